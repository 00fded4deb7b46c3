"""The lidar observation model (Eq. 6) and its Jacobians, shared by the Kalman estimators.

h(X) = R_T^T [ R_B^T (X - P_B) - ^B P_T ]: the target's global position X seen in Sigma_T.
H = dh/dX. M = dh/d(zeta) for zeta = [detection noise (2), vehicle pose noise x, y, theta]: the
vehicle's own localisation error enters the observation (the M of Eq. 9), so a noisy pose widens
the innovation covariance instead of being ignored.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from runtime.geometry import Pose2D, TurntableMount, global_to_turntable, rotation, turntable_to_global

_J = np.array([[0.0, -1.0], [1.0, 0.0]])  # d R(theta) / d theta = R(theta) @ _J


@dataclass(frozen=True)
class SensorNoise:
    """What the estimators assume of the sensor and of the vehicle's localisation (std devs)."""

    detection_std_m: float
    pose_std_m: float = 0.0
    heading_std_rad: float = 0.0
    speed_std_mps: float = 0.0  # odometry speed error (xi_xB, xi_yB of Eq. 2)
    yaw_rate_std_rad: float = 0.0  # odometry yaw-rate error (xi_thetaB)

    @cached_property
    def r(self) -> np.ndarray:
        """diag of the detection, pose and heading variances (read-only: computed once, shared)."""
        r = np.diag(
            [
                self.detection_std_m**2,
                self.detection_std_m**2,
                self.pose_std_m**2,
                self.pose_std_m**2,
                self.heading_std_rad**2,
            ]
        )
        r.flags.writeable = False
        return r


def h(x: np.ndarray, pose: Pose2D, mount: TurntableMount) -> np.ndarray:
    return global_to_turntable(x, pose, mount)


def jacobians(x: np.ndarray, pose: Pose2D, mount: TurntableMount) -> tuple[np.ndarray, np.ndarray]:
    """H (2x2) and M (2x5) of Eq. 6 at the target position x."""
    r_b, r_t = rotation(pose.heading), rotation(mount.yaw)
    h_x = r_t.T @ r_b.T
    # d/dtheta of R_B^T (X - P_B) = -(R_B J)^T (X - P_B) = J^T R_B^T d... written out:
    d_theta = r_t.T @ (r_b @ _J).T @ (x - pose.position)
    m = np.column_stack([np.eye(2), -h_x, d_theta])
    return h_x, m


def invert(z: np.ndarray, pose: Pose2D, mount: TurntableMount) -> np.ndarray:
    """A detection in Sigma_T back to the global frame (Eq. 4)."""
    return turntable_to_global(z, pose, mount)


def innovation_covariance(
    x: np.ndarray, p: np.ndarray, pose: Pose2D, mount: TurntableMount, noise: SensorNoise
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """H, M R M^T and S = H P H^T + M R M^T for the position block p."""
    h_x, m = jacobians(x, pose, mount)
    mrm = m @ noise.r @ m.T
    return h_x, mrm, h_x @ p @ h_x.T + mrm
