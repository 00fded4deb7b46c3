"""A step of the detections' clock told from a gap (runtime/nodes/stamp_step.py), and the track
carried through it: every estimator's `shift_clock`, the tracker core's rebase."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from runtime.estimator import ESTIMATORS, make_estimator
from runtime.estimator.base import LidarFrame, Odometry
from runtime.estimator.observation import SensorNoise
from runtime.geometry import Pose2D, TurntableMount
from runtime.messages import Detection, VehiclePose
from runtime.nodes.stamp_step import MIN_STEP_S, Arrival, StampStep

T0 = 1_800_000_000.0
STEP_S = -3.0


def _at(mono: float, offset: float = T0 - 100.0) -> Arrival:
    """An arrival at `mono`, the wall clock `offset` ahead of the monotonic one."""
    return Arrival(mono, mono + offset)


def test_a_step_is_the_stamps_jump_beyond_the_monotonic_time_between_arrivals() -> None:
    s = StampStep()
    assert s.observe(T0, _at(100.0)) == 0.0  # the first frame: nothing to compare with
    assert s.observe(T0 + 0.1, _at(100.1)) == 0.0
    back = _at(100.2, T0 - 103.0)  # the machine's clock, stamps and reader alike, 3 s back
    assert s.observe(T0 + 0.2 - 3.0, back) == pytest.approx(-3.0)
    assert s.observe(T0 + 0.3 - 3.0, _at(100.3, T0 - 103.0)) == 0.0  # on the new clock: no more
    assert s.observe(T0 + 0.4 + 2.5, _at(100.4, T0 - 97.5)) == pytest.approx(5.5)  # forward past it
    assert s.steps == 2


def test_a_gap_or_a_delivery_stall_is_no_step() -> None:
    s = StampStep()
    s.observe(T0, _at(100.0))
    assert s.observe(T0 + 30.0, _at(130.0)) == 0.0  # 30 s without a frame: the stamps kept time
    # A frame delivered 0.6 s late, then one on time: their latencies differ, the clock did not step.
    assert s.observe(T0 + 30.1, _at(130.7)) == 0.0
    assert s.observe(T0 + 30.2, _at(130.2)) == 0.0
    assert s.steps == 0


def test_a_replay_is_no_step_nor_a_step_away_from_the_readers_clock() -> None:
    """A recording an hour old replayed at twice its speed: a recorded 4 s gap passes in 2 s, a
    2 s jump against the monotonic clock, and no clock stepped. Nor is a jump of the sensors'
    clock away from the reader's (frames then stale or from the future, refused upstream)."""
    s = StampStep()
    s.observe(T0 - 3600.0, _at(100.0))
    assert s.observe(T0 - 3600.0 + 4.0, _at(102.0)) == 0.0
    s.reset()
    s.observe(T0, _at(100.0))
    assert s.observe(T0 + 0.1 + 3.0, _at(100.1)) == 0.0  # the sensors 3 s ahead of the reader
    assert s.steps == 0


@given(
    gap=st.floats(0.0, 1e4),
    latencies=st.tuples(st.floats(0.0, 0.45), st.floats(0.0, 0.45)),
    step=st.floats(-1e9, 1e9).filter(lambda v: abs(v) > MIN_STEP_S + 1.0),
)
def test_a_step_is_measured_to_the_latencies_difference_and_only_a_step_counts(gap, latencies, step) -> None:
    (l0, l1), s = latencies, StampStep()
    s.observe(T0, _at(100.0 + l0))
    assert s.observe(T0 + gap, _at(100.0 + gap + l1)) == 0.0
    s.reset()
    s.observe(T0, _at(100.0 + l0))
    measured = s.observe(T0 + gap + step, _at(100.0 + gap + l1, T0 - 100.0 + step))
    assert abs(measured - step) <= abs(l1 - l0) + 1e-6 * max(1.0, abs(step), gap)


def test_settle_must_be_positive() -> None:
    for bad in (0.0, -1.0, math.nan, math.inf):
        with pytest.raises(ValueError, match="settle_s"):
            StampStep(bad)


@pytest.mark.parametrize("late_s", [1.05, 1.2, 1.3])
def test_a_frame_out_late_and_its_backlog_replaced_is_no_step(late_s: float) -> None:
    """The perception bridge's one-slot mailbox: a frame held `late_s` by a stall, the frames
    behind it replaced by the newest. The stamps then run ahead of the monotonic time by the
    stall with no clock stepped; taken for a step forward (a jump over 1 s onto the reader's
    clock), it moved the belief 1.2 s on and the track was lost."""
    s = StampStep()
    for k in range(10):
        assert s.observe(T0 + 0.1 * k, _at(100.0 + 0.1 * k + 0.003)) == 0.0
    assert s.observe(T0 + 1.0, _at(101.0 + late_s)) == 0.0  # frame 10, out late
    k = 10 + int(late_s / 0.1) + 1  # the newest when the bridge resumed: on time
    assert s.observe(T0 + 0.1 * k, _at(100.0 + 0.1 * k + 0.003)) == 0.0
    assert s.observe(T0 + 0.1 * (k + 1), _at(100.0 + 0.1 * (k + 1) + 0.003)) == 0.0
    assert s.steps == 0 and not s.early and s.lag == 0.0


def test_a_step_waits_for_the_stamps_through_a_stall_or_frames_in_flight() -> None:
    """The reader's step (0.4 s forward, exact) and a frame delivered 0.3 s late after it: the
    stamps' jump is 0.1 s, not within 0.1 s of the step, and the step was missed for good (the
    belief 0.4 s off, a new track). Now each frame is of the clock on which it needs the smaller
    plausible latency."""
    s = StampStep()
    s.observe(T0, _at(100.0))
    s.observe(T0 + 0.1, _at(100.1))
    fwd = T0 - 100.0 + 0.4
    assert s.observe(T0 + 0.2 + 0.4, _at(100.5, fwd)) == pytest.approx(0.4)  # 0.3 s late
    assert s.observe(T0 + 0.3 + 0.4, _at(100.5, fwd)) == 0.0  # the burst behind it: no second step
    assert s.steps == 1
    # Back 0.4 s, two frames in flight across it (stamped before, out 0.3 s late in a burst), then
    # the new clock's: the two are of the old clock, `lag` places them on the reader's; the third
    # steps (before: the step was looked for at the first frame after it and the next only).
    s = StampStep()
    s.observe(T0, _at(100.0))
    back = T0 - 100.0 - 0.4
    assert s.observe(T0 + 0.1, _at(100.4, back)) == 0.0 and s.lag == pytest.approx(-0.4)
    assert s.observe(T0 + 0.2, _at(100.4, back)) == 0.0 and s.lag == pytest.approx(-0.4)
    assert s.lag_of(T0 + 0.3 - 0.4, _at(100.4, back)) == 0.0  # what placing asks, observing nothing
    assert s.observe(T0 + 0.3 - 0.4, _at(100.4, back)) == pytest.approx(-0.4)
    assert s.lag == 0.0 and s.steps == 1
    back = T0 - 100.0 - 0.15
    # A step the stamps never show (a sender on another machine's clock) is forgotten once every
    # frame stamped before it has come: the frames after are no step, nor placed by it.
    s = StampStep()
    s.observe(T0, _at(100.0))
    for k in range(1, 5):
        assert s.observe(T0 + 0.1 * k, _at(100.0 + 0.1 * k, back)) == 0.0
        assert s.lag == pytest.approx(-0.15)
    for k in range(7, 10):
        assert s.observe(T0 + 0.1 * k, _at(100.0 + 0.1 * k, back)) == 0.0 and s.lag == 0.0
    assert s.steps == 0


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_a_stamp_not_a_number_is_no_step_and_hides_none_after_it(bad: float) -> None:
    s = StampStep()
    s.observe(T0, _at(100.0))
    assert s.observe(bad, _at(100.1)) == 0.0 and not s.early and s.lag == 0.0
    assert s.observe(T0 + 0.2, _at(100.2)) == 0.0
    assert s.observe(T0 + 0.3 - 3.0, _at(100.3, T0 - 103.0)) == pytest.approx(-3.0)
    assert s.steps == 1


def test_a_frame_ahead_of_the_reader_by_its_jump_is_early() -> None:
    """A sender that stepped forward (0.2 s, within the stamp guard's 0.25 s) a frame before the
    reader: that frame is from the reader's future by its jump (`early`), and the reader's own
    step at the next frame matches the jump. A stall's burst (jumps of a frame period, on time)
    is not early."""
    s = StampStep()
    s.observe(T0, _at(100.0))
    assert s.observe(T0 + 0.1 + 0.2, _at(100.103)) == 0.0 and s.early
    assert s.observe(T0 + 0.2 + 0.2, _at(100.203, T0 - 100.0 + 0.2)) == pytest.approx(0.2)
    assert not s.early and s.steps == 1
    s = StampStep()
    s.observe(T0, _at(100.0 + 0.5))  # out 0.5 s late, the next ones behind it in a burst
    for k in range(1, 6):
        s.observe(T0 + 0.1 * k + 0.004, _at(100.5 + 0.001 * k))  # a sender 4 ms ahead
        assert not s.early
    assert s.steps == 0


def _run(name: str, shift: bool | None) -> list[tuple[str, np.ndarray]]:
    """An estimator on 60 frames of a target crossing at 1 m/s (every 5th frame dropped) past a
    vehicle driving and turning; from frame 30 the stamps are STEP_S back (shift None: no step;
    True: `shift_clock` told; False: not told)."""
    rng = np.random.default_rng(7)
    est = make_estimator(name, None, TurntableMount(x=0.3), SensorNoise(detection_std_m=0.02))
    out = []
    for k in range(60):
        t = T0 + 0.1 * k
        if shift is not None and k >= 30:
            t += STEP_S
            if shift and k == 30:
                est.shift_clock(STEP_S)
        odom = Odometry(Pose2D(0.05 * k, 0.0, 0.01 * k), speed=0.5, yaw_rate=0.1)
        z = None if k % 5 == 4 else np.array([3.0 - 0.1 * k, 1.0]) + rng.normal(0.0, 0.02, 2)
        e = est.step(LidarFrame(t, z), odom)
        out.append((e.status, e.position))
    return out


@pytest.mark.parametrize("name", sorted(ESTIMATORS))
def test_an_estimator_told_of_the_step_carries_on_as_if_there_was_none(name: str) -> None:
    plain, told, untold = _run(name, None), _run(name, True), _run(name, False)
    assert [s for s, _ in told] == [s for s, _ in plain]
    for (_, a), (_, b) in zip(told, plain, strict=True):
        np.testing.assert_allclose(a, b, atol=1e-6)  # epoch stamps: dt differs in the 7th decimal
    if name != "mean_filter":  # the mean keeps no times: a step changes nothing there
        assert untold[30][0] == "init"  # not told: a frame older than the belief, a new track


def _core():
    from runtime.demo import SIM_DEPLOYMENT
    from runtime.nodes.settings import load_deployment, mount_of
    from runtime.nodes.tracker import TrackerCore
    from runtime.tracker_config import load_tracker

    dep = load_deployment(SIM_DEPLOYMENT)
    return TrackerCore(dep, load_tracker(dep.resolve(dep.tracker)), mount_of(dep.perception))


def _track(arrivals: bool) -> list[tuple[str | None, object]]:
    """The shipped tracker core on a target crossing at 1 m/s, the clock stepped back 3 s at frame
    60 (stamps and poses together, as on a machine whose clock stepped): (estimate status,
    prediction) per frame; `arrivals`: the node's monotonic arrival times given."""
    core, out = _core(), []
    for k in range(100):
        t = T0 + 0.1 * k + (STEP_S if k >= 60 else 0.0)
        det = Detection.hit(t, 4.0, -2.0 + 0.1 * k).model_copy(update={"seq": k})
        pose = VehiclePose(stamp=t, x=0.0, y=0.0, heading=0.0, speed=0.0, steering=0.0)
        arrival = Arrival(50.0 + 0.1 * k, t + 0.003)  # the reader's clock steps with the stamps
        pred, finish = core.step_prediction_first(det, pose, arrived=arrival if arrivals else None)
        est = finish()
        out.append((None if est is None else est.status, pred))
    return out


def test_the_tracker_keeps_its_track_and_forecasts_through_a_clock_step() -> None:
    carried, restarted = _track(arrivals=True), _track(arrivals=False)
    assert carried[59][1] is not None, "the track was not forecast before the step"
    assert all(s != "init" for s, _ in carried[1:]), "the step started a new track"
    assert all(p is not None for _, p in carried[59:]), "forecasts withheld through the step"
    # The forecast after the step is on the new clock and where the target will be.
    pred = carried[60][1]
    assert pred.stamp == pytest.approx(T0 + 6.0 + STEP_S)
    y_end = -2.0 + 0.1 * 60 + (pred.t[-1] - pred.stamp)  # the target's y at the horizon's end
    assert abs(pred.y[-1] - y_end) < 0.15 and abs(pred.x[-1] - 4.3) < 0.15  # 0.3: the mount
    # Without the arrival times (the lockstep loop's way) the step starts a new track, and its
    # forecasts are withheld while the predictor warms up: what the vehicle stopped for.
    assert restarted[60][0] == "init" and restarted[60][1] is None


def test_the_wall_clocks_own_step_is_what_it_moved_beyond_the_monotonic_one() -> None:
    from runtime.nodes.stamp_step import wall_step

    since = Arrival(100.0, T0)
    assert wall_step(since, Arrival(100.5, T0 + 0.5)) == 0.0
    assert wall_step(since, Arrival(160.0, T0 + 60.0 + 0.04)) == 0.0  # 40 ms of NTP slew in a minute
    assert wall_step(since, Arrival(100.1, T0 + 0.1 - 3.0)) == pytest.approx(-3.0)
    assert wall_step(since, Arrival(100.1, T0 + 0.1 + 2e8)) == pytest.approx(2e8)  # a boot-time set


def test_the_controller_restamps_what_it_holds_onto_its_stepped_clock() -> None:
    from runtime.messages import TargetPrediction
    from runtime.nodes.controller import HeldClocks, restamped

    pose = VehiclePose(stamp=T0, x=1.0, y=2.0, heading=0.0, speed=1.0, steering=0.0)
    pred = TargetPrediction(stamp=T0, t=(T0, T0 + 0.1), x=(1.0, 1.1), y=(0.0, 0.0), method="bt_blend")
    state = {"pose": pose, "pred": pred, "arrival": T0 + 0.002}
    seen = {"update": T0, "cov": 0.01}
    clock = HeldClocks()
    for watch in (clock.pose, clock.pred, clock.update):
        watch.mark(Arrival(100.0, T0 + 0.002))
    assert restamped(state, seen, clock, Arrival(100.05, T0 + 0.052)) == 0.0  # no step: nothing moves
    assert state["pred"] is pred and seen["update"] == T0
    step = restamped(state, seen, clock, Arrival(100.06, T0 + 0.062 - 3.0))  # the machine's clock 3 s back
    assert step == pytest.approx(-3.0)
    assert state["pose"].stamp == pytest.approx(T0 - 3.0) and state["pose"].x == 1.0
    assert state["pred"].stamp == pytest.approx(T0 - 3.0)
    assert state["pred"].t == pytest.approx((T0 - 3.0, T0 - 2.9))
    assert state["arrival"] == pytest.approx(T0 + 0.002 - 3.0) and seen["update"] == pytest.approx(T0 - 3.0)
    # Once moved, the same clock is no new step.
    assert restamped(state, seen, clock, Arrival(100.07, T0 + 0.072 - 3.0)) == 0.0
    assert state["pred"].stamp == pytest.approx(T0 - 3.0)


def test_a_step_under_a_second_is_one_when_the_readers_own_clock_moved_as_much() -> None:
    """ntpd steps from 128 ms, systemd-timesyncd from 0.4 s: below MIN_STEP_S a jump of the
    stamps alone is a stall, with the reader's clock moving as much it is the machine's step."""
    s = StampStep()
    s.observe(T0, _at(100.0))
    # Stamped, and read, on the clock 0.4 s back: the reader's own step, exactly.
    assert s.observe(T0 + 0.1 - 0.4, _at(100.103, T0 - 100.4)) == pytest.approx(-0.4)
    # Stamped before the step, arrived after it: no jump yet, the next frame shows it.
    s = StampStep()
    s.observe(T0, _at(100.0))
    assert s.observe(T0 + 0.1, _at(100.103, T0 - 100.4)) == 0.0
    assert s.observe(T0 + 0.2 - 0.4, _at(100.203, T0 - 100.4)) == pytest.approx(-0.4)
    # The reader stepped and the stamps jumped, by different amounts: not one clock, no step.
    s = StampStep()
    s.observe(T0, _at(100.0))
    assert s.observe(T0 + 0.1 - 0.7, _at(100.1, T0 - 100.4)) == 0.0
    # Two frames stamped before the step arrived after it, then one of the new clock a stall
    # late: the step waits for the stamps and is taken once, when they show it; a stall after
    # that is no second step.
    s = StampStep()
    s.observe(T0, _at(100.0))
    assert s.observe(T0 + 0.1, _at(100.1, T0 - 100.4)) == 0.0
    assert s.observe(T0 + 0.2, _at(100.2, T0 - 100.4)) == 0.0
    assert s.observe(T0 + 0.3 - 0.4, _at(100.7, T0 - 100.4)) == pytest.approx(-0.4)
    assert s.observe(T0 + 0.4 - 0.4, _at(100.71, T0 - 100.4)) == 0.0
    assert s.observe(T0 + 0.5 - 0.4, _at(101.3, T0 - 100.4)) == 0.0
    assert s.steps == 1


def test_the_pose_history_moves_with_the_clock() -> None:
    from runtime.nodes.pose_history import PoseHistory

    h = PoseHistory()
    for k in range(10):
        h.add(VehiclePose(stamp=T0 + 0.02 * k, x=0.02 * k, y=0.0, heading=0.0, speed=1.0, steering=0.0))
    h.shift(-0.4)
    # The new clock's poses follow on after the old ones instead of landing among them.
    h.add(VehiclePose(stamp=T0 + 0.2 - 0.4, x=0.2, y=0.0, heading=0.0, speed=1.0, steering=0.0))
    used = h.at(T0 + 0.19 - 0.4, 0.05)
    assert used is not None and [p.x for p in used] == pytest.approx([0.18, 0.2])


def test_a_frame_just_older_than_the_track_is_dropped_and_the_next_one_matches_the_step() -> None:
    """The sender's clock stepped 0.4 s back a moment before the tracker's (the bench's processes
    step within a tick of each other): its first frame is older than the track, with no step of
    the tracker's clock yet. Dropped (not a new track); at the next frame the tracker's own step
    matches the jump, the track moves by it and carries on."""
    core = _core()
    out = []
    for k in range(80):
        t = T0 + 0.1 * k - (0.4 if k >= 60 else 0.0)
        wall = t + 0.003 + (0.4 if k == 60 else 0.0)  # the tracker's clock steps a frame later
        det = Detection.hit(t, 4.0, -2.0 + 0.1 * k).model_copy(update={"seq": k})
        pose = VehiclePose(stamp=t, x=0.0, y=0.0, heading=0.0, speed=0.0, steering=0.0)
        pred, finish = core.step_prediction_first(det, pose, arrived=Arrival(50.0 + 0.1 * k, wall))
        est = finish()
        out.append((None if est is None else est.status, pred))
    assert out[60] == (None, None) and core.behind_track == 1  # dropped, not a new track
    assert core.stamp_step.steps == 1
    assert all(s not in ("init", None) for s, _ in out[61:]) and all(p is not None for _, p in out[61:])
    assert out[61][1].stamp == pytest.approx(T0 + 6.1 - 0.4)


def _carry(stamp_of, arrival_of, n: int = 100):
    """The shipped tracker core on a target crossing at 1 m/s past a vehicle standing still,
    frame k stamped `stamp_of(k)` and arriving at `arrival_of(k)` (None: lost): (estimate
    status, prediction) per frame that arrived, and the core."""
    core, out = _core(), {}
    for k in range(n):
        arrival = arrival_of(k)
        if arrival is None:
            continue
        t = stamp_of(k)
        det = Detection.hit(t, 4.0, -2.0 + 0.1 * k).model_copy(update={"seq": k})
        pose = VehiclePose(stamp=t, x=0.0, y=0.0, heading=0.0, speed=0.0, steering=0.0)
        pred, finish = core.step_prediction_first(det, pose, arrived=arrival)
        est = finish()
        out[k] = (None if est is None else est.status, pred)
    return out, core


def test_the_track_carries_through_a_step_with_the_next_frame_out_late() -> None:
    """The machine's clock 0.4 s forward at frame 60, the first frame after it out 0.3 s late
    and two more behind it in a burst. Before, the step was missed (the stamps' jump 0.1 s, not
    within 0.1 s of the reader's 0.4 s): the belief was predicted 0.4 s too far, two detections
    were rejected and a new track began, its forecasts withheld (the vehicle stopped)."""

    def arrival(k: int) -> Arrival:
        mono = 50.0 + 0.1 * k + 0.003 + (0.3 if k == 60 else 0.2 if k == 61 else 0.1 if k == 62 else 0.0)
        return Arrival(mono, mono - 50.0 + T0 + (0.4 if k >= 60 else 0.0))

    out, core = _carry(lambda k: T0 + 0.1 * k + (0.4 if k >= 60 else 0.0), arrival)
    assert core.stamp_step.steps == 1
    assert all(s not in ("init", None) for k, (s, _) in out.items() if k > 0), "a new track"
    assert all(p is not None for k, (_, p) in out.items() if k >= 59), "forecasts withheld"
    pred = out[70][1]  # on the new clock and where the target will be
    y_end = -2.0 + 0.1 * 70 + (pred.t[-1] - pred.stamp)
    assert abs(pred.y[-1] - y_end) < 0.15 and abs(pred.x[-1] - 4.3) < 0.15


def test_a_sender_that_steps_forward_first_is_dropped_once_and_the_step_taken_once() -> None:
    """The sender's clock 0.2 s forward a frame before the tracker's (the bench's processes step
    milliseconds apart; 0.2 s passes the stamp guard's 0.25 s). Fused, that frame took the jump
    into the track (here rejected), and the tracker's own step at the next frame moved the track
    by it again: the next frame was older than the track, dropped (with the vehicle moving, in
    the scratch rehearsal of the node: two dropped, two rejected, then a new track)."""
    out, core = _carry(
        lambda k: T0 + 0.1 * k + (0.2 if k >= 60 else 0.0),
        lambda k: Arrival(50.0 + 0.1 * k + 0.003, T0 + 0.1 * k + 0.003 + (0.2 if k >= 61 else 0.0)),
    )
    assert out[60] == (None, None) and core.ahead_of_clock == 1  # dropped, counted once
    assert core.stamp_step.steps == 1 and core.behind_track == 0
    assert all(s not in ("init", "rejected", None) for k, (s, _) in out.items() if k > 60)
    assert all(p is not None for k, (_, p) in out.items() if k > 60)
    assert out[61][1].stamp == pytest.approx(T0 + 6.1 + 0.2)
