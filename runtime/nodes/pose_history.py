"""The vehicle's pose at a given time, from the poses received: the tracker places each detection
with the pose at the detection's own stamp, the controller plans from the pose at its tick.

Why: vehicle/pose comes at 50 Hz over a hop, so the newest pose is 1-25 ms older than a lidar
frame or a control tick, and at 1 m/s the vehicle has moved on by as many millimetres. Placed with
the newest pose as it was, a detection lands up to 2 cm behind where the vehicle saw it (the
distributed demo's estimation error was twice the lockstep run's, which places every frame with
the pose at its stamp); and which pose was newest depended on the order two publishers' samples
reached the tracker, so a replay of the same recording gave a different error.

Between two poses: linear interpolation (the heading along the shorter arc). After the newest:
dead reckoning at constant speed and yaw rate (midpoint heading: exact on a straight line, second
order in a turn). Pure functions and a small buffer, no I/O.
"""

from __future__ import annotations

import bisect
import math
from collections import deque

from runtime.controller.base import VehicleState
from runtime.messages import VehiclePose
from runtime.nodes.stamp_step import MIN_WALL_STEP_S, Arrival, WallClockWatch

# A pose is stamped on the vehicle's clock as it is published, so one ahead of a subscriber's
# clock by more than a clock sync's error is a glitch; admitted, it would hold back every genuine
# pose until then (out of order) while the node used it frozen (no dead reckoning backwards). The
# subscriptions of the tracker and the controller admit at most this much (the default: 0.25 s).
POSE_MAX_FUTURE_S = 0.05


def dead_reckoned(pose: VehiclePose, t: float) -> tuple[float, float, float]:
    """(x, y, heading) at t >= pose.stamp, dead-reckoned at the pose's speed and yaw rate; a t
    before the stamp gives the pose's own (a pose from the future is clock skew, not motion to
    undo). `extrapolate` without building a payload: the controller's tick needs only the numbers,
    and a payload's copy costs ~50 us on a cold frame (docs/latency.md)."""
    dt = t - pose.stamp
    if dt <= 0.0:
        return pose.x, pose.y, pose.heading
    mid = pose.heading + 0.5 * pose.yaw_rate * dt
    return (
        pose.x + pose.speed * dt * math.cos(mid),
        pose.y + pose.speed * dt * math.sin(mid),
        math.remainder(pose.heading + pose.yaw_rate * dt, math.tau),
    )


def extrapolate(pose: VehiclePose, t: float) -> VehiclePose:
    """The pose at t, re-stamped, at `dead_reckoned`'s position and heading."""
    if t - pose.stamp <= 0.0:
        return pose.model_copy(update={"stamp": t})
    x, y, heading = dead_reckoned(pose, t)
    return pose.model_copy(update={"stamp": t, "x": x, "y": y, "heading": heading})


def _weight(a: VehiclePose, b: VehiclePose, t: float) -> float:
    """b's share at t, clamped to [0, 1]."""
    span = b.stamp - a.stamp
    return 0.0 if span <= 0.0 else min(max((t - a.stamp) / span, 0.0), 1.0)


def interpolated(a: VehiclePose, b: VehiclePose, t: float) -> VehicleState:
    """The state at t between a.stamp <= t <= b.stamp (the heading along the shorter arc), as
    numbers: `interpolate` without building a payload (the tracker's hot path: a payload's copy
    costs ~50 us on a cold frame, docs/latency.md)."""
    w = _weight(a, b, t)

    def mix(u: float, v: float) -> float:
        return u + w * (v - u)

    turn = math.remainder(b.heading - a.heading, math.tau)
    return VehicleState(
        t,
        mix(a.x, b.x),
        mix(a.y, b.y),
        math.remainder(a.heading + w * turn, math.tau),
        mix(a.speed, b.speed),
        mix(a.steering, b.steering),
        mix(a.yaw_rate, b.yaw_rate),
    )


def interpolate(a: VehiclePose, b: VehiclePose, t: float) -> VehiclePose:
    """The pose at t between a.stamp <= t <= b.stamp: `interpolated`'s numbers, with the seq of
    the nearer of the two."""
    s = interpolated(a, b, t)
    return a.model_copy(
        update={
            "stamp": t,
            "seq": b.seq if _weight(a, b, t) >= 0.5 else a.seq,
            "x": s.x,
            "y": s.y,
            "heading": s.heading,
            "speed": s.speed,
            "steering": s.steer,
            "yaw_rate": s.yaw_rate,
        }
    )


def pose_at(used: tuple[VehiclePose, ...], t: float) -> VehiclePose:
    """The pose at t from the one or two poses `PoseHistory.at` chose (so that a replay holding the
    same poses computes the same pose)."""
    return interpolate(used[0], used[1], t) if len(used) == 2 else extrapolate(used[0], t)


def state_at(used: tuple[VehiclePose, ...], t: float) -> VehicleState:
    """`pose_at`'s numbers, without the payload (the same values, to the bit)."""
    if len(used) == 2:
        return interpolated(used[0], used[1], t)
    p = used[0]
    x, y, heading = dead_reckoned(p, t)
    return VehicleState(t, x, y, heading, p.speed, p.steering, p.yaw_rate)


# A pose this much older than the newest kept is of a clock stepped back, not a reordering (poses
# come at 50 Hz; a reordered one is milliseconds late): the history starts anew with it.
CLOCK_STEP_S = 1.0


class PoseHistory:
    """The newest poses in stamp order (a pose older than the newest is inserted in place; one with
    the newest's stamp replaces it)."""

    def __init__(self, maxlen: int = 64) -> None:
        self._poses: deque[VehiclePose] = deque(maxlen=maxlen)

    def __len__(self) -> int:
        return len(self._poses)

    def add(self, pose: VehiclePose) -> None:
        if not self._poses or pose.stamp > self._poses[-1].stamp:
            self._poses.append(pose)
            return
        if pose.stamp < self._poses[-1].stamp - CLOCK_STEP_S:
            # Of a clock stepped back: the subscription's stamp guard forgets its last stamp and
            # admits the new clock's poses, and kept among the old ones they were older than every
            # pose of a full history and dropped (every detection then had no pose for the step)
            self._poses.clear()
            self._poses.append(pose)
            return
        stamps = [p.stamp for p in self._poses]
        i = bisect.bisect_left(stamps, pose.stamp)
        if i < len(stamps) and stamps[i] == pose.stamp:
            self._poses[i] = pose
            return
        if len(self._poses) == self._poses.maxlen:
            if i == 0:
                return  # older than every pose kept
            self._poses.popleft()
            i -= 1
        self._poses.insert(i, pose)

    def clear(self) -> None:
        self._poses.clear()

    def span(self) -> tuple[float, float] | None:
        """The oldest and the newest stamp held; None for none."""
        poses = self._poses
        return (poses[0].stamp, poses[-1].stamp) if poses else None

    def shift(self, dt: float) -> None:
        """Every pose's stamp by dt: the wall clock they were stamped on stepped (the reader's
        own, runtime/nodes/stamp_step.py). Kept as they were, a step back under CLOCK_STEP_S put
        the new clock's poses among the old ones, and a detection was placed between the two
        (0.4 m off at 1 m/s after a 0.4 s step: rejected by the filter's gate)."""
        self._poses = deque(
            (p.model_copy(update={"stamp": p.stamp + dt}) for p in self._poses), self._poses.maxlen
        )

    def at(self, t: float, max_age: float) -> tuple[VehiclePose, ...] | None:
        """The poses that give the pose at t (`pose_at`): the two around it, or the newest before
        it when t is past the newest; None if the nearest pose is more than max_age from t or t is
        before the oldest (a frame that cannot be placed)."""
        poses = self._poses
        if not poses or not math.isfinite(t):
            return None
        newest = poses[-1]
        if t >= newest.stamp:
            return (newest,) if t - newest.stamp <= max_age else None
        if t < poses[0].stamp:
            return None
        stamps = [p.stamp for p in poses]
        i = bisect.bisect_right(stamps, t)  # poses[i-1].stamp <= t < poses[i].stamp
        a, b = poses[i - 1], poses[i]
        if min(t - a.stamp, b.stamp - t) > max_age:
            return None
        return (a, b)


# The poses held follow their wall clock's steps from this much against the monotonic clock. On
# Linux slewing moves both clocks alike, so between two arrivals their offset moves only by the
# reads' skew: under 0.03 ms, or 2-8 ms for a thread preempted between its two reads (~1e-5 of the
# reads with both cores overloaded, none beyond 8.2 ms in 4.7e7). From stamp_step's
# MIN_WALL_STEP_S (0.1 s), the poses of a smaller step back stayed on the old clock and the new
# clock's, which the bus's stamp guard now admits (runtime/messages.py), fell among them: a frame
# was placed up to the step's motion off, and through six steps back of 0.09 s 45 ms apart, none
# of them followed, 0.54 m off at 1 m/s (docs/reliability.md "Wall clock steps").
FOLLOW_STEP_S = 0.01


class FramePlacer:
    """The vehicle's poses held, on this machine's wall clock, and the pose a frame is placed with:
    the one at the frame's instant on that clock (the caller's lock held around each call). The
    tracker places its detections with it, the perception node its clouds.

    When the clock steps (from FOLLOW_STEP_S), the poses held move with it (`PoseHistory.shift`),
    at the first pose or frame after the step: kept on the old clock, a step back put the new
    clock's poses among the old ones and a frame was placed between (0.53 m off after 0.15 s).
    A pose or a frame stamped before the step and arriving after it (in flight or stalled) is put
    on the new clock from the stamp's bounds (`WallClockWatch.lag_of`): a pose in flight across a
    step back of 0.05 s was held 0.05 s ahead, the newest, with the new clock's poses put below it.
    Which steps the bounds judge is the placer's mode:
    - every step, by default (no StampStep: the perception node); `place` places a frame.
    - `small_steps_only`: those under MIN_WALL_STEP_S, for a pose and for a frame; a larger one,
      a frame's, is judged by the caller's StampStep, which sees it (the tracker's `place_frame`,
      runtime/nodes/tracker.py: the bounds' lag from `lag_by_bounds`, the frame judged once,
      placed with both by `place_at`). Placed at its stamp, a detection across such a step had the
      pose the step's time off (0.12 m at 1 m/s after a 0.12 s step back: fused, the estimate
      0.22 m off; 0.4 m forward).
    """

    def __init__(self, max_age_s: float, *, small_steps_only: bool = False) -> None:
        self.poses = PoseHistory()
        self.max_age_s = max_age_s
        self.small_steps_only = small_steps_only
        # The clock the poses held are stamped on (the steps it saw: `WallClockWatch.small_steps_of`).
        self.watch = WallClockWatch(FOLLOW_STEP_S)

    def follow_clock(self, now: Arrival) -> float:
        """Onto now's clock: the poses held move by the step since the last call (from
        FOLLOW_STEP_S); that step, or 0.0. Again at the same `now`, 0.0."""
        step = self.watch.step(now)
        if step:  # the poses held are stamped on the old clock
            self.poses.shift(step)
        self.watch.mark(now)
        return step

    def _own_lag(self, bounds_lag: float) -> float:
        """The lag of a stamp made before the latest step, from its bounds' (`lag_by_bounds`): a
        step of any size by default (the perception node, which has no StampStep: a cloud in
        flight across a step of 0.5 s forward fell among the poses of 0.5 s before, 3.5 m wrong
        15 m off in a turn); `small_steps_only`, only under MIN_WALL_STEP_S (a larger one is the
        caller's StampStep's)."""
        return bounds_lag if not self.small_steps_only or abs(bounds_lag) < MIN_WALL_STEP_S else 0.0

    def lag_by_bounds(self, stamp: float, arrived: Arrival) -> float:
        """The clock followed to `arrived` (`follow_clock`; a frame may come first after a step),
        how far `stamp` lies behind it by its bounds (`WallClockWatch.lag_of`)."""
        self.follow_clock(arrived)
        return self.watch.lag_of(stamp, arrived)

    def add(self, pose: VehiclePose, arrived: Arrival) -> None:
        lag = self._own_lag(self.lag_by_bounds(pose.stamp, arrived))
        self.poses.add(pose.model_copy(update={"stamp": pose.stamp + lag}) if lag else pose)

    def place_at(
        self, stamp: float, bounds_lag: float, stamp_step_lag: float = 0.0
    ) -> tuple[tuple[VehiclePose, ...], VehicleState] | None:
        """The poses used and the vehicle's state at the frame's instant, stamp plus its lag: its
        bounds' (`lag_by_bounds`, read at its arrival) first, else StampStep's; None when no pose
        is within max_age_s of it (the frame cannot be placed). Its own bounds first: StampStep's
        lag is of the sum of the steps between two frames (two steps back of 0.09 s, a frame in
        flight across the second: placed 0.09 s off)."""
        t = stamp + (self._own_lag(bounds_lag) or stamp_step_lag)
        used = self.poses.at(t, self.max_age_s)
        return None if used is None else (used, state_at(used, t))

    def place(self, stamp: float, arrived: Arrival) -> tuple[tuple[VehiclePose, ...], VehicleState] | None:
        """`place_at` with the bounds read at `arrived`, for a placer whose bounds judge every step;
        a `small_steps_only` one's caller has the lag of a larger step, and passes it to `place_at`."""
        if self.small_steps_only:
            raise ValueError("a small_steps_only FramePlacer places with place_at and its caller's lag")
        return self.place_at(stamp, self.lag_by_bounds(stamp, arrived))
