"""The CAN driver node: it ends when its bus is gone, and its last frames are stop frames.

The node's `run` runs in a thread of the test, against an in-process simulated bus (SimBusThread)
and an in-process zenoh router on a free loopback port (multicast scouting off:
deploy/zenoh/node.json5); the test sets the node's stop event whatever happens.
"""

from __future__ import annotations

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
from runtime.drivers.can import BusConfig, CanCodec, CanDriver, CommandFrame, Mode, open_bus, sim_bus_config
from runtime.drivers.can.driver import LinkWatch, frame_from_message
from runtime.drivers.can.simbus import SimBusThread
from runtime.errors import DriverError
from runtime.messages import ControlCommand
from runtime.nodes.can_driver import LINK_LOST_S, CommandSender, run
from runtime.nodes.settings import CanSection, Deployment, NodeContext
from tests.node_process import wait_alive

NODE_CONFIG = DEPLOY / "zenoh" / "node.json5"
CODEC = CanCodec()
CMD = CODEC.command_id


def _commands(bus: can.BusABC, wait_s: float = 0.2) -> list[CommandFrame]:
    """Every command frame waiting on `bus`, decoded, until it stays quiet for `wait_s`."""
    out = []
    while (msg := bus.recv(wait_s)) is not None:
        if msg.arbitration_id == CMD:
            decoded = CODEC.decode(frame_from_message(msg))
            assert isinstance(decoded, CommandFrame), decoded
            out.append(decoded)
    return out


# ---------------------------------------------------------------------------------------------
# The pure parts


def test_link_watch_needs_a_run_of_failures_that_lasts():
    watch = LinkWatch(max_failures=3, timeout_s=0.5)
    assert not watch.failed(0.0) and not watch.failed(0.1)
    assert not watch.failed(0.2)  # three in a row, but over 0.2 s only: a burst, ridden out
    watch.sent(0.3)  # one that left resets the run
    assert watch.failures == 0 and watch.failing_for(0.3) == 0.0
    assert not watch.failed(1.0)
    assert not watch.failed(1.6)  # long enough, but two failures only
    assert watch.failed(1.7) and watch.lost
    watch.sent(1.8)
    assert watch.lost  # lost stays lost: the node exits
    with pytest.raises(ValueError):
        LinkWatch(max_failures=0)


def test_the_stop_frames_are_the_last_frames_and_keep_an_estop():
    channel = f"ugv-{uuid.uuid4().hex}"
    for last, stop_mode in ((Mode.AUTO, Mode.STANDBY), (Mode.ESTOP, Mode.ESTOP)):
        with (
            open_bus(BusConfig(interface="virtual", channel=channel)) as bus,
            open_bus(BusConfig(interface="virtual", channel=channel)) as ecu,
        ):
            sender = CommandSender(CanDriver(bus))
            assert sender.send(1.0, 0.1, last) == 0
            assert sender.stop() == 2
            assert sender.send(1.0, 0.1, Mode.AUTO) is None  # after the stop: nothing more
            assert sender.stop() == 0
            frames = _commands(ecu, 0.05)
            first = 1.0 if last is Mode.AUTO else 0.0  # an Estop frame carries speed 0: no ECU applies it
            assert [(f.mode, f.speed) for f in frames] == [(last, first), (stop_mode, 0.0), (stop_mode, 0.0)]
            assert [f.counter for f in frames] == [0, 1, 2]  # in order: the ECU accepts both


@contextmanager
def _clocked_sender(now: list[float]) -> Iterator[tuple[CommandSender, object]]:
    """A sender on `now[0]`'s clock and the ECU's end of its virtual bus."""
    channel = f"ugv-{uuid.uuid4().hex}"
    with (
        open_bus(BusConfig(interface="virtual", channel=channel)) as bus,
        open_bus(BusConfig(interface="virtual", channel=channel)) as ecu,
    ):
        yield CommandSender(CanDriver(bus), clock=lambda: now[0]), ecu


def test_the_watchdog_frame_goes_only_after_a_silence_and_keeps_an_estop():
    now = [100.0]
    with _clocked_sender(now) as (sender, ecu):
        assert sender.send_stop_if_silent(0.25)  # no command yet: the vehicle is held
        sender.send(0.0, 0.0, Mode.ESTOP)
        now[0] += 0.2
        assert not sender.send_stop_if_silent(0.25)  # a command left 0.2 s ago
        now[0] += 0.1
        assert sender.send_stop_if_silent(0.25)  # 0.3 s of silence
        sender.stop()
        assert not sender.send_stop_if_silent(0.25)  # after the stop frames: nothing
        modes = [f.mode for f in _commands(ecu, 0.05)]
        # Standby before the first command; from the Estop on, Estop (a Standby releases the latch)
        assert modes == [Mode.STANDBY, Mode.ESTOP, Mode.ESTOP, Mode.ESTOP, Mode.ESTOP]


def test_an_auto_after_an_estop_does_not_make_the_stop_frames_release_the_latch():
    """Estop, then Auto and Standby commands (routine traffic): every frame stays Estop, the
    watchdog's and the stop's too, until an operator's release. They followed the last frame's
    mode once: a Standby watchdog frame released the ECU's latch and the next Auto drove at 1 m/s;
    then a Standby command did (ugv-can 1.0), and the controller sends one on every stale tick."""
    now = [100.0]
    with _clocked_sender(now) as (sender, ecu):
        sender.send(0.0, 0.0, Mode.ESTOP)
        sender.send(1.0, 0.0, Mode.AUTO)
        now[0] += 0.3
        assert sender.send_stop_if_silent(0.25) and sender.stop_mode() is Mode.ESTOP
        sender.send(0.0, 0.0, Mode.STANDBY)  # the controller's stale tick: no release
        assert sender.stop_mode() is Mode.ESTOP
        sender.request_release("operator")  # the operator's: Release frames until the ECU confirms
        assert sender.stop_mode() is Mode.RELEASE
        sender.send(0.0, 0.0, Mode.ESTOP)  # engaged again: a later engage wins
        sender.send(1.0, 0.0, Mode.AUTO)
        assert sender.stop() == 2
        modes = [f.mode for f in _commands(ecu, 0.05)]
        assert modes == [
            Mode.ESTOP,
            Mode.ESTOP,
            Mode.ESTOP,
            Mode.ESTOP,
            Mode.RELEASE,
            Mode.ESTOP,
            Mode.ESTOP,
            Mode.ESTOP,
            Mode.ESTOP,
        ]


def test_a_gone_bus_server_sets_lost_within_the_timeout():
    with SimBusThread() as hub:
        bus = open_bus(sim_bus_config(hub.port))
    with bus:
        sender = CommandSender(CanDriver(bus))
        t0, errors = time.monotonic(), 0
        while not sender.lost.is_set() and time.monotonic() - t0 < 3.0:
            try:
                sender.send(0.0, 0.0, Mode.STANDBY)
            except DriverError:
                errors += 1
            time.sleep(0.05)
        assert sender.lost.is_set(), f"{errors} failed sends, link not lost"
        assert LINK_LOST_S <= time.monotonic() - t0 < LINK_LOST_S + 1.0
        assert sender.stop() == 0  # nothing goes on a gone bus, and nothing raises


# ---------------------------------------------------------------------------------------------
# The node


@contextmanager
def _node(
    port: int, endpoint: str, vehicle: str
) -> Iterator[tuple[threading.Thread, list[int], NodeContext]]:
    dep = Deployment(source_dir=str(DEPLOY), can=CanSection(bus=sim_bus_config(port)))
    ctx = NodeContext("can_driver", dep, vehicle, [endpoint], threading.Event())
    result: list[int] = []
    thread = threading.Thread(target=lambda: result.append(run(ctx)), name="can-driver-node", daemon=True)
    thread.start()
    try:
        yield thread, result, ctx
    finally:
        ctx.stop.set()
        thread.join(10)


@contextmanager
def _running_node() -> Iterator[tuple[can.BusABC, Any, threading.Thread, list[int], NodeContext]]:
    """The node on a simulated bus behind a router, a controller's publisher on its input, and an
    ECU's view of the bus: (ecu bus, command publisher, node thread, its result, its context)."""
    vehicle = f"t{uuid.uuid4().hex[:8]}"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with (
        open_router(endpoint),
        SimBusThread() as hub,
        open_bus(sim_bus_config(hub.port)) as ecu,
        _node(hub.port, endpoint, vehicle) as (thread, result, ctx),
        open_session(NODE_CONFIG, connect=[endpoint]) as session,
        Node("controller", vehicle, session) as controller,
    ):
        assert wait_alive(session, vehicle, "can_driver", timeout_s=15), "the CAN driver did not come up"
        yield ecu, controller.publisher("control/command"), thread, result, ctx


def _command(pub: Any, mode: str, speed: float) -> None:
    pub.put(
        ControlCommand(
            stamp=time.time(),
            seq=pub.next_seq,
            speed=speed,
            steer=0.0,
            mode=mode,
            qp_status="none",
            solve_ms=0.0,
        )
    )


def test_the_node_sends_stop_frames_when_stopped():
    with _running_node() as (ecu, pub, thread, result, ctx):
        deadline = time.monotonic() + 1.0
        while time.monotonic() < deadline:  # Auto commands at 20 Hz right up to the stop
            _command(pub, "auto", 1.0)
            time.sleep(0.05)
        ctx.stop.set()
        thread.join(5)
        assert result == [0]
        frames = _commands(ecu)
        assert any(f.mode is Mode.AUTO and f.speed == pytest.approx(1.0) for f in frames)
        assert [(f.mode, f.speed) for f in frames[-2:]] == [(Mode.STANDBY, 0.0)] * 2


def test_the_node_exits_non_zero_when_its_bus_server_goes():
    vehicle = f"t{uuid.uuid4().hex[:8]}"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    hub = SimBusThread().start()
    try:
        with open_router(endpoint), _node(hub.port, endpoint, vehicle) as (thread, result, _):
            with open_session(NODE_CONFIG, connect=[endpoint]) as session:
                assert wait_alive(session, vehicle, "can_driver", timeout_s=15), (
                    "the CAN driver did not come up"
                )
            time.sleep(0.3)  # the watchdog's Standby frames flow
            hub.stop()
            thread.join(LINK_LOST_S + 2.5)  # the watchdog sends at 20 Hz: lost after LINK_LOST_S
            assert not thread.is_alive(), "the node lives on without its bus"
            assert result == [1]
    finally:
        hub.stop()


def _commands_then_silence(mode: str, speed: float) -> list[Any]:
    """Six commands at 20 Hz, 0.6 s without (the watchdog sends after control.command_timeout_s),
    then the node stopped: every command frame the ECU saw."""
    with _running_node() as (ecu, pub, thread, result, ctx):
        for _ in range(6):
            _command(pub, mode, speed)
            time.sleep(0.05)
        time.sleep(0.6)
        ctx.stop.set()
        thread.join(5)
        assert result == [0]
        return _commands(ecu)


def test_the_watchdog_keeps_an_estop_when_commands_stop():
    """The watchdog's frames stop the vehicle as Standby, except after an Estop: every frame is an
    Estop then, until an operator's release."""
    modes = [f.mode for f in _commands_then_silence("estop", 0.0)]
    assert Mode.ESTOP in modes
    # Before the first command the watchdog's frames are Standby; from the first Estop on:
    # the Estops, the watchdog's while the commands are silent, the stop frames.
    since = modes[modes.index(Mode.ESTOP) :]
    assert len(since) >= 10 and set(since) == {Mode.ESTOP}, modes


def test_the_watchdog_stops_the_vehicle_through_a_wall_clock_stepped_back(monkeypatch):
    """NTP steps the wall clock back 5 s as the commands stop: the watchdog's timeout runs on the
    monotonic clock, so its stop frames still go (on wall time, now - last stayed below the
    timeout for the step's length, and the ECU's own timeout was the only stop)."""
    import runtime.nodes.can_driver as node_module

    class SteppedBack:  # the node's view of the clock module: wall time 5 s behind
        def __getattr__(self, name: str) -> Any:
            return getattr(time, name)

        @staticmethod
        def time() -> float:
            return time.time() - 5.0

    monkeypatch.setattr(node_module, "time", SteppedBack())
    frames = _commands_then_silence("auto", 1.0)
    modes = [f.mode for f in frames]
    assert Mode.AUTO in modes
    after = frames[len(modes) - modes[::-1].index(Mode.AUTO) :]
    # ~0.35 s of the watchdog's Standby frames at 20 Hz, then the two stop frames
    assert len(after) >= 5 and {f.mode for f in after} == {Mode.STANDBY}, modes
