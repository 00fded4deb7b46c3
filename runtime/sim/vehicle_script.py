"""Open-loop vehicle: drives the drone's nominal track a fixed time behind it.

Used where no controller runs (estimation-only benches and tests): the vehicle moves and turns like
a tracking UGV would, so the estimators see the paper's moving, rotating turntable.
"""

from __future__ import annotations

import numpy as np

from runtime.estimator.base import Odometry
from runtime.geometry import Pose2D
from runtime.scenario.tracks import NominalTrack


class ScriptedVehicle:
    def __init__(self, track: NominalTrack, lag_s: float) -> None:
        self.track, self.lag = track, lag_s
        self._t = track.t
        self._heading = track.heading(track.t)
        self._speed = np.hypot(*track.velocity(track.t).T)
        self._yaw_rate = np.gradient(self._heading, self._t)

    def odometry(self, t: float) -> Odometry:
        """True pose, speed and yaw rate at time t."""
        tau = max(t - self.lag, 0.0)
        x, y = self.track.position(tau)
        heading = float(np.interp(tau, self._t, self._heading))
        moving = t >= self.lag
        speed = float(np.interp(tau, self._t, self._speed)) if moving else 0.0
        yaw_rate = float(np.interp(tau, self._t, self._yaw_rate)) if moving else 0.0
        return Odometry(Pose2D(float(x), float(y), heading), speed, yaw_rate)
