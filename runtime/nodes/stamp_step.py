"""Tells a step of a stream's clock from a gap in it, by the monotonic time between arrivals.

Why: when the whole machine's wall clock steps (NTP or GPS setting it on the vehicle's one
computer), the lidar's frames keep coming at 10 Hz but their stamps jump by the step, and so do
the reader's clock and every other stamp: nothing is stale, yet a filter sees a frame older than
its belief (a step back) or a gap longer than its max_dt (forward) and starts a new track; with
the forecasts withheld until the predictor is warm again, the vehicle stood for ~1 s at every
step (docs/reliability.md "Wall clock steps"). The monotonic clock does not step: between two
frames the stamps advance by the monotonic time between their arrivals, give or take the
difference of their delivery latencies. What is beyond that is the step, to move the belief by.

A gap (frames lost, the target unseen) advances both alike: no step. A delivery stall shows as
the two frames' latency difference (up to ~0.5 s under load here), so a jump alone is a step only
beyond MIN_STEP_S, and only onto the reader's clock (the frame after it within MIN_STEP_S of the
wall clock at its arrival: a replay's stamps, hours old and sent faster or slower than recorded,
jump against the monotonic clock at every recorded gap without any clock stepping). Below that it
is a step when the reader's own wall clock moved as much (within AGREE_S) at that frame or one
frame apart (a frame stamped before the step may arrive after it; a sender may step a moment
before the reader): the stream and the reader on one machine's clock, as ntpd steps it from
128 ms and systemd-timesyncd from 0.4 s; the reader's own move is then the exact step. A frame
that shows such a jump back before the reader's own step is older than the track: the tracker
drops it (`behind_track`) rather than start a new track on it, and the next frame matches.

`wall_step` is the other side, for a node that holds what it received (the controller): how far
its own wall clock stepped since, against the monotonic one, so that what it holds can be
restamped onto the new clock instead of reading 3 s ahead of it (or behind) and stopping the
vehicle for a tick.
Pure: the arrival times are given.
"""

from __future__ import annotations

import math
from typing import NamedTuple

# Below this a stamp jump between two arrivals alone is not told apart from a delivery stall
# (0.3-0.5 s seen under load); the pose history's CLOCK_STEP_S (1 s) draws the same line.
MIN_STEP_S = 1.0
# The reader's own wall clock moving this much against the monotonic clock between two arrivals
# is a step: slewing moves it by at most 0.5 ms/s (ntpd) or 83 ms/s (chrony's ceiling), a few
# milliseconds between frames; over a long gap the slew itself, which the stamps then share.
MIN_WALL_STEP_S = 0.1
# A jump of the stamps and the reader's own step agree within this: consecutive frames' latencies
# differ by milliseconds, short of a stall.
AGREE_S = 0.1


class Arrival(NamedTuple):
    """When a frame arrived: on the monotonic clock, and on the wall clock its stamps are read
    against."""

    mono: float
    wall: float


def wall_step(since: Arrival, now: Arrival) -> float:
    """How far the wall clock stepped between two instants beyond the monotonic clock's advance
    (0.0 for less than MIN_WALL_STEP_S: slewing)."""
    step = (now.wall - now.mono) - (since.wall - since.mono)
    return step if abs(step) > MIN_WALL_STEP_S else 0.0


class WallClockWatch:
    """What a node holds, and the wall clock it was stamped on: `mark(now)` when something
    arrives, `step(now)` for how far the wall clock stepped since (`wall_step`; 0.0 for none, or
    nothing marked), after which the watch reads the new clock."""

    def __init__(self) -> None:
        self._since: Arrival | None = None

    def mark(self, now: Arrival) -> None:
        self._since = now

    def step(self, now: Arrival) -> float:
        since = self._since
        if since is None:
            return 0.0
        step = wall_step(since, now)
        if step:
            self._since = Arrival(since.mono, since.wall + step)
        return step


class StampStep:
    """`observe(stamp, arrival)` for each frame in arrival order: the step of the stamps' clock
    since the previous frame (0.0 for none)."""

    def __init__(self, min_step_s: float = MIN_STEP_S) -> None:
        if not (math.isfinite(min_step_s) and min_step_s > 0):
            raise ValueError(f"min_step_s must be a positive number, got {min_step_s!r}")
        self.min_step_s = min_step_s
        self.steps = 0  # steps seen
        self._last: tuple[float, Arrival] | None = None  # the previous frame's stamp and arrival
        # At the previous frame, unmatched: the reader's own step, and the stamps' jump.
        self._own = 0.0
        self._jump = 0.0

    def observe(self, stamp: float, arrival: Arrival) -> float:
        last, self._last = self._last, (stamp, arrival)
        if last is None:
            return 0.0
        jump = (stamp - last[0]) - (arrival.mono - last[1].mono)
        own = wall_step(last[1], arrival)
        # The reader's step and the stamps' jump at this frame, or one of them at the frame
        # before: a frame stamped before the step may arrive after it (the jump comes a frame
        # after the reader's step), and a sender may step before the reader (the jump a frame
        # before). `not ... >`: NaN is no step.
        for o, j in ((own, jump), (self._own, jump), (own, self._jump)):
            if o and abs(j) > MIN_WALL_STEP_S and abs(j - o) <= AGREE_S:
                self._own = self._jump = 0.0
                self.steps += 1
                return o
        self._own, self._jump = own, jump
        if not abs(jump) > self.min_step_s or not abs(arrival.wall - stamp) < self.min_step_s:
            return 0.0
        self._own = self._jump = 0.0
        self.steps += 1
        return jump

    def reset(self) -> None:
        self._last = None
        self._own = self._jump = 0.0
