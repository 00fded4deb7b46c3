"""When the controller ticks: phase-locked to prediction arrivals, 20 Hz on average (docs/latency.md).

A fixed 20 Hz clock beside a 10 Hz lidar whose frames come 100 +- 15 ms apart gives every other
command a detection up to one lidar period old, and a prediction waits up to one period for the
next tick. The phase-locked rule instead:

1. arrival: a new prediction is used at once (one tick as soon as it arrives);
2. follow-ups: then n - 1 more ticks at the detection's stamp + k * period - lead, k = 1..n-1,
   where n = round(frame period / period) and the frame period is the median interval of the last
   `window` prediction stamps (so 2 ticks per frame for a 10 Hz lidar and a 50 ms period, hence
   20 Hz on average whatever the frame jitter). `lead` (a few ms) starts a follow-up that much
   early, so that its CAN frame, one tick and one hop later, carries a detection about one period
   old rather than one period plus the controller's own latency;
3. coast: when the next prediction is late, the controller waits for it up to `coast_after`
   periods after the last tick (the usual lidar jitter is far less), then ticks every period on
   the newest data it has, so the node's stale-input watchdog keeps running and the CAN side
   keeps receiving commands (a gap of at most `coast_after` periods, well inside the ECU's 0.2 s).

A follow-up is never less than `min_gap` periods after the previous tick, nor an arrival tick
less than `min_gap` periods after the previous one (a burst of predictions cannot burst
commands), nor more than `coast_after` periods after it (a prediction stamped ahead of the
clock, which the bus admits by up to 0.25 s, put its follow-ups 0.25 s out). A frame has at most
MAX_FOLLOW_UPS follow-ups (a stamp jump of 1e4 s made its median frame period and queued 2e5).
`fixed` mode is the plain clock: a tick every period, prediction arrivals ignored.

A clock step the caller sees (the controller node, by its monotonic clock) moves every time the
schedule holds (`shift`), so that it keeps its phase and frame period through it. Unseen, a clock
stepped back (NTP) is a new start: a `now` more than `coast_after` periods before the last
tick, or a prediction stamped that much before the newest, drops the schedule's memory. Kept,
the next tick was due at the old clock's time (100 s back: no tick for 100 s) and every new
prediction was older than the last one seen. A smaller step back is not told from jitter here:
it delays the next tick by the step (0.15 s back: 0.18 s between two commands, beside the ECU's
0.2 s timeout), which is why the node shifts the schedule.

A pure core: explicit float times (any clock, the same for stamps and arrivals), no I/O, no threads.
"""

from __future__ import annotations

import itertools
import math
from collections import deque
from collections.abc import Sequence
from typing import Literal

TickMode = Literal["phase_locked", "fixed"]
MAX_FOLLOW_UPS = 20  # follow-up ticks of one frame: a 1 s frame period at 20 Hz
TickReason = Literal["arrival", "follow", "coast", "clock"]


class TickSchedule:
    """`next_tick()` says when and why the controller ticks next; `ticked()` records that it did."""

    def __init__(
        self,
        period: float,
        mode: TickMode = "phase_locked",
        *,
        coast_after: float = 2.0,
        min_gap: float = 0.25,
        window: int = 15,
        lead: float = 0.0,
    ) -> None:
        if not (math.isfinite(period) and period > 0):
            raise ValueError(f"period must be a positive number of seconds, got {period!r}")
        if mode not in ("phase_locked", "fixed"):
            raise ValueError(f"unknown tick mode {mode!r}; known: phase_locked, fixed")
        if not coast_after >= 1.0:
            raise ValueError(f"coast_after must be at least 1 period, got {coast_after!r}")
        if not 0.0 <= min_gap <= 1.0:
            raise ValueError(f"min_gap must be within [0, 1] periods, got {min_gap!r}")
        if not 0.0 <= lead <= 0.25 * period:
            raise ValueError(f"lead must be within [0, period / 4], got {lead!r}")
        self.period = period
        self.lead = lead
        self.mode = mode
        self.coast_after = coast_after
        self.min_gap = min_gap
        self._stamps: deque[float] = deque(maxlen=max(2, window + 1))
        self._last_tick: float | None = None
        self._arrival: float | None = None  # a prediction waiting for its arrival tick
        self._follow: deque[float] = deque()
        self._coasting = False

    # -- inputs ----------------------------------------------------------------------------------

    def on_prediction(self, stamp: float, arrival: float) -> None:
        """A new prediction made from the detection stamped `stamp` arrived at `arrival`."""
        if self.mode == "fixed" or not (math.isfinite(stamp) and math.isfinite(arrival)):
            return
        if self._stamps and stamp < self._stamps[-1] - self.coast_after * self.period:
            self._forget()  # the clock was stepped back: the stamps no longer compare
        if self._stamps and stamp <= self._stamps[-1]:
            return  # not newer than the last one: nothing new to act on
        self._stamps.append(stamp)
        self._arrival = arrival
        n = min(self.ticks_per_frame(), MAX_FOLLOW_UPS)
        # From the detection's stamp, or the arrival if that is earlier: a stamp ahead of our clock
        # (a sensor's clock a little ahead: the bus admits 0.25 s) would put them out of reach
        base = min(stamp, arrival)
        self._follow = deque(base + k * self.period - self.lead for k in range(1, n))
        self._coasting = False

    def shift(self, dt: float) -> None:
        """The clock of every time held moved by dt (a wall clock step the caller measured): they
        move with it, so the next tick is due when it was, not `dt` later or earlier."""
        if not math.isfinite(dt) or dt == 0.0:
            return
        self._stamps = deque((s + dt for s in self._stamps), maxlen=self._stamps.maxlen)
        self._follow = deque(f + dt for f in self._follow)
        if self._last_tick is not None:
            self._last_tick += dt
        if self._arrival is not None:
            self._arrival += dt

    def _forget(self) -> None:
        self._stamps.clear()
        self._last_tick = self._arrival = None
        self._follow.clear()
        self._coasting = False

    def ticked(self, at: float, reason: TickReason) -> None:
        """The controller ticked at `at` for `reason` (the one `next_tick` gave)."""
        self._last_tick = at
        if reason == "arrival":
            self._arrival = None
        elif reason == "follow" and self._follow:
            self._follow.popleft()
        elif reason == "coast":
            self._coasting = True

    # -- outputs ---------------------------------------------------------------------------------

    def frame_period(self) -> float | None:
        """The median interval of the recent prediction stamps (None before two)."""
        if len(self._stamps) < 2:
            return None
        s = list(self._stamps)
        gaps = sorted(b - a for a, b in itertools.pairwise(s))
        m = len(gaps)
        return gaps[m // 2] if m % 2 else 0.5 * (gaps[m // 2 - 1] + gaps[m // 2])

    def ticks_per_frame(self) -> int:
        """n of the rule: round(frame period / period), at least 1 (1 before the period is known)."""
        fp = self.frame_period()
        return 1 if fp is None else max(1, round(fp / self.period))

    def next_tick(self, now: float) -> tuple[float, TickReason]:
        """The time of the next tick (maybe already past: tick at once) and its reason."""
        last = self._last_tick
        if last is not None and now < last - self.coast_after * self.period:
            self._forget()  # the clock was stepped back: a new start
            last = None
        if last is None:
            # A prediction that came first after a new start is this tick's: reported as "clock",
            # its arrival stayed pending and it was ticked again min_gap later.
            return now, ("clock" if self._arrival is None else "arrival")
        gap = self.min_gap * self.period
        if self.mode == "fixed":
            due = last + self.period
            # Fell behind by more than a period (a pause): restart the clock, do not burst.
            return (now, "clock") if now - due > self.period else (due, "clock")
        if self._arrival is not None:
            return max(self._arrival, last + gap), "arrival"
        if self._follow:
            return max(min(self._follow[0], last + self.coast_after * self.period), last + gap), "follow"
        return last + (self.period if self._coasting else self.coast_after * self.period), "coast"


def simulate_ticks(
    schedule: TickSchedule, stamps: Sequence[float], arrivals: Sequence[float], until: float
) -> tuple[list[float], list[TickReason], list[float | None]]:
    """Drive `schedule` on simulated time as the controller node does: prediction k (of the
    detection stamped stamps[k]) arrives at arrivals[k]; ticks happen when due.

    Returns the tick times, their reasons and the stamp of the newest detection at each tick.
    """
    now, newest, i = 0.0, None, 0
    ticks: list[float] = []
    reasons: list[TickReason] = []
    used: list[float | None] = []
    while now < until:
        due, reason = schedule.next_tick(now)
        if i < len(arrivals) and arrivals[i] <= max(due, now):
            now = float(arrivals[i])
            schedule.on_prediction(float(stamps[i]), now)
            newest = float(stamps[i])
            i += 1
            continue
        now = max(due, now)
        schedule.ticked(now, reason)
        ticks.append(now)
        reasons.append(reason)
        used.append(newest)
    return ticks, reasons, used
