"""What the controller node holds through steps back of its machine's wall clock smaller than its
subscriptions' future bounds (runtime/nodes/controller.py HeldInputs, HeldClocks.stamped_on): the
bus's StampGuard admits what was stamped before such a step and arrives after it (runtime/messages.py),
a prediction ~30 ms after its lidar frame's stamp, a pose a millisecond after its own, and taken on
the new clock its stamps read the step ahead of it.

The node's callbacks are driven on one machine's clocks: wall = T0 + real time + the steps so far,
monotonic = MONO0 + real time.
"""

from __future__ import annotations

import pytest

from runtime.messages import PayloadRejected, StampGuard, TargetEstimate, TargetPrediction, VehiclePose
from runtime.nodes.controller import HeldInputs, state_at
from runtime.nodes.pose_history import POSE_MAX_FUTURE_S
from runtime.nodes.stamp_step import Arrival
from runtime.nodes.tick_schedule import TickSchedule

T0 = 1_800_000_000.0
MONO0 = 1000.0
SPEED = 1.0  # the vehicle's, m/s along x
PRED_LATENCY_S = 0.030  # a prediction's arrival after its frame's stamp
# 25 step instants 4 ms apart across a lidar frame (frames at 0.1 k + 0.005 s, poses every 20 ms)
INSTANTS = [1.0005 + 0.004 * i for i in range(25)]


def _wall(steps: list[tuple[float, float]], r: float) -> float:
    return T0 + r + sum(s for at, s in steps if r >= at)


def _at(steps: list[tuple[float, float]], r: float) -> Arrival:
    return Arrival(MONO0 + r, _wall(steps, r))


def _pose(stamp: float, r: float, seq: int = 0) -> VehiclePose:
    """The vehicle's pose at real time r, stamped `stamp`."""
    return VehiclePose(stamp=stamp, seq=seq, x=SPEED * r, y=0.0, heading=0.0, speed=SPEED, steering=0.0)


def _pred(stamp: float, seq: int = 0) -> TargetPrediction:
    """The prediction made from the frame stamped `stamp`: 2 s of forecast from it, 0.1 s apart."""
    return TargetPrediction(
        stamp=stamp, seq=seq, t=tuple(stamp + 0.1 * k for k in range(21)),
        x=tuple(5.0 + 0.1 * k for k in range(21)), y=(0.0,) * 21, method="atp", detection_seq=seq,
    )  # fmt: skip


def _estimate(stamp: float, seq: int = 0) -> TargetEstimate:
    cov = ((1e-3, 0.0), (0.0, 1e-3))
    return TargetEstimate(
        stamp=stamp, seq=seq, x=5.0, y=0.0, vx=1.0, vy=0.0, covariance=cov, status="updated"
    )


@pytest.mark.parametrize("step", [-0.04, -0.09, -0.2])
def test_a_prediction_in_flight_across_a_step_back_is_put_on_the_new_clock(step: float) -> None:
    """The frame stamped at 1.005 s, the step at 1.02 s, the prediction (and the estimate) made from
    the frame arriving at 1.035 s: admitted, 10-170 ms ahead of the new clock, within the 0.25 s
    its subscription allows. Taken on the new clock, its forecast times read the step late until
    the next prediction (0.09 s: the reference 9 cm behind a target at 1 m/s), and the governor's
    last update as that much fresher."""
    steps = [(1.02, step)]
    held = HeldInputs(TickSchedule(0.05))
    held.on_pose(_pose(_wall(steps, 1.0), 1.0), _at(steps, 1.001))
    frame = _wall(steps, 1.005)  # on the clock before the step
    held.on_prediction(_pred(frame), _at(steps, 1.005 + PRED_LATENCY_S))
    held.on_estimate(_estimate(frame), _at(steps, 1.006 + PRED_LATENCY_S))
    now = _at(steps, 1.05)
    got = held.inputs(now)
    on_now = frame + step  # the frame's instant on the tick's clock
    assert got.pred.stamp == pytest.approx(on_now, abs=1e-6)
    assert got.pred.t[0] == pytest.approx(on_now, abs=1e-6)
    assert got.pred.t[-1] == pytest.approx(on_now + 2.0, abs=1e-6)
    assert got.update == pytest.approx(on_now, abs=1e-6)
    assert got.arrival == pytest.approx(_wall(steps, 1.005 + PRED_LATENCY_S), abs=1e-6)


@pytest.mark.parametrize("step", [-0.03, -0.045])
def test_a_pose_in_flight_across_a_step_back_is_dead_reckoned_from_its_instant(step: float) -> None:
    """A pose published just before a step back of 30-45 ms arrives a millisecond after it, the
    step ahead of the new clock (its subscription admits 50 ms). Held on the new clock, it was
    never dead-reckoned: the tick's state stood where the pose was, up to 20 ms of motion behind."""
    steps = [(1.0205, step)]
    held = HeldInputs(TickSchedule(0.05))
    held.on_pose(_pose(_wall(steps, 1.0), 1.0), _at(steps, 1.001))
    held.on_pose(_pose(_wall(steps, 1.02), 1.02), _at(steps, 1.021))  # published before the step
    now = _at(steps, 1.035)
    got = held.inputs(now)
    assert got.pose.stamp == pytest.approx(_wall(steps, 1.02) + step, abs=1e-6)
    assert state_at(got.pose, now.wall).x == pytest.approx(SPEED * 1.035, abs=1e-6)


def test_what_is_stamped_after_a_step_back_stays_on_the_new_clock() -> None:
    """A pose published after the step and the next frame's prediction: stamped on the new clock
    (a sender's a millisecond ahead of the node's too), judged by their stamps as before."""
    steps = [(1.02, -0.09)]
    held = HeldInputs(TickSchedule(0.05))
    held.on_pose(_pose(_wall(steps, 1.0), 1.0), _at(steps, 1.001))
    held.on_prediction(_pred(_wall(steps, 1.005)), _at(steps, 1.035))  # in flight across the step
    held.on_pose(_pose(_wall(steps, 1.04) + 0.0009, 1.04), _at(steps, 1.04))
    held.on_prediction(_pred(_wall(steps, 1.105), 1), _at(steps, 1.135))
    got = held.inputs(_at(steps, 1.14))
    assert got.pose.stamp == _wall(steps, 1.04) + 0.0009
    assert got.pred.stamp == _wall(steps, 1.105)


def _errors(steps: list[tuple[float, float]], until: float = 1.7) -> list[tuple[float, float, float]]:
    """What the node holds on one machine's stepping clock, its inputs through the subscriptions'
    real StampGuards: poses at 50 Hz delivered 1 ms after their stamps, the prediction and the
    estimate of each frame 30 and 31 ms after its stamp, a tick taken whenever one is due at an
    arrival. At each arrival from 1 s: (real time, the held forecast's first time minus its frame's
    instant on the node's clock, the state dead-reckoned from the held pose minus the vehicle's x)."""
    events = [(0.02 * j + 0.001, 0.02 * j, j, "pose") for j in range(round(until / 0.02))]
    for k in range(round(until / 0.1)):
        events += [(0.1 * k + 0.005 + PRED_LATENCY_S, 0.1 * k + 0.005, k, "pred")]
        events += [(0.1 * k + 0.006 + PRED_LATENCY_S, 0.1 * k + 0.005, k, "est")]
    guards = {
        "pose": StampGuard(None, max_future_s=POSE_MAX_FUTURE_S, monotonic=None),
        "pred": StampGuard(None, monotonic=None),
        "est": StampGuard(None, monotonic=None),
    }
    held = HeldInputs(TickSchedule(0.05, lead=0.003))
    out: list[tuple[float, float, float]] = []
    for arrive, r, seq, kind in sorted(events):
        now = _at(steps, arrive)
        stamp = _wall(steps, r)
        try:
            guards[kind].check(stamp, seq, now=now.wall, mono=now.mono)
        except PayloadRejected:
            continue
        if kind == "pose":
            held.on_pose(_pose(stamp, r, seq), now)
        elif kind == "est":
            held.on_estimate(_estimate(stamp, seq), now)
        else:
            held.on_prediction(_pred(stamp, seq), now)
        held.take(now)
        got = held.inputs(now)
        if arrive >= 1.0 and got.pred is not None:
            frame = 0.1 * got.pred.seq + 0.005
            clock = now.wall - arrive  # the node's clock reads clock + r at real time r
            e_pose = state_at(got.pose, now.wall).x - SPEED * arrive
            out.append((arrive, got.pred.t[0] - (clock + frame), e_pose))
    return out


SERIES = {
    "-0.05": lambda at: [(at, -0.05)],
    "-0.09": lambda at: [(at, -0.09)],
    "-0.2": lambda at: [(at, -0.2)],
    "6 x -0.09, 45 ms apart": lambda at: [(at + 0.045 * i, -0.09) for i in range(6)],
    "8 x -0.045, 30 ms apart": lambda at: [(at + 0.03 * i, -0.045) for i in range(8)],
}


@pytest.mark.parametrize("series", list(SERIES))
def test_every_tick_reads_the_forecast_and_the_pose_at_their_instants_through_steps_back(series: str) -> None:
    """Steps back of 0.05-0.2 s, and two series, at 25 instants across a lidar frame. The forecast
    of a prediction in flight across a step was read the step late until the next prediction (at
    7 of the 25 instants for one step, 24-25 for a series: up to 90 ms, 9 cm behind a target at
    1 m/s, for 0.1-0.3 s), and the tick's state up to 15 mm behind (a pose in flight, 2-4 instants).
    Now every tick reads both at their instants."""
    worst_fc = worst_pose = 0.0
    for at in INSTANTS:
        errors = _errors(SERIES[series](at))
        assert len(errors) >= 40  # every arrival from 1 s
        worst_fc = max([worst_fc] + [abs(e) for _, e, _ in errors])
        worst_pose = max([worst_pose] + [abs(e) for _, _, e in errors])
    assert worst_fc < 1e-6 and worst_pose < 1e-6
