"""The trajectory-predictor interface: the estimator's recent output in, timed future points out.

A predictor is a pure function of the history it is given (no hidden state), so a node and the
lockstep runner call it the same way and a test can feed it any history.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np


@dataclass(frozen=True)
class History:
    """Target estimates, oldest first: times (N,) in seconds, positions (N, 2) in Sigma_G."""

    t: np.ndarray
    xy: np.ndarray

    def __len__(self) -> int:
        return int(self.t.shape[0])


@dataclass(frozen=True)
class Forecast:
    """Predicted target positions at the query times (absolute seconds)."""

    t: np.ndarray  # (H,)
    xy: np.ndarray  # (H, 2)
    ok: bool = True
    reason: str = ""
    j_score: float | None = None  # ATP's disturbance score J_LM, where the method has one
    weights: tuple[float, float] | None = None  # ATP's (CLAV, CV) weights, where it has them


class TrajectoryPredictor(Protocol):
    def predict(self, history: History, query_t: np.ndarray) -> Forecast: ...
