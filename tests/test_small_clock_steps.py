"""The vehicle's poses held through steps of the machine's wall clock smaller than the tracker's
0.1 s (runtime/nodes/pose_history.py FramePlacer, runtime/nodes/stamp_step.py WallClockWatch):
the bus's StampGuard admits the new clock's poses, older than the last one, across such a step
back (runtime/messages.py), and kept on the old clock the poses held took them in among their own.

The frame path of the tracker node (and the perception node's) is driven on one machine's clocks:
wall = T0 + real time + the steps so far, monotonic = MONO0 + real time.
"""

from __future__ import annotations

import math

import pytest

from runtime.messages import Detection, PayloadRejected, StampGuard, VehiclePose
from runtime.nodes.pose_history import FOLLOW_STEP_S, POSE_MAX_FUTURE_S, FramePlacer
from runtime.nodes.stamp_step import MIN_WALL_STEP_S, Arrival, StampStep, WallClockWatch

T0 = 1_800_000_000.0
MONO0 = 1000.0
SPEED = 1.0  # m/s along x
# 25 step instants 4 ms apart across a lidar frame (frames at 0.1 k + 0.005 s, poses every 20 ms)
INSTANTS = [6.0005 + 0.004 * i for i in range(25)]


def _placements(steps: list[tuple[float, float]], tracker: bool) -> list[tuple[float, float]]:
    """The vehicle at SPEED, its poses at 50 Hz stamped on the machine's wall clock and admitted by
    the pose subscription's StampGuard 1 ms later; lidar frames at 10 Hz through the detection
    subscription's guard 4 ms after their stamps, placed by the FramePlacer: the tracker's
    (`tracker`: its bounds judge the steps under 0.1 s, its StampStep the larger) or the perception
    node's (the bounds judge every step). `steps`: (real time, step s).
    Per frame from 5.5 s: (real time, how far from the vehicle it was placed, m; inf: no pose)."""

    def wall(r: float) -> float:
        return T0 + r + sum(s for at, s in steps if r >= at)

    stamp_step = StampStep()
    placer = FramePlacer(0.3, small_steps_only=tracker)
    pose_guard = StampGuard(None, max_future_s=POSE_MAX_FUTURE_S, monotonic=None)
    frame_guard = StampGuard(None, monotonic=None)
    events = [(0.02 * j + 0.001, 0.02 * j, j, "pose") for j in range(250, 375)]
    events += [(0.1 * k + 0.009, 0.1 * k + 0.005, k, "frame") for k in range(50, 75)]
    out = []
    for arrive, r, seq, kind in sorted(events):
        at = Arrival(MONO0 + arrive, wall(arrive))
        guard = pose_guard if kind == "pose" else frame_guard
        try:
            guard.check(wall(r), seq, now=at.wall, mono=at.mono)
        except PayloadRejected:
            if kind == "frame":
                out.append((r, math.inf))
            continue
        if kind == "pose":
            pose = VehiclePose(
                stamp=wall(r), seq=seq, x=SPEED * r, y=0.0, heading=0.0, speed=SPEED, steering=0.0
            )
            placer.add(pose, at)
            continue
        det = Detection.miss(wall(r))
        if tracker:  # placed with StampStep's lag of a step from 0.1 s; TrackerCore then observes it
            placed = placer.place_at(
                det.stamp, placer.lag_by_bounds(det.stamp, at), stamp_step.lag_of(det.stamp, at)
            )
            stamp_step.observe(det.stamp, at)
        else:
            placed = placer.place(det.stamp, at)
        if r >= 5.5:
            out.append((r, math.inf if placed is None else abs(placed[1].x - SPEED * r)))
    return out


def _worst(steps_at) -> list[tuple[float, float, float]]:
    """(step instant, real time of the frame, error m) of the worst-placed frame at each instant."""
    return [
        (at, *max(_placements(steps_at(at), tracker), key=lambda row: row[1]))
        for at in INSTANTS
        for tracker in (True, False)
    ]


@pytest.mark.parametrize("step", [-0.02, -0.05, -0.09, 0.05, 0.09])
def test_every_frame_is_placed_at_its_instant_through_a_step_under_a_tenth_of_a_second(step: float) -> None:
    """The whole machine's wall clock steps by 0.02-0.09 s. The poses held followed steps from
    0.1 s only: a frame stamped within the step after it was placed among the old clock's poses,
    the step's time off (0.02-0.09 m at 1 m/s, at 2-21 of the 25 instants back, 2 forward), or
    between a pose of each clock. Now the poses held follow the step, and a pose or a frame in
    flight across it is put on the new clock."""
    assert abs(step) < MIN_WALL_STEP_S
    bad = sorted(
        (row for row in _worst(lambda at: [(at, step)]) if not row[2] < 1e-4), key=lambda row: -row[2]
    )
    assert not bad, (
        f"{step:+} s: {len(bad)} of {2 * len(INSTANTS)} (step at, frame at, error m), worst {bad[:3]}"
    )


@pytest.mark.parametrize(("n", "step", "apart"), [(6, -0.09, 0.045), (8, -0.045, 0.03)])
def test_every_frame_is_placed_at_its_instant_through_a_series_of_small_steps_back(
    n: int, step: float, apart: float
) -> None:
    """Steps back each under 0.1 s, a pose or two apart (those of the stamp guard's tests): the
    poses held, marked at every pose, never saw one, and the new clocks' poses, which the guard now
    admits, fell among them: frames placed up to the sum's time off (0.54 m at 1 m/s after six of
    0.09 s; in the tracker's rehearsal 14 new tracks and 82 standby commands over 25 instants)."""
    rows = _worst(lambda at: [(at + i * apart, step) for i in range(n)])
    bad = sorted((row for row in rows if not row[2] < 1e-4), key=lambda row: -row[2])
    assert not bad, (
        f"{n} x {step:+} s: {len(bad)} of {len(rows)} (first step at, frame at, error m), worst {bad[:3]}"
    )


def _watch_stepped(step: float) -> tuple[WallClockWatch, Arrival, float]:
    """A watch that saw `step` between a read at MONO0 + 1.0 and one at MONO0 + 1.02: the watch,
    the read after, and the step as measured (float64 at epoch seconds)."""
    watch = WallClockWatch(FOLLOW_STEP_S)
    watch.mark(Arrival(MONO0 + 1.0, T0 + 1.0))
    after = Arrival(MONO0 + 1.02, T0 + 1.02 + step)
    seen = watch.step(after)
    assert seen == pytest.approx(step, abs=1e-6)
    watch.mark(after)
    return watch, after, seen


def test_a_stamp_made_before_a_step_is_told_by_its_bounds() -> None:
    """A stamp of the clock before the step is no later than the read that saw it, on that clock;
    one of the new clock lies between the read before the step, on the new clock, and its arrival."""
    watch, after, back = _watch_stepped(-0.05)  # the step at ~ +1.01 s
    assert watch.lag_of(T0 + 1.015, after) == back  # in flight: 35 ms in the reader's future
    assert watch.lag_of(T0 + 1.02 - 0.05 - 0.001, after) == 0.0  # of the new clock, 1 ms old
    # A step back no larger than the stamp's latency: either clock's, taken for the new one.
    assert watch.lag_of(T0 + 1.01 - 0.06, after) == 0.0
    assert watch.lag_of(math.nan, after) == 0.0
    watch, after, forward = _watch_stepped(0.05)
    assert watch.lag_of(T0 + 1.005, after) == forward  # before the new clock's first stamp
    assert watch.lag_of(T0 + 1.015 + 0.05, after) == 0.0
    later = Arrival(MONO0 + 1.3, T0 + 1.3 + 0.05)
    assert watch.lag_of(T0 + 0.9, later) == forward  # stalled since before the step: of the old clock
    assert WallClockWatch().lag_of(T0, after) == 0.0  # no step seen
