"""A predictor that knows the future: the drone's true positions at the query times.

Simulation only (it reads the world's truth). The tracking bench drives each controller with it
beside the real predictor, so that the table separates what the controller loses from what the
forecast loses: with the true future the remaining error is the controller's (and the vehicle's,
and the estimate-free timing of a forecast issued per lidar frame); the gap to the real pipeline
is the forecast's.
"""

from __future__ import annotations

import numpy as np

from runtime.predictor.base import Forecast, History
from runtime.sim.world import World


class TrueFuture:
    """`predict` returns the truth at the query times, whatever the history says."""

    name = "true_future"

    def __init__(self, world: World) -> None:
        self.world = world

    def predict(self, history: History, query_t: np.ndarray) -> Forecast:
        t = np.asarray(query_t, dtype=float)
        return Forecast(t=t, xy=self.world.drone_position(t))
