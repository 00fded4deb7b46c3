"""The tracker on point-cloud detections: a stray return must not re-initialise it.

`ugv demo --sensor points` ended in about 1 run of 5 with the tracker rejecting three detections in
a row and re-initialising (its forecast withheld ~1 s, the controller stopped). The cause, measured
on the lockstep cloud chain (runtime.sim.cloud_chain, the bridge gated on the tracker's estimate):
in ~2 % of frames a spurious airborne return fell in a voxel touching the drone's cluster, and the
cluster's box, half of its position, reached out to it: the detection came 0.05-0.18 m off. The
IMM took one of them after a dropout, ran ahead, and turned away the good detections that followed
(open loop, seeds 1-100: 15 re-initialisations in 13 seeds). The detector now leaves such strays
out of a cluster's position (runtime.perception.detector.stray_returns; docs/perception.md).
"""

from __future__ import annotations

import numpy as np
import pytest

from runtime.estimator import make_estimator
from runtime.perception.detector import DetectorConfig
from runtime.scenario.model import load_scenario
from runtime.sim.cloud_chain import CloudChain
from runtime.sim.lidar import mount_of
from runtime.sim.lockstep import run_estimation
from runtime.tracker_config import load_tracker

# Seeds of the paper scenario cut to 10 s on which the old centre (strays kept) re-initialised the
# tracker once each (a stray-moved detection taken, the next ones rejected); none does now.
REINIT_SEEDS = (8, 12, 26, 40)


@pytest.fixture(scope="module")
def short_paper():
    return load_scenario(None, {"duration_s": 10.0})


def cloud_chain_statuses(scenario, seed: int, cfg: DetectorConfig, **more) -> list[str]:
    """Each frame's estimate status: the mpc pipeline's estimator (the demo's tracker) fed by the
    lockstep cloud chain, the bridge gated on that estimator's estimates. `more`: its parameters
    changed."""
    tracker = load_tracker(None)
    params = {**tracker.pipeline_estimator_params("mpc"), **more}
    est = make_estimator("imm", params, mount_of(scenario.lidar), tracker.sensor.noise())
    statuses: list[str] = []
    step = est.step

    def recorded(frame, odom):
        out = step(frame, odom)
        statuses.append(out.status)
        return out

    est.step = recorded  # type: ignore[method-assign]

    def clouds(world, schedule):
        return CloudChain(scenario, seed, world, schedule, cfg)

    run_estimation(scenario, seed, {"imm": est}, clouds, "imm")
    return statuses


def reinitialisations(statuses: list[str]) -> int:
    """'init' once a track existed (not the first detection after frames of 'waiting')."""
    tracked = np.cumsum([s not in ("waiting", "init") for s in statuses]) > 0
    return sum(1 for i, s in enumerate(statuses) if s == "init" and i > 0 and tracked[i - 1])


def test_stray_returns_no_longer_reinitialise_the_tracker_on_clouds(short_paper):
    new = [cloud_chain_statuses(short_paper, seed, DetectorConfig()) for seed in REINIT_SEEDS]
    assert [reinitialisations(s) for s in new] == [0] * len(REINIT_SEEDS)
    assert sum(s.count("rejected") for s in new) == 0  # on these frames nothing is far enough to reject
    # The same frames with the strays kept in the position (the old centre): each seed re-initialised
    # as a new track (reanchor_m 0: before session 21); now the filter re-anchors on its target.
    old_centre = DetectorConfig(stray_gap_p=0.0)
    old = [cloud_chain_statuses(short_paper, seed, old_centre, reanchor_m=0.0) for seed in REINIT_SEEDS]
    assert [reinitialisations(s) for s in old] == [1] * len(REINIT_SEEDS)
    kept = [cloud_chain_statuses(short_paper, seed, old_centre) for seed in REINIT_SEEDS]
    assert [reinitialisations(s) for s in kept] == [0] * len(REINIT_SEEDS)
