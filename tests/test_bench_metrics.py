"""The bench's reductions on made-up runs: what a figure means (runtime/bench/tracking.py, metrics.py)."""

from __future__ import annotations

import numpy as np
import pytest

from runtime.bench.metrics import seed_max
from runtime.bench.tracking import tick_weights, timing_stats, tracking_stats
from runtime.sim.closed_loop import TrackingRun


def made_up_run(t: np.ndarray, error: np.ndarray, stage: str = "disturbed", step_ms=()) -> TrackingRun:
    m = t.size
    return TrackingRun(
        seed=0,
        t=t,
        vehicle=np.zeros((m, 5)),
        truth=np.zeros((m, 2)),
        stage=np.full(m, stage),
        error=error,
        lateral=error / 2.0,
        command=np.zeros((m, 2)),
        step_ms=list(step_ms),
        step_cpu_ms=list(step_ms),
        qp_ms=list(step_ms),
    )


def test_the_max_is_the_largest_over_every_seed_beside_the_mean_of_the_seeds_maxima() -> None:
    t = np.arange(10) * 0.05
    runs = [made_up_run(t, np.full(10, 0.1)), made_up_run(t, np.r_[np.full(9, 0.1), 0.5])]
    st = tracking_stats(runs, warmup_s=0.0)["disturbed"]
    assert st["max_error_m"] == pytest.approx(0.5)  # a bound: the worst seed's
    assert st["mean_seed_max_error_m"] == pytest.approx(0.3)
    assert seed_max([{"m": 1.0}, {"m": 3.0}], "m") == {"m": 3.0, "mean_seed_m": 2.0}


def test_the_rms_over_irregular_ticks_is_a_time_average() -> None:
    # 0.2 m of error for 0.9 s, 0.0 m for 0.1 s, the second span sampled ten times as densely:
    # a plain mean of the samples would weigh it as much as the first.
    t = np.r_[np.linspace(0.0, 0.9, 10), np.linspace(0.91, 1.0, 10)]
    e = np.r_[np.full(10, 0.2), np.zeros(10)]
    rms = tracking_stats([made_up_run(t, e)], warmup_s=0.0)["overall"]["rms_error_m"]
    w = tick_weights(t)
    assert w.sum() == pytest.approx(t[-1] - t[0])
    assert rms == pytest.approx(np.sqrt(np.sum(w * e**2) / w.sum()))
    assert rms > 0.18  # the plain mean's RMS is 0.141
    # On a fixed clock the weights are equal (the interior ones; the ends stand for half a gap).
    assert np.ptp(tick_weights(np.arange(5) * 0.05)[1:-1]) == pytest.approx(0.0)


def test_timing_counts_its_samples_per_pipeline() -> None:
    t = np.arange(4) * 0.05
    out = timing_stats([made_up_run(t, np.zeros(4), step_ms=[1.0, 2.0, 3.0])])
    assert out["mpc_step_ms"]["n"] == 3 and out["mpc_step_ms"]["max"] == 3.0
    assert set(out) == {"mpc_step_ms", "mpc_step_cpu_ms", "qp_solve_ms"}
    assert timing_stats([made_up_run(t, np.zeros(4))]) == {}  # Pure Pursuit: no MPC step


def test_warm_up_forecasts_are_scored_on_the_common_frames_and_counted() -> None:
    # poly5's window (100 estimates, 10 s at 10 Hz) is not full for its first frames: those
    # forecasts say not ok (the tracker withholds them); the table scores every method on the same
    # frames and counts them.
    from runtime.bench.estimation import build_estimators
    from runtime.bench.prediction import prediction_stats, run_predictions
    from runtime.scenario.model import load_scenario
    from runtime.sim.lockstep import run_estimation
    from runtime.tracker_config import load_tracker

    tracker = load_tracker(None)
    scenario = load_scenario(None, {"duration_s": 14.0})
    run = run_estimation(scenario, 1, build_estimators(scenario, tracker, ["ekf"]))
    predictors = {"poly5": tracker.predictor["poly5"], "cv": tracker.predictor["cv"]}
    pr = run_predictions(run, tracker, predictors)
    assert pr.ok["poly5"].size == pr.t.size and not pr.ok["poly5"][0] and pr.ok["poly5"][-1]
    assert pr.ok["cv"][5:].all()
    st = prediction_stats([pr], tracker.prediction.horizon_s)
    counted = st["poly5"]["disturbed"]["not_ok"] + st["poly5"]["smooth"]["not_ok"]
    assert counted == int((~pr.ok["poly5"]).sum()) > 0
