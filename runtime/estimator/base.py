"""The estimator interface: lidar frames plus odometry in, the target's global position out.

Every estimator is a pure core (numpy in, numbers out, explicit float time, no I/O). It keeps its
own belief between calls; `reset()` forgets it. A frame without a target (a dropped detection) is
still a call: the estimator predicts through it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from runtime.geometry import Pose2D


@dataclass(frozen=True)
class Odometry:
    """What the vehicle knows of itself at a frame's time (its own localisation, possibly noisy)."""

    pose: Pose2D
    speed: float = 0.0  # m/s along the body x axis
    yaw_rate: float = 0.0  # rad/s; Eq. (2): 2 v tan(delta) / L


@dataclass(frozen=True)
class LidarFrame:
    """One lidar frame: the sensor's stamp and the target in Sigma_T, or None when not detected.

    A frame is checked where it is made: a non-finite stamp or a position that is not two numbers
    is a ValueError. Inside an estimator the first froze the filter's clock for good (a stamp of
    inf: no frame after it is ever newer), and the paper EKF took a one-element position broadcast
    to both axes as a detection. A NaN or infinite coordinate is a frame without a detection, as
    before: the estimators predict through it."""

    t: float
    position: np.ndarray | None  # (2,) metres in the turntable frame

    def __post_init__(self) -> None:
        if not math.isfinite(self.t):
            raise ValueError(f"lidar frame stamp {self.t!r} is not finite")
        p = self.position
        # The hot path's frames (a float (2,) array) pass without a numpy call
        if p is not None and not (isinstance(p, np.ndarray) and p.shape == (2,) and p.dtype == np.float64):
            position = np.asarray(p, dtype=float)
            if position.shape != (2,):
                raise ValueError(f"lidar frame position must be 2 numbers (x, y), got shape {position.shape}")
            object.__setattr__(self, "position", position)


@dataclass(frozen=True)
class Estimate:
    """The estimated target state in Sigma_G at time t."""

    t: float
    position: np.ndarray  # (2,)
    covariance: np.ndarray  # (2, 2) of the position
    velocity: np.ndarray | None = None  # (2,) when the estimator has one
    status: str = "updated"  # "updated" | "predicted" | "rejected" | "init" | "waiting"
    extras: dict[str, float] = field(default_factory=dict)

    @property
    def valid(self) -> bool:
        return self.status != "waiting"


class Estimator(Protocol):
    """One verb: a frame in, an estimate out."""

    def step(self, frame: LidarFrame, odom: Odometry) -> Estimate: ...

    def reset(self) -> None: ...

    def shift_clock(self, dt: float) -> None:
        """The frames' clock was stepped by dt (the tracker node tells a step from a gap): every
        time the belief holds moves with it, so the next frame's dt is the time that passed."""
        ...
