"""`ugv bench perception`: the bridge from simulated point clouds, against direct detections.

Per seed, the same scenario runs twice in lockstep: fed by the simulator's direct detections, and
fed by its point clouds through the perception bridge (runtime.sim.cloud_chain). perception.json
holds exactly the issue's keys:
- frames: lidar frames over all seeds;
- recall: frames in which the drone returned points, share in which the bridge's output lay within
  RECALL_GATE_M of its true position in Sigma_T;
- false_rate: share of all frames whose output was not the drone (farther than the gate, or any
  output in a frame without the drone);
- estimation_error_ratio: the best estimator's mean position error (all frames with an estimate,
  seed-averaged) fed from clouds, over the same fed from direct detections;
- cloud_ms: the bridge's time per cloud (decode excluded: extrinsic, detector, selection), p50/p99.
perception_details.json beside it adds the per-seed figures, reasons of misses and decode time.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from runtime.bench.estimation import build_estimators, run_error
from runtime.errors import ConfigError
from runtime.perception.cloud import decode_cloud, encode_cloud
from runtime.perception.detector import DetectorConfig
from runtime.scenario.model import Scenario, load_scenario
from runtime.sim.cloud_chain import CloudChain
from runtime.sim.lockstep import run_estimation
from runtime.tracker_config import load_tracker

RECALL_GATE_M = 0.2  # a detection within 0.2 m of the drone is on the drone (its span is 0.35 m)
BEST_ESTIMATOR = "imm"  # deploy/tracker.toml's pipelines run on it (docs/estimators.md)


def _mean_error(run, name: str) -> float:
    e = run_error(run, name)
    return float(np.nanmean(e))


def check_detector_ground(cfg: DetectorConfig, scenario: Scenario) -> None:
    """The detector's ground must be the scenario's: its band hangs off the ground, and a wrong
    ground silently empties or floods it."""
    height = scenario.lidar.points.sensor_height_m
    if abs(cfg.ground_z_m + height) > 0.05:
        raise ConfigError(
            f"perception.detector.ground_z_m = {cfg.ground_z_m} but the scenario's "
            f"lidar.points.sensor_height_m = {height}: the ground must be at z = {-height} in Sigma_T"
        )


def run(
    scenario_path: str | None,
    tracker_path: str | None,
    seeds: int,
    out: Path,
    cfg: DetectorConfig | None = None,
    progress=None,
) -> dict:
    scenario = load_scenario(scenario_path)
    tracker = load_tracker(tracker_path)
    cfg = cfg or DetectorConfig()
    check_detector_ground(cfg, scenario)
    hits = present = false = frames = 0
    times: list[float] = []
    per_seed = []
    reasons: dict[str, int] = {}
    err_direct, err_cloud = [], []
    decode_s: list[float] = []
    for seed in range(scenario.seed, scenario.seed + seeds):
        direct = run_estimation(scenario, seed, build_estimators(scenario, tracker, [BEST_ESTIMATOR]))
        chains: list[CloudChain] = []

        def source(world, schedule, seed=seed, chains=chains):
            chains.append(CloudChain(scenario, seed, world, schedule, cfg))
            return chains[-1]

        clouds = run_estimation(
            scenario, seed, build_estimators(scenario, tracker, [BEST_ESTIMATOR]), source, BEST_ESTIMATOR
        )
        rec = chains[0].record
        s_hits = s_present = s_false = 0
        for is_present, truth, det in zip(rec.present, rec.truth, rec.detected, strict=True):
            on_target = det is not None and float(np.hypot(*(det - truth))) <= RECALL_GATE_M
            s_present += is_present
            s_hits += is_present and on_target
            s_false += det is not None and not (is_present and on_target)
        for r in rec.reasons:
            reasons[r] = reasons.get(r, 0) + 1
        hits, present, false, frames = (
            hits + s_hits,
            present + s_present,
            false + s_false,
            frames + len(rec.present),
        )
        times.extend(rec.detector_s)
        ed, ec = _mean_error(direct, BEST_ESTIMATOR), _mean_error(clouds, BEST_ESTIMATOR)
        err_direct.append(ed)
        err_cloud.append(ec)
        per_seed.append(
            {
                "seed": seed,
                "frames": len(rec.present),
                "recall": s_hits / max(s_present, 1),
                "false_rate": s_false / max(len(rec.present), 1),
                "mean_error_direct_m": ed,
                "mean_error_cloud_m": ec,
                "lost_frames": int(sum(rec.lost)),
            }
        )
        # Decoding cost of one frame of this size in the bus layout (the node pays it too).
        pts = np.zeros((rec.n_points[0], 3), dtype=np.float32)
        blob = encode_cloud(1.0, pts, np.zeros(pts.shape[0], dtype=np.float32))
        for _ in range(20):
            t0 = time.perf_counter()
            decode_cloud(blob)
            decode_s.append(time.perf_counter() - t0)
        if progress:
            progress()
    ms = np.array(times) * 1e3
    result = {
        "frames": frames,
        "recall": hits / max(present, 1),
        "false_rate": false / max(frames, 1),
        "estimation_error_ratio": float(np.mean(err_cloud) / np.mean(err_direct)),
        "cloud_ms": {"p50": float(np.percentile(ms, 50)), "p99": float(np.percentile(ms, 99))},
    }
    details = {
        "scenario": scenario.name,
        "seeds": list(range(scenario.seed, scenario.seed + seeds)),
        "estimator": BEST_ESTIMATOR,
        "recall_gate_m": RECALL_GATE_M,
        "points_per_frame": scenario.lidar.points.points_per_frame,
        "frames_with_target": present,
        "reasons": reasons,
        "mean_error_direct_m": float(np.mean(err_direct)),
        "mean_error_cloud_m": float(np.mean(err_cloud)),
        "cloud_ms_max": float(ms.max()),
        "decode_ms": {
            "p50": float(np.percentile(decode_s, 50) * 1e3),
            "p99": float(np.percentile(decode_s, 99) * 1e3),
        },
        "detector": cfg.model_dump(),
        "per_seed": per_seed,
    }
    out.mkdir(parents=True, exist_ok=True)
    (out / "perception.json").write_text(json.dumps(result, indent=2) + "\n")
    (out / "perception_details.json").write_text(json.dumps(details, indent=2) + "\n")
    return {**result, "details": details}
