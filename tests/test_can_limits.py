"""The CAN driver as the last hop: Auto commands clamped into the vehicle file's speed range,
steering angle and steering rate (runtime/drivers/can/limits.py, docs/can.md "The driver").

The limiter as a pure core; the sender over python-can's virtual bus; the real node on the
simulated bus (tests/test_can_driver_node.py's harness: an in-process router on a free loopback
port, multicast scouting off).
"""

from __future__ import annotations

import itertools
import logging
import math
import random
import time
import uuid

import pytest

from runtime.drivers.can import BusConfig, CanCodec, CanDriver, CommandFrame, Mode, open_bus
from runtime.drivers.can.driver import frame_from_message
from runtime.messages import ControlCommand
from runtime.nodes.can_driver import CommandSender
from runtime.vehicle.params import load_vehicle

CODEC = CanCodec()
VEHICLE = load_vehicle()  # deploy/vehicle/ugv.toml: 2.5 m/s, 0.5 rad, 1.2 rad/s


def _limiter():
    from runtime.drivers.can.limits import CommandLimiter, CommandLimits

    return CommandLimiter(CommandLimits.from_vehicle(VEHICLE))


def test_limits_come_from_the_vehicle_file():
    from runtime.drivers.can.limits import CommandLimits

    lim = CommandLimits.from_vehicle(VEHICLE)
    assert (lim.max_speed, lim.min_speed, lim.max_steer, lim.max_steer_rate) == (2.5, 0.0, 0.5, 1.2)
    for bad in ({"max_speed": -1.0}, {"max_steer_rate": math.nan}, {"burst_s": -0.1}):
        with pytest.raises(ValueError):
            CommandLimits(
                **{"max_speed": 2.5, "min_speed": 0.0, "max_steer": 0.5, "max_steer_rate": 1.2, **bad}
            )


def test_speed_and_angle_are_clamped_and_reverse_is_refused():
    lim = _limiter()
    out = lim.limit(20.0, 1.0, 0.0)
    assert (out.speed, out.steer, out.exceeded) == (2.5, 0.5, ("speed_above_max", "steer_beyond_max"))
    out = lim.limit(-20.0, 0.5, 0.05)  # no reverse range in the vehicle file: 0
    assert (out.speed, out.steer, out.exceeded) == (0.0, 0.5, ("reverse",))
    out = lim.limit(2.5, 0.5, 0.1)  # at the limits: unchanged
    assert (out.speed, out.steer, out.exceeded) == (2.5, 0.5, ())
    nan = lim.limit(math.nan, 0.0, 0.15)  # passes unchanged: the encoder refuses it
    assert math.isnan(nan.speed) and nan.exceeded == ()


def test_the_steering_rate_is_the_vehicles_with_a_burst_of_two_periods():
    lim = _limiter()
    assert lim.limit(1.0, 0.0, 0.0).steer == 0.0  # the reference: the first command (no status)
    out = lim.limit(1.0, 0.5, 0.05)  # a step of 0.5 rad: at most 1.2 rad/s x 0.1 s at once
    assert out.steer == pytest.approx(0.12) and out.exceeded == ("steer_rate",)
    steers = [out.steer]
    for k in range(2, 42):  # flipped +-0.5 every frame at 20 Hz for 2 s
        steers.append(lim.limit(1.0, 0.5 if k % 2 else -0.5, 0.05 * k).steer)
    steps = [abs(b - a) for a, b in itertools.pairwise(steers)]
    assert max(steps) <= 0.12 + 1e-12
    assert sum(steps) <= 1.2 * (0.05 * 40) + 0.12 + 1e-9  # the vehicle's rate on average


def test_a_flood_of_commands_moves_the_wheels_no_faster_than_the_servo():
    lim = _limiter()
    lim.limit(1.0, -0.5, 0.0)
    for k in range(1, 501):  # 1 kHz for 0.5 s, each asking the other lock
        out = lim.limit(1.0, 0.5, 0.001 * k)
    # the burst at the first, then 1.2 rad/s over the 0.499 s since it
    assert out.steer == pytest.approx(-0.5 + 0.12 + 1.2 * 0.499)


def test_a_controllers_rate_bounded_steps_pass_through_the_arrival_jitter():
    """The MPC bounds each step by its own tick times (1.2 rad/s x 0.05 s = 0.06 rad); its commands
    arrive with a few ms of jitter either way. None of them is cut."""
    rng = random.Random(3)
    lim = _limiter()
    steer, t = -0.5, 0.0
    lim.limit(1.0, steer, t)
    for _ in range(200):  # lock to lock and back, at the full rate
        steer = min(0.5, steer + 0.06) if _ // 20 % 2 == 0 else max(-0.5, steer - 0.06)
        t += 0.05 + rng.uniform(-0.01, 0.01)
        out = lim.limit(1.0, steer, t)
        assert out.steer == steer and out.exceeded == (), (t, steer, out)


def test_the_first_step_starts_from_the_measured_steering():
    lim = _limiter()
    out = lim.limit(1.0, 0.5, 0.0, measured_steer=-0.3)
    assert out.steer == pytest.approx(-0.3 + 0.12) and out.exceeded == ("steer_rate",)


def test_the_sender_clamps_auto_frames_counts_and_logs_at_decades(caplog: pytest.LogCaptureFixture):
    from runtime.drivers.can.limits import CommandLimits

    now = [0.0]
    channel = f"lim-{uuid.uuid4().hex}"
    with (
        open_bus(BusConfig(interface="virtual", channel=channel)) as bus,
        open_bus(BusConfig(interface="virtual", channel=channel)) as ecu,
        caplog.at_level(logging.WARNING, logger="runtime.nodes.can_driver"),
    ):
        sender = CommandSender(
            CanDriver(bus), clock=lambda: now[0], limits=CommandLimits.from_vehicle(VEHICLE)
        )
        for _ in range(12):
            sender.send(20.0, 0.0, Mode.AUTO)
            now[0] += 0.05
        sender.send(0.0, 0.9, Mode.STANDBY)  # not applied by the ECU: speed 0, the steering held
        frames = []
        while (msg := ecu.recv(0.05)) is not None:
            frames.append(CODEC.decode(frame_from_message(msg)))
    assert all(isinstance(f, CommandFrame) for f in frames)
    assert [(f.mode, f.speed) for f in frames[:12]] == [(Mode.AUTO, 2.5)] * 12
    assert (frames[12].mode, frames[12].speed, frames[12].steer_front) == (Mode.STANDBY, 0.0, 0.0)
    assert sender.limited == {"speed_above_max": 12}
    logged = [r.getMessage() for r in caplog.records if "beyond the vehicle's limits" in r.getMessage()]
    assert len(logged) == 2 and "(1 so far" in logged[0] and "(10 so far" in logged[1], logged


def test_the_node_sends_no_command_beyond_the_vehicle():
    """A valid control/command of +20 m/s and +1 rad went out as UGV_Command +3.000 m/s +0.6 rad
    (the DBC's range), -20 m/s as full reverse, and +-0.5 rad flips as 1 rad steps in 50 ms."""
    from tests.test_can_driver_node import _running_node

    asked = [(20.0, 1.0), (20.0, -1.0), (-20.0, 0.0)] + [(1.0, 0.5 if k % 2 else -0.5) for k in range(8)]
    with _running_node() as (ecu, pub, thread, _, ctx):
        while ecu.recv(0.05) is not None:  # the watchdog's frames before the first command
            pass
        frames = []
        for speed, steer in asked:
            t0 = time.time()
            pub.put(
                ControlCommand(
                    stamp=t0,
                    seq=pub.next_seq,
                    speed=speed,
                    steer=steer,
                    mode="auto",
                    qp_status="none",
                    solve_ms=0.0,
                )
            )
            while (msg := ecu.recv(1.0)) is not None:
                frame = CODEC.decode(frame_from_message(msg))
                if isinstance(frame, CommandFrame) and frame.mode is Mode.AUTO:
                    frames.append((msg.timestamp, frame))
                    break
            time.sleep(max(0.0, 0.05 - (time.time() - t0)))
        ctx.stop.set()
        thread.join(5)
    assert len(frames) == len(asked)
    assert all(0.0 <= f.speed <= 2.5 and abs(f.steer_front) <= 0.5 for _, f in frames), frames
    assert frames[0][1].speed == 2.5 and frames[2][1].speed == 0.0
    for (_, a), (_, b) in itertools.pairwise(frames):
        assert abs(b.steer_front - a.steer_front) <= 0.12 + 2e-4, (a, b)  # one LSB of rounding
    total = sum(abs(b.steer_front - a.steer_front) for (_, a), (_, b) in itertools.pairwise(frames))
    assert total <= 1.2 * (frames[-1][0] - frames[0][0]) + 0.12 + 0.01
