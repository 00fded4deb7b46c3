"""The fast cores give the results of the code they replaced (tests/legacy_fastcore), to 1e-12.

The old IMM/Kalman/motion/observation and ATP/common modules are kept verbatim under
tests/legacy_fastcore; here both run side by side, on simulated tracker inputs that visit every
branch (init, predict-only, gated rejections, re-initialisation, long gaps) and in a full
closed-loop lockstep run of deploy/scenarios/paper.toml as the "mpc" pipeline runs it.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from runtime.estimator import make_estimator
from runtime.estimator.base import Estimate
from runtime.geometry import TurntableMount
from runtime.predictor import History, make_predictor
from tests.fastcore_inputs import FORECAST_OFFSETS, atp_history, tracker_frames
from tests.legacy_fastcore import atp as legacy_atp
from tests.legacy_fastcore import imm as legacy_imm
from tests.legacy_fastcore import kalman as legacy_kalman
from tests.legacy_fastcore import observation as legacy_obs

TOL = 1e-12


def _legacy_noise(noise):
    return legacy_obs.SensorNoise(*(getattr(noise, f.name) for f in dataclasses.fields(noise)))


def _close(a, b) -> bool:
    if a is None or b is None:
        return a is None and b is None
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return a.shape == b.shape and bool(np.allclose(a, b, rtol=TOL, atol=TOL, equal_nan=True))


def assert_same_estimate(new: Estimate, old) -> None:
    assert (new.t, new.status) == (old.t, old.status)
    assert _close(new.position, old.position)
    assert _close(new.covariance, old.covariance)
    assert _close(new.velocity, old.velocity)
    assert new.extras.keys() == old.extras.keys()
    for key in new.extras:
        assert _close(new.extras[key], old.extras[key]), key


def assert_same_forecast(new, old) -> None:
    assert (new.ok, new.reason) == (old.ok, old.reason)
    assert _close(new.t, old.t) and _close(new.xy, old.xy)
    assert _close(new.j_score, old.j_score) and _close(new.weights, old.weights)


class SideBySideEstimator:
    """Steps the new and the old estimator on every frame, asserts equality, returns the new one's."""

    def __init__(self, new, old) -> None:
        self.new, self.old, self.frames = new, old, 0

    def reset(self) -> None:
        self.new.reset()
        self.old.reset()

    def step(self, frame, odom):
        est = self.new.step(frame, odom)
        assert_same_estimate(est, self.old.step(frame, odom))
        self.frames += 1
        return est


class SideBySidePredictor:
    def __init__(self, new, old) -> None:
        self.new, self.old, self.calls = new, old, 0

    def predict(self, history, query_t):
        fc = self.new.predict(history, query_t)
        assert_same_forecast(fc, self.old.predict(History(history.t.copy(), history.xy.copy()), query_t))
        self.calls += 1
        return fc


IMM_VARIANTS = [
    {},  # the mpc pipeline's params, below
    {"frame": "global_turn"},
    {"frame": "relative"},
    {"quiet_accel_psd": 0.003, "sojourn_s": 3.0},
]


def _imm_pair(tracker, mount, overrides):
    params = {**tracker.pipeline_estimator_params("mpc"), **overrides}
    noise = tracker.sensor.noise()
    new = make_estimator("imm", params, mount, noise)
    old = legacy_imm.Imm(legacy_imm.ImmParams(**params), mount, _legacy_noise(noise))
    return SideBySideEstimator(new, old)


@pytest.mark.parametrize("overrides", IMM_VARIANTS)
@pytest.mark.parametrize("mount", [TurntableMount(), TurntableMount(0.2, 0.05, 0.03)])
def test_imm_matches_legacy(tracker, mount, overrides):
    pair = _imm_pair(tracker, mount, overrides)
    statuses = set()
    for frame, odom in tracker_frames(700, seed=3, mount=mount):
        statuses.add(pair.step(frame, odom).status)
    assert statuses == {"init", "updated", "predicted", "rejected", "waiting"}


@pytest.mark.parametrize(
    ("name", "legacy_cls"),
    [
        ("cv_ekf", legacy_kalman.CvEkf),
        ("ekf_cv", legacy_kalman.EkfCv),
        ("singer_ekf", legacy_kalman.SingerEkf),
    ],
)
def test_gated_ekfs_match_legacy(tracker, name, legacy_cls):
    """The shared Kalman and motion code changed under these too."""
    mount, noise = TurntableMount(0.2, 0.05, 0.03), tracker.sensor.noise()
    params = tracker.estimator.get(name, {})
    new = make_estimator(name, params, mount, noise)
    old = legacy_cls(legacy_cls.Params(**params), mount, _legacy_noise(noise))
    pair = SideBySideEstimator(new, old)
    for frame, odom in tracker_frames(400, seed=5, mount=mount):
        pair.step(frame, odom)


ATP_VARIANTS = [
    {},  # the shipped [predictor.atp]
    {"n_l": 20, "order": 2, "omega_max": 1.5},
    {"fit": "y_of_x"},
    {"cv_velocity": "latest", "origin": "fit", "final_order": 5},
    {"clip_j": False, "h": 40.0},
]


@pytest.mark.parametrize("overrides", ATP_VARIANTS)
def test_atp_matches_legacy(tracker, overrides):
    params = {**tracker.predictor["atp"], **overrides}
    pair = SideBySidePredictor(
        make_predictor("atp", params), legacy_atp.ATP(legacy_atp.ATPParams(**params))
    )
    for i in range(150):
        t, xy = atp_history(i)
        n = [150, 150, 150, 1, 2, 5, 9, 10, 11, 40][i % 10]  # warm-up and short histories too
        pair.predict(History(t[-n:], xy[-n:]), t[-1] + FORECAST_OFFSETS)
    assert pair.calls == 150
    # Inputs the template must clean: NaN rows, repeated and out-of-order stamps.
    t, xy = atp_history(7)
    xy[3] = np.nan
    t[100] = t[99]
    t[[50, 51]] = t[[51, 50]]
    pair.predict(History(t, xy), t[-1] + FORECAST_OFFSETS)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 4])  # seed 4: the 0.8 s dropout of deploy/tracker.toml's notes
def test_closed_loop_lockstep_matches_legacy(paper_scenario, tracker, seed):
    """A full lockstep run of the paper scenario as the "mpc" pipeline, both cores side by side."""
    from runtime.sim.closed_loop import run_tracking
    from runtime.sim.lidar import mount_of
    from runtime.tracker_config import vehicle_path
    from runtime.vehicle.params import load_vehicle

    pipe = tracker.tracking.pipelines["mpc"]
    est = _imm_pair(tracker, mount_of(paper_scenario.lidar), {})
    params = tracker.predictor["atp"]
    pred = SideBySidePredictor(make_predictor("atp", params), legacy_atp.ATP(legacy_atp.ATPParams(**params)))
    run = run_tracking(
        paper_scenario,
        seed,
        est,
        pred,
        pipe.controller,
        tracker.controller.get(pipe.controller, {}),
        load_vehicle(vehicle_path(tracker)),
        forecast_horizon_s=tracker.tracking.forecast_horizon_s,
        forecast_step_s=tracker.tracking.forecast_step_s,
        history_len=tracker.prediction.history_len,
    )
    assert est.frames > 100 and pred.calls > 100 and run.t.size > 100
    print(f"seed {seed}: {est.frames} frames, {pred.calls} forecasts, {run.t.size} control ticks compared")
