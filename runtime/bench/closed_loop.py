"""`ugv bench closed-loop`: one pipeline's lockstep closed loop over a range of seeds, on direct
detections or on point clouds through the perception bridge, with the events behind each seed's
figures.

`ugv bench paper` judges the pipelines on five seeds; a robustness question (does a dropout's
shifted re-acquisition make the estimator re-anchor, does the vehicle stop, how often is a
forecast withheld) needs many seeds and the counts, per seed, that explain an error. Per seed:
the tracking RMS and max after the acquisition warm-up (and when the max was), the driving
estimator's rejections, re-initialisations of a track it had and re-anchorings, the forecasts
handed to the controller not ok after its first ok one ("withheld"), the controller's ticks not
"ok" after the warm-up ("stops"); on point clouds the bridge's lost frames and reasons too. The
tracking figures per stage are `ugv bench paper`'s (`tracking_stats`), so a row here and a row
there agree on the same seeds. `paired_comparison` sets two pipelines' runs on the same seeds side
by side (`--against`): bench paper's cut with a bootstrap interval over the seeds, because five
seeds cannot tell two laws a few per cent apart (docs/control.md "The comparison over 100 seeds").
"""

from __future__ import annotations

import multiprocessing
import os
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from contextlib import nullcontext
from typing import Any, Literal

import numpy as np

from runtime.bench.metrics import STAGES
from runtime.bench.perception import check_detector_ground
from runtime.bench.tracking import (
    lidar_rate_warnings,
    run_pipeline,
    seed_stage_rms,
    stage_cut,
    tracking_stats,
)
from runtime.errors import ConfigError
from runtime.perception.detector import DetectorConfig
from runtime.scenario.model import Scenario
from runtime.sim.closed_loop import TrackingRun
from runtime.sim.cloud_chain import ChainRecord, CloudChain
from runtime.sim.lidar import LidarSchedule, make_schedule, reacquire_shifts
from runtime.sim.world import World
from runtime.tracker_config import TrackerConfig

Sensor = Literal["detections", "points"]
SENSORS: tuple[Sensor, ...] = ("detections", "points")

# Statuses of an estimator that has no track yet or starts one: a track existed before an "init"
# only if some earlier frame had neither (runtime/estimator/base.py Estimate.status).
_NO_TRACK = ("waiting", "init")
# The per-seed counts the summary sums.
_COUNTS = ("shifted", "rejected", "reanchored", "withheld", "stops", "qp_failures")


def seed_outcome(
    run: TrackingRun, scenario: Scenario, warmup_s: float, chain: ChainRecord | None = None
) -> dict[str, Any]:
    """One seed's figures and events (module doc), `run` on `scenario`."""
    # The run's own schedule (a pure function of the scenario and the seed): the frames' stamps,
    # detections and re-acquisition shifts.
    schedule = make_schedule(scenario, run.seed)
    status = run.frame_status
    if len(status) != len(schedule):
        raise ValueError(f"{len(status)} frame statuses for a schedule of {len(schedule)} frames")
    had_track = np.cumsum([s not in _NO_TRACK for s in status]) > 0
    reinit_s = [
        round(float(schedule.t[i]), 3) for i, s in enumerate(status) if s == "init" and i and had_track[i - 1]
    ]
    ok = np.asarray(run.forecast_ok, dtype=bool)
    withheld = int((~ok[int(np.argmax(ok)) :]).sum()) if ok.any() else 0
    after = run.t >= warmup_s
    if not after.any():
        raise ValueError(f"no control tick after the warm-up ({warmup_s:g} s): nothing to judge")
    e = run.error[after]
    i_max = int(np.argmax(e))
    shifted = 0
    if scenario.lidar.reacquire_shift_m > 0.0:
        shifts = reacquire_shifts(schedule.detected, scenario.lidar, run.seed)
        shifted = int(np.any(shifts != 0.0, axis=1).sum())
    (per_stage,) = seed_stage_rms([run], warmup_s)
    out: dict[str, Any] = {
        "seed": run.seed,
        "frames": len(status),
        "detections": int(schedule.detected.sum()),
        "shifted": shifted,
        "rejected": status.count("rejected"),
        "reinit_s": reinit_s,
        "reanchored": run.reanchored,
        "withheld": withheld,
        "stops": int(sum(s != "ok" for s in np.asarray(run.status)[after])),
        "rms_error_m": per_stage["overall"],  # every tick after the warm-up, time-weighted
        # Per stage as bench paper's table has it (None: the run has no tick in the stage)
        "stage_rms_m": {stage: _finite_or_none(per_stage[stage]) for stage in STAGES},
        "max_error_m": float(e[i_max]),
        "max_error_t_s": round(float(run.t[after][i_max]), 3),
        "qp_failures": run.qp_failures,
    }
    if chain is not None:
        out["bridge_lost_frames"] = int(sum(chain.lost))
        out["bridge_reasons"] = dict(Counter(chain.reasons))
    return out


def _finite_or_none(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


def paired_comparison(a: Mapping[str, Any], b: Mapping[str, Any]) -> dict[str, Any]:
    """Per stage, run `a`'s seeds against run `b`'s (`run`'s results, the same seeds): bench
    paper's cut with its 95 % bootstrap interval and the seeds `a` won (`stage_cut`); None for a
    stage no seed of both reached. Five seeds say little; the interval says how little."""
    seeds_a = [o["seed"] for o in a["per_seed"]]
    if seeds_a != [o["seed"] for o in b["per_seed"]]:
        raise ValueError("a paired comparison needs the same seeds on both sides")
    rows_a, rows_b = ([o["stage_rms_m"] for o in r["per_seed"]] for r in (a, b))
    out: dict[str, Any] = {"pipeline": a["pipeline"], "against": b["pipeline"], "seeds": len(seeds_a)}
    out.update({stage: stage_cut(rows_a, rows_b, stage) for stage in STAGES})
    return out


def run_seed(
    scenario: Scenario,
    tracker: TrackerConfig,
    seed: int,
    pipeline: str,
    sensor: Sensor,
    detector: DetectorConfig | None = None,
) -> tuple[TrackingRun, dict[str, Any]]:
    """One seed of `pipeline`, its run (without its estimation record, which the figures here do
    not need and a worker would otherwise pickle back) and its outcome."""
    chains: list[CloudChain] = []
    source: Callable[[World, LidarSchedule], CloudChain] | None = None
    if sensor == "points":

        def source(world: World, schedule: LidarSchedule) -> CloudChain:
            chains.append(CloudChain(scenario, seed, world, schedule, detector or DetectorConfig()))
            return chains[-1]

    run = run_pipeline(scenario, tracker, seed, pipeline, source=source)
    run.estimation = None
    return run, seed_outcome(run, scenario, tracker.tracking.warmup_s, chains[0].record if chains else None)


def _job(job: tuple) -> tuple[TrackingRun, dict[str, Any]]:
    return run_seed(*job)


def summarise(outcomes: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """The seeds' events summed, their RMS averaged, the largest max with its seed."""
    worst = max(outcomes, key=lambda o: o["max_error_m"])
    out: dict[str, Any] = {
        "seeds": len(outcomes),
        "runs_with_reinit": sum(bool(o["reinit_s"]) for o in outcomes),
        "reinits": sum(len(o["reinit_s"]) for o in outcomes),
        **{k: sum(o[k] for o in outcomes) for k in _COUNTS},
        "mean_rms_error_m": float(np.mean([o["rms_error_m"] for o in outcomes])),
        "mean_max_error_m": float(np.mean([o["max_error_m"] for o in outcomes])),
        "worst_max_error_m": worst["max_error_m"],
        "worst_seed": worst["seed"],
    }
    if "bridge_lost_frames" in outcomes[0]:
        out["bridge_lost_frames"] = sum(o["bridge_lost_frames"] for o in outcomes)
    return out


def check_pipeline(tracker: TrackerConfig, pipeline: str) -> None:
    """A ConfigError for a pipeline the tracker file does not define, naming those it does."""
    if pipeline not in tracker.tracking.pipelines:
        known = ", ".join(tracker.tracking.pipelines)
        raise ConfigError(f"pipeline {pipeline!r} is not in {tracker.source} (pipelines: {known})")


def run(
    scenario: Scenario,
    tracker: TrackerConfig,
    seeds: Sequence[int],
    pipeline: str,
    sensor: Sensor = "detections",
    detector: DetectorConfig | None = None,
    workers: int | None = None,
    progress: Callable[[], None] | None = None,
) -> dict[str, Any]:
    """Every seed of `seeds`, spread over `workers` processes (default: the machine's cores).
    Returns per-seed outcomes, their summary and `ugv bench paper`'s tracking figures per stage."""
    check_pipeline(tracker, pipeline)
    if sensor not in SENSORS:
        raise ConfigError(f"sensor {sensor!r}: one of {', '.join(SENSORS)}")
    if not seeds:
        raise ValueError("no seeds to run")
    if sensor == "points":
        check_detector_ground(detector or DetectorConfig(), scenario)
    jobs = [(scenario, tracker, seed, pipeline, sensor, detector) for seed in seeds]
    n = max(1, min(len(jobs), workers or os.cpu_count() or 1))
    runs: list[TrackingRun] = []
    outcomes: list[dict[str, Any]] = []
    # Fork, as `bench paper` does: the workers inherit the imported (and compiled) modules.
    pool = (
        ProcessPoolExecutor(max_workers=n, mp_context=multiprocessing.get_context("fork")) if n > 1 else None
    )
    with pool or nullcontext():
        for r, o in (pool.map if pool else map)(_job, jobs):
            runs.append(r)
            outcomes.append(o)
            if progress:
                progress()
    return {
        "scenario": scenario.name,
        "tracker": str(tracker.source),
        "pipeline": pipeline,
        "sensor": sensor,
        "warnings": lidar_rate_warnings(scenario, tracker),
        "warmup_s": tracker.tracking.warmup_s,
        "summary": summarise(outcomes),
        "tracking": tracking_stats(runs, tracker.tracking.warmup_s),
        "per_seed": outcomes,
    }
