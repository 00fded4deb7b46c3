"""The divergence detector: has the estimator stopped agreeing with what the lidar sees?

A Kalman-type estimator that has drifted (a bad initialisation, a manoeuvre its model cannot
follow, a run of outliers it accepted) can lock itself out: its gate rejects the real target as
an outlier, frame after frame, while its covariance still looks plausible. The detector watches,
per frame with a detection, the normalised distance between the detection (in Sigma_G) and the
estimate,

    d2 = e^T (P + R)^-1 e,     e = z - x_hat,   R = sigma_z^2 I

and declares divergence after `consecutive` frames with d2 above `gate_d2` *and* |e| above
`gate_m` (both: a tiny covariance must not turn centimetres into divergence). It also declares it
at once for numbers no estimator should produce: non-finite values, a covariance trace above
`max_cov_trace_m2`, or a non-positive-definite covariance. The node then resets the estimator
(and the predictor's history), which re-initialises from the next detection.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pydantic import Field

from runtime.config import Frozen


class DivergenceParams(Frozen):
    """When the tracker resets its estimator."""

    gate_d2: float = Field(
        13.8, gt=0, description="chi-square gate of the normalised distance (99.9 % for 2 dof)"
    )
    gate_m: float = Field(1.0, gt=0, description="and the detection must be at least this far, m")
    consecutive: int = Field(5, ge=1, description="frames in a row beyond the gate -> diverged")
    max_cov_trace_m2: float = Field(100.0, gt=0, description="covariance trace above this -> diverged, m^2")
    meas_std_m: float = Field(0.05, gt=0, description="sigma_z of R = sigma_z^2 I, m")


@dataclass(frozen=True, slots=True)
class Verdict:
    diverged: bool
    reason: str  # "ok" | "no_detection" | "far" | "non_finite" | "covariance" | "inconsistent"
    d2: float  # the frame's normalised distance (nan without a detection)
    streak: int  # frames in a row beyond the gate


class DivergenceDetector:
    """See the module docstring. State: the current streak only."""

    def __init__(self, params: DivergenceParams | None = None) -> None:
        self.params = params or DivergenceParams()
        self.streak = 0
        self.resets = 0

    def check(self, position: np.ndarray, covariance: np.ndarray, z: np.ndarray | None) -> Verdict:
        """One frame: the estimate (position (2,), covariance (2, 2)) and the detection in Sigma_G."""
        p = self.params
        x = np.asarray(position, dtype=float)
        cov = np.asarray(covariance, dtype=float)
        if x.shape != (2,) or cov.shape != (2, 2):
            return self._diverged("inconsistent", math.nan)
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(cov))):
            return self._diverged("non_finite", math.nan)
        if np.trace(cov) > p.max_cov_trace_m2:
            return self._diverged("covariance", math.nan)
        s = 0.5 * (cov + cov.T) + (p.meas_std_m**2) * np.eye(2)
        if s[0, 0] <= 0 or np.linalg.det(s) <= 0:
            return self._diverged("covariance", math.nan)
        if z is None:
            return Verdict(False, "no_detection", math.nan, self.streak)  # coasting is not diverging
        zz = np.asarray(z, dtype=float)
        if zz.shape != (2,) or not np.all(np.isfinite(zz)):
            return Verdict(False, "no_detection", math.nan, self.streak)
        e = zz - x
        d2 = float(e @ np.linalg.solve(s, e))
        if d2 > p.gate_d2 and float(np.hypot(*e)) > p.gate_m:
            self.streak += 1
            if self.streak >= p.consecutive:
                return self._diverged("far", d2)
            return Verdict(False, "far", d2, self.streak)
        self.streak = 0
        return Verdict(False, "ok", d2, 0)

    def _diverged(self, reason: str, d2: float) -> Verdict:
        self.streak = 0
        self.resets += 1
        return Verdict(True, reason, d2, 0)
