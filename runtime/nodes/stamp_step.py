"""Tells a step of a stream's clock from a gap in it, by the monotonic time between arrivals.

Why: when the whole machine's wall clock steps (NTP or GPS setting it on the vehicle's one
computer), the lidar's frames keep coming at 10 Hz but their stamps jump by the step, and so do
the reader's clock and every other stamp: nothing is stale, yet a filter sees a frame older than
its belief (a step back) or a gap longer than its max_dt (forward) and starts a new track; with
the forecasts withheld until the predictor is warm again, the vehicle stood for ~1 s at every
step (docs/reliability.md "Wall clock steps"). The monotonic clock does not step: between two
frames the stamps advance by the monotonic time between their arrivals, give or take the
difference of their delivery latencies. What is beyond that is the step, to move the belief by.

A step is the reader's own: its wall clock moving against the monotonic one between two arrivals
(`wall_step`, exact), which the stamps then show, the stream and the reader on one machine's
clock. A jump of the stamps alone is never one: a gap (frames lost, the target unseen) advances
both alike, and a delivery stall shows as the latency difference of two frames, which the
perception bridge's one-slot mailbox makes as large as the stall (a frame out 1.2 s late, the
backlog replaced by the newest: the stamps 1.2 s ahead of the monotonic time, taken for a step
forward, moved the belief 1.2 s on and the track was lost). Nor is a replay's jump (hours-old
stamps sent faster or slower than recorded), nor a sender's clock stepping away from the reader's.

Which frames are on the new clock: a frame stamped before the step may arrive after it (in
flight, or stalled), and shows no jump. The reader's step waits (`pending`) until every frame
stamped before it has come (`settle_s`, a stall) for the stamps to show it. Each frame meanwhile
is judged by the delivery latency it would have had on either clock beyond the least-delayed of
the last second's frames (a latency not much below that, LEAN_S, nor beyond a stall, STALL_S,
and the frame not before the previous one: frames come in stamp order): on time on one clock
(within LEAN_S), of that one; late on both, of the one a misjudgement costs least on, a frame
dropped as older than the track (back, the old clock; forward, the new); if neither fits, of
none. A frame of the old clock is placed by `lag`: how far its stamp is behind the reader's
clock, to place it among poses held on the new one. A stall at the step then no longer hides it
(0.4 s forward with the next frame 0.3 s late: matched to 0.1 s at that frame or the next, it
was missed, the belief a step off and a new track), nor do two frames in flight. A frame late by
about the step is not told by arrival times from one on time on the other clock (docs).
A sender may step a moment before the reader (processes that read one offset file, the bench):
the jump then comes a frame before the reader's step and matches it there. Such a frame forward
is from the reader's future by its jump (`early`: the tracker drops it, so that what it holds is
all of the old clock when the step comes, not moved by the step twice; back, older than the
track, it drops it as `behind_track`).

`wall_step` is the other side, for a node that holds what it received (the controller): how far
its own wall clock stepped since, against the monotonic one, so that what it holds can be
restamped onto the new clock instead of reading 3 s ahead of it (or behind) and stopping the
vehicle for a tick.
Pure: the arrival times are given; `read_clocks` is how every node reads them.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable
from typing import NamedTuple

# A frame this much older than the track is of another track or another clock, not a late frame
# (late frames: 0.3-0.5 s under load); the pose history's CLOCK_STEP_S (1 s) draws the same line.
MIN_STEP_S = 1.0
# The reader's own wall clock moving this much against the monotonic clock between two arrivals
# is a step StampStep follows. On Linux slewing (ntpd, chrony, adjtimex) moves the monotonic clock
# with the wall clock, so their offset moves only by a step (ntpd's, from 128 ms down to its
# threshold; chrony's makestep; a manual date) or by a read's skew (a thread preempted between its
# two reads: 2-8 ms, pose_history's FOLLOW_STEP_S). Why not from less: StampStep tells the frames of
# the new clock by their latencies, within LEAN_S, and misjudged them for steps of 0.05 s and less.
# Smaller steps are followed from the stamps' bounds instead (`WallClockWatch.lag_of`): the poses
# held (runtime/nodes/pose_history.py) and with them the tracker's belief (`SmallSteps`).
MIN_WALL_STEP_S = 0.1
# A jump of the stamps and the reader's own step agree within this, a frame apart: consecutive
# frames' latencies differ by milliseconds, short of a stall.
AGREE_S = 0.1
# The longest delivery stall told apart from a step (0.3-0.5 s seen under load), and the most a
# step waits for the stamps to show it (frames in flight or stalled across it arrive by then).
STALL_S = 0.5
SETTLE_S = STALL_S
# How much faster than the least-delayed recent frame a frame may have been delivered, and how
# late it may be and still be on time: latency jitter between unstalled frames is milliseconds.
LEAN_S = 0.05
# Stamps in arrival order may tie to this, not go back (rounding of epoch seconds).
ORDER_SLACK_S = 1e-3
# Latencies are judged against the least of the last this many frames' (1 s at 10 Hz): the last
# frame before a step may itself have come late, at the tail of a burst after a stall (0.1 s late,
# a step of 0.6 s back was missed and the track lost).
FLOOR_FRAMES = 10


class Arrival(NamedTuple):
    """When a frame arrived: on the monotonic clock, and on the wall clock its stamps are read
    against."""

    mono: float
    wall: float


# A pair of reads whose monotonic reads lie further apart than this is read again (`read_clocks`).
READ_SPAN_S = 1e-3


def read_clocks(
    mono: Callable[[], float] = time.monotonic, wall: Callable[[], float] = time.time, tries: int = 3
) -> Arrival:
    """Both clocks at one instant, as every node reads an arrival: the wall clock read between two
    monotonic reads, again when those lie more than READ_SPAN_S apart; the monotonic time is their
    midpoint, so the pair's skew is under half that (0.5 ms). Why: a thread preempted between two
    reads back to back sees the clocks as far apart as it waited (2-8 ms on overloaded cores, ~1e-5
    of the reads), which the poses held and the tracker's belief follow as a step from
    FOLLOW_STEP_S (10 ms, runtime/nodes/pose_history.py) and the controller restamps from: with a
    12 ms preemption a pose was held 12 ms early and the frame placed with it 12 mm off at 1 m/s,
    the belief moved there and back (docs/reliability.md "Wall clock steps")."""
    m0 = w = m1 = 0.0
    for _ in range(tries):
        m0 = mono()
        w = wall()
        m1 = mono()
        if m1 - m0 <= READ_SPAN_S:
            break
    return Arrival(0.5 * (m0 + m1), w)


def wall_step(since: Arrival, now: Arrival, min_step_s: float = MIN_WALL_STEP_S) -> float:
    """How far the wall clock stepped between two instants beyond the monotonic clock's advance
    (0.0 for no more than `min_step_s`, and for a clock that reads NaN)."""
    step = (now.wall - now.mono) - (since.wall - since.mono)
    return step if abs(step) > min_step_s else 0.0


class SmallSteps(NamedTuple):
    """How far a WallClockWatch has seen the wall clock step in steps under MIN_WALL_STEP_S, which
    StampStep does not see (their sum since the watch began): on the clock a stamp was made on,
    and at the read it arrived at (`WallClockWatch.small_steps_of`)."""

    stamp: float = 0.0
    arrival: float = 0.0


class WallClockWatch:
    """What a node holds, and the wall clock it was stamped on: `mark(now)` when something
    arrives, `step(now)` for how far the wall clock stepped since (as `wall_step`, from
    `min_step_s`; 0.0 for none, or nothing marked), after which the watch reads the new clock;
    `lag_of(stamp, now)` for a stamp made on the clock before the latest step; `small_steps_of`
    for the sum of the steps under MIN_WALL_STEP_S seen, on a stamp's clock."""

    def __init__(self, min_step_s: float = MIN_WALL_STEP_S) -> None:
        self.min_step_s = min_step_s
        self._since: Arrival | None = None
        # The latest step: a read before it (the mark), the read that saw it, the step.
        self._latest: tuple[Arrival, Arrival, float] | None = None
        self._small_steps = 0.0  # the sum of the steps seen under MIN_WALL_STEP_S

    def mark(self, now: Arrival) -> None:
        self._since = now

    def step(self, now: Arrival) -> float:
        since = self._since
        if since is None:
            return 0.0
        step = wall_step(since, now, self.min_step_s)
        if not step:
            return 0.0
        self._latest = (since, now, step)
        self._since = Arrival(since.mono, since.wall + step)
        if abs(step) < MIN_WALL_STEP_S:
            self._small_steps += step
        return step

    def lag_of(self, stamp: float, now: Arrival) -> float:
        """How far `stamp`, a sender's on this machine's clock arriving at `now`, lies behind now's
        clock: the latest step if it was made on the clock before that step (in flight across it,
        or stalled), else 0.0. Its instant on now's clock is stamp + lag (StampStep's `lag`).

        From bounds, not latencies: a stamp of the clock before the step was made before the read
        that saw it, so it is no later than that read on that clock (after.wall - step); one of the
        new clock was made after the read before the step and before it arrived, within
        [before.wall + step, now.wall] (ORDER_SLACK_S either side: rounding). Of the old clock if
        within its bound and outside the new clock's: a step back larger than the stamp's latency
        puts it in now's future, a step forward larger than the time from the read before it puts
        it before the new clock's first stamp. Within both, the new clock: misjudged by at most the
        step, which is then no larger than that latency or that time (a pose or a frame apart)."""
        if self._latest is None:
            return 0.0
        before, after, step = self._latest
        on_old = stamp <= after.wall - step
        on_new = before.wall + step - ORDER_SLACK_S <= stamp <= now.wall + ORDER_SLACK_S
        return step if on_old and not on_new else 0.0

    def small_steps_of(self, stamp: float, now: Arrival, lag: float | None = None) -> SmallSteps:
        """The sum of the steps under MIN_WALL_STEP_S seen, at `now` and on the clock `stamp` was
        made on: without the latest step if that is one and the stamp is of the clock before it
        (`lag_of`, as the FramePlacer judges it; `lag`: that, if the caller has it). A reader
        holding times on the stamps' clock (the tracker's belief) follows these steps by the
        difference, and feeds StampStep the stamp and the read less them: each step is then
        followed once, by this watch or by StampStep."""
        if lag is None:
            lag = self.lag_of(stamp, now)
        small = self._small_steps
        return SmallSteps(small - lag if abs(lag) < MIN_WALL_STEP_S else small, small)


class _Pending(NamedTuple):
    """The reader's own step the stamps have not shown yet."""

    step: float
    stamp: float  # the last frame before it: its stamp and arrival
    mono: float
    since: float  # the monotonic time it was seen


class Verdict(NamedTuple):
    """What observing a frame gives (`StampStep.judge`): the step, the frame's `lag` and `early`,
    and the state after it."""

    step: float
    lag: float
    early: bool
    pending: _Pending | None  # after the frame
    jump: float  # to remember, unmatched
    before: bool = False  # the step came a frame before (a sender first): that frame is of the new clock


class StampStep:
    """`observe(stamp, arrival)` for each frame in arrival order: the step of the stamps' clock
    since the previous frame (0.0 for none); after it `lag` (the frame's stamp is that far behind
    the reader's clock, stamped before its step: its instant on the reader's clock is stamp + lag)
    and `early` (the frame jumped ahead of the reader by a step the reader has not made yet).
    `judge(stamp, arrival)`: what observing the frame would give, observing nothing (pure);
    `lag_of(stamp, arrival)`: its `lag`."""

    def __init__(self, settle_s: float = SETTLE_S) -> None:
        if not (math.isfinite(settle_s) and settle_s > 0):
            raise ValueError(f"settle_s must be a positive number, got {settle_s!r}")
        self.settle_s = settle_s
        self.steps = 0  # steps seen
        self.lag = 0.0
        self.early = False
        self._last: tuple[float, Arrival] | None = None  # the previous frame's stamp and arrival
        self._jump = 0.0  # the previous frame's jump, unmatched
        self._pending: _Pending | None = None
        # stamp - arrival.mono of the last frames on the clock the stamps were last known on: the
        # largest is the least-delayed frame's
        self._offsets: deque[float] = deque(maxlen=FLOOR_FRAMES)

    def observe(self, stamp: float, arrival: Arrival, verdict: Verdict | None = None) -> float:
        """`verdict`: `judge(stamp, arrival)`'s, if the caller judged the frame already with nothing
        observed since (the tracker, which judges each frame once to place it)."""
        v = self.judge(stamp, arrival) if verdict is None else verdict
        step, self.lag, self.early, self._pending, self._jump = v.step, v.lag, v.early, v.pending, v.jump
        self._last = (stamp, arrival)
        if step:
            self.steps += 1
            # onto the new clock; a sender's early frame, the newest, was on it already
            old = list(self._offsets)[:-1] if v.before else list(self._offsets)
            moved = [o + step for o in old] + list(self._offsets)[len(old) :]
            self._offsets = deque(moved, maxlen=FLOOR_FRAMES)
        offset = stamp - arrival.mono
        # the clock of the frames kept (a stamp not a number would be every later frame's floor)
        if (step or self._pending is None or self.lag) and math.isfinite(offset):
            self._offsets.append(offset)
        return step

    def lag_of(self, stamp: float, arrival: Arrival) -> float:
        return self.judge(stamp, arrival).lag

    def judge(self, stamp: float, arrival: Arrival) -> Verdict:
        """What observing the frame gives; pure."""
        last = self._last
        if last is None:
            return Verdict(0.0, 0.0, False, None, 0.0)
        jump = (stamp - last[0]) - (arrival.mono - last[1].mono)
        own = wall_step(last[1], arrival)
        pending = self._pending
        if own and pending is not None and self._late(pending, arrival):
            pending = None  # a new step: the last one's frames are all in
        if own and pending is None:
            # A sender that stepped a moment before the reader: the jump came a frame before.
            # `not ... >`: NaN is no step.
            if abs(self._jump) > MIN_WALL_STEP_S and abs(self._jump - own) <= AGREE_S:
                return Verdict(own, 0.0, False, None, 0.0, before=True)
            pending = _Pending(own, last[0], last[1].mono, arrival.mono)
        elif own:
            pending = pending._replace(step=pending.step + own)  # stepped again before the stamps did
        if pending is not None:
            p = pending.step
            if not abs(p) > MIN_WALL_STEP_S:
                return Verdict(0.0, 0.0, False, None, 0.0)  # stepped back where it was
            # Its latency beyond the least of the last frames', if of the new clock or the old;
            # None where its instant would come before the previous frame's (frames come in
            # order), or for the old clock once a frame stamped on it would have arrived.
            floor = max(self._offsets, default=pending.stamp - pending.mono)
            shown = (stamp - arrival.mono) - floor
            late = self._late(pending, arrival)
            on_new = p - shown if stamp - p >= last[0] - ORDER_SLACK_S else None
            on_old = -shown if stamp >= last[0] - ORDER_SLACK_S and not late else None
            new = _likelier(on_new, on_old, p > 0, wide=last[1].mono == pending.mono)
            if new:
                return Verdict(p, 0.0, False, None, 0.0)
            if new is None and late:
                return Verdict(0.0, 0.0, False, None, 0.0)  # the stamps did not follow: another clock's
            return Verdict(0.0, p if new is False else 0.0, False, pending, 0.0)
        # Ahead of the reader by its jump: its sender stepped forward first (no stall makes a
        # frame younger than zero on one clock; a burst after one, from a sender a few ms ahead,
        # is as many ms in the future, not LEAN_S).
        early = MIN_WALL_STEP_S < jump < math.inf and stamp - arrival.wall >= max(jump - AGREE_S, LEAN_S)
        return Verdict(0.0, 0.0, early, None, jump)

    def _late(self, pending: _Pending, arrival: Arrival) -> bool:
        """Past the time by which every frame stamped before the step has arrived."""
        return not arrival.mono - pending.since <= self.settle_s

    def reset(self) -> None:
        self._last = None
        self._jump = 0.0
        self._pending = None
        self._offsets.clear()
        self.lag = 0.0
        self.early = False


def _likelier(on_new: float | None, on_old: float | None, forward: bool, wide: bool) -> bool | None:
    """True for the new clock, False for the old, None for neither, from the frame's latency
    beyond the least recent one's on each (None: not on that clock). On time on one (within
    LEAN_S): that one. Else the one a misjudgement costs least on, if its latency is plausible
    (not much below the least, at most a stall): back, the old (a frame of the new clock taken for
    one of the old is older than the track, dropped); forward, the new (one of the old taken for
    the new is older than the moved track, dropped); else the other. `wide` (the successor of the
    last frame before the step): within a stall either way if neither fits, that frame may have
    been the late one."""
    for v, is_new in ((on_old, False), (on_new, True)):
        if v is not None and abs(v) <= LEAN_S:
            return is_new
    order = ((on_new, True), (on_old, False)) if forward else ((on_old, False), (on_new, True))
    for floor in (-LEAN_S, -STALL_S) if wide else (-LEAN_S,):
        for v, is_new in order:
            if v is not None and floor <= v <= STALL_S:
                return is_new
    return None
