"""The estimation part of the paper bench (Table I): errors of every estimator, per stage, over seeds."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from runtime.bench.metrics import STAGES, average, error_stats, seed_max, stage_masks
from runtime.estimator import make_estimator
from runtime.scenario.model import Scenario
from runtime.sim.lidar import mount_of
from runtime.sim.lockstep import EstimationRun, run_estimation
from runtime.tracker_config import TrackerConfig

# Table I of the paper, mean positioning error (m).
PAPER_TABLE_I = {
    "mean_filter": {"disturbed": 0.0439, "smooth": 0.0357},
    "ekf": {"disturbed": 0.0196, "smooth": 0.0241},
}


def build_estimators(scenario: Scenario, tracker: TrackerConfig, names: Sequence[str] | None = None) -> dict:
    mount = mount_of(scenario.lidar)
    noise = tracker.sensor.noise()
    names = list(names or tracker.estimator)
    return {
        n: make_estimator(n, tracker.estimator.get(n, {}), mount, noise, f"{tracker.source}: estimator")
        for n in names
    }


def run_error(run: EstimationRun, name: str) -> np.ndarray:
    return np.hypot(*(run.estimates[name] - run.truth).T)


def estimation_stats(runs: Sequence[EstimationRun]) -> dict[str, dict[str, dict[str, float]]]:
    """{estimator: {stage: {mean_error_m, rmse_m, max_error_m, mean_seed_max_error_m,
    detected_mean_error_m}}}: seed-averaged, but the max the largest over every seed."""
    out: dict[str, dict[str, dict[str, float]]] = {}
    for name in runs[0].estimates:
        per_stage: dict[str, dict[str, float]] = {}
        for stage in STAGES:
            rows = []
            for run in runs:
                mask = stage_masks(run.stage)[stage]
                err = run_error(run, name)[mask]
                detected = np.isfinite(run.detection[mask, 0])
                s = error_stats(err)
                rows.append(
                    {
                        "mean_error_m": s["mean"],
                        "rmse_m": s["rmse"],
                        "max_error_m": s["max"],
                        # The same errors on frames that had a detection only: how much of the
                        # error comes from coasting through dropouts.
                        "detected_mean_error_m": error_stats(err[detected])["mean"],
                    }
                )
            per_stage[stage] = average(rows) | seed_max(rows, "max_error_m")
        out[name] = per_stage
    return out


def run_seeds(scenario: Scenario, tracker: TrackerConfig, seeds: Sequence[int], names=None, progress=None):
    runs = []
    for seed in seeds:
        runs.append(run_estimation(scenario, seed, build_estimators(scenario, tracker, names)))
        if progress:
            progress()
    return runs
