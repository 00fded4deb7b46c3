"""The tracker node's core without I/O: what it publishes when the estimator starts a new track
and when a payload cannot or must not be built."""

from __future__ import annotations

import math

import numpy as np

from runtime.estimator.base import Estimate
from runtime.messages import MAX_SPEED_MPS, Detection, VehiclePose
from runtime.nodes.tracker import FORECAST_SLACK_M, TrackerCore
from runtime.predictor.base import Forecast

T0 = 1_800_000_000.0


def _core() -> TrackerCore:
    from runtime.demo import SIM_DEPLOYMENT
    from runtime.nodes.settings import load_deployment, mount_of
    from runtime.tracker_config import load_tracker

    dep = load_deployment(SIM_DEPLOYMENT)
    return TrackerCore(dep, load_tracker(dep.resolve(dep.tracker)), mount_of(dep.perception))


def _still(t: float) -> VehiclePose:
    return VehiclePose(stamp=t, x=0.0, y=0.0, heading=0.0, speed=0.0, steering=0.0)


def test_a_new_track_is_forecast_from_its_own_estimates_only() -> None:
    """The shipped IMM re-initialises on its own after rejections; fitted across the jump, the
    blend forecast a target standing still at 300 m 1-2 km away. Now the forecasts are withheld
    until the new track is warm, and each published one stays by its target."""
    core = _core()
    statuses, ends = [], []
    for k in range(80):
        x = 3.0 if k < 40 else 300.0  # a target standing still, then the track switches
        det = Detection.hit(T0 + 0.1 * k, x, 0.0).model_copy(update={"seq": k})
        pred, finish = core.step_prediction_first(det, _still(det.stamp))
        est = finish()
        statuses.append(est.status if est is not None else None)
        ends.append(None if pred is None else (pred.x[-1], pred.y[-1]))
    first_init = statuses.index("init", 40)
    assert ends[first_init] is None  # the new track's first estimate: nothing to fit yet
    published = [e for e in ends[first_init:] if e is not None]
    assert published, "the new track never got a forecast"
    assert all(math.dist(e, (300.3, 0.0)) < 1.0 for e in published), published  # 0.3: the mount


class _Wild:
    """A predictor whose forecast ends far off, as an extrapolation of wild inputs does."""

    def predict(self, history, query_t):
        xy = np.column_stack([np.linspace(0.0, 5e4, len(query_t)), np.zeros(len(query_t))])
        return Forecast(np.asarray(query_t), xy)


def test_an_implausible_forecast_is_withheld_and_the_estimate_still_goes_out() -> None:
    core = _core()
    core.predictor = _Wild()
    counted: list[tuple[str, str]] = []
    core.on_refuse = lambda key, reason, msg: counted.append((key, reason))
    for k in range(3):
        det = Detection.hit(T0 + 0.1 * k, 3.0, 0.0).model_copy(update={"seq": k})
        pred, finish = core.step_prediction_first(det, _still(det.stamp))
        assert pred is None
        assert finish() is not None
    assert core.refused["prediction_implausible"] == 3
    assert counted == [("target/prediction", "implausible")] * 3  # the node's drops report
    # What a forecast may reach: the fastest target the bus carries over the horizon, plus slack.
    reach = MAX_SPEED_MPS * float(core.offsets[-1]) + FORECAST_SLACK_M
    assert reach < 5e4 and core.refused["prediction_invalid"] == 0


class _Turning:
    """An estimator that reports an absurd velocity (a relative-frame filter's first frames)."""

    def step(self, frame, odom):
        return Estimate(frame.t, np.array([3.0, 0.0]), np.eye(2) * 1e-3, np.array([24.0, 0.0]), "updated")

    def reset(self) -> None:
        pass


def test_an_estimate_with_an_implausible_velocity_goes_out_without_it() -> None:
    core = _core()
    core.estimator = _Turning()
    det = Detection.hit(T0, 3.0, 0.0)
    _pred, finish = core.step_prediction_first(det, _still(T0))
    est = finish()
    assert est is not None and (est.x, est.y) == (3.0, 0.0)
    assert est.vx is None and est.vy is None
    assert core.refused["estimate_velocity_implausible"] == 1


def test_a_forecast_grid_finer_than_a_message_holds_is_refused_at_load() -> None:
    """The tracker publishes its forecast as one target/prediction message: a grid of more points
    than the message carries loaded, and then every prediction was withheld as invalid."""
    import pytest

    from runtime.errors import ConfigError
    from runtime.messages import MAX_PREDICTION_POINTS
    from runtime.tracker_config import load_tracker

    edge = 2.0 / (MAX_PREDICTION_POINTS - 1)  # the shipped 2 s horizon in exactly 500 points
    cfg = load_tracker(overrides={"tracking.forecast_step_s": edge})
    core = _core()
    core.offsets = np.arange(0.0, cfg.tracking.forecast_horizon_s + 1e-9, edge)
    assert core.offsets.size == MAX_PREDICTION_POINTS
    for k in range(20):  # the largest grid the file allows goes out
        det = Detection.hit(T0 + 0.1 * k, 3.0, 0.0).model_copy(update={"seq": k})
        pred, finish = core.step_prediction_first(det, _still(det.stamp))
        finish()
    assert pred is not None and len(pred.t) == MAX_PREDICTION_POINTS
    assert core.refused["prediction_invalid"] == 0
    with pytest.raises(ConfigError, match=r"tracking.forecast_step_s: .*572 forecast points .* at most 500"):
        load_tracker(overrides={"tracking.forecast_step_s": 0.0035})


class _Broken:
    """An estimator whose belief went non-finite (a numerical failure)."""

    def __init__(self) -> None:
        self.resets = 0

    def step(self, frame, odom):
        return Estimate(frame.t, np.array([np.nan, 0.0]), np.eye(2), status="updated")

    def reset(self) -> None:
        self.resets += 1


def test_a_non_finite_estimate_resets_the_estimator():
    """Its payload was refused before the divergence detector ran, so nothing reset the estimator
    and the tracker stayed silent for good."""
    core = _core()
    core.estimator = _Broken()
    for k in range(5):
        det = Detection.hit(T0 + 0.1 * k, 3.0, 0.0).model_copy(update={"seq": k})
        pred, finish = core.step_prediction_first(det, _still(det.stamp))
        assert pred is None and finish() is None
    assert core.estimator.resets == 5 and core.refused["estimate_non_finite"] == 5
