"""The tracker's belief through steps of the machine's wall clock smaller than StampStep's 0.1 s
(runtime/nodes/tracker.py `small_steps`, `TrackerCore.step_prediction_first`'s `small`): the poses
held follow such steps (runtime/nodes/pose_history.py FramePlacer, from 10 ms), and the belief now
moves with them at the first frame on the new clock. Left on the old clock, the frames' stamps
were the step closer together (back) or further apart (forward) than the time that passed, and
the filter integrated that.

The tracker node's frame path is driven as the node wires it (`frame_placer`, `place_frame`) on
one machine's clocks, through the subscriptions' stamp guards: wall = T0 + real time + the steps
so far, monotonic = MONO0 + real time; the vehicle along x, its poses at 50 Hz delivered 1 ms
after their stamps, the lidar's frames at 10 Hz (at 0.1 k + 0.005 s) 4 ms after theirs, a target
crossing ahead, seeded detection noise (the same in every run).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from runtime.estimator.observation import h
from runtime.geometry import Pose2D
from runtime.messages import Detection, PayloadRejected, StampGuard, VehiclePose
from runtime.nodes.pose_history import POSE_MAX_FUTURE_S
from runtime.nodes.stamp_step import MIN_WALL_STEP_S, Arrival, SmallSteps, WallClockWatch
from runtime.nodes.tracker import TrackerCore, frame_placer, place_frame

T0 = 1_800_000_000.0
MONO0 = 1000.0
# 25 step instants 4 ms apart across a lidar frame (frames at 0.1 k + 0.005 s, poses every 20 ms)
INSTANTS = [6.0005 + 0.004 * i for i in range(25)]
FROM_S, UNTIL_S = 5.9, 7.5  # the frames compared: from just before the steps to 1.5 s after
NOISE = np.random.default_rng(0).normal(0.0, 0.015, (80, 2))  # per frame, m


def _core() -> TrackerCore:
    from runtime.demo import SIM_DEPLOYMENT
    from runtime.nodes.settings import load_deployment, mount_of
    from runtime.tracker_config import load_tracker

    dep = load_deployment(SIM_DEPLOYMENT)
    return TrackerCore(dep, load_tracker(dep.resolve(dep.tracker)), mount_of(dep.perception))


def _track(steps: list[tuple[float, float]], speed: float) -> tuple[dict[int, tuple], TrackerCore]:
    """Per frame from FROM_S to UNTIL_S: (estimate status or the drop's reason, estimate (x, y),
    forecast points or None); and the core. `steps`: (real time, step s) of the wall clock."""

    def wall(r: float) -> float:
        return T0 + r + sum(s for at, s in steps if r >= at)

    core = _core()
    placer = frame_placer(0.3)
    pose_guard = StampGuard(None, max_future_s=POSE_MAX_FUTURE_S, monotonic=None)
    frame_guard = StampGuard(None, monotonic=None)
    events = [(0.02 * j + 0.001, 0.02 * j, j, "pose") for j in range(int(UNTIL_S / 0.02) + 1)]
    events += [(0.1 * k + 0.009, 0.1 * k + 0.005, k, "frame") for k in range(int(UNTIL_S / 0.1))]
    out: dict[int, tuple] = {}
    for arrive, r, seq, kind in sorted(events):
        at = Arrival(MONO0 + arrive, wall(arrive))
        try:
            (pose_guard if kind == "pose" else frame_guard).check(wall(r), seq, now=at.wall, mono=at.mono)
        except PayloadRejected as exc:
            if kind == "frame":
                out[seq] = (f"refused {exc.reason}", None, None)
            continue
        if kind == "pose":
            placer.add(VehiclePose(stamp=wall(r), seq=seq, x=speed * r, y=0.0, heading=0.0, speed=speed,
                                   steering=0.0), at)  # fmt: skip
            continue
        target = np.array([speed * r + 5.0, -3.0 + r])
        z = h(target, Pose2D(speed * r, 0.0, 0.0), core.estimator.mount) + NOISE[seq]
        det = Detection.hit(wall(r), float(z[0]), float(z[1])).model_copy(update={"seq": seq})
        placed = place_frame(placer, core, det.stamp, at)
        if placed is None:
            out[seq] = ("no_pose", None, None)
            continue
        behind, ahead = core.behind_track, core.ahead_of_clock
        pred, finish = core.step_prediction_first(det, placed.state, seq, at, placed.small, placed.verdict)
        est = finish()
        if core.behind_track != behind or core.ahead_of_clock != ahead:
            out[seq] = ("behind_track" if core.behind_track != behind else "ahead_of_clock", None, None)
        elif est is None:
            out[seq] = ("no estimate", None, None)
        else:
            fc = None if pred is None else np.column_stack([pred.x, pred.y])
            out[seq] = (est.status, (est.x, est.y), fc)
    return {k: v for k, v in out.items() if FROM_S <= 0.1 * k + 0.005 < UNTIL_S}, core


def _against_no_step(steps_at, speed: float) -> list[tuple[float, float, float, list]]:
    """Per step instant: (instant, the estimate's largest move against the run without a step, m,
    the forecast's, m, the frames not estimated as 'updated' with their status)."""
    base, _ = _track([], speed)
    rows = []
    for at in INSTANTS:
        frames, _ = _track(steps_at(at), speed)
        d_est, d_fc, odd = 0.0, 0.0, []
        for k, (status, est, fc) in frames.items():
            _, b_est, b_fc = base[k]
            if status != "updated":
                odd.append((k, status))
            if est is not None and b_est is not None:
                d_est = max(d_est, math.dist(est, b_est))
            if fc is not None and b_fc is not None:
                d_fc = max(d_fc, float(np.max(np.hypot(*(fc - b_fc).T))))
            elif (fc is None) != (b_fc is None):
                odd.append((k, "forecast withheld" if fc is None else "forecast"))
        rows.append((at, d_est, d_fc, odd))
    return rows


def _assert_as_without_a_step(rows: list[tuple[float, float, float, list]], what: str) -> None:
    moved = [row for row in rows if not (row[1] < 1e-4 and row[2] < 1e-4)]
    odd = [(row[0], row[3]) for row in rows if row[3]]
    assert not moved, (
        f"{what}: the estimate or forecast moved at {len(moved)} of {len(rows)} instants "
        f"(instant, estimate m, forecast m), worst {max(moved, key=lambda row: row[2])[:3]}"
    )
    assert not odd, f"{what}: frames not 'updated' (instant, [(frame, status)]): {odd[:3]}"


@pytest.mark.parametrize("step", [-0.09, -0.05, -0.02, 0.05, 0.09])
def test_a_step_under_a_tenth_of_a_second_leaves_the_estimate_and_the_forecast_as_they_are(
    step: float,
) -> None:
    """The whole machine's wall clock steps by 0.02-0.09 s, at 25 instants across a lidar frame,
    the vehicle and the target at 1 m/s. The belief followed steps from 0.1 s only: the estimate
    moved by up to the target's motion in the step (0.13 m at 0.09 s), the forecast by up to
    1.03 m (0.09 s back; 0.36 m at 0.05 s), and at +-0.09 s a detection was rejected at 23-25 of
    the instants. Now estimate and forecast are those of the run without the step."""
    assert abs(step) < MIN_WALL_STEP_S
    _assert_as_without_a_step(_against_no_step(lambda at: [(at, step)], 1.0), f"{step:+} s")


@pytest.mark.parametrize("step", [-0.09, 0.09])
def test_at_2_5_m_s_a_step_under_a_tenth_of_a_second_starts_no_new_track(step: float) -> None:
    """At the 2.5 m/s limit a step of +-0.09 s moved the estimate by 0.25 m: two detections were
    rejected and a new track started at 23-25 of the 25 instants, and with the forecasts withheld
    until the predictor was warm again the vehicle stood ~0.6 s. Now the track carries on."""
    rows = _against_no_step(lambda at: [(at, step)], 2.5)
    new_tracks = [(at, odd) for at, _, _, odd in rows if any(status == "init" for _, status in odd)]
    assert not new_tracks, f"{step:+} s: a new track at {len(new_tracks)} of 25 instants: {new_tracks[:2]}"
    _assert_as_without_a_step(rows, f"{step:+} s at 2.5 m/s")


@pytest.mark.parametrize(("n", "step", "apart"), [(6, -0.09, 0.045), (8, -0.045, 0.03), (6, 0.09, 0.045)])
def test_a_series_of_small_steps_is_followed_once(n: int, step: float, apart: float) -> None:
    """Steps each under 0.1 s a pose or two apart add up to 0.18-0.27 s between two frames, which
    StampStep then took for a step of its own while the others went unfollowed: six of 0.09 s back
    rejected 34 detections over the 25 instants, started a new track, the forecast 2.1 m off.
    StampStep is now fed the stamps and arrivals less the steps the belief follows by itself, so
    each step is followed once."""
    _assert_as_without_a_step(
        _against_no_step(lambda at: [(at + i * apart, step) for i in range(n)], 1.0),
        f"{n} x {step:+} s {apart} s apart",
    )


def test_a_small_and_a_large_step_within_a_frame_are_each_followed_once() -> None:
    """0.05 s back, then 0.2 s back 20 ms later. With a frame's arrival between the two, StampStep
    saw the 0.2 s alone and the 0.05 s went unfollowed (at 6 of the 25 instants the forecast 0.36 m
    off); within one frame it saw the 0.25 s of both. Now the belief follows the 0.05 s with the
    poses, and StampStep, fed the clock less that, sees the 0.2 s alone either way."""
    rows = _against_no_step(lambda at: [(at, -0.05), (at + 0.02, -0.2)], 1.0)
    _assert_as_without_a_step(rows, "-0.05 s, -0.2 s 20 ms later")
    _, core = _track([(INSTANTS[0], -0.05), (INSTANTS[0] + 0.02, -0.2)], 1.0)
    assert core.stamp_step.steps == 1
    assert core.small_steps_followed == pytest.approx(-0.05, abs=1e-6)


def test_the_small_steps_seen_are_told_on_a_stamps_clock() -> None:
    """What the belief follows: the sum of the steps under MIN_WALL_STEP_S the watch saw, without
    the latest if the stamp was made before it (`lag_of`'s bounds, as the poses are placed); a step
    from MIN_WALL_STEP_S is StampStep's and not in the sum."""
    watch = WallClockWatch(0.01)
    watch.mark(Arrival(MONO0 + 1.0, T0 + 1.0))
    after = Arrival(MONO0 + 1.02, T0 + 1.02 - 0.05)  # 0.05 s back at ~ +1.01 s
    assert watch.step(after) == pytest.approx(-0.05, abs=1e-6)
    watch.mark(after)
    in_flight = watch.small_steps_of(T0 + 1.015, after)  # 35 ms in the reader's future: the old clock
    assert in_flight.stamp == 0.0 and in_flight.arrival == pytest.approx(-0.05, abs=1e-6)
    on_new = watch.small_steps_of(T0 + 1.02 - 0.05 - 0.001, after)
    assert on_new.stamp == on_new.arrival == pytest.approx(-0.05, abs=1e-6)
    later = Arrival(MONO0 + 1.04, T0 + 1.04 - 0.05 - 0.3)  # 0.3 s back: StampStep's
    assert watch.step(later) == pytest.approx(-0.3, abs=1e-6)
    assert watch.small_steps_of(T0 + 1.04 - 0.35 - 0.001, later).stamp == pytest.approx(-0.05, abs=1e-6)
    assert WallClockWatch().small_steps_of(T0, after) == SmallSteps()  # no step seen
