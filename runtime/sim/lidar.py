"""The simulated lidar on its turntable: frame times, dropouts and detection noise.

All random draws of a run are made up front from the seed (`LidarSchedule`), independent of where
the vehicle drives, so the same seed gives the same sensor noise in open loop, closed loop and the
distributed bench. `observe` then turns the true geometry of one frame into a detection in Sigma_T
(Eq. 6, seen from the vehicle's true pose).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from runtime.estimator.base import LidarFrame, Odometry
from runtime.geometry import Pose2D, TurntableMount, global_to_turntable
from runtime.scenario.model import LidarSpec, Scenario


@dataclass(frozen=True)
class LidarSchedule:
    t: np.ndarray  # (K,) sensor stamps of the frames
    detected: np.ndarray  # (K,) bool: False where the frame has no target (a dropout)
    noise: np.ndarray  # (K, 2) detection error in Sigma_T, m (outliers and re-acquisition shifts included)
    pose_noise: np.ndarray  # (K, 3) localisation error (x, y, heading) of the vehicle at the frame
    odom_noise: np.ndarray  # (K, 2) odometry error (speed m/s, yaw rate rad/s) at the frame

    def __len__(self) -> int:
        return int(self.t.size)


def mount_of(spec: LidarSpec) -> TurntableMount:
    return TurntableMount(spec.mount.x, spec.mount.y, math.radians(spec.mount.yaw_deg))


def make_schedule(scenario: Scenario, seed: int) -> LidarSchedule:
    spec = scenario.lidar
    rng = np.random.default_rng([seed, 0x11DA2])
    period = 1.0 / spec.rate_hz
    n_max = math.ceil(scenario.duration_s / period * 1.5) + 2
    # Interval fluctuation, clipped so frames never run backwards or bunch up absurdly.
    intervals = np.clip(period + spec.jitter_std_s * rng.standard_normal(n_max), 0.3 * period, 3 * period)
    t = np.concatenate([[period], period + np.cumsum(intervals)])
    t = t[t <= scenario.duration_s]
    k = t.size
    detected = np.ones(k, dtype=bool)
    starts = rng.random(k) < spec.dropout_probability
    # Burst lengths are geometric with the given mean (>= 1 frame).
    lengths = rng.geometric(1.0 / spec.burst_mean_frames, k)
    i = 0
    while i < k:
        if starts[i]:
            detected[i : i + lengths[i]] = False
            i += lengths[i]
        else:
            i += 1
    noise = spec.noise_std_m * rng.standard_normal((k, 2))
    wild = rng.random(k) < spec.outlier_probability
    noise[wild] += spec.outlier_std_m * rng.standard_normal((int(wild.sum()), 2))
    if spec.reacquire_shift_m > 0.0:  # off: not even a zero added (a -0.0 error stays -0.0)
        noise += reacquire_shifts(detected, spec, seed)
    veh = scenario.vehicle
    pose_noise = np.column_stack(
        [
            veh.pose_noise_m * rng.standard_normal((k, 2)),
            math.radians(veh.heading_noise_deg) * rng.standard_normal(k),
        ]
    )
    odom_noise = np.column_stack(
        [
            veh.speed_noise_mps * rng.standard_normal(k),
            math.radians(veh.yaw_rate_noise_dps) * rng.standard_normal(k),
        ]
    )
    return LidarSchedule(t, detected, noise, pose_noise, odom_noise)


def reacquire_shifts(detected: np.ndarray, spec: LidarSpec, seed: int) -> np.ndarray:
    """(K, 2) extra detection error in Sigma_T: `reacquire_shift_m` in a uniformly random direction
    on a detected frame after a dropped one, with `reacquire_shift_probability`; zero elsewhere.

    Its own generator, so the schedule's other draws (and, with the shift off, every schedule) stay
    what they were. Per re-acquisition an angle, then the coin, in the order and from the seed the
    notes' injection used (issue 4's session-21 repro.py "dropout:D:P"), so on direct detections
    this is that injection draw for draw."""
    shifts = np.zeros((detected.size, 2))
    reacquired = np.flatnonzero(detected[1:] & ~detected[:-1]) + 1
    draws = np.random.default_rng([seed, 0x5EA4C]).random((reacquired.size, 2))
    angle = 2.0 * np.pi * draws[:, 0]
    moved = draws[:, 1] < spec.reacquire_shift_probability
    k = reacquired[moved]
    shifts[k] = spec.reacquire_shift_m * np.column_stack([np.cos(angle[moved]), np.sin(angle[moved])])
    return shifts


def observe(
    schedule: LidarSchedule, k: int, drone_xy: np.ndarray, true_pose: Pose2D, mount: TurntableMount
) -> LidarFrame:
    """Frame k as the sensor reports it: the true relative position plus noise, or no target."""
    if not schedule.detected[k]:
        return LidarFrame(float(schedule.t[k]), None)
    p_t = global_to_turntable(drone_xy, true_pose, mount) + schedule.noise[k]
    return LidarFrame(float(schedule.t[k]), p_t)


def measured_odometry(schedule: LidarSchedule, k: int, true: Odometry) -> Odometry:
    """The vehicle's own (noisy) localisation and odometry at frame k."""
    dx, dy, dh = schedule.pose_noise[k]
    dv, dw = schedule.odom_noise[k]
    pose = Pose2D(true.pose.x + dx, true.pose.y + dy, true.pose.heading + dh)
    return Odometry(pose, true.speed + dv, true.yaw_rate + dw)
