"""The cloud path across processes: the world publishes point clouds, the perception node finds the drone.

Real processes on free loopback ports (multicast off), ended by their own pid even on failure.
"""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from runtime.bus.router import open_router
from runtime.bus.session import loopback_config, open_session
from runtime.demo import Ports, write_deployment
from runtime.geometry import Pose2D, global_to_turntable
from runtime.messages import Detection, decode
from runtime.scenario.model import load_scenario
from runtime.sim.lidar import make_schedule, mount_of
from runtime.sim.world import make_world

pytestmark = pytest.mark.slow


def _node(name: str, deployment, endpoint: str) -> subprocess.Popen:
    cmd = [
        sys.executable,
        "-m",
        "runtime.cli",
        "node",
        name,
        "--config",
        str(deployment),
        "--connect",
        endpoint,
    ]
    return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def test_world_clouds_reach_the_tracker_as_detections(tmp_path):
    ports = Ports.pick()
    deployment = write_deployment(tmp_path, ports)
    text = deployment.read_text()
    assert 'sensor = "detections"' in text
    text = text.replace('sensor = "detections"', 'sensor = "points"')
    # Only the bridge runs beside the world here: t = 0 must not wait for the rest of the vehicle.
    text = re.sub(r"start_when_up = \[[^]]*\]", 'start_when_up = ["perception"]', text)
    assert 'start_when_up = ["perception"]' in text
    deployment.write_text(text)
    endpoint = f"tcp/127.0.0.1:{ports.router}"
    got: list[Detection] = []
    epochs: list[float] = []
    lock = threading.Lock()

    def on_det(sample) -> None:
        with lock:
            got.append(decode("perception/detection", sample.payload.to_bytes()))

    def on_epoch(sample) -> None:
        with lock:
            epochs.append(decode("sim/epoch", sample.payload.to_bytes()).epoch)

    procs: list[subprocess.Popen] = []
    with open_router(endpoint), open_session(loopback_config("client", connect=[endpoint])) as session:
        subs = [
            session.declare_subscriber("ugv/ugv1/perception/detection", on_det),
            session.declare_subscriber("ugv/ugv1/sim/epoch", on_epoch),
        ]
        try:
            procs = [_node("perception", deployment, endpoint), _node("world", deployment, endpoint)]
            deadline = time.monotonic() + 30.0
            while time.monotonic() < deadline:
                with lock:
                    if len(got) >= 15:
                        break
                if any(p.poll() is not None for p in procs):
                    break
                time.sleep(0.05)
        finally:
            for p in procs:
                if p.poll() is None:
                    p.send_signal(signal.SIGTERM)
            for p in procs:
                try:
                    p.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
            for s in subs:
                s.undeclare()
    errors = [p.stderr.read() for p in procs if p.stderr]
    assert len(got) >= 15, errors
    assert epochs, "no sim/epoch seen"
    epoch = epochs[-1]
    scenario = load_scenario(None)
    schedule = make_schedule(scenario, 1)
    world, mount = make_world(scenario, 1), mount_of(scenario.lidar)
    v = scenario.vehicle.start
    start = Pose2D(v.x, v.y, scenario.heading_rad)
    # The sensor's stamps, frame by frame (rate fluctuation and dropped frames as they happened).
    rel = np.array([d.stamp - epoch for d in got[:15]])
    idx = np.abs(schedule.t[None, :] - rel[:, None]).argmin(axis=1)
    assert np.allclose(schedule.t[idx], rel, atol=1e-5)  # epoch + t in float64: ~1e-7 s resolution
    assert np.all(np.diff(idx) == 1)  # every frame, in order
    for d, k in zip(got[:15], idx, strict=True):
        assert d.detected == bool(schedule.detected[k]), (k, d)
        if d.detected:
            # No ECU runs, so the world sees the drone from the UGV's start pose; the frame's own
            # detection error is in the cloud, the rest is the sparse returns' sampling (~1 cm).
            seen = global_to_turntable(world.drone_position(float(schedule.t[k])), start, mount)
            assert np.hypot(d.x - seen[0] - schedule.noise[k, 0], d.y - seen[1] - schedule.noise[k, 1]) < 0.05
