"""The tracking part of the paper bench: closed-loop runs of each pipeline, errors per stage.

Tracking error: Euclidean distance from the UGV's reference point (mid-wheelbase) to the drone's
true ground position at every control tick after the acquisition warm-up; lateral: its signed
component across the drone's path (the paper's Fig. 6(b) plots an error "in Y", which on its
mostly-x track is close to this lateral error).

Steering activity (the paper's second claim: "with the characteristics of control increment
limiting, UGV in MPC has smaller motion mutations than PP"): the RMS over a stage of the rate of
the wheels' actual steering angle and of the commanded one, tick to tick, rad/s. The servo's rate
limit bounds the first; the second shows how hard the steering law itself jerks.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from runtime.bench.metrics import STAGES, stage_masks
from runtime.estimator import make_estimator
from runtime.predictor import make_predictor
from runtime.predictor.frame_rate import scenario_rate_warning
from runtime.scenario.model import Scenario
from runtime.sim.closed_loop import TrackingRun, run_tracking
from runtime.sim.lidar import LidarSchedule, mount_of
from runtime.sim.lockstep import FrameSource
from runtime.sim.true_future import TrueFuture, TrueFutureKind
from runtime.sim.world import World, make_world
from runtime.tracker_config import TrackerConfig, vehicle_path
from runtime.vehicle.params import load_vehicle

PAPER_TRACKING = {"mpc_vs_pp_rms_cut": {"disturbed": 0.410, "smooth": 0.527}, "max_error_m": 0.346}
# The row pairs the paper's comparison is made on, and whose upstream each pair shares.
COMPARED_ROWS = (("mpc", "pp", "ours"), ("mpc_paper", "pp_paper", "the paper's upstream (its EKF -> ATP)"))


def paired_cut(
    ra: Sequence[float], rb: Sequence[float], resamples: int = 10_000, seed: int = 0
) -> dict[str, Any]:
    """Row a's per-seed RMS against row b's on the same seeds: the cut 1 - mean_a / mean_b (bench
    paper's), its 95 % bootstrap interval (the seeds resampled in pairs, `resamples` times, from a
    fixed generator: the same figures every run) and on how many seeds a was lower."""
    a, b = np.asarray(ra, dtype=float), np.asarray(rb, dtype=float)
    if a.shape != b.shape or a.ndim != 1 or a.size == 0:
        raise ValueError(
            f"a paired cut needs two equal, non-empty rows of seeds ({a.shape} against {b.shape})"
        )
    idx = np.random.default_rng(seed).integers(0, a.size, size=(resamples, a.size))
    lo, hi = np.percentile(1.0 - a[idx].mean(axis=1) / b[idx].mean(axis=1), [2.5, 97.5])
    return {
        "rms_a_m": float(a.mean()),
        "rms_b_m": float(b.mean()),
        "cut": float(1.0 - a.mean() / b.mean()),
        "cut_95": [float(lo), float(hi)],
        "seeds_a_lower": int(np.sum(a < b)),
        "seeds": int(a.size),
    }


def seed_stage_rms(runs: Sequence[TrackingRun], warmup_s: float) -> list[dict[str, float]]:
    """Per run, each stage's RMS as `tracking_stats` computes it (NaN: no tick in the stage)."""
    return [{s: st[s]["rms_error_m"] for s in STAGES} for st in (tracking_stats([r], warmup_s) for r in runs)]


def stage_cut(
    rows_a: Sequence[Mapping[str, float | None]], rows_b: Sequence[Mapping[str, float | None]], stage: str
) -> dict[str, Any] | None:
    """`paired_cut` of one stage over the seeds where both rows have it (a value that is None or
    not finite: the run had no tick in the stage); None when no seed has it on both sides."""

    def has(x: float | None) -> bool:
        return x is not None and math.isfinite(x)

    pairs = [
        (a[stage], b[stage]) for a, b in zip(rows_a, rows_b, strict=True) if has(a[stage]) and has(b[stage])
    ]
    return paired_cut(*zip(*pairs, strict=True)) if pairs else None


def comparisons(
    table: Mapping[str, Mapping[str, Any]],
    per_seed: Mapping[str, Sequence[Mapping[str, float]]] | None = None,
) -> dict[str, dict[str, Any]]:
    """{"<mpc row>_vs_<pp row>": {"rows", "upstream", "rms_cut": {stage: 1 - mpc / pp RMS},
    "mpc_max_error_m", "mpc_mean_seed_max_error_m"}} for each pair of COMPARED_ROWS in the tracking
    table (a positive cut: the MPC's error is lower). With `per_seed` (`seed_stage_rms` of each
    row's runs, the same seeds) also "rms_cut_95" and "seeds_mpc_lower" per stage (`paired_cut`):
    what five seeds can tell."""
    out = {}
    for mpc, pp, upstream in COMPARED_ROWS:
        if mpc in table and pp in table:
            rms = {r: {s: table[r][s]["rms_error_m"] for s in ("disturbed", "smooth")} for r in (mpc, pp)}
            c: dict[str, Any] = {
                "rows": [mpc, pp],
                "upstream": upstream,
                "rms_cut": {s: 1.0 - rms[mpc][s] / rms[pp][s] for s in rms[mpc]},
                "mpc_max_error_m": table[mpc]["overall"]["max_error_m"],
                "mpc_mean_seed_max_error_m": table[mpc]["overall"]["mean_seed_max_error_m"],
            }
            if per_seed is not None and mpc in per_seed and pp in per_seed:
                found = {s: stage_cut(per_seed[mpc], per_seed[pp], s) for s in ("disturbed", "smooth")}
                cuts = {s: v for s, v in found.items() if v is not None}
                c["rms_cut_95"] = {s: v["cut_95"] for s, v in cuts.items()}
                c["seeds_mpc_lower"] = {s: v["seeds_a_lower"] for s, v in cuts.items()}
                c["seeds"] = {s: v["seeds"] for s, v in cuts.items()}
            out[f"{mpc}_vs_{pp}"] = c
    return out


def run_pipeline(
    scenario: Scenario,
    tracker: TrackerConfig,
    seed: int,
    name: str,
    controller_params: dict | None = None,
    shadows: dict | None = None,
    true_forecast: TrueFutureKind | None = None,
    tick_times: np.ndarray | None = None,
    source: Callable[[World, LidarSchedule], FrameSource] | None = None,
) -> TrackingRun:
    """One seed of pipeline `name`; with `true_forecast` its predictor is replaced by the true
    future (`runtime.sim.true_future`): the controller's own floor on the same loop. "truth" is
    the drone's path; "drift" leaves the drone's jitter out of it. `source`: the frames' source
    instead of the direct detections (`run_tracking`)."""
    pipe = tracker.tracking.pipelines[name]
    est = make_estimator(
        pipe.estimator,
        tracker.pipeline_estimator_params(name),
        mount_of(scenario.lidar),
        tracker.sensor.noise(),
        f"{tracker.source}: tracking.pipelines.{name}",
    )
    pred = (
        TrueFuture(make_world(scenario, seed), true_forecast)
        if true_forecast is not None
        else make_predictor(pipe.predictor, tracker.pipeline_predictor_params(name))
    )
    params = controller_params if controller_params is not None else tracker.pipeline_controller_params(name)
    return run_tracking(
        scenario,
        seed,
        est,
        pred,
        pipe.controller,
        params,
        load_vehicle(vehicle_path(tracker)),
        forecast_horizon_s=tracker.tracking.forecast_horizon_s,
        forecast_step_s=tracker.tracking.forecast_step_s,
        history_len=tracker.prediction.history_len,
        forecast_max_lost_s=tracker.tracking.forecast_max_lost_s,
        shadows=shadows,
        tick_times=tick_times,
        source=source,
    )


def lidar_rate_warnings(scenario: Scenario, tracker: TrackerConfig) -> list[str]:
    """A bench's warnings: a scenario lidar whose rate departs from the one the predictors'
    windows were tuned at (runtime/predictor/frame_rate.py)."""
    p = tracker.prediction
    w = scenario_rate_warning(
        scenario.lidar.rate_hz, p.frame_rate_hz, p.frame_rate_tolerance, str(tracker.source)
    )
    return [w] if w else []


def steer_rates(run: TrackingRun) -> tuple[np.ndarray, np.ndarray]:
    """(actual, commanded) steering rate at every tick from the previous one, rad/s; 0 at the
    first tick (the ticks strictly increase: runtime.sim.closed_loop checks them)."""
    dt = np.diff(run.t)
    actual, commanded = np.zeros(len(run.t)), np.zeros(len(run.t))
    actual[1:] = np.diff(run.vehicle[:, 4]) / dt
    commanded[1:] = np.diff(run.command[:, 1]) / dt
    return actual, commanded


def tick_weights(t: np.ndarray) -> np.ndarray:
    """The time each tick stands for: half the gap to each neighbour (the first and last tick: half
    their one gap), so an RMS over irregular ticks (the phase-locked clock of `ugv bench ticks`) is
    a time average; on a fixed clock every weight is the same."""
    if t.size < 2:
        return np.ones(t.shape)
    gaps = np.diff(t)
    w = np.empty(t.shape)
    w[0], w[-1] = gaps[0] / 2.0, gaps[-1] / 2.0
    w[1:-1] = (gaps[:-1] + gaps[1:]) / 2.0
    return w


def _rms(x: np.ndarray, weights: np.ndarray) -> float:
    return float(np.sqrt(np.average(x**2, weights=weights)))


def tracking_stats(runs: Sequence[TrackingRun], warmup_s: float) -> dict[str, float | dict]:
    """Per stage, each seed's time-weighted RMS figures averaged over the seeds, and the largest
    error over every seed (`max_error_m`) beside the mean of the seeds' maxima."""
    per_stage: dict[str, dict[str, float]] = {}
    rates = [steer_rates(r) for r in runs]  # once per run, not per stage
    weights = [tick_weights(r.t) for r in runs]
    for stage in STAGES:
        rows = []
        for r, (all_actual, all_commanded), all_w in zip(runs, rates, weights, strict=True):
            mask = stage_masks(r.stage)[stage] & (r.t >= warmup_s)
            e, lat, w = r.error[mask], r.lateral[mask], all_w[mask]
            actual, commanded = all_actual[mask], all_commanded[mask]
            if not mask.any():  # a stage this run has no tick in (after the warm-up)
                rows.append([np.nan] * 5)
                continue
            rows.append([_rms(e, w), e.max(), _rms(lat, w), _rms(actual, w), _rms(commanded, w)])
        m = np.mean(rows, axis=0)
        # The max is the largest over every seed: the paper's figure is a bound ("within 0.346 m"),
        # which a mean of the seeds' maxima would understate (0.305 against 0.360 m, session 14).
        per_stage[stage] = {
            "rms_error_m": float(m[0]),
            "max_error_m": float(np.max([r[1] for r in rows])),
            "mean_seed_max_error_m": float(m[1]),
            "rms_lateral_m": float(m[2]),
            "rms_steer_rate_rad_s": float(m[3]),
            "rms_steer_command_rate_rad_s": float(m[4]),
        }
    return {
        **per_stage,
        "qp_failures": int(sum(r.qp_failures for r in runs)),
        "fallback_steps": int(sum(r.fallbacks for r in runs)),
    }


def timing_stats(runs: Sequence[TrackingRun]) -> dict[str, dict[str, float]]:
    """p50 / p99 / max and the sample count `n` of the MPC step (wall and thread CPU time) and of
    its QP solve, over the runs given: pass one pipeline's runs (two MPCs differ in their QPs)."""
    out = {}
    keys = (("mpc_step_ms", "step_ms"), ("mpc_step_cpu_ms", "step_cpu_ms"), ("qp_solve_ms", "qp_ms"))
    for key, attr in keys:
        vals = np.concatenate([np.asarray(getattr(r, attr), dtype=float) for r in runs] or [np.array([])])
        if vals.size:
            out[key] = {
                "p50": float(np.percentile(vals, 50)),
                "p99": float(np.percentile(vals, 99)),
                "max": float(vals.max()),
                "n": int(vals.size),
            }
    return out
