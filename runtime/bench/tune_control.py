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

import json
import multiprocessing
import os
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from runtime.bench.tracking import run_pipeline, tracking_stats
from runtime.bench.tune import check_names, grid
from runtime.errors import ConfigError
from runtime.scenario.model import Scenario
from runtime.sim.true_future import TrueFutureKind
from runtime.tracker_config import TrackerConfig

STAGE_KEYS = ("disturbed", "smooth")
# What `ugv bench tune --family controller` tunes when no names are given: the shared cascade
# first, then each controller's lateral grid with it.
DEFAULT_NAMES = ("cascade", "mpc", "pp")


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


def pipeline_names(tracker: TrackerConfig, pipeline: str, names: Sequence[str] | None) -> list[str]:
    """The one controller tuned on `pipeline` (`tune_controllers(pipeline=...)`), checked against
    the names asked for."""
    pipes = tracker.tracking.pipelines
    if pipeline not in pipes:
        known = ", ".join(pipes)
        raise ConfigError(f"{tracker.source}: no tracking pipeline {pipeline!r} (pipelines: {known})")
    controller = pipes[pipeline].controller
    if names and list(names) != [controller]:
        raise ConfigError(
            f"pipeline {pipeline!r} runs controller {controller!r}: only it can be tuned on it, "
            f"not {', '.join(names)} (the cascade is shared: tuned on the controllers' own pipelines)"
        )
    return [controller]


def pipeline_override(tracker: TrackerConfig, pipeline: str, best: Mapping[str, Any]) -> str:
    """The tracker-file line that ships `best` for `pipeline` (`tune_controllers(pipeline=...)`):
    its `controller_params` with the tuned values over what it had, as a TOML inline table (a JSON
    number, string, boolean or list is a TOML value too). A None (the parameter's "off") is left
    out: the controller's section then decides it."""
    params = {**tracker.tracking.pipelines[pipeline].controller_params, **best}
    body = ", ".join(f"{k} = {json.dumps(v)}" for k, v in params.items() if v is not None)
    return f"[tracking.pipelines.{pipeline}] controller_params = {{ {body} }}"


def _run_job(job: tuple) -> tuple[int, dict[str, Any]]:
    """One closed-loop run, reduced to its statistics in the worker (a run's arrays are large)."""
    index, scenario, tracker, seed, pipeline, params, warmup, true_forecast = job
    run = run_pipeline(scenario, tracker, seed, pipeline, params, true_forecast=true_forecast)
    stats = tracking_stats([run], warmup)
    stats["step_ms"] = np.asarray(run.step_ms, dtype=float)
    return index, stats


def _combine(per_seed: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Seed-averaged statistics, as `tracking_stats` would give for all the seeds' runs at once."""
    out: dict[str, Any] = {}
    for stage in ("disturbed", "smooth", "overall"):
        rows = [s[stage] for s in per_seed]
        out[stage] = {k: float(np.mean([r[k] for r in rows])) for k in rows[0] if k != "max_error_m"}
        out[stage]["max_error_m"] = float(max(r["max_error_m"] for r in rows))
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
    true_forecast: TrueFutureKind | None = None,
) -> list[dict[str, Any]]:
    """Closed-loop statistics of each full parameter set in `candidates` on `pipeline`, over
    `seeds`; one entry per candidate (seed-averaged, `tracking_stats` form, plus "score"). With
    `true_forecast` ("truth", "drift": `run_pipeline`) the pipeline's predictor is replaced by the
    truth: a law's own best with nothing left to the forecast."""
    warmup = tracker.tracking.warmup_s
    jobs = [
        (i, scenario, tracker, seed, pipeline, dict(params), warmup, true_forecast)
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


def _valid_points(
    name: str, base: Mapping[str, Any], space: Mapping[str, Sequence[Any]]
) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """(grid points, full parameter sets) of `space` around `base`, minus the points the
    controller's model rejects (an invalid corner of a grid, e.g. N_c > N_p)."""
    from runtime.config import validate
    from runtime.controller import params_model

    points, full = [], []
    first_error: ConfigError | None = None
    for point in grid({k: list(v) for k, v in space.items()}):
        params = merge_params(base, point)
        try:
            validate(params_model(name), params, f"tuning grid of {name}")
        except ConfigError as exc:
            first_error = first_error or exc
            continue
        points.append(point)
        full.append(params)
    if not points:
        raise ConfigError(f"tuning grid of {name}: no valid point; the first one: {first_error}")
    return points, full


def read_grids(path: str | Path) -> dict[str, dict[str, list[Any]]]:
    """A grid file: a table per controller name (or "cascade"), each of parameter = [values];
    nested parameters as TOML dotted keys (`cascade.position_gain = [1.2, 2.4]`), flattened to the
    dotted grid keys of `TUNING_GRID`. The parameters themselves are checked when the grid is
    expanded: a point the controller's model rejects is skipped, a grid with no valid point is an
    error."""
    from runtime.config import read_toml
    from runtime.controller import CONTROLLERS

    def axes(table: Mapping[str, Any], prefix: str) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for key, value in table.items():
            if isinstance(value, dict):
                out |= axes(value, f"{prefix}{key}.")
            else:
                out[f"{prefix}{key}"] = value
        return out

    data = read_toml(path)
    if not data:
        raise ConfigError(f"{path}: no grid: add a table per controller, e.g. [pp] lookahead_time = [0.5, 1]")
    known = [*CONTROLLERS, "cascade"]
    grids: dict[str, dict[str, list[Any]]] = {}
    for name, table in data.items():
        if name not in known:
            raise ConfigError(f"{path}: [{name}]: not a controller (known: {', '.join(known)})")
        if not isinstance(table, dict) or not table:
            raise ConfigError(f"{path}: [{name}]: a table of parameter = [values]")
        grids[name] = axes(table, "")
        for key, values in grids[name].items():
            if not isinstance(values, list) or not values:
                raise ConfigError(f"{path}: {name}.{key}: a grid axis is a non-empty list of values")
    return grids


def _ranked(points: Sequence[dict[str, Any]], stats: Sequence[dict[str, Any]]) -> list[tuple[dict, dict]]:
    # A point with a QP failure ranks after every point without one, whatever its errors.
    return sorted(zip(points, stats, strict=True), key=lambda r: (r[1]["qp_failures"] > 0, r[1]["score"]))


def tune_cascade(
    scenario: Scenario,
    tracker: TrackerConfig,
    seeds: Sequence[int],
    controllers: Sequence[str] | None = None,
    space: Mapping[str, Sequence[Any]] | None = None,
    progress: Callable[[], None] | None = None,
    workers: int | None = None,
    true_forecast: TrueFutureKind | None = None,
) -> dict[str, Any]:
    """The shared longitudinal cascade, tuned once for every controller: each grid point is run
    on every tracking row whose controller is one of `controllers` (`cascade_rows`: the main rows
    and the paper's upstream rows alike; each law's lateral parameters as its row runs them), and
    scored by the mean of the rows' scores, so the cascade favours no law and no upstream. Until
    session 22 only each controller's own row (`pipeline_for`) was scored: its pick at the
    vehicle's 1 m/s^2 (position_gain 2.0) cut those rows' score by 1.8 % and raised the paper
    upstream rows' by 15-20 % (docs/control.md "Tuning grids")."""
    from runtime.controller import CASCADE_GRID, TUNING_GRID

    space = space if space is not None else CASCADE_GRID
    controllers = list(controllers or TUNING_GRID)
    cascade_space = {f"cascade.{k}": v for k, v in space.items()}
    per_pipeline: dict[str, list[dict[str, Any]]] = {}
    points: list[dict[str, Any]] = []
    rows_of = cascade_rows(tracker, controllers)
    for pipeline, name in rows_of.items():
        pts, full = _valid_points(name, tracker.pipeline_controller_params(pipeline), cascade_space)
        if points and pts != points:
            raise ConfigError(f"cascade grid is valid for some controllers only ({name})")
        points = pts
        per_pipeline[pipeline] = evaluate(
            scenario,
            tracker,
            pipeline,
            full,
            seeds,
            workers=workers,
            progress=progress,
            true_forecast=true_forecast,
        )
    combined = []
    for i in range(len(points)):
        scores = {p: per_pipeline[p][i]["score"] for p in rows_of}
        combined.append(
            {
                "score": float(np.mean(list(scores.values()))),
                "qp_failures": int(sum(per_pipeline[p][i]["qp_failures"] for p in rows_of)),
                "per_pipeline": scores,
                "per_controller": {
                    n: float(np.mean([scores[p] for p, c in rows_of.items() if c == n])) for n in controllers
                },
            }
        )
    rows = _ranked([{k.removeprefix("cascade."): v for k, v in p.items()} for p in points], combined)
    best_point, best = rows[0]
    return {
        "controllers": controllers,
        "pipelines": list(rows_of),
        "best": best_point,
        "score": best["score"],
        "per_controller": best["per_controller"],
        "per_pipeline": best["per_pipeline"],
        "table": [(p, s["score"]) for p, s in rows],
    }


def cascade_rows(tracker: TrackerConfig, controllers: Sequence[str]) -> dict[str, str]:
    """{pipeline: controller}: the tracking rows the shared cascade is scored on, every row that
    runs one of `controllers` (the tracker file's order); a controller without a row is an error."""
    rows = {
        p: pipe.controller for p, pipe in tracker.tracking.pipelines.items() if pipe.controller in controllers
    }
    for name in controllers:
        pipeline_for(tracker, name)  # raises, naming the controller, where no row runs it
    return rows


def with_cascade(
    tracker: TrackerConfig, cascade: Mapping[str, Any], controllers: Sequence[str]
) -> TrackerConfig:
    """`tracker` with the cascade parameters `cascade` set in each controller's section."""
    sections = dict(tracker.controller)
    for name in controllers:
        sections[name] = merge_params(sections.get(name, {}), {f"cascade.{k}": v for k, v in cascade.items()})
    return tracker.model_copy(update={"controller": sections})


def tune_controllers(
    scenario: Scenario,
    tracker: TrackerConfig,
    seeds: Sequence[int],
    names: Sequence[str] | None = None,
    progress: Callable[[], None] | None = None,
    grids: Mapping[str, Mapping[str, Sequence[Any]]] | None = None,
    workers: int | None = None,
    pipeline: str | None = None,
    true_forecast: TrueFutureKind | None = None,
) -> dict[str, dict[str, Any]]:
    """{name: {"best": params, "score": x, "stages": {...}, "pipeline": p, "table": [(params,
    score), ...]}} for each name's grid (default `runtime.controller.TUNING_GRID`, and
    `CASCADE_GRID` for the name "cascade").

    Each controller is tuned on its own pipeline (`pipeline_for`), or on `pipeline` if given: then
    only that pipeline's controller, from the parameters it runs with (its section and its
    `controller_params`); its best belongs in that pipeline's `controller_params`.

    "cascade" (if named) is tuned first, for all the controllers named with it (all if none),
    and its best is then used while the controllers' own grids are searched: one pass of
    coordinate descent, longitudinal then lateral. `true_forecast`: every run is driven by the
    true future instead of its pipeline's predictor (`evaluate`)."""
    from runtime.controller import CASCADE_GRID, TUNING_GRID

    grids = dict(grids) if grids is not None else {**TUNING_GRID, "cascade": CASCADE_GRID}
    if pipeline is not None:
        names = pipeline_names(tracker, pipeline, names)
    names = check_names(names or list(grids), grids, "controller")
    lateral = [n for n in names if n != "cascade"]
    out: dict[str, dict[str, Any]] = {}
    if "cascade" in names:
        controllers = cascade_controllers(lateral, grids)
        out["cascade"] = tune_cascade(
            scenario, tracker, seeds, controllers, grids["cascade"], progress, workers, true_forecast
        )
        tracker = with_cascade(tracker, out["cascade"]["best"], controllers)
    for name in lateral:
        on = pipeline or pipeline_for(tracker, name)
        points, full = _valid_points(name, tracker.pipeline_controller_params(on), grids[name])
        stats = evaluate(
            scenario,
            tracker,
            on,
            full,
            seeds,
            workers=workers,
            progress=progress,
            true_forecast=true_forecast,
        )
        rows = _ranked(points, stats)
        best_point, best = rows[0]
        out[name] = {
            "pipeline": on,
            "best": best_point,
            "score": best["score"],
            "stages": {s: best[s]["rms_error_m"] for s in STAGE_KEYS},
            "overall_max_error_m": best["overall"]["max_error_m"],
            "qp_failures": best["qp_failures"],
            "table": [(p, s["score"]) for p, s in rows],
        }
    return out


def with_upstream(
    tracker: TrackerConfig, estimator: str, predictor: str, pipelines: Sequence[str] = ("mpc", "pp")
) -> TrackerConfig:
    """`tracker` with the named pipelines fed by `estimator` -> `predictor` (controllers kept)."""
    pipes = dict(tracker.tracking.pipelines)
    for name in pipelines:
        pipe = pipes[name]
        # A pipeline's estimator overrides belong to its estimator: another one starts from its own section.
        overrides = pipe.estimator_params if estimator == pipe.estimator else {}
        pipes[name] = pipe.model_copy(
            update={"estimator": estimator, "predictor": predictor, "estimator_params": overrides}
        )
    return tracker.model_copy(update={"tracking": tracker.tracking.model_copy(update={"pipelines": pipes})})


def tune_upstreams(
    scenario: Scenario,
    tracker: TrackerConfig,
    seeds: Sequence[int],
    upstreams: Sequence[tuple[str, str]],
    names: Sequence[str] = ("mpc", "pp"),
    progress: Callable[[], None] | None = None,
    workers: int | None = None,
) -> dict[str, dict[str, Any]]:
    """Which (estimator, predictor) serves tracking best: for each, every controller in `names`
    is tuned on its own grid with that upstream (the cascade as in the tracker file), and the
    upstream is scored by the mean of the controllers' best scores, so that it is chosen for
    the loop, not for one controller. {"est/pred": {"score": x, <controller>: result, ...}}."""
    out: dict[str, dict[str, Any]] = {}
    for estimator, predictor in upstreams:
        trial = with_upstream(tracker, estimator, predictor, [pipeline_for(tracker, n) for n in names])
        res = tune_controllers(scenario, trial, seeds, list(names), progress, workers=workers)
        out[f"{estimator}/{predictor}"] = {"score": float(np.mean([res[n]["score"] for n in names])), **res}
    return dict(sorted(out.items(), key=lambda kv: kv[1]["score"]))


def n_runs(
    names: Sequence[str],
    n_seeds: int,
    grids: Mapping[str, Mapping[str, Sequence[Any]]] | None = None,
    tracker: TrackerConfig | None = None,
) -> int:
    """Closed-loop runs `tune_controllers` makes (for a progress bar): grid points x seeds, the
    cascade's once per row it is scored on (`cascade_rows` of `tracker`; without one, once per
    controller)."""
    from runtime.controller import CASCADE_GRID, TUNING_GRID

    grids = dict(grids) if grids is not None else {**TUNING_GRID, "cascade": CASCADE_GRID}
    check_names(names, grids, "controller")  # before the bar: an unknown name raised KeyError here
    lateral = [n for n in names if n != "cascade"]
    total = sum(int(np.prod([len(v) for v in grids[n].values()])) for n in lateral)
    if "cascade" in names:
        controllers = cascade_controllers(lateral, grids)
        rows = len(cascade_rows(tracker, controllers)) if tracker is not None else len(controllers)
        total += int(np.prod([len(v) for v in grids["cascade"].values()])) * rows
    return total * n_seeds


def cascade_controllers(lateral: Sequence[str], grids: Mapping[str, Any]) -> list[str]:
    """The controllers the shared cascade is tuned with: those named with it, else those with a
    grid, else all (a grid file of only a [cascade] table: the cascade for every controller, as
    `tune_cascade` takes none; the bar's total had counted none and read 480/0)."""
    from runtime.controller import TUNING_GRID

    return list(lateral) or [n for n in grids if n != "cascade"] or list(TUNING_GRID)
