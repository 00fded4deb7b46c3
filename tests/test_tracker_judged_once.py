"""The tracker node judges each frame's stamp once (runtime/nodes/tracker.py `place_frame`): the
watch's bounds read once, StampStep's judgement made once and passed to `step_prediction_first`.

Before, the node placed a frame with `FramePlacer.place` (the watch's bounds, then StampStep's
lag through a callback of the placer's, `frame_placer`'s lag_of: the bounds again for the small
steps, StampStep judging the frame), took the small steps again (`small_steps`: the bounds a third
time) and StampStep judged the frame a second time to observe it. That path is spelled out here
(`_frame_as_before`: the placer's callback is gone since session 22), and on random sequences of
the machine's clock steps, stalls and losses the two decide alike, to the bit: placements,
estimates, forecasts, statuses, drops and StampStep's state.

One machine's clocks: wall = T0 + real time + the steps so far, monotonic = MONO0 + real time;
poses at 50 Hz and the lidar's frames at 10 Hz stamped on the wall clock, through the
subscriptions' stamp guards.
"""

from __future__ import annotations

import numpy as np
from hypothesis import example, given, settings
from hypothesis import strategies as st

from runtime.estimator.observation import h
from runtime.geometry import Pose2D
from runtime.messages import Detection, PayloadRejected, StampGuard, VehiclePose
from runtime.nodes.pose_history import POSE_MAX_FUTURE_S
from runtime.nodes.stamp_step import MIN_WALL_STEP_S, Arrival
from runtime.nodes.tracker import TrackerCore, frame_placer, place_frame, small_steps

T0 = 1_800_000_000.0
MONO0 = 1000.0
DURATION_S = 6.0
# Step sizes: under FOLLOW_STEP_S, the placer's (under 0.1 s), StampStep's (from 0.1 s), a large one.
STEP_SIZES = st.one_of(
    st.sampled_from([-3.0, -0.4, -0.2, -0.12, -0.09, -0.05, -0.02, 0.02, 0.05, 0.09, 0.12, 0.2, 0.4, 3.0]),
    st.floats(-0.3, 0.3, allow_nan=False),
)
# When: often within a frame's latency after its stamp (0.1 k + 0.005 s), where a frame is in
# flight across the step and StampStep's lag places it.
STEP_TIMES = st.builds(lambda k, dt: 0.1 * k + 0.005 + dt, st.integers(15, 45), st.floats(0.0, 0.012))
STEPS = st.lists(st.tuples(STEP_TIMES, STEP_SIZES), max_size=3)


def _core() -> TrackerCore:
    from runtime.demo import SIM_DEPLOYMENT
    from runtime.nodes.settings import load_deployment, mount_of
    from runtime.tracker_config import load_tracker

    dep = load_deployment(SIM_DEPLOYMENT)
    core = TrackerCore(dep, load_tracker(dep.resolve(dep.tracker)), mount_of(dep.perception))
    core.quiet = True
    return core


def _events(steps: list[tuple[float, float]], seed: int, speed: float, lead: float = 0.0) -> list[tuple]:
    """(arrival r, kind, seq, stamp, payload, the wall clock at arrival) in arrival order: poses
    1-3 ms after their stamps, frames 3-8 ms; 10 % of frames and 3 % of poses lost; stalls of
    0.3-0.45 s from 5 % of the frames on, every frame due meanwhile delivered at the stall's end.
    `lead`: the frames' sender steps that long before the reader (processes that read one offset
    file, the bench)."""
    rng = np.random.default_rng(seed)

    def wall(r: float) -> float:
        return T0 + r + sum(s for at, s in steps if r >= at)

    out = []
    for j in range(int(DURATION_S / 0.02)):
        r = 0.02 * j
        if rng.random() < 0.03:
            continue
        pose = VehiclePose(stamp=wall(r), seq=j, x=speed * r, y=0.0, heading=0.0, speed=speed, steering=0.0)
        out.append((r + rng.uniform(0.001, 0.003), "pose", j, pose.stamp, pose))
    mount = _core().estimator.mount
    stall_until = 0.0
    for k in range(int(DURATION_S / 0.1)):
        r = 0.1 * k + 0.005
        z = h(np.array([speed * r + 5.0, -3.0 + r]), Pose2D(speed * r, 0.0, 0.0), mount)
        z = z + rng.normal(0.0, 0.015, 2)
        arrive = r + rng.uniform(0.003, 0.008)
        if arrive > stall_until and rng.random() < 0.05:
            stall_until = arrive + rng.uniform(0.3, 0.45)
        if rng.random() < 0.1:
            continue
        det = Detection.hit(wall(r + lead), float(z[0]), float(z[1])).model_copy(update={"seq": k})
        arrive = max(arrive, stall_until + 1e-4 * k)  # in order
        out.append((arrive, "frame", k, det.stamp, det))
    out.sort(key=lambda e: e[0])
    return [(a, kind, seq, stamp, payload, wall(a)) for a, kind, seq, stamp, payload in out]


def _frame_as_before(placer, core: TrackerCore, det: Detection, at: Arrival) -> tuple:
    """The node's frame path before `place_frame`: `FramePlacer.place` as it was, with
    `frame_placer`'s lag_of (StampStep's lag, asked when the bounds gave none) inlined."""
    bounds_lag = placer.lag_by_bounds(det.stamp, at)
    own = bounds_lag if abs(bounds_lag) < MIN_WALL_STEP_S else 0.0
    lag = 0.0 if own else core.judge(det.stamp, at, small_steps(placer, det.stamp, at)).lag
    placed = placer.place_at(det.stamp, bounds_lag, lag)
    if placed is None:
        return None, None
    small = small_steps(placer, det.stamp, at)
    return placed, core.step_prediction_first(det, placed[1], det.seq, at, small)


def _frame_judged_once(placer, core: TrackerCore, det: Detection, at: Arrival) -> tuple:
    placed = place_frame(placer, core, det.stamp, at)
    if placed is None:
        return None, None
    return (placed.used, placed.state), core.step_prediction_first(
        det, placed.state, det.seq, at, placed.small, placed.verdict
    )


def _core_state(core: TrackerCore) -> tuple:
    s = core.stamp_step
    return (core.behind_track, core.ahead_of_clock, core.small_steps, core.small_steps_followed,
            core.last_stamp, s.steps, s.lag, s.early, s._pending, s._jump, tuple(s._offsets))  # fmt: skip


@settings(max_examples=100, deadline=None)
@example(steps=[(2.015, 0.2)], seed=3, fast=False, lead=0.015)  # a sender first: a frame ahead_of_clock
@example(steps=[(2.015, -0.2), (3.009, 0.05)], seed=4, fast=True, lead=0.015)  # back, then a small step
@given(steps=STEPS, seed=st.integers(0, 2**31), fast=st.booleans(), lead=st.sampled_from([0.0, 0.004, 0.015]))
def test_judging_a_frame_once_decides_as_judging_it_twice(
    steps: list[tuple[float, float]], seed: int, fast: bool, lead: float
) -> None:
    speed = 2.5 if fast else 1.0
    cores = (_core(), _core())
    placers = tuple(frame_placer(0.3) for _ in cores)
    paths = (_frame_as_before, _frame_judged_once)
    pose_guard = StampGuard(None, max_future_s=POSE_MAX_FUTURE_S, monotonic=None)
    frame_guard = StampGuard(None, monotonic=None)
    frames = 0
    for arrive, kind, seq, stamp, payload, wall in _events(steps, seed, speed, lead):
        at = Arrival(MONO0 + arrive, wall)
        try:
            (pose_guard if kind == "pose" else frame_guard).check(stamp, seq, now=at.wall, mono=at.mono)
        except PayloadRejected:
            continue
        if kind == "pose":
            for placer in placers:
                placer.add(payload, at)
            assert list(placers[0].poses._poses) == list(placers[1].poses._poses)
            continue
        frames += 1
        (placed_a, stepped_a), (placed_b, stepped_b) = (
            path(p, c, payload, at) for path, p, c in zip(paths, placers, cores, strict=True)
        )
        assert placed_a == placed_b, f"frame {seq}: placed differently"
        if placed_a is None:
            continue
        (pred_a, finish_a), (pred_b, finish_b) = stepped_a, stepped_b
        assert pred_a == pred_b, f"frame {seq}: the forecasts differ"
        assert finish_a() == finish_b(), f"frame {seq}: the estimates differ"
        assert _core_state(cores[0]) == _core_state(cores[1]), f"frame {seq}: the cores' state differs"
    assert frames > 30


def test_the_node_judges_each_frame_once() -> None:
    """Per frame, place_frame reads the watch's bounds once and StampStep judges once (before:
    three reads of the bounds and two judgements)."""
    core = _core()
    placer = frame_placer(0.3)
    calls = {"judge": 0, "bounds": 0}
    judge, bounds = core.stamp_step.judge, placer.watch.lag_of

    def counted_judge(*args):
        calls["judge"] += 1
        return judge(*args)

    def counted_bounds(*args):
        calls["bounds"] += 1
        return bounds(*args)

    core.stamp_step.judge, placer.watch.lag_of = counted_judge, counted_bounds  # type: ignore[method-assign]
    placed = 0
    for arrive, kind, _seq, _stamp, payload, wall in _events([(2.0, -0.05), (3.0, 0.4)], 1, 1.0):
        at = Arrival(MONO0 + arrive, wall)
        if kind == "pose":
            placer.add(payload, at)
            continue
        calls.update(judge=0, bounds=0)
        _, stepped = _frame_judged_once(placer, core, payload, at)
        if stepped is not None:
            placed += 1
            assert calls == {"judge": 1, "bounds": 1}, calls
    assert placed > 30
