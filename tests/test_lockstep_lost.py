"""The lockstep loop withholds a forecast with no detection taken for `forecast_max_lost_s`, as the
tracker node does (runtime/nodes/tracker.py; docs/reliability.md "No forecast without a recent
detection"). Until session 23 only the node did: blind for 8 s, the lockstep MPC drove on the
estimator's coasting forecasts, 8.4 m from 10 s."""

from __future__ import annotations

import numpy as np
import pytest

from runtime.bench.tracking import run_pipeline
from runtime.estimator.base import LidarFrame
from runtime.scenario.model import load_scenario
from runtime.sim.lockstep import DirectDetections
from runtime.tracker_config import load_tracker

BLIND = (10.0, 18.0)  # every detection removed in this span


class BlindSpan(DirectDetections):
    """The direct detections with every one in BLIND removed."""

    def frame(self, i, truth_xy, true_pose, odom, previous):
        frame = super().frame(i, truth_xy, true_pose, odom, previous)
        return LidarFrame(frame.t, None) if BLIND[0] <= frame.t < BLIND[1] else frame


@pytest.fixture(scope="module")
def blind_runs():
    scenario = load_scenario(None, {"duration_s": 22.0})
    return {
        bound: run_pipeline(
            scenario, load_tracker(None, {"tracking.forecast_max_lost_s": bound}), 1, "mpc", source=BlindSpan
        )
        for bound in (4.0, 1000.0)
    }


def _speed_at(run, t: float) -> float:
    return float(run.vehicle[int(np.searchsorted(run.t, t)), 3])


def test_blind_for_longer_than_the_bound_the_lockstep_vehicle_brakes(blind_runs):
    run = blind_runs[4.0]
    newest = BLIND[0] - 0.1  # about the newest detection taken before the blind span
    assert _speed_at(run, newest + 3.5) > 0.7  # forecasts still handed over: it drives on
    assert _speed_at(run, newest + 5.5) < 0.1  # braked from 4 s after it
    stopped = (run.t > newest + 5.5) & (run.t < BLIND[1])
    assert np.all(run.vehicle[stopped, 3] < 0.1)
    # A detection brings the forecasts back: it sets off again
    assert _speed_at(run, BLIND[1] + 3.0) > 0.5


def test_the_bound_is_what_stops_it(blind_runs):
    # The same frames with a bound the blind span never reaches: it drives on blind, as it did
    assert _speed_at(blind_runs[1000.0], BLIND[1] - 0.5) > 0.7
