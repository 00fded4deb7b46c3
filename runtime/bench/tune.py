"""`ugv bench tune`: a documented grid search giving every method its own best on a scenario.

Each method is scored by the mean of its disturbed and smooth figure (they weigh the same) of its
own table: estimators by the mean error (Table I), predictors by the RMSE at the horizon (Table
II), averaged over tuning seeds that are disjoint from the bench's evaluation seeds, so the
tables are never measured on the seeds the parameters were picked on.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from runtime.bench.metrics import stage_masks
from runtime.errors import ConfigError
from runtime.estimator import TUNING_GRID, make_estimator
from runtime.scenario.model import Scenario
from runtime.sim.lidar import mount_of
from runtime.sim.lockstep import run_estimation
from runtime.tracker_config import TrackerConfig

TUNING_SEED_OFFSET = 1000  # tuning seeds: scenario.seed + 1000 + i, never used by `bench paper`


def tuning_seeds(scenario: Scenario, n: int) -> list[int]:
    return [scenario.seed + TUNING_SEED_OFFSET + i for i in range(n)]


def family_grids(family: str) -> Mapping[str, Any]:
    """The shipped tuning grids of the estimators or the predictors, by method name."""
    if family == "estimator":
        return TUNING_GRID
    from runtime.predictor import TUNING_GRID as PREDICTOR_GRID

    return PREDICTOR_GRID


def check_names(names: Sequence[str], grids: Mapping[str, Any], family: str) -> list[str]:
    """`names` if each has a tuning grid; else ConfigError naming the ones that have (an unknown
    name raised KeyError from the grid, after the tuning runs had been set up)."""
    unknown = [n for n in names if n not in grids]
    if unknown:
        raise ConfigError(f"no tuning grid for {', '.join(unknown)} ({family} grids: {', '.join(grids)})")
    return list(names)


def grid(space: dict[str, list[Any]]) -> list[dict[str, Any]]:
    keys = list(space)
    return [dict(zip(keys, values, strict=True)) for values in itertools.product(*space.values())]


def tune_estimators(
    scenario: Scenario,
    tracker: TrackerConfig,
    seeds: Sequence[int],
    names: Sequence[str] | None = None,
    progress: Callable[[], None] | None = None,
) -> dict[str, dict[str, Any]]:
    """{name: {"best": params, "score": x, "stages": {...}, "table": [(params, score), ...]}}"""
    names = check_names(names or list(TUNING_GRID), TUNING_GRID, "estimator")
    mount, noise = mount_of(scenario.lidar), tracker.sensor.noise()
    candidates: dict[tuple[str, int], Any] = {}
    params_of: dict[tuple[str, int], dict[str, Any]] = {}
    for name in names:
        for i, params in enumerate(grid(TUNING_GRID[name])):
            merged = {**tracker.estimator.get(name, {}), **params}
            candidates[(name, i)] = make_estimator(name, merged, mount, noise)
            params_of[(name, i)] = params
    scores: dict[tuple[str, int], list[list[float]]] = {key: [] for key in candidates}
    for seed in seeds:
        run = run_estimation(scenario, seed, {f"{n}#{i}": est for (n, i), est in candidates.items()})
        masks = stage_masks(run.stage)
        for n, i in candidates:
            err = np.hypot(*(run.estimates[f"{n}#{i}"] - run.truth).T)
            scores[(n, i)].append([float(np.nanmean(err[masks[s]])) for s in ("disturbed", "smooth")])
        if progress:
            progress()
    out: dict[str, dict[str, Any]] = {}
    for name in names:
        rows = []
        for (n, i), per_seed in scores.items():
            if n == name:
                stages = np.mean(per_seed, axis=0)
                rows.append((params_of[(n, i)], float(stages.mean()), stages.tolist()))
        rows.sort(key=lambda r: r[1])
        best = rows[0]
        out[name] = {
            "best": best[0],
            "score": best[1],
            "stages": {"disturbed": best[2][0], "smooth": best[2][1]},
            "table": [(p, s) for p, s, _ in rows],
        }
    return out


def tune_predictors(
    scenario: Scenario,
    tracker: TrackerConfig,
    seeds: Sequence[int],
    names: Sequence[str] | None = None,
    progress: Callable[[], None] | None = None,
) -> dict[str, dict[str, Any]]:
    """Each predictor's grid, scored by the mean of its disturbed and smooth RMSE at the horizon."""
    from runtime.bench.estimation import build_estimators
    from runtime.bench.prediction import prediction_stats, run_predictions
    from runtime.predictor import TUNING_GRID as PREDICTOR_GRID
    from runtime.predictor import make_predictor

    names = check_names(names or list(PREDICTOR_GRID), PREDICTOR_GRID, "predictor")
    source = tracker.prediction.source_estimator
    runs = [run_estimation(scenario, s, build_estimators(scenario, tracker, [source])) for s in seeds]
    out: dict[str, dict[str, Any]] = {}
    for name in names:
        rows = []
        for params in grid(PREDICTOR_GRID[name]):
            merged = {**tracker.predictor.get(name, {}), **params}
            try:
                make_predictor(name, merged)
            except ConfigError:
                continue  # an invalid corner of the grid (the params model says why)
            pruns = [run_predictions(r, tracker, {name: merged}) for r in runs]
            st = prediction_stats(pruns, tracker.prediction.horizon_s)[name]
            score = 0.5 * (st["disturbed"]["rmse_mm"] + st["smooth"]["rmse_mm"])
            rows.append((params, score, st["disturbed"]["rmse_mm"], st["smooth"]["rmse_mm"]))
        rows.sort(key=lambda r: r[1])
        out[name] = {
            "best": rows[0][0],
            "score": rows[0][1],
            "stages": {"disturbed": rows[0][2], "smooth": rows[0][3]},
            "table": [(p, s) for p, s, _, _ in rows],
        }
        if progress:
            progress()
    return out
