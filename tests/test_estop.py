"""The e-stop: latched until an operator's release at rest, through routine traffic and restarts.

Three levels (docs/can.md "The e-stop"): the pure cores (the CAN driver's copy of the latch, the
operator key's gate, the ground station's confirmation); the CAN driver's sender against the
simulated ECU core over python-can's virtual bus, the ECU's status fed back as the node does; and
end to end on the simulated bus: the real ECU and CAN driver nodes (threads of the test) behind
an in-process zenoh router on a free loopback port (multicast scouting off: deploy/zenoh/node.json5),
a controller's publisher, and `ugv estop`.
"""

from __future__ import annotations

import json
import threading
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import can
import pytest

from runtime.bus.node import Node
from runtime.bus.router import open_router
from runtime.bus.session import open_session
from runtime.demo import DEPLOY, free_port
from runtime.drivers.can import CanCodec, CanDriver, EcuCanDriver, Fault, Mode, open_bus
from runtime.drivers.can.codec import CommandFrame, Received, StatusFrame
from runtime.drivers.can.driver import frame_from_message
from runtime.messages import ControlCommand, diag_key
from runtime.nodes.can_driver import CommandSender
from runtime.sim.ecu import Ecu, EcuParams
from runtime.vehicle.params import load_vehicle
from tests.node_process import wait_alive

NODE_CONFIG = DEPLOY / "zenoh" / "node.json5"
CLIENT_CONFIG = DEPLOY / "zenoh" / "client.json5"
CODEC = CanCodec()

# ---------------------------------------------------------------------------------------------
# The pure cores


def test_the_latch_holds_until_the_ecu_confirms_a_release_and_lapses_without_it():
    from runtime.drivers.can.estop import EstopChange, EstopLatch, EstopState

    latch = EstopLatch(release_window_s=1.0)
    assert latch.frame_mode(Mode.AUTO) is Mode.AUTO
    # Nothing to release: no Release frame (a Standby to an unlatched ECU: a driving vehicle's blip)
    assert latch.request_release(now=0.0) is None and latch.state is EstopState.CLEAR
    assert latch.engage("operator alice") is EstopChange.ENGAGED and latch.engage("x") is None
    for mode in Mode:
        assert latch.frame_mode(mode) is Mode.ESTOP  # every frame, whatever was asked
    assert latch.observe(ecu_latched=False, now=0.1) is None  # the ECU not latched yet: still engaged
    assert latch.request_release(now=1.0) is EstopChange.RELEASING
    assert latch.frame_mode(Mode.AUTO) is Mode.RELEASE
    assert latch.observe(ecu_latched=True, now=1.5) is None  # sent before the release took
    assert latch.observe(ecu_latched=True, now=2.01) is EstopChange.LAPSED  # refused (still moving)
    assert latch.state is EstopState.ENGAGED and latch.frame_mode(Mode.STANDBY) is Mode.ESTOP
    assert latch.request_release(now=3.0) is EstopChange.RELEASING
    assert latch.observe(ecu_latched=False, now=3.1) is EstopChange.RELEASED
    assert latch.state is EstopState.CLEAR and latch.frame_mode(Mode.AUTO) is Mode.AUTO
    assert latch.tick(100.0) is None
    with pytest.raises(ValueError):
        EstopLatch(release_window_s=0.0)


def test_the_latch_takes_over_the_ecus_latch_and_a_later_engage_wins():
    from runtime.drivers.can.estop import EstopChange, EstopLatch

    latch = EstopLatch()  # a driver just started
    assert latch.observe(ecu_latched=True, now=0.0) is EstopChange.ADOPTED
    assert latch.engaged_by == "ecu" and latch.frame_mode(Mode.AUTO) is Mode.ESTOP
    latch.request_release(now=1.0)
    assert latch.engage("control/command") is EstopChange.ENGAGED  # during the release: engaged
    assert latch.observe(ecu_latched=False, now=1.1) is None and latch.frame_mode(Mode.AUTO) is Mode.ESTOP


def test_the_gate_acts_on_every_engage_and_only_on_fresh_releases_newer_than_them():
    from runtime.drivers.can.estop import RequestGate

    gate = RequestGate(max_age_s=2.0, max_future_s=0.25)
    now = 1000.0
    for stamp in (now - 3600.0, now + 3600.0, now - 5.0):  # late, ahead, behind another's: all acted on
        assert gate.admit("engage", stamp, now) is None
    # The engage stamped an hour ahead counts as made at now + 0.25 s: it does not block releases
    assert gate.admit("release", now + 0.2, now) == "out_of_order"
    assert gate.admit("release", now + 0.3, now) == "future"
    assert gate.admit("release", now - 2.5, now + 0.0) == "stale"  # a recording replayed
    later = now + 1.0
    assert gate.admit("release", later, later) is None
    gate.admit("engage", later + 0.5, later + 0.6)  # a second operator engages
    assert gate.admit("release", later + 0.4, later + 0.6) == "out_of_order"  # made before it: refused
    assert gate.admit("release", later + 0.6, later + 0.6) is None


def test_the_tool_confirms_by_the_ecus_fault():
    from runtime.groundstation.estop import confirms
    from runtime.messages import VehicleStatus

    latched = VehicleStatus(stamp=1.0, speed=0.0, steer=0.0, mode="estop", faults=("estop",), counter=1)
    clear = VehicleStatus(stamp=1.0, speed=0.0, steer=0.0, mode="standby", faults=(), counter=2)
    assert confirms("engage", latched) and not confirms("engage", clear)
    assert confirms("release", clear) and not confirms("release", latched)


# ---------------------------------------------------------------------------------------------
# The sender against the ECU core, over the virtual bus


class _Bench:
    """A CommandSender and the simulated ECU core on one virtual bus, stepped by hand at 20 Hz:
    each step sends (a command, or the watchdog's frame), runs the ECU on every frame, and feeds
    one status frame back to the sender as the node's poll loop does (where the sender takes it)."""

    def __init__(self, channel: str) -> None:
        self.t = 0.0
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.ecu_bus = can.Bus(interface="virtual", channel=channel)
        self.link = EcuCanDriver(self.ecu_bus, CODEC)
        self.ecu = Ecu(EcuParams.from_vehicle(load_vehicle(), command_timeout_s=0.2))
        self.sender, self.driver = self.restart()

    def restart(self) -> tuple[CommandSender, CanDriver]:
        """A new sender: the CAN driver restarted (its old one's stop frames first, if any)."""
        if hasattr(self, "sender"):
            self.sender.stop()
        self.driver = CanDriver(self.bus, CODEC)
        self.sender = CommandSender(self.driver, clock=lambda: self.t)
        return self.sender, self.driver

    def step(self, mode: Mode | None, speed: float = 1.0) -> Any:
        if mode is not None:
            self.sender.send(speed if mode is Mode.AUTO else 0.0, 0.0, mode)
        else:
            self.sender.send_stop_if_silent(0.25)
        self.ecu_frames()
        sp = self.ecu.setpoint(self.t)
        self.ecu.measure(max(0.0, sp.speed), 0.0)  # a vehicle that does what the ECU says
        st = self.ecu.status(self.t)
        self.link.send_status(st.speed, st.steer, st.mode, st.faults)
        got = self.driver.poll_status(0.05)
        if isinstance(got, Received) and hasattr(self.sender, "observe_status"):
            self.sender.observe_status(got.frame)
        self.t = round(self.t + 0.05, 6)
        return sp

    def ecu_frames(self) -> list[CommandFrame]:
        frames = []
        while (got := self.link.poll_command(0.01)) is not None:
            if isinstance(got, Received):
                self.ecu.command(got.frame, self.t)
                frames.append(got.frame)
            else:
                self.ecu.reject(got.reason, self.t)
        return frames

    def close(self) -> None:
        self.bus.shutdown()
        self.ecu_bus.shutdown()


@contextmanager
def _bench() -> Iterator[_Bench]:
    bench = _Bench(f"estop-{uuid.uuid4().hex}")
    try:
        yield bench
    finally:
        bench.close()


def _drive_then_estop(bench: _Bench) -> None:
    for _ in range(10):
        assert bench.step(Mode.AUTO).mode is Mode.AUTO
    bench.step(Mode.ESTOP)
    for _ in range(10):  # the controller drives on: the latched ECU brakes to rest
        sp = bench.step(Mode.AUTO)
    assert sp.mode is Mode.ESTOP and sp.speed == 0.0


def test_the_controllers_standby_and_auto_never_release_an_estop():
    """The controller sends Standby on every stale tick and governor stop: until ugv-can 1.1 the
    first one released the ECU's latch and the next Auto drove at 1 m/s."""
    with _bench() as bench:
        _drive_then_estop(bench)
        for mode in (Mode.STANDBY, Mode.AUTO, Mode.AUTO, Mode.STANDBY, *[Mode.AUTO] * 10):
            sp = bench.step(mode)
            assert sp.mode is Mode.ESTOP and sp.speed == 0.0 and Fault.ESTOP in sp.faults, mode
        for _ in range(10):  # the controller silent: the watchdog's frames
            assert bench.step(None).mode is Mode.ESTOP


def test_a_restarted_can_driver_keeps_the_ecus_estop():
    """A driver restarted while e-stopped (a crash, a systemd restart) started with no latch: its
    watchdog's Standby released the ECU's, and the controller's next Auto drove."""
    with _bench() as bench:
        _drive_then_estop(bench)
        bench.restart()
        for _ in range(10):  # the controller silent for 0.5 s: the new driver's watchdog frames
            assert bench.step(None).mode is Mode.ESTOP
        for _ in range(10):
            sp = bench.step(Mode.AUTO)
            assert sp.mode is Mode.ESTOP and sp.speed == 0.0


def test_an_operators_release_at_rest_lets_the_vehicle_drive_again():
    with _bench() as bench:
        _drive_then_estop(bench)
        bench.sender.request_release("alice")  # a Release frame at once
        bench.ecu_frames()
        # Released into Standby; the step's frame was a Release too (the driver had not yet
        # had the ECU's word), and its status frame says the latch is gone: the next is Auto
        assert bench.step(Mode.AUTO).mode is Mode.STANDBY
        assert bench.ecu.estop_releases == 1
        sp = bench.step(Mode.AUTO)
        assert sp.mode is Mode.AUTO and sp.speed == 1.0 and bench.sender.estop_state == "clear"


def test_a_release_asked_while_braking_takes_once_the_vehicle_stands():
    with _bench() as bench:
        for _ in range(10):
            bench.step(Mode.AUTO)
        bench.step(Mode.ESTOP)
        bench.sender.request_release("alice")  # at once, while the vehicle brakes from 1 m/s
        frames = bench.ecu_frames()
        assert [f.mode for f in frames] == [Mode.RELEASE] and bench.ecu.releases_refused == 1
        speeds = []
        while bench.ecu.estop_releases == 0 and len(speeds) < 20:  # Release frames, refused while moving
            sp = bench.step(Mode.AUTO)
            assert sp.mode is Mode.ESTOP or bench.ecu.estop_releases == 1, sp
            speeds.append(sp.speed)
        # released within the window (1 s) once at rest: 1 m/s at 5 m/s^2, held below 0.2 m/s
        assert bench.ecu.estop_releases == 1 and len(speeds) <= 6 and speeds[-2] == 0.0, speeds
        assert bench.ecu.releases_refused >= 2
        assert bench.step(Mode.AUTO).mode is Mode.AUTO  # the status said so: Auto again


def test_a_release_the_ecu_never_takes_lapses_to_estop_frames():
    with _bench() as bench:
        _drive_then_estop(bench)
        bench.ecu.params = bench.ecu.params.model_copy(update={"rest_speed": 1e-9})
        bench.ecu.measure(0.5, 0.0)  # a vehicle that never stands (a sensor stuck at 0.5 m/s)
        bench.ecu.measure = lambda speed, steer: None  # type: ignore[method-assign]
        bench.sender.request_release("alice")
        modes = []
        for _ in range(30):
            bench.step(Mode.AUTO)
            modes.append(bench.sender.stop_mode())
        assert Mode.RELEASE in modes and modes[-1] is Mode.ESTOP  # lapsed after the 1 s window
        assert bench.ecu.estop_releases == 0 and bench.ecu.setpoint(bench.t).mode is Mode.ESTOP


def test_the_controller_cannot_send_a_release():
    with _bench() as bench:
        with pytest.raises(ValueError, match="operator"):
            bench.sender.send(0.0, 0.0, Mode.RELEASE)
        assert bench.ecu_frames() == []


# ---------------------------------------------------------------------------------------------
# End to end: the real nodes on the simulated bus


def _thread_node(run: Any, name: str, dep: Any, vehicle: str, endpoint: str) -> tuple[threading.Thread, Any]:
    from runtime.nodes.settings import NodeContext

    ctx = NodeContext(name, dep, vehicle, [endpoint], threading.Event())
    result: list[int] = []
    thread = threading.Thread(target=lambda: result.append(run(ctx)), name=f"{name}-node", daemon=True)
    thread.start()
    return thread, ctx


class _Controller:
    """Auto 1 m/s at 20 Hz on control/command, as the controller node publishes, with a Standby
    now and then on request (a stale tick)."""

    def __init__(self, pub: Any) -> None:
        self.pub, self.standby, self.stop = pub, threading.Event(), threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self.stop.wait(0.05):
            mode = "standby" if self.standby.is_set() else "auto"
            self.standby.clear()
            self.pub.put(
                ControlCommand(
                    stamp=time.time(),
                    seq=self.pub.next_seq,
                    speed=1.0 if mode == "auto" else 0.0,
                    steer=0.0,
                    mode=mode,
                    qp_status="none",
                    solve_ms=0.0,
                )
            )

    def close(self) -> None:
        self.stop.set()
        self.thread.join(2)


class _BusView:
    """A third client of the simulated bus: every status and command frame, decoded, with its time."""

    def __init__(self, port: int) -> None:
        from runtime.drivers.can import sim_bus_config

        self.bus = open_bus(sim_bus_config(port))
        self.status: list[tuple[float, StatusFrame]] = []
        self.commands: list[tuple[float, CommandFrame]] = []
        self.lock, self.stop = threading.Lock(), threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self.stop.is_set():
            msg = self.bus.recv(0.05)
            if msg is None:
                continue
            out = CODEC.decode(frame_from_message(msg))
            with self.lock:
                if isinstance(out, StatusFrame):
                    self.status.append((time.monotonic(), out))
                elif isinstance(out, CommandFrame):
                    self.commands.append((time.monotonic(), out))

    def since(self, t0: float) -> tuple[list[StatusFrame], list[CommandFrame]]:
        with self.lock:
            return [f for t, f in self.status if t >= t0], [f for t, f in self.commands if t >= t0]

    def wait_status(self, ok: Any, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self.lock:
                if self.status and ok(self.status[-1][1]):
                    return True
            time.sleep(0.02)
        return False

    def close(self) -> None:
        self.stop.set()
        self.thread.join(2)
        self.bus.shutdown()


def _put_request(session: Any, vehicle: str, action: str, stamp: float, operator: str = "bob") -> None:
    from runtime.messages import EstopRequest, encode, key_for

    session.put(
        key_for(vehicle, "operator/estop"),
        encode(EstopRequest(stamp=stamp, action=action, operator=operator)),
    )


def _drops(session: Any, vehicle: str) -> dict[str, Any]:
    for reply in session.get(diag_key(vehicle, "can_driver", "drops"), timeout=2.0):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_bytes())
    return {}


def test_an_operators_estop_end_to_end_on_the_simulated_bus(capsys: pytest.CaptureFixture[str]):
    """Engage from the operator's key (stamped behind the controller's commands: on control/command
    that was dropped as out_of_order), hold through the controller's Standby and Auto and a CAN
    driver restart, refuse a stale and an out-of-order release, then `ugv estop --release` at rest:
    confirmed, and the vehicle drives again."""
    from runtime.cli import main
    from runtime.drivers.can import sim_bus_config
    from runtime.drivers.can.simbus import SimBusThread
    from runtime.nodes import can_driver, ecu
    from runtime.nodes.settings import CanSection, Deployment

    vehicle = f"t{uuid.uuid4().hex[:8]}"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    nodes: list[tuple[threading.Thread, Any]] = []
    with open_router(endpoint), SimBusThread() as hub:
        dep = Deployment(source_dir=str(DEPLOY), can=CanSection(bus=sim_bus_config(hub.port)))
        view = _BusView(hub.port)
        try:
            nodes.append(_thread_node(ecu.run, "ecu", dep, vehicle, endpoint))
            nodes.append(_thread_node(can_driver.run, "can_driver", dep, vehicle, endpoint))
            with (
                open_session(NODE_CONFIG, connect=[endpoint]) as session,
                Node("controller", vehicle, session) as node,
            ):
                for name in ("ecu", "can_driver"):
                    assert wait_alive(session, vehicle, name, timeout_s=20), f"{name} did not come up"
                controller = _Controller(node.publisher("control/command"))
                try:
                    assert view.wait_status(lambda s: s.mode is Mode.AUTO and s.speed > 0.5, 10), (
                        "not driving"
                    )
                    # The operator's engage, stamped 50 ms behind the controller's newest command
                    _put_request(session, vehicle, "engage", time.time() - 0.05)
                    latched = view.wait_status(
                        lambda s: bool(s.faults & Fault.ESTOP) and s.mode is Mode.ESTOP, 2
                    )
                    assert latched, "the ECU did not latch"
                    assert view.wait_status(lambda s: s.speed == 0.0, 2), "the vehicle did not stop"
                    t_latched = time.monotonic()
                    controller.standby.set()  # a stale tick
                    time.sleep(0.5)
                    # The CAN driver restarted while the controller drives on
                    thread, ctx = nodes.pop()
                    ctx.stop.set()
                    thread.join(10)
                    nodes.append(_thread_node(can_driver.run, "can_driver", dep, vehicle, endpoint))
                    assert wait_alive(session, vehicle, "can_driver", timeout_s=20)
                    time.sleep(1.0)
                    now = time.time()
                    _put_request(session, vehicle, "release", now - 5.0)  # stale: a replayed recording
                    _put_request(session, vehicle, "engage", now, operator="carol")
                    _put_request(session, vehicle, "release", now - 0.1)  # before carol's engage
                    time.sleep(1.0)
                    status, commands = view.since(t_latched)
                    assert status and all(s.mode is Mode.ESTOP and s.speed == 0.0 for s in status), {
                        (s.mode, s.speed) for s in status
                    }
                    # Every frame of the new driver once it heard the ECU is an Estop
                    assert commands[-20:] and {c.mode for c in commands[-20:]} == {Mode.ESTOP}
                    refused = _drops(session, vehicle)["dropped"]["operator/estop"]
                    assert refused == {"stale": 1, "out_of_order": 1}, refused
                    tool = [
                        "estop",
                        "--vehicle",
                        vehicle,
                        "--release",
                        "--operator",
                        "alice",
                        "--timeout",
                        "5",
                    ]
                    rc = main([*tool, "--zenoh", str(CLIENT_CONFIG), "--connect", endpoint])
                    out = capsys.readouterr().out
                    assert rc == 0 and "released" in out, out
                    assert view.wait_status(lambda s: s.mode is Mode.AUTO and s.speed > 0.3, 5), (
                        "not driving again"
                    )
                finally:
                    controller.close()
        finally:
            for thread, ctx in nodes:
                ctx.stop.set()
                thread.join(10)
            view.close()


def test_ugv_estop_without_a_vehicle_says_it_was_not_confirmed(capsys: pytest.CaptureFixture[str]):
    from runtime.cli import main

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with open_router(endpoint):
        rc = main(
            [
                "estop",
                "--vehicle",
                "nobody",
                "--timeout",
                "0.6",
                "--zenoh",
                str(CLIENT_CONFIG),
                "--connect",
                endpoint,
            ]
        )
    err = capsys.readouterr().err
    assert rc == 1 and "engage NOT confirmed" in err and "no vehicle/status" in err, err
