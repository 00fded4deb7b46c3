"""A predictor that knows the future: the drone's true positions at the query times.

Simulation only (it reads the world's truth). The tracking bench drives each controller with it
beside the real predictor, so that the table separates what the controller loses from what the
forecast loses: with the true future the remaining error is the controller's (and the vehicle's,
and the estimate-free timing of a forecast issued per lidar frame); the gap to the real pipeline
is the forecast's.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Literal, get_args

import numpy as np

from runtime.predictor.base import Forecast, History
from runtime.sim.world import World, drifted_track

#: "truth": the drone's positions; "drift": without the high-frequency jitter (the nominal track
#: and the crosswind drift), the most any forecast could know: the jitter's 1-2 Hz wobble of
#: 5 mm bends the true path by up to ~0.4 /m, which a controller that trusts the path's curvature
#: chases (the MPC's steering then oscillates at the jitter's frequency).
TrueFutureKind = Literal["truth", "drift"]


def without_jitter(world: World) -> World:
    """`world` with the drone on its nominal track plus the drift: the jitter taken out."""
    return replace(world, xy=drifted_track(world.nominal, world.drift))


class TrueFuture:
    """`predict` returns the truth at the query times, whatever the history says."""

    name = "true_future"

    def __init__(self, world: World, kind: TrueFutureKind = "truth") -> None:
        if kind not in get_args(TrueFutureKind):
            raise ValueError(f"true future kind {kind!r}: one of {', '.join(get_args(TrueFutureKind))}")
        self.world = world if kind == "truth" else without_jitter(world)

    def predict(self, history: History, query_t: np.ndarray) -> Forecast:
        t = np.asarray(query_t, dtype=float)
        return Forecast(t=t, xy=self.world.drone_position(t))
