"""`ugv bench ticks`: does the phase-locked tick rule cost tracking? The same closed loop, two clocks.

The MPC and the speed cascade assume their period `dt` between ticks. The distributed controller
ticks at each prediction's arrival and one period after the detection (runtime/nodes/tick_schedule.py),
so its intervals vary around dt (about 25-95 ms for a 10 Hz lidar with 15 ms jitter) while their
mean stays dt. This bench runs the lockstep closed loop of the deployment's pipeline on the same
seeds twice: ticks every dt (as in `ugv bench paper`), and ticks where the phase-locked rule puts
them for the seed's lidar schedule (predictions arriving `lag_s` after each frame, as measured in
the distributed bench). The difference in tracking error is what the irregular intervals cost
(or buy: each tick acts on a fresher forecast); the detection ages show the other side.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from runtime.bench.tracking import run_pipeline, tracking_stats
from runtime.nodes.tick_schedule import TickSchedule, simulate_ticks
from runtime.scenario.model import load_scenario
from runtime.sim.lidar import make_schedule
from runtime.tracker_config import load_tracker

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"


def phase_locked_ticks(
    stamps: np.ndarray, period: float, duration_s: float, *, lag_s: float, lead_s: float
) -> tuple[np.ndarray, np.ndarray]:
    """The rule's tick times for these frame stamps, and the newest detection's age at each."""
    sched = TickSchedule(period, lead=lead_s)
    ticks, _, used = simulate_ticks(sched, stamps, stamps + lag_s, duration_s)
    t = np.asarray(ticks)
    age = np.array([np.nan if u is None else tk - u for tk, u in zip(ticks, used, strict=True)])
    keep = t <= duration_s
    return t[keep], age[keep]


def fixed_ages(stamps: np.ndarray, ticks: np.ndarray, lag_s: float) -> np.ndarray:
    """The newest detection's age at each tick of a fixed clock (predictions `lag_s` late)."""
    idx = np.searchsorted(stamps + lag_s, ticks, side="right") - 1
    return np.where(idx >= 0, ticks - stamps[np.maximum(idx, 0)], np.nan)


def compare(
    seeds: Sequence[int],
    *,
    scenario_path: Path = DEPLOY / "scenarios" / "paper.toml",
    tracker_path: Path = DEPLOY / "tracker.toml",
    pipeline: str = "mpc",
    lag_s: float = 0.004,
    lead_s: float = 0.003,
) -> dict[str, Any]:
    scenario = load_scenario(scenario_path)
    tracker = load_tracker(tracker_path)
    params = tracker.pipeline_controller_params(pipeline)
    period = float(params.get("dt", 0.05))
    out: dict[str, Any] = {"seeds": list(seeds), "lag_ms": lag_s * 1e3, "lead_ms": lead_s * 1e3}
    runs: dict[str, list] = {"fixed": [], "phase_locked": []}
    ages: dict[str, list[np.ndarray]] = {"fixed": [], "phase_locked": []}
    intervals: list[np.ndarray] = []
    for seed in seeds:
        stamps = make_schedule(scenario, seed).t
        fixed = np.arange(int(scenario.duration_s / period) + 1) * period
        locked, locked_age = phase_locked_ticks(
            stamps, period, scenario.duration_s, lag_s=lag_s, lead_s=lead_s
        )
        runs["fixed"].append(run_pipeline(scenario, tracker, seed, pipeline))
        runs["phase_locked"].append(run_pipeline(scenario, tracker, seed, pipeline, tick_times=locked))
        ages["fixed"].append(fixed_ages(stamps, fixed, lag_s))
        ages["phase_locked"].append(locked_age)
        intervals.append(np.diff(locked))
    warmup = tracker.tracking.warmup_s
    for name in runs:
        a = np.concatenate(ages[name]) * 1e3
        a = a[np.isfinite(a)]
        out[name] = {
            "tracking": tracking_stats(runs[name], warmup),
            "ticks": int(sum(r.t.size for r in runs[name])),
            "detection_age_ms": {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99))},
        }
    iv = np.concatenate(intervals) * 1e3
    out["phase_locked"]["interval_ms"] = {
        "p1": float(np.percentile(iv, 1)),
        "p50": float(np.percentile(iv, 50)),
        "p99": float(np.percentile(iv, 99)),
        "mean": float(iv.mean()),
    }
    return out
