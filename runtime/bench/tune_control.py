"""`ugv bench tune --family controller`: each controller's own best in the closed loop.

A controller is only as good as the forecast it is given and the vehicle it drives, so it is tuned
where it is used: the lockstep closed loop (scenario -> lidar -> estimator -> predictor ->
controller -> vehicle) of its pipeline in deploy/tracker.toml, on tuning seeds that are disjoint
from the bench's evaluation seeds (`runtime.bench.tune.tuning_seeds`: 1001, 1002, ...), so the
tracking table is never measured on the seeds its parameters were picked on.

Score: the mean of the disturbed and the smooth stage's RMS tracking error (the two figures the
paper compares), averaged over seeds; lower is better. Every grid point runs the same seeds.

Grid keys are the controller's parameter names; a dotted key reaches into a nested model
("cascade.position_gain"). Grid values override the tracker file's `[controller.<name>]`, so a
grid searches around what is configured, not around the code's defaults.
"""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import numpy as np

from runtime.bench.tracking import run_pipeline, tracking_stats
from runtime.bench.tune import grid
from runtime.errors import ConfigError
from runtime.scenario.model import Scenario
from runtime.tracker_config import TrackerConfig

STAGE_KEYS = ("disturbed", "smooth")


def merge_params(base: Mapping[str, Any], override: Mapping[str, Any]) -> dict[str, Any]:
    """`base` with `override` applied; "a.b" keys set field b of the nested mapping a."""
    out: dict[str, Any] = {k: (dict(v) if isinstance(v, Mapping) else v) for k, v in base.items()}
    for key, value in override.items():
        head, _, rest = key.partition(".")
        if rest:
            out[head] = merge_params(out.get(head) or {}, {rest: value})
        else:
            out[key] = value
    return out


def score_of(stats: Mapping[str, Any]) -> float:
    """Mean of the disturbed and smooth RMS tracking errors, m."""
    return float(np.mean([stats[s]["rms_error_m"] for s in STAGE_KEYS]))


def pipeline_for(tracker: TrackerConfig, controller: str) -> str:
    """The tracking pipeline a controller is tuned on: the one named after it, else the first
    that uses it."""
    pipes = tracker.tracking.pipelines
    if controller in pipes and pipes[controller].controller == controller:
        return controller
    for name, pipe in pipes.items():
        if pipe.controller == controller:
            return name
    raise ConfigError(f"no tracking pipeline uses controller {controller!r}: add one to [tracking.pipelines]")


def _run_job(job: tuple) -> tuple[int, dict[str, Any]]:
    """One closed-loop run, reduced to its statistics in the worker (a run's arrays are large)."""
    index, scenario, tracker, seed, pipeline, params, warmup = job
    run = run_pipeline(scenario, tracker, seed, pipeline, params)
    stats = tracking_stats([run], warmup)
    stats["step_ms"] = np.asarray(run.step_ms, dtype=float)
    return index, stats


def _combine(per_seed: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Seed-averaged statistics, as `tracking_stats` would give for all the seeds' runs at once."""
    out: dict[str, Any] = {}
    for stage in ("disturbed", "smooth", "overall"):
        rows = [s[stage] for s in per_seed]
        out[stage] = {k: float(np.mean([r[k] for r in rows])) for k in rows[0] if k != "worst_seed_max_error_m"}
        out[stage]["worst_seed_max_error_m"] = float(max(r["worst_seed_max_error_m"] for r in rows))
    out["qp_failures"] = int(sum(s["qp_failures"] for s in per_seed))
    out["fallback_steps"] = int(sum(s["fallback_steps"] for s in per_seed))
    steps = np.concatenate([s["step_ms"] for s in per_seed])
    if steps.size:
        out["step_ms_p99"] = float(np.percentile(steps, 99))
    return out


def evaluate(
    scenario: Scenario,
    tracker: TrackerConfig,
    pipeline: str,
    candidates: Sequence[Mapping[str, Any]],
    seeds: Sequence[int],
    *,
    workers: int | None = None,
    progress: Callable[[], None] | None = None,
) -> list[dict[str, Any]]:
    """Closed-loop statistics of each full parameter set in `candidates` on `pipeline`, over
    `seeds`; one entry per candidate (seed-averaged, `tracking_stats` form, plus "score")."""
    warmup = tracker.tracking.warmup_s
    jobs = [
        (i, scenario, tracker, seed, pipeline, dict(params), warmup)
        for i, params in enumerate(candidates)
        for seed in seeds
    ]
    per_candidate: list[list[dict[str, Any]]] = [[] for _ in candidates]
    n_workers = min(len(jobs), workers or min(2, os.cpu_count() or 1))
    if n_workers <= 1:
        results = map(_run_job, jobs)
        for i, stats in results:
            per_candidate[i].append(stats)
            if progress:
                progress()
    else:
        # Fork, as `bench paper` does: the workers inherit the imported modules, and each job is
        # one closed-loop run (~1-2 s), so the pickling of the scenario and tracker is negligible.
        ctx = multiprocessing.get_context("fork")
        with ProcessPoolExecutor(max_workers=n_workers, mp_context=ctx) as pool:
            for i, stats in pool.map(_run_job, jobs, chunksize=max(1, len(seeds) // 2)):
                per_candidate[i].append(stats)
                if progress:
                    progress()
    out = []
    for stats in per_candidate:
        combined = _combine(stats)
        combined["score"] = score_of(combined)
        out.append(combined)
    return out


def tune_controllers(
    scenario: Scenario,
    tracker: TrackerConfig,
    seeds: Sequence[int],
    names: Sequence[str] | None = None,
    progress: Callable[[], None] | None = None,
    grids: Mapping[str, Mapping[str, Sequence[Any]]] | None = None,
    workers: int | None = None,
) -> dict[str, dict[str, Any]]:
    """{name: {"best": params, "score": x, "stages": {...}, "pipeline": p, "table": [(params,
    score), ...]}} for each controller's grid (default `runtime.controller.TUNING_GRID`).

    Grid points whose parameters the controller's model rejects are skipped (the model says
    why); a point with any QP failure is ranked after every point without one."""
    from runtime.controller import TUNING_GRID, params_model
    from runtime.config import validate

    grids = grids if grids is not None else TUNING_GRID
    names = list(names or grids)
    out: dict[str, dict[str, Any]] = {}
    for name in names:
        pipeline = pipeline_for(tracker, name)
        base = tracker.controller.get(name, {})
        points, full = [], []
        for point in grid({k: list(v) for k, v in grids[name].items()}):
            params = merge_params(base, point)
            try:
                validate(params_model(name), params, f"tuning grid of {name}")
            except ConfigError:
                continue
            points.append(point)
            full.append(params)
        stats = evaluate(scenario, tracker, pipeline, full, seeds, workers=workers, progress=progress)
        rows = sorted(zip(points, stats, strict=True), key=lambda r: (r[1]["qp_failures"] > 0, r[1]["score"]))
        best_point, best = rows[0]
        out[name] = {
            "pipeline": pipeline,
            "best": best_point,
            "score": best["score"],
            "stages": {s: best[s]["rms_error_m"] for s in STAGE_KEYS},
            "overall_max_error_m": best["overall"]["max_error_m"],
            "qp_failures": best["qp_failures"],
            "table": [(p, s["score"]) for p, s in rows],
        }
    return out


def grid_size(name: str, grids: Mapping[str, Mapping[str, Sequence[Any]]] | None = None) -> int:
    from runtime.controller import TUNING_GRID

    space = (grids if grids is not None else TUNING_GRID)[name]
    return int(np.prod([len(v) for v in space.values()]))
