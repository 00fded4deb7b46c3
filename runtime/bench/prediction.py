"""The prediction part of the paper bench (Table II): every predictor fed the same estimates.

At every lidar frame after the warm-up, each predictor gets the newest `history_len` estimates of
the source estimator and predicts the target's position at t + h for the report horizons. The
error is the Euclidean distance to the true drone position at t + h; `bias` is its signed lateral
component (left of the target's direction of motion at t + h), comparable with the paper's signed
"average error". A prediction counts in the stage of the time it was made.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from runtime.bench.metrics import STAGES, stage_masks
from runtime.geometry import lateral_component
from runtime.predictor import History, make_predictor
from runtime.sim.lockstep import EstimationRun
from runtime.tracker_config import TrackerConfig

# Table II of the paper (mm): mean (signed), RMSE, max; disturbed then smooth.
PAPER_TABLE_II = {
    "poly5": {"disturbed": (-153.69, 1.36e-3, 1.34e4), "smooth": (15.67, 721.40, 3.71e3)},
    "kf": {"disturbed": (28.61, 71.15, 395.19), "smooth": (-3.96, 26.59, 110.23)},
    "cv": {"disturbed": (28.22, 62.31, 318.61), "smooth": (-10.63, 31.74, 111.72)},
    "clav": {"disturbed": (20.02, 89.86, 643.60), "smooth": (9.82, 34.66, 221.10)},
    "atp": {"disturbed": (26.07, 57.38, 318.61), "smooth": (-0.83, 27.35, 93.30)},
}


@dataclass
class PredictionRun:
    """One seed: per scored frame and horizon, every predictor's error vector (pred - truth)."""

    seed: int
    t: np.ndarray  # (K,) times predictions were made
    stage: np.ndarray  # (K,)
    horizons: np.ndarray  # (H,)
    errors: dict[str, np.ndarray] = field(default_factory=dict)  # name -> (K, H, 2)
    lateral: dict[str, np.ndarray] = field(default_factory=dict)  # name -> (K, H) signed, left +
    call_s: dict[str, list[float]] = field(default_factory=dict)  # name -> per-call seconds
    # name -> (K,) whether the forecast was fit to act on (`Forecast.ok`). The tracker withholds
    # the others (a warm-up, a failure); the tables still score them, so that every method is
    # judged on the same frames (excluded, a longer warm-up would skip the take-off: KF's tuning
    # moved to window 40 that way, 147.7 -> 132.4 mm), and count them (`not_ok`).
    ok: dict[str, np.ndarray] = field(default_factory=dict)
    snapshots: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)


def horizons_of(tracker: TrackerConfig) -> np.ndarray:
    s = tracker.prediction
    return np.array(sorted({s.horizon_s, *s.report_horizons_s}))


def run_predictions(
    run: EstimationRun,
    tracker: TrackerConfig,
    predictors: dict[str, dict],
    snapshot_t: float | None = None,
) -> PredictionRun:
    settings = tracker.prediction
    est = run.estimates[settings.source_estimator]
    valid = np.isfinite(est[:, 0])
    horizons = horizons_of(tracker)
    frames = np.flatnonzero(valid & (run.t >= settings.warmup_s))
    out = PredictionRun(run.seed, run.t[frames], run.stage[frames], horizons)
    cores = {name: make_predictor(name, params) for name, params in predictors.items()}
    target_t = run.t[frames, None] + horizons[None, :]
    truth = run.world.drone_position(target_t)  # (K, H, 2)
    heading = run.world.drone_heading(target_t)
    snap_k = int(np.argmin(np.abs(run.t[frames] - snapshot_t))) if snapshot_t is not None else -1
    snap_offsets = np.linspace(0.0, 3.0, 31)
    t_valid, xy_valid = run.t[valid], est[valid]
    idx_in_valid = np.searchsorted(t_valid, run.t[frames])
    for name, core in cores.items():
        pred = np.empty((frames.size, horizons.size, 2))
        ok = np.ones(frames.size, dtype=bool)
        calls = []
        for k, j in enumerate(idx_in_valid):
            lo = max(0, j + 1 - settings.history_len)
            history = History(t_valid[lo : j + 1], xy_valid[lo : j + 1])
            t0 = time.perf_counter()
            forecast = core.predict(history, run.t[frames[k]] + horizons)
            calls.append(time.perf_counter() - t0)
            pred[k] = forecast.xy
            ok[k] = forecast.ok
            if k == snap_k:
                snap = core.predict(history, run.t[frames[k]] + snap_offsets)
                out.snapshots[name] = (snap.xy, history.xy)
        err = pred - truth
        out.errors[name] = err
        out.lateral[name] = lateral_component(err, heading)
        out.call_s[name] = calls
        out.ok[name] = ok
    return out


def prediction_stats(runs: Sequence[PredictionRun], horizon: float) -> dict[str, dict[str, dict[str, float]]]:
    """{predictor: {stage: {mean_error_mm, rmse_mm, max_error_mm, mean_seed_max_error_mm, bias_mm}}}
    at one horizon: seed-averaged, but the max the largest over every seed."""
    out: dict[str, dict[str, dict[str, float]]] = {}
    for name in runs[0].errors:
        out[name] = {}
        for stage in STAGES:
            rows = []
            for r in runs:
                h = int(np.argmin(np.abs(r.horizons - horizon)))
                mask = stage_masks(r.stage)[stage]
                ok = r.ok[name][mask] if name in r.ok else np.ones(int(mask.sum()), dtype=bool)
                dist = np.hypot(*r.errors[name][mask, h].T) * 1000.0
                lat = r.lateral[name][mask, h] * 1000.0
                finite = np.isfinite(dist)
                counts = [float((~finite).sum()), float((~ok).sum())]
                if not finite.any():  # a stage without a (finite) prediction in this run
                    rows.append([np.nan] * 4 + counts)
                    continue
                d, lf = dist[finite], lat[finite]
                rows.append([d.mean(), np.sqrt(np.mean(d**2)), d.max(), lf.mean(), *counts])
            m = np.mean(rows, axis=0)
            out[name][stage] = {
                "mean_error_mm": float(m[0]),
                "rmse_mm": float(m[1]),
                "max_error_mm": float(np.max([r[2] for r in rows])),  # over every seed: a bound
                "mean_seed_max_error_mm": float(m[2]),
                "bias_mm": float(m[3]),
                "non_finite": int(sum(r[4] for r in rows)),
                "not_ok": int(sum(r[5] for r in rows)),  # scored, but the tracker withholds them
            }
    return out


def timing_stats(runs: Sequence[PredictionRun]) -> dict[str, dict[str, float]]:
    out = {}
    for name in runs[0].call_s:
        calls = np.concatenate([r.call_s[name] for r in runs]) * 1000.0
        out[f"{name}_ms"] = {
            "p50": float(np.percentile(calls, 50)),
            "p99": float(np.percentile(calls, 99)),
            "max": float(calls.max()),
        }
    return out
