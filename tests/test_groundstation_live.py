"""The ground station against a live virtual bench: monitor, a killed node, record -> replay -> report.

One short run of the bench (the launcher's processes on free loopback ports, multicast off)
serves every test here. It runs with the vehicle's secured router (`ugv demo --secure`: the nodes
log in with their deployment's credentials) and the ground station watches it as on a vehicle:
the shipped deploy/zenoh/groundstation.json5 over TLS, user `groundstation`, read-only. A
recorder runs beside it from the start. The replay test then starts a fresh router and a tracker
node of its own, replays only the sensor-side keys, and compares the recomputed estimates' error
with the run's.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import pytest
import zenoh

from runtime.demo import DEPLOY, Ports, free_port, write_deployment
from runtime.groundstation.bench import SecureBench, secure_launch
from runtime.groundstation.connect import GroundLink, open_with_retry
from runtime.groundstation.mcapfile import Record
from runtime.launch.supervisor import Supervisor
from runtime.messages import KEYS, decode
from tests.node_process import node_process, wait_alive

pytestmark = pytest.mark.slow

# The recording runs until the figures the tests below read have these many samples (counted live
# on the ground link, as the recorder gets them), at most MAX_RUN_S. What they get of the run: the
# simulation's epoch comes 2-3 s after the launch here, the metrics skip its first 2 s, the
# killed-node test costs ~1.3 s of estimates and a prediction counts once the truth covers its 2 s
# horizon. (A fixed 8 s gave the estimation figure 28-35 samples against the 30 asked: it failed
# 4 runs in 5 on 2026-12-18.)
SAMPLES_NEEDED = {"estimation_m": 40, "prediction_final_m": 15, "tracking_m": 15}
MAX_RUN_S = 60.0
# What the live count reads (runtime.groundstation.metrics.to_series).
COUNTED_KEYS = ("sim/epoch", "target/truth", "target/estimate", "target/prediction", "vehicle/pose")
NODE_CONFIG = DEPLOY / "zenoh" / "node.json5"  # a node: a peer linked to the others directly
CLIENT_CONFIG = DEPLOY / "zenoh" / "client.json5"  # a monitor: through the router only


@dataclass
class Bench:
    out: Path
    setup: SecureBench
    link: GroundLink  # the ground station's: TLS, user groundstation
    deployment: Path
    supervisor: Supervisor
    recording: Path
    stop_recording: threading.Event
    recorder: threading.Thread
    started: float
    live: list  # Records of COUNTED_KEYS as they arrive on the ground link


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    from runtime.groundstation.record import record

    out = tmp_path_factory.mktemp("gs")
    setup = secure_launch(out, Ports.pick(), log_dir=out / "logs")
    lines: list[str] = []
    sup = Supervisor(setup.spec, router_endpoint=setup.endpoint, sink=lines.append)
    stop = threading.Event()
    th = threading.Thread(target=sup.run, args=(stop,), name="launcher", daemon=True)
    th.start()
    stop_rec = threading.Event()
    rec_path = out / "run.mcap"
    link = setup.ground_link()
    rec = threading.Thread(target=record, args=(link, rec_path, stop_rec), name="recorder", daemon=True)
    rec.start()
    live: list = []
    try:
        with contextlib.ExitStack() as stack:
            # As the recorder does: the router may not listen yet.
            session = open_with_retry(link, stop, deadline_s=30.0)
            assert session is not None, "the bench's router never answered"
            stack.enter_context(session)
            for short in COUNTED_KEYS:
                sub = session.declare_subscriber(
                    f"ugv/ugv1/{short}",
                    lambda s: live.append(Record(time.time(), str(s.key_expr), s.payload.to_bytes(), "")),
                )
                stack.callback(sub.undeclare)
            yield Bench(
                out, setup, link, setup.deployment, sup, rec_path, stop_rec, rec, time.monotonic(), live
            )
    finally:
        stop_rec.set()
        rec.join(timeout=10)
        stop.set()  # the supervisor SIGTERMs every process group, then SIGKILLs stragglers
        th.join(timeout=30)


def _monitor_once(bench: Bench, window_s: float) -> dict:
    secrets = bench.setup.secrets
    cmd = [
        sys.executable, "-m", "runtime.cli", "monitor", "--once", "--json",  # groundstation.json5
        "--connect", bench.setup.tls_endpoint, "--credentials", str(secrets.groundstation),
        "--tls-ca", str(secrets.ca), "--vehicle", "ugv1", "--config", str(bench.deployment),
        "--window", str(window_s),
    ]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr[-2000:]
    return json.loads(done.stdout)


def _wait_for_run(bench: Bench, seconds: float) -> None:
    """Until the bench's clock has run `seconds` (the processes need ~3-5 s to come up here)."""
    while time.monotonic() - bench.started < seconds:
        assert not bench.supervisor.failed, bench.supervisor.failed
        time.sleep(0.1)


def _wait_until_driving(bench: Bench, speed_mps: float, deadline_s: float) -> None:
    """Until a vehicle/pose on the ground link shows the vehicle driving. Through the drone's
    hover the MPC stands, told to stand, and solves no plan: its commands say qp_status "none"
    (runtime/controller/mpc/ltv_mpc.py `step`), and on a slow start the snapshot fell there
    (2026-12-24: the simulation's epoch came late, the last command at 5 s was still standing)."""
    deadline = time.monotonic() + deadline_s
    while time.monotonic() < deadline:
        assert not bench.supervisor.failed, bench.supervisor.failed
        for rec in list(bench.live):
            if rec.key.endswith("vehicle/pose") and decode("vehicle/pose", rec.data).speed > speed_mps:
                return
        time.sleep(0.2)
    raise AssertionError(f"the vehicle never drove faster than {speed_mps} m/s in {deadline_s} s")


def test_monitor_once_every_node_alive_every_rate_within_10pct(bench):
    _wait_for_run(bench, 5.0)
    _wait_until_driving(bench, 0.3, 30.0)
    expected_nodes = {p.node for p in bench.supervisor.spec.process if p.node}
    # Up to three 3-s snapshots: on this shared 2-core machine a burst of other work can starve
    # every process of the bench for a second or more (seen once: every rate 25-30 % low at once),
    # which no monitor can hide; a bench that runs at its rates shows it in one window.
    attempts = []
    for _ in range(3):
        snap = _monitor_once(bench, window_s=3.0)
        assert expected_nodes <= set(snap["nodes"]), snap["nodes"].keys()
        assert all(snap["nodes"][n]["alive"] for n in expected_nodes)
        off = {}
        for short in KEYS:
            k = snap["keys"][f"ugv/ugv1/{short}"]
            assert k["expected_hz"] == pytest.approx(KEYS[short].rate_hz)  # the sim deployment's rates
            if not k["rate_ok"]:
                off[short] = round(k["rate_hz"], 2)
        attempts.append(off)
        if not off:
            break
    assert not attempts[-1], attempts
    v = snap["vehicles"]["ugv1"]
    assert {"estimate", "prediction", "pose", "command", "errors", "can"} <= v.keys()
    assert v["errors"]["truth"] and v["errors"]["estimation_m"] < 1.0
    assert v["can"]["commands_sent"] > 0 and v["command"]["qp_status"] in ("solved", "stale")


def test_killed_node_is_shown_down_within_2s_and_back_after_restart(bench):
    from runtime.groundstation.monitor import watching
    from runtime.groundstation.state import GroundState

    _wait_for_run(bench, 5.0)
    state = GroundState("ugv1")
    lock = threading.Lock()

    def alive(name: str) -> bool | None:
        with lock:
            node = state.snapshot(time.time())["nodes"].get(name)
        return None if node is None else node["alive"]

    with bench.link.open() as session, watching(session, state, lock):
        deadline = time.monotonic() + 5
        while alive("perception") is not True:
            assert time.monotonic() < deadline, "perception never seen alive"
            time.sleep(0.01)
        pid = bench.supervisor.pids()["perception"]
        os.kill(pid, signal.SIGKILL)  # by its own pid; the supervisor restarts it (on-failure)
        killed = time.monotonic()
        while alive("perception") is not False and time.monotonic() - killed < 5:
            time.sleep(0.005)
        down_after = time.monotonic() - killed
        assert down_after < 2.0, down_after
        while alive("perception") is not True and time.monotonic() - killed < 20:
            time.sleep(0.05)
        assert alive("perception") is True, "not back after its restart"
    print(f"perception shown down {down_after * 1e3:.0f} ms after SIGKILL")


def _recorded(bench: Bench) -> Path:
    """The run's recording, stopped once the figures have SAMPLES_NEEDED (the first call)."""
    from runtime.groundstation.metrics import summarize, to_series

    while not bench.stop_recording.is_set():
        assert not bench.supervisor.failed, bench.supervisor.failed
        figures = summarize(to_series(list(bench.live), "ugv1"))
        have = {k: figures[k]["n"] for k in SAMPLES_NEEDED}
        if all(have[k] >= n for k, n in SAMPLES_NEEDED.items()):
            time.sleep(0.5)  # the recorder's copy of the last of them
            print(f"recorded {time.monotonic() - bench.started:.1f} s of the run: {have}")
            break
        assert time.monotonic() - bench.started < MAX_RUN_S, have
        time.sleep(1.0)
    bench.stop_recording.set()
    bench.recorder.join(timeout=10)
    assert bench.recording.exists()
    return bench.recording


def test_record_replay_into_a_live_tracker_reproduces_the_estimation_error(bench, tmp_path):
    from runtime.bus.router import open_router
    from runtime.bus.session import open_session
    from runtime.groundstation.mcapfile import read_records
    from runtime.groundstation.metrics import summarize, to_series
    from runtime.groundstation.replay import SENSOR_KEYS, replay

    path = _recorded(bench)
    original = summarize(to_series(read_records(path), "ugv1"))
    assert original["estimation_m"]["n"] > 30
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    plain = write_deployment(tmp_path, Ports.pick())  # the run's, without credentials: a bench router
    got: list[Record] = []
    with (
        open_router(endpoint),
        node_process("tracker", plain, endpoint),
        open_session(NODE_CONFIG, connect=[endpoint]) as session,
    ):
        # Only the outputs (and the truth), and the replayed epoch: the run's figures start
        # WARMUP_S after the bench's epoch, and without it the replay's would count from the first
        # truth (the drone's telemetry runs before the epoch). The inputs' publishers then match
        # the tracker alone.
        def keep(s) -> None:
            got.append(Record(time.time(), str(s.key_expr), s.payload.to_bytes(), ""))

        subs = [session.declare_subscriber(k, keep) for k in ("ugv/ugv1/target/**", "ugv/ugv1/sim/epoch")]
        assert wait_alive(session, "ugv1", "tracker"), "the tracker did not come up"
        inputs = ("perception/detection", "vehicle/pose")  # the tracker's subscriptions
        counts = replay(session, path, threading.Event(), keys=SENSOR_KEYS, wait_for=inputs)
        time.sleep(0.5)  # the last estimates in flight
        for sub in subs:
            sub.undeclare()
    assert counts["sent"] > 100
    replayed = summarize(to_series(got, "ugv1"))
    a, b = original["estimation_m"], replayed["estimation_m"]
    print(f"estimation error: run {a['mean']:.4f} m (n {a['n']}), replay {b['mean']:.4f} m (n {b['n']})")
    assert b["n"] >= 0.9 * a["n"]
    # Not equal: the ground station records through the router, the tracker gets its inputs over
    # direct links, so the recording's arrival order differs from the tracker's wherever a pose and
    # a detection came within a hop (~0.1-0.3 ms) of each other; each such crossing gives the
    # replay a 5-15 mm kick that decays in ~0.5 s. Measured: run / replay means within 0.1-6.4 %
    # over 7 runs (n 52-61); 0.5 % when both went through the router.
    assert b["mean"] == pytest.approx(a["mean"], rel=0.10)


def test_report_writes_the_figures_and_the_table(bench, tmp_path):
    path = _recorded(bench)
    out = tmp_path / "report"
    done = subprocess.run(
        [sys.executable, "-m", "runtime.cli", "report", str(path), "--out", str(out),
         "--scenario", str(DEPLOY / "scenarios" / "paper.toml")],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
    for name in ("paths.png", "errors.png", "summary.md", "summary.json"):
        assert (out / name).stat().st_size > 0, name
    summary = json.loads((out / "summary.json").read_text())
    for figure in ("estimation_m", "prediction_final_m", "tracking_m"):
        assert summary[figure]["n"] > 10 and 0 < summary[figure]["mean"] < 5.0, (figure, summary[figure])
    assert summary["solve_ms"]["p50"] > 0
    assert summary["stages"]["disturbed"]["estimation_m"]["n"] > 10  # an 8 s run is all disturbed stage
    assert "| estimation error (m) |" in (out / "summary.md").read_text()


def test_monitor_survives_the_vehicle_going_away_and_coming_back():
    """The vehicle's router goes (its nodes show down) and comes back on the same endpoint."""
    from runtime.bus.router import open_router
    from runtime.bus.session import open_session
    from runtime.groundstation.monitor import render, watching
    from runtime.groundstation.state import GroundState
    from runtime.messages import encode, example

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    state, lock = GroundState("ugv1"), threading.Lock()

    def snap() -> dict:
        with lock:
            return state.snapshot(time.time())

    def wait(cond, timeout_s: float = 10.0) -> bool:
        end = time.monotonic() + timeout_s
        while not cond():
            if time.monotonic() > end:
                return False
            time.sleep(0.01)
        return True

    def tracker_alive() -> bool | None:
        node = snap()["nodes"].get("tracker")
        return None if node is None else node["alive"]

    router = open_router(endpoint)
    try:
        with (
            open_session(NODE_CONFIG, connect=[endpoint]) as vehicle,
            open_session(CLIENT_CONFIG, connect=[endpoint]) as ground,
            watching(ground, state, lock),
        ):
            token = vehicle.liveliness().declare_token("ugv/ugv1/health/tracker")
            assert wait(lambda: tracker_alive() is True)
            router.close()  # the vehicle goes away
            assert wait(lambda: tracker_alive() is False, 5.0)
            router = open_router(endpoint)  # and comes back: both clients reconnect by themselves
            assert wait(lambda: tracker_alive() is True, 15.0)
            pose = encode(example("vehicle/pose", stamp=time.time()))
            assert wait(lambda: (vehicle.put("ugv/ugv1/vehicle/pose", pose), snap()["keys"].get(
                "ugv/ugv1/vehicle/pose", {}).get("count", 0) > 0)[1])  # fmt: skip
            render(snap(), "connected")  # the live view draws this state
            token.undeclare()
    finally:
        router.close()


def test_replay_keeps_the_recorded_timing_and_selects_keys(tmp_path):
    from runtime.bus.router import open_router
    from runtime.bus.session import open_session
    from runtime.groundstation.mcapfile import McapRecorder
    from runtime.groundstation.replay import replay
    from runtime.messages import encode, example

    path = tmp_path / "t.mcap"
    with McapRecorder(path) as rec:
        for k in range(20):  # 50 ms apart, then one 300 ms gap
            t = 1000.0 + 0.05 * k + (0.3 if k >= 10 else 0.0)
            rec.write("ugv/ugv1/vehicle/pose", encode(example("vehicle/pose", stamp=t)), t)
            rec.write("ugv/ugv1/control/command", encode(example("control/command", stamp=t)), t)
            if k in (0, 15):  # the node up at the start, down in the middle
                rec.liveliness("ugv/ugv1/health/world", k == 0, t)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    arrivals: list[tuple[float, str]] = []
    with (
        open_router(endpoint),
        open_session(NODE_CONFIG, connect=[endpoint]) as pub,
        open_session(NODE_CONFIG, connect=[endpoint]) as sub,
    ):
        sub.declare_subscriber("ugv/**", lambda s: arrivals.append((time.monotonic(), str(s.key_expr))))
        tokens: list[bool] = []
        sub.liveliness().declare_subscriber(
            "ugv/*/health/*", lambda s: tokens.append(s.kind == zenoh.SampleKind.PUT)
        )
        counts = replay(pub, path, threading.Event(), keys=["vehicle/*", "health/*"])
        end = time.monotonic() + 2
        while len(arrivals) < 20 and time.monotonic() < end:
            time.sleep(0.01)
    assert counts["sent"] == 20
    assert tokens == [True, False]  # the recorded node came and went: a monitor of the replay sees it
    assert {k for _, k in arrivals} == {"ugv/ugv1/vehicle/pose"}  # the command was not selected
    t = [a for a, _ in arrivals]
    assert t[-1] - t[0] == pytest.approx(0.95 + 0.3, abs=0.1)
    assert t[10] - t[9] == pytest.approx(0.35, abs=0.1)
