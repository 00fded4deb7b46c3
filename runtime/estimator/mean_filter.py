"""The paper's baseline: a moving average of the last detections, converted to the global frame."""

from __future__ import annotations

from collections import deque

import numpy as np
from pydantic import Field

from runtime.config import Frozen
from runtime.estimator.base import Estimate, LidarFrame, Odometry
from runtime.estimator.observation import SensorNoise, invert
from runtime.geometry import TurntableMount


class MeanFilterParams(Frozen):
    window: int = Field(2, ge=1, le=100, description="detections averaged (tuned: see docs/estimators.md)")


class MeanFilter:
    """Average of the last `window` detections in Sigma_G; holds its value through dropouts."""

    Params = MeanFilterParams

    def __init__(self, params: MeanFilterParams, mount: TurntableMount, noise: SensorNoise) -> None:
        self.params, self.mount, self.noise = params, mount, noise
        self._points: deque[np.ndarray] = deque(maxlen=params.window)

    def reset(self) -> None:
        self._points.clear()

    def shift_clock(self, dt: float) -> None:
        """Nothing to move: the mean keeps no times."""

    def step(self, frame: LidarFrame, odom: Odometry) -> Estimate:
        status = "predicted"
        if frame.position is not None and np.all(np.isfinite(frame.position)):
            self._points.append(invert(frame.position, odom.pose, self.mount))
            status = "updated"
        if not self._points:
            return Estimate(frame.t, np.full(2, np.nan), np.full((2, 2), np.nan), status="waiting")
        pts = np.asarray(self._points)
        var = self.noise.detection_std_m**2 / len(pts)
        return Estimate(frame.t, pts.mean(axis=0), np.eye(2) * var, status=status)
