"""Frames of the bridge: the sensor on the turntable, and the turntable plane.

A lidar reports points in its own frame Sigma_L. It sits on the turntable at `SensorExtrinsic`
(translation and roll/pitch/yaw, Sigma_L -> Sigma_T). The estimator wants the target's planar
position in Sigma_T (Sec. II-A): the first two coordinates after the extrinsic. z stays in Sigma_T
for the detector's height band (the ground lies at `ground_z_m` there, below the turntable).
"""

from __future__ import annotations

import math

import numpy as np
from pydantic import Field

from runtime.config import Frozen
from runtime.geometry import Pose2D, TurntableMount, global_to_turntable


class SensorExtrinsic(Frozen):
    """Pose of the lidar on the turntable (Sigma_L -> Sigma_T); identity when it sits at the axis."""

    x: float = Field(0.0, allow_inf_nan=False, description="lidar origin in Sigma_T, m")
    y: float = Field(0.0, allow_inf_nan=False, description="lidar origin in Sigma_T, m")
    z: float = Field(0.0, allow_inf_nan=False, description="lidar origin above the turntable plane, m")
    roll_deg: float = Field(0.0, allow_inf_nan=False, description="rotation about x, deg")
    pitch_deg: float = Field(0.0, allow_inf_nan=False, description="rotation about y, deg")
    yaw_deg: float = Field(0.0, allow_inf_nan=False, description="rotation about z, deg")

    def rotation(self) -> np.ndarray:
        """R = Rz(yaw) Ry(pitch) Rx(roll): maps a vector of Sigma_L into Sigma_T."""
        r, p, y = (math.radians(a) for a in (self.roll_deg, self.pitch_deg, self.yaw_deg))
        cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
        rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
        ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
        rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
        return rz @ ry @ rx

    @property
    def is_identity(self) -> bool:
        return not any((self.x, self.y, self.z, self.roll_deg, self.pitch_deg, self.yaw_deg))

    def to_turntable(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) points of Sigma_L -> Sigma_T (float32 in, float32 out; the input is not mutated)."""
        if self.is_identity:  # the common case costs nothing on 40 000 points
            return points
        r = self.rotation().astype(np.float32)
        return points @ r.T + np.array([self.x, self.y, self.z], dtype=np.float32)


def predicted_in_turntable(
    position: np.ndarray,
    velocity: np.ndarray | None,
    t_estimate: float,
    t_frame: float,
    pose: Pose2D,
    mount: TurntableMount,
) -> np.ndarray:
    """The tracker's estimate (Sigma_G) carried to the frame's stamp and seen from the vehicle (Sigma_T)."""
    p = np.asarray(position, dtype=float)
    if velocity is not None:
        p = p + np.asarray(velocity, dtype=float) * max(0.0, t_frame - t_estimate)
    return global_to_turntable(p, pose, mount)
