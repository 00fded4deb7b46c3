"""The pose at a given time from the poses received (runtime/nodes/pose_history.py)."""

from __future__ import annotations

import math

import pytest

from runtime.messages import VehiclePose
from runtime.nodes.pose_history import PoseHistory, dead_reckoned, extrapolate, interpolate, pose_at, state_at

T0 = 1_800_000_000.0


def pose(t: float, x: float = 0.0, heading: float = 0.0, seq: int = 0, **kw) -> VehiclePose:
    base = {"speed": 1.0, "steering": 0.0, "yaw_rate": 0.0, "y": 0.0}
    return VehiclePose(stamp=T0 + t, seq=seq, x=x, heading=heading, **{**base, **kw})


def test_interpolation_is_linear_and_takes_the_short_way_round():
    a, b = pose(0.0, x=0.0, heading=3.1, seq=1), pose(0.02, x=0.02, heading=-3.1, seq=2)
    mid = interpolate(a, b, T0 + 0.01)
    assert mid.stamp == T0 + 0.01 and mid.x == pytest.approx(0.01)
    # 3.1 -> -3.1 is 0.083 rad through pi, not 6.2 rad back through 0.
    assert abs(math.remainder(mid.heading - math.pi, math.tau)) < 1e-9
    assert interpolate(a, b, T0 - 1.0).x == 0.0 and interpolate(a, b, T0 + 1.0).x == 0.02  # clamped


def test_extrapolation_dead_reckons_and_never_runs_backwards():
    p = pose(0.0, x=1.0, heading=math.pi / 2, speed=2.0)
    ahead = extrapolate(p, T0 + 0.01)
    assert (ahead.x, ahead.y, ahead.stamp) == pytest.approx((1.0, 0.02, T0 + 0.01))
    before = extrapolate(p, T0 - 0.01)
    assert (before.x, before.y, before.stamp) == (1.0, 0.0, T0 - 0.01)
    # Heading stays in the payload's (-pi, pi] range through a turn past pi.
    turning = extrapolate(pose(0.0, heading=3.1, yaw_rate=1.0), T0 + 0.1)
    assert -math.pi <= turning.heading <= math.pi and turning.heading == pytest.approx(3.2 - math.tau)


@pytest.mark.parametrize("dt", [-0.01, 0.0, 0.004, 0.02, 0.3])
def test_dead_reckoned_is_the_extrapolated_poses_position_and_heading(dt):
    """The controller's tick takes the numbers without the payload (runtime/nodes/controller.py
    state_at): the same ones, to the bit."""
    p = pose(0.0, x=1.0, heading=3.0, speed=1.5, yaw_rate=0.8, y=-0.4)
    q = extrapolate(p, T0 + dt)
    assert dead_reckoned(p, T0 + dt) == (q.x, q.y, q.heading)


@pytest.mark.parametrize("dt", [-0.01, 0.0, 0.007, 0.02, 0.05])
def test_state_at_is_pose_at_without_the_payload(dt):
    """The tracker places a frame with state_at's numbers: pose_at's, to the bit, between two
    poses (through +-pi) and dead-reckoned from one."""
    a = pose(0.0, x=1.0, heading=3.1, speed=1.2, steering=0.1, yaw_rate=0.6, seq=1)
    b = pose(0.02, x=1.03, heading=-3.1, speed=1.25, steering=0.12, yaw_rate=0.7, seq=2)
    for used in ((a, b), (b,)):
        p, s = pose_at(used, T0 + dt), state_at(used, T0 + dt)
        assert (s.t, s.x, s.y, s.heading, s.speed, s.steer, s.yaw_rate) == (
            p.stamp,
            p.x,
            p.y,
            p.heading,
            p.speed,
            p.steering,
            p.yaw_rate,
        )


def test_history_picks_the_poses_around_a_stamp_or_the_newest_before_it():
    h = PoseHistory()
    for k in (0, 2, 1, 3):  # one arrives late: it is put in its place
        h.add(pose(0.02 * k, x=0.02 * k, seq=k))
    used = h.at(T0 + 0.03, max_age=0.3)
    assert used is not None and [p.seq for p in used] == [1, 2]
    assert pose_at(used, T0 + 0.03).x == pytest.approx(0.03)
    ahead = h.at(T0 + 0.07, max_age=0.3)
    assert ahead is not None and [p.seq for p in ahead] == [3]
    assert pose_at(ahead, T0 + 0.07).x == pytest.approx(0.07)
    assert h.at(T0 + 0.5, max_age=0.3) is None  # the newest is too old for it
    assert h.at(T0 - 0.01, max_age=0.3) is None  # before every pose kept: cannot be placed
    assert PoseHistory().at(T0, max_age=1.0) is None


def test_history_starts_anew_on_the_poses_of_a_clock_stepped_back():
    """A wall clock stepped back 60 s: the stamp guard forgets and admits the new clock's poses,
    which a full history dropped as older than every pose kept: no detection had a pose."""
    h = PoseHistory(maxlen=64)
    for k in range(100):
        h.add(pose(0.02 * k, x=0.02 * k, seq=k))
    for k in range(50):
        h.add(pose(-60.0 + 0.02 * k, x=100.0 + 0.02 * k, seq=100 + k))
    used = h.at(T0 - 60.0 + 0.5, max_age=0.3)
    assert used is not None and pose_at(used, T0 - 60.0 + 0.5).x == pytest.approx(100.5)
    assert len(h) == 50 and h.at(float("nan"), max_age=0.3) is None
    h.add(pose(-60.0 + 0.99 - 0.5, seq=999))  # a reordering within the new clock: put in its place
    assert len(h) == 51


def test_the_span_is_the_oldest_and_the_newest_stamp_held():
    h = PoseHistory(maxlen=3)
    assert h.span() is None
    for k in (2, 0, 1, 3):  # out of order, bounded: 1..3 kept
        h.add(pose(0.02 * k, seq=k))
    assert h.span() == (T0 + 0.02, T0 + 0.06)
    h.shift(-0.5)
    assert h.span() == (T0 + 0.02 - 0.5, T0 + 0.06 - 0.5)
    h.clear()
    assert h.span() is None


def test_history_is_bounded_and_a_repeated_stamp_replaces():
    h = PoseHistory(maxlen=3)
    for k in range(5):
        h.add(pose(0.02 * k, seq=k))
    assert len(h) == 3
    h.add(pose(0.0, seq=99))  # older than all it keeps: dropped
    assert h.at(T0 + 0.0, max_age=0.3) is None
    h.add(pose(0.05, seq=7))  # between 2 and 3 of the kept 2..4: the oldest goes
    used = h.at(T0 + 0.055, max_age=0.3)
    assert used is not None and [p.seq for p in used] == [7, 3]
    h.add(pose(0.08, x=5.0, seq=8))  # the newest's stamp: replaced
    assert [p.x for p in h.at(T0 + 0.09, max_age=0.3)] == [5.0]


def _arrival(real: float, step: float = 0.0, late_read: float = 0.0):
    """Both clocks at real time `real` (s after T0) on a machine whose wall clock stepped by
    `step`; `late_read`: the wall clock read that much after the monotonic one (a preempted read)."""
    from runtime.nodes.stamp_step import Arrival

    return Arrival(1000.0 + real, T0 + real + late_read + step)


def test_the_poses_held_follow_a_step_back_smaller_than_a_tenth_of_a_second():
    """The machine's clock 0.05 s back, which the pose subscription's stamp guard now crosses: the
    poses held followed steps from 0.1 s only, the new clock's poses were put among the old ones,
    and a frame stamped on the new clock was placed between a pose of each (25 mm off at 1 m/s). A
    read preempted for 5 ms between the two clocks' reads is no step (FOLLOW_STEP_S)."""
    from runtime.nodes.pose_history import FOLLOW_STEP_S, FramePlacer

    placer = FramePlacer(0.3)
    for k in range(10):  # true time 0.02 k; pose 4's arrival read 5 ms late
        placer.add(pose(0.02 * k, x=0.02 * k, seq=k), _arrival(0.02 * k + 0.001, late_read=0.005 * (k == 4)))
    assert FOLLOW_STEP_S > 0.005
    stamps = [p.stamp - T0 for p in placer.poses._poses]
    assert stamps == pytest.approx([0.02 * k for k in range(10)], abs=1e-6)  # nothing moved at the late read
    for k in range(10, 14):  # the step at 0.19
        placer.add(pose(0.02 * k - 0.05, x=0.02 * k, seq=k), _arrival(0.02 * k + 0.001, -0.05))
    stamps = [p.stamp - T0 for p in placer.poses._poses]
    assert stamps == pytest.approx([0.02 * k - 0.05 for k in range(14)], abs=1e-6)  # one clock, in order
    placed = placer.place(T0 + 0.235 - 0.05, _arrival(0.239, -0.05))  # a frame of the new clock
    assert placed is not None and placed[1].x == pytest.approx(0.235, abs=1e-6)


def test_a_pose_in_flight_across_a_small_step_back_is_put_on_the_new_clock():
    """Stamped just before a step back of 0.05 s and arriving just after it, the pose lay 0.05 s in
    the new clock's future: once the poses held followed the step it was their newest, the next
    poses went in below it, and a frame after them was placed between it and one of the new clock
    (25 mm off at 1 m/s)."""
    from runtime.nodes.pose_history import FramePlacer

    placer = FramePlacer(0.3)
    for k in range(5):
        placer.add(pose(0.02 * k, x=0.02 * k, seq=k), _arrival(0.02 * k + 0.001))
    # Pose 5 stamped at 0.1, the step at 0.1005, the pose at 0.1015; then poses 6, 7 of the new clock.
    placer.add(pose(0.1, x=0.1, seq=5), _arrival(0.1015, -0.05))
    for k in (6, 7):
        placer.add(pose(0.02 * k - 0.05, x=0.02 * k, seq=k), _arrival(0.02 * k + 0.001, -0.05))
    assert [p.seq for p in placer.poses._poses] == list(range(8))
    assert placer.poses._poses[5].stamp == pytest.approx(T0 + 0.1 - 0.05, abs=1e-6)
    placed = placer.place(T0 + 0.145 - 0.05, _arrival(0.149, -0.05))
    assert placed is not None and placed[1].x == pytest.approx(0.145, abs=1e-6)


@pytest.mark.parametrize("step", [-0.2, -0.05])
def test_a_placer_of_small_steps_only_leaves_a_larger_step_to_its_caller(step: float):
    """The placer's two modes (`small_steps_only`, the tracker's; it was the presence of a callback
    for StampStep's lag, which the tracker's frame path never called). A frame stamped at 0.185 s,
    in flight across a step back and arriving after it: by default the stamp's bounds judge every
    step and it is placed at its instant; small_steps_only, they judge a step under MIN_WALL_STEP_S
    alone, and a larger one is placed at the caller's lag (at its stamp without it: the step's
    time off, 0.2 m at 1 m/s), where `place`, which has no such lag, refuses."""
    from runtime.nodes.pose_history import FramePlacer
    from runtime.nodes.stamp_step import MIN_WALL_STEP_S

    placers = {mode: FramePlacer(0.3, small_steps_only=mode) for mode in (False, True)}
    for placer in placers.values():
        for k in range(11):  # true time 0.02 k, arriving 1 ms later; the step between poses 9 and 10
            s = step if k >= 10 else 0.0
            placer.add(pose(0.02 * k + s, x=0.02 * k, seq=k), _arrival(0.02 * k + 0.001, s))
    stamp, arrived = T0 + 0.185, _arrival(0.205, step)
    placed = placers[False].place(stamp, arrived)
    assert placed is not None and placed[1].x == pytest.approx(0.185, abs=1e-6)
    ours = placers[True]
    bounds_lag = ours.lag_by_bounds(stamp, arrived)
    assert bounds_lag == pytest.approx(step, abs=1e-6)
    by_caller = ours.place_at(stamp, bounds_lag, step)  # the caller's (StampStep's) lag of the step
    assert by_caller is not None and by_caller[1].x == pytest.approx(0.185, abs=1e-6)
    without = ours.place_at(stamp, bounds_lag)
    large = abs(step) >= MIN_WALL_STEP_S
    assert without is not None and without[1].x == pytest.approx(0.185 - step if large else 0.185, abs=1e-6)
    with pytest.raises(ValueError):
        ours.place(stamp, arrived)
