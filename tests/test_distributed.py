"""The distributed runtime end to end: real processes (router, nodes, simulation) over loopback.

One short run of the virtual bench (free ports, multicast off) serves several checks; a second
test drives the simulated ECU over the simulated CAN bus and checks its command timeout.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

from runtime.demo import DEPLOY, Overrides, Ports, run_demo, write_deployment
from runtime.messages import KEYS

pytestmark = pytest.mark.slow


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split()[2] != "Z"
    except FileNotFoundError:
        return False


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    summary = run_demo(8.0, out)
    return out, summary


def test_every_design_key_carries_data(demo_run):
    _, summary = demo_run
    for short, spec in KEYS.items():
        stats = summary["keys"].get(f"ugv/ugv1/{short}")
        assert stats is not None and stats["count"] > 0, short
        # Within 25 % of its nominal rate over the run (a loaded 2-core machine runs all of it).
        assert stats["rate_hz"] == pytest.approx(spec.rate_hz, rel=0.25), (short, stats)


def test_summary_contract_and_sane_figures(demo_run):
    out, _ = demo_run
    on_disk = json.loads((out / "summary.json").read_text())
    assert {"tracking", "estimation", "can", "keys", "latency_ms"} <= on_disk.keys()
    assert {"commands_sent", "status_received", "rejected"} == set(on_disk["can"])
    assert on_disk["can"]["commands_sent"] > 50 and on_disk["can"]["status_received"] > 100
    assert on_disk["can"]["rejected"] == 0  # every frame on the bus decodes with the DBC
    # Sanity bounds of an 8 s run on a loaded machine (the targets are issue 5's, measured by the demo).
    assert on_disk["estimation"]["mean_error_m"] < 0.3
    assert on_disk["tracking"]["max_error_m"] < 2.0
    for name in ("pipeline", "detection_age"):
        assert {"p50", "p99", "max"} <= on_disk["latency_ms"][name].keys()


def test_the_demos_files_are_strict_json_and_a_recording_report_reads(demo_run, tmp_path):
    """summary.json had `"share_of_p50": NaN`, which strict JSON readers refuse; the demo's one
    recording was recording.jsonl, which `ugv report` and `ugv replay` refuse (not MCAP). Now
    recording.mcap beside it (the ground station's writer) holds the same samples, and the report
    of it gives the demo's own figures."""
    from runtime.cli import main
    from runtime.groundstation.mcapfile import read_records

    out, _ = demo_run

    def refuse(constant: str):
        raise ValueError(f"not JSON: {constant}")

    on_disk = json.loads((out / "summary.json").read_text(), parse_constant=refuse)
    assert on_disk["latency_ms"]["stages"]["wait"]["share_of_p50"] is None
    lines = [json.loads(line) for line in (out / "recording.jsonl").read_text().splitlines()]
    records = list(read_records(out / "recording.mcap"))
    assert on_disk["recording"] == {"written": len(lines), "skipped": 0}  # detections: no cloud
    assert sorted((r.t, r.key) for r in records) == sorted((d["t"], d["key"]) for d in lines)
    assert main(["report", str(out / "recording.mcap"), "--out", str(tmp_path / "report")]) == 0
    report = json.loads((tmp_path / "report" / "summary.json").read_text())
    assert report["estimation_m"]["mean"] == pytest.approx(on_disk["estimation"]["mean_error_m"], rel=1e-9)
    assert report["tracking_m"]["rmse"] == pytest.approx(on_disk["tracking"]["rms_error_m"], rel=1e-9)


def test_the_bridge_holds_the_cpu_latency_request(demo_run):
    """The perception bridge holds it (deploy/config/sim.toml: cpu_latency.hold) where the device is
    writable, and says it is off where it is not (runtime/launch/cpu_latency.py)."""
    out, _ = demo_run
    log = (out / "logs" / "perception.log").read_text()
    from runtime.launch.cpu_latency import cpuidle_driver

    if os.access("/dev/cpu_dma_latency", os.W_OK) and cpuidle_driver() == "none":
        assert "request on /dev/cpu_dma_latency held, but this kernel has no cpuidle driver" in log
    elif os.access("/dev/cpu_dma_latency", os.W_OK):
        assert "cpu latency request on /dev/cpu_dma_latency: idle CPUs wake within 0 us" in log
    else:
        assert "cpu latency request off: cannot open /dev/cpu_dma_latency" in log


def test_launcher_leaves_no_child_behind(demo_run):
    out, summary = demo_run
    assert summary["launcher_exit"] == 0
    log = (out / "launch.log").read_text()
    pids = [int(p) for p in re.findall(r"started \S+ \(pid (\d+)\)", log)]
    assert len(pids) >= 10
    deadline = time.monotonic() + 5
    while any(alive(p) for p in pids) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not [p for p in pids if alive(p)]


def _status_within(driver, timeout_s: float) -> bool:
    """Whether a UGV_Status frame arrives within `timeout_s`."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        got = driver.poll_status(timeout=0.05)
        if got is not None and hasattr(got, "frame"):
            return True
    return False


def test_ecu_stops_the_vehicle_after_its_command_timeout(tmp_path):
    from runtime.bus.router import open_router
    from runtime.drivers.can.bus import open_bus
    from runtime.drivers.can.codec import CanCodec, Fault
    from runtime.drivers.can.driver import CanDriver
    from runtime.drivers.can.simbus import SimBusThread
    from runtime.nodes.settings import load_deployment

    ports = Ports.pick()
    deployment = write_deployment(tmp_path, ports)
    endpoint = f"tcp/127.0.0.1:{ports.router}"
    dep = load_deployment(deployment)
    with SimBusThread(host="127.0.0.1", port=ports.simbus), open_router(endpoint):
        ecu = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "runtime.cli",
                "node",
                "ecu",
                "--config",
                str(deployment),
                "--connect",
                endpoint,
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        bus = None
        try:
            bus = open_bus(dep.can.bus)
            driver = CanDriver(bus, CanCodec(str(DEPLOY / "can" / "ugv.dbc")))

            def latest_status(window_s: float):
                last, end = None, time.monotonic() + window_s
                while time.monotonic() < end:
                    got = driver.poll_status(timeout=0.02)
                    if got is not None and hasattr(got, "frame"):
                        last = got.frame
                return last

            # The node is up once it reports (its start under a loaded machine took most of the
            # 2 s drive below: the vehicle had not reached 0.5 m/s when the commands stopped).
            assert _status_within(driver, 15.0), "the ECU node sent no status"
            # Drive at 1 m/s for 2 s with 20 Hz commands.
            start = time.monotonic()
            while time.monotonic() - start < 2.0:
                driver.send_command(1.0, 0.0)
                latest_status(0.05)
            moving = latest_status(0.1)
            assert moving is not None and moving.speed > 0.5
            # Commands stop. The ECU flags the timeout once 0.2 s pass without a valid command and
            # ramps its setpoint to zero; the vehicle brakes on the same ramp (drive.brake_decel,
            # held at rest below drive.hold_speed: EcuParams.from_vehicle).
            stopped_at = time.monotonic()
            flagged = slow = None
            while time.monotonic() - stopped_at < 3.0 and slow is None:
                status = latest_status(0.02)
                if status is None:
                    continue
                if flagged is None and status.faults & Fault.CMD_TIMEOUT:
                    flagged = time.monotonic() - stopped_at
                if abs(status.speed) < 0.05:
                    slow = time.monotonic() - stopped_at
            assert flagged is not None and flagged < 0.4, flagged
            assert slow is not None and slow < 2.0, slow
        finally:
            if bus is not None:
                bus.shutdown()
            ecu.terminate()
            try:
                ecu.wait(timeout=10)
            except subprocess.TimeoutExpired:
                ecu.kill()
                ecu.wait()


def test_every_shipped_zenoh_config_has_multicast_off():
    from runtime.bus.session import load_config

    configs = sorted((DEPLOY / "zenoh").glob("*.json5"))
    assert configs
    for path in configs:
        load_config(path)  # refuses any config whose multicast scouting is not explicitly off
        assert re.search(r"multicast:\s*\{\s*enabled:\s*false", path.read_text()), path


def test_sim_deployment_matches_the_scenario():
    from runtime.nodes.settings import load_deployment
    from runtime.scenario.model import load_scenario

    dep = load_deployment(DEPLOY / "config" / "sim.toml")
    mount = load_scenario(dep.resolve(dep.sim.scenario)).lidar.mount
    p = dep.perception
    assert (p.mount_x, p.mount_y, p.mount_yaw_deg) == (mount.x, mount.y, mount.yaw_deg)
    assert Path(dep.resolve(dep.tracker)).exists()


@pytest.mark.parametrize("name", ["sim", "vehicle"])
def test_shipped_launch_and_deployment_files_validate(name):
    from runtime.launch.spec import load_launch
    from runtime.nodes import NODES
    from runtime.nodes.settings import load_deployment

    spec = load_launch(DEPLOY / "launch" / f"{name}.toml")
    for proc in spec.process:
        if proc.node:
            assert proc.node in NODES
            assert spec.resolve(proc.config or "").exists()
    load_deployment(DEPLOY / "config" / f"{name}.toml")


def _recording(out: Path, short: str) -> list[dict]:
    rows = [json.loads(line) for line in (out / "recording.jsonl").read_text().splitlines()]
    return [json.loads(r["payload"]) for r in rows if r["key"] == f"ugv/ugv1/{short}"]


def test_distributed_sensor_matches_lockstep_schedule(demo_run):
    """Same scenario and seed: the world emits the lockstep run's frames, dropouts and noise."""
    import numpy as np

    from runtime.scenario.model import load_scenario
    from runtime.sim.lidar import make_schedule

    out, _ = demo_run
    epoch = _recording(out, "sim/epoch")[0]["epoch"]
    frames = _recording(out, "sensor/detections")
    schedule = make_schedule(load_scenario(DEPLOY / "scenarios" / "paper.toml"), 1)
    stamps = np.array([f["stamp"] for f in frames]) - epoch
    n = stamps.size
    assert n > 50
    np.testing.assert_allclose(stamps, schedule.t[:n], atol=1e-6)  # tolerance: float rounding of wall time
    np.testing.assert_array_equal([bool(f["objects"]) for f in frames], schedule.detected[:n])


def test_distributed_estimates_replay_through_the_lockstep_core(demo_run):
    """The tracker node's estimates are the lockstep core's on the same inputs (tolerance 1e-9 m)."""
    import numpy as np

    from runtime.messages import Detection, VehiclePose
    from runtime.nodes.pose_history import pose_at
    from runtime.nodes.settings import load_deployment, mount_of
    from runtime.nodes.tracker import TrackerCore
    from runtime.tracker_config import load_tracker

    out, _ = demo_run
    dep = load_deployment(out / "deployment.toml")
    core = TrackerCore(dep, load_tracker(dep.resolve(dep.tracker)), mount_of(dep.perception))
    rows = [json.loads(line) for line in (out / "recording.jsonl").read_text().splitlines()]
    # The tracker's spans name every detection it ran through its core. On a loaded machine it may
    # subscribe a few frames after the world's epoch (the recorder saw those frames, it did not):
    # the replay starts where the tracker did, or its filter would start from different frames.
    spans = [s for d in _recording(out, "diag/tracker/spans") for s in d["spans"]]
    first = min((s["detection_seq"] for s in spans), default=0)
    # The poses each frame was placed with, as the tracker reports them (the pose at the frame's
    # stamp is interpolated between two, or dead-reckoned from one: runtime/nodes/pose_history.py).
    # The recorder's own order of poses and detections can differ from the tracker's (the router
    # forwards the two publishers' samples from two threads), so the replay takes the tracker's
    # poses by seq from the whole recording. Frames without a span (its last batch may not be
    # recorded) are not compared.
    used = {s["detection_seq"]: s["pose_seqs"] for s in spans if "pose_seqs" in s}
    pose_rows = (r["payload"] for r in rows if r["key"].endswith("/vehicle/pose"))
    poses = {p.seq: p for p in map(VehiclePose.model_validate_json, pose_rows)}
    replayed = {}
    for r in rows:
        if not r["key"].endswith("/perception/detection"):
            continue
        det = Detection.model_validate_json(r["payload"])
        seqs = used.get(det.seq)
        if det.seq < first or seqs is None or not all(q in poses for q in seqs):
            continue
        est, _ = core.step(det, pose_at(tuple(poses[q] for q in seqs), det.stamp))
        if est is not None:
            replayed[round(est.stamp, 6)] = (est.x, est.y)
    published = {round(e["stamp"], 6): (e["x"], e["y"]) for e in _recording(out, "target/estimate")}
    common = sorted(set(replayed) & set(published))
    assert len(common) > 0.8 * len(published)
    diffs = [np.hypot(*np.subtract(replayed[k], published[k])) for k in common]
    # Every frame agrees: the same detections placed with the same poses through the same core.
    assert max(diffs) < 1e-9, (float(np.median(diffs)), float(max(diffs)))


# Lockstep vs distributed tracking, stated tolerance (docs/architecture.md, "Lockstep and
# distributed agree"): after the 2 s acquisition the distributed vehicle's true path stays within
# PATH_TOL_M of the lockstep run's on the same scenario, seed, pipeline and tick times, and the two
# tracking RMS errors differ by at most RMS_TOL_M. Measured on a quiet machine (36 s demo): path gap
# p50 0.023 / max 0.15 m (0.07 m in the first 8 s), RMS 0.102 vs 0.090 m (ATP); with bt_blend
# (session 10) gap p50 0.019 / max 0.16 m, RMS 0.093 vs 0.077 m. The distributed loop has
# what lockstep does not: real transport and compute latency, the ECU's CAN round trip, wall-clock
# jitter; a controller that misbehaves in only one of them (the hover drive-off, 0.5 m) fails it.
PATH_TOL_M = 0.2
RMS_TOL_M = 0.06


def test_distributed_tracking_agrees_with_lockstep(demo_run):
    import numpy as np

    from runtime.bench.tracking import run_pipeline
    from runtime.nodes.settings import load_deployment
    from runtime.scenario.model import load_scenario
    from runtime.tracker_config import load_tracker

    out, _ = demo_run
    dep = load_deployment(out / "deployment.toml")
    epoch = _recording(out, "sim/epoch")[0]["epoch"]
    truth = _recording(out, "sim/vehicle_truth")
    vt = np.array([d["stamp"] for d in truth]) - epoch
    vxy = np.array([(d["x"], d["y"]) for d in truth])
    ticks = np.unique(np.array([c["stamp"] for c in _recording(out, "control/command")]) - epoch)
    ticks = ticks[ticks > 0.0]
    run = run_pipeline(
        load_scenario(dep.resolve(dep.sim.scenario)),
        load_tracker(dep.resolve(dep.tracker)),
        dep.sim.seed,
        dep.control.pipeline,
        tick_times=ticks,
    )
    keep = (run.t >= 2.0) & (run.t <= vt[-1])
    assert keep.sum() > 50
    dist = np.stack([np.interp(run.t[keep], vt, vxy[:, i]) for i in (0, 1)], -1)
    gap = np.hypot(*(dist - run.vehicle[keep, :2]).T)
    assert gap.max() < PATH_TOL_M, (float(np.median(gap)), float(gap.max()))
    err_dist = np.hypot(*(dist - run.truth[keep]).T)
    rms = [float(np.sqrt(np.mean(e**2))) for e in (err_dist, run.error[keep])]
    assert abs(rms[0] - rms[1]) < RMS_TOL_M, rms


def _rehearsal_stats(out, node: str) -> dict:
    """The counters a node's rehearsal logs when it stops (runtime/nodes/rehearsal.py)."""
    import ast

    lines = [
        line
        for path in (out / "logs").glob("*.log")
        for line in path.read_text().splitlines()
        if f"rehearsal {node}: {{" in line
    ]
    assert lines, f"no rehearsal counters logged by {node}"
    return ast.literal_eval(lines[-1].split(f"rehearsal {node}: ", 1)[1])


def test_the_controller_rehearses_ahead_of_its_predictions(demo_run):
    """The shipped default: the controller's twin ticks when the lidar frame arrives, before the
    prediction computed from it (docs/latency.md "Rehearsal"); it never fails."""
    out, summary = demo_run
    report = summary["latency_ms"]["rehearsal"]
    assert set(report) == {"controller"}
    assert report["controller"]["ahead_share"] > 0.5 and report["controller"]["gap_p50_ms"] < 5.0
    stats = _rehearsal_stats(out, "controller")
    assert stats["errors"] == 0 and stats["runs"] > 40


def test_every_node_can_rehearse(tmp_path):
    """The tracker's and the CAN driver's rehearsals (off by default on two cores) run too, fail
    never, and change nothing that leaves the vehicle: every CAN frame decodes, tracking holds."""
    summary = run_demo(6.0, tmp_path, overrides=Overrides(rehearse=("tracker", "controller", "can_driver")))
    for node in ("tracker", "controller", "can_driver"):
        stats = _rehearsal_stats(tmp_path, node)
        assert stats["errors"] == 0 and stats["runs"] > 3, (node, stats)  # the CAN driver's is often late
        assert node in summary["latency_ms"]["rehearsal"], node
    assert summary["can"]["rejected"] == 0 and summary["can"]["commands_sent"] > 50
    assert summary["tracking"]["max_error_m"] < 2.0
    assert summary["estimation"]["mean_error_m"] < 0.3


def test_control_ticks_are_phase_locked_to_the_lidar_at_20_hz(demo_run):
    """Two ticks per lidar frame (arrival + follow-up): 20 Hz on average, fresh detections.

    Timing bounds are loose (a loaded 2-core machine runs the whole bench); the fixed 20 Hz clock
    this replaced gives a 90th percentile detection age near 95 ms, so the age bound still tells
    the two apart. The targets themselves are measured by `ugv bench latency` (docs/latency.md).
    """
    import numpy as np

    out, summary = demo_run
    ticks = summary["ticks"]
    assert ticks["rate_hz"] == pytest.approx(20.0, rel=0.1)
    assert ticks["reasons"].get("arrival", 0) > 20 and ticks["reasons"].get("follow", 0) > 20
    assert ticks["interval_ms"]["max"] < 200.0  # never a gap the ECU's 0.2 s timeout would catch
    sent = {d["seq"]: d["sent"] for d in _recording(out, "perception/detection")}
    ages = [
        (tx["t_send"] - sent[tx["detection_seq"]]) * 1e3
        for tx in _recording(out, "diag/can_driver/tx")
        if tx.get("detection_seq") in sent
    ]
    assert len(ages) > 50
    assert np.percentile(ages, 90) < 75.0
    stages = summary["latency_ms"]["stages"]
    assert stages["pipeline"]["n"] > 30 and stages["pipeline"]["p50"] > 0
