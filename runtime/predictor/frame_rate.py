"""The lidar's frame rate against the rate the predictors were tuned at.

The predictors count their windows in estimates, one per lidar frame (`prediction.history_len`,
bt_blend's members, ATP's N_L, ...), and the shipped counts were tuned at the scenario's 10 Hz. On
a lidar at another rate the same counts span another time: at 20 Hz bt_blend's 10 s line is a 5 s
line and its backtest reaches half as far back, and every forecast comes from windows it was not
tuned for, with nothing to show for it. The tracker measures the rate (the median interval
between consecutive frames over the newest WINDOW frames: a dropped frame, a late one or a step of
the clock moves one interval, not the median) and says so once when it leaves
`prediction.frame_rate_hz` by more than `prediction.frame_rate_tolerance`, and once when it comes
back; `departures` counts the first (diag/tracker/stats). docs/predictors.md says how to scale the
windows to another rate.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

WINDOW = 50  # frames: 5 s at 10 Hz
EVERY = 10  # frames between two judgements: the median is not computed on every frame


def departs(rate_hz: float, expected_hz: float, tolerance: float) -> bool:
    """Whether `rate_hz` lies outside `expected_hz` by more than the fraction `tolerance`."""
    return abs(rate_hz / expected_hz - 1.0) > tolerance


def departure_message(rate_hz: float, expected_hz: float, where: str) -> str:
    """What a departure means, for a log line or a bench's warning; `where`: the tracker file."""
    return (
        f"the lidar's frames come at {rate_hz:.1f} Hz, but the predictors' windows (counted in frames) were "
        f"tuned at {expected_hz:g} Hz (prediction.frame_rate_hz in {where}): every forecast spans "
        f"{expected_hz / rate_hz:.2g}x the time it was tuned for; scale prediction.history_len and the "
        "windows to this rate and retune (docs/predictors.md), then set frame_rate_hz"
    )


def scenario_rate_warning(rate_hz: float, expected_hz: float, tolerance: float, where: str) -> str | None:
    """A lockstep bench's warning for a scenario whose lidar (`lidar.rate_hz`) departs from the
    predictors' tuned rate, or None: the bench runs, and its figures are of windows off their tuning."""
    if not departs(rate_hz, expected_hz, tolerance):
        return None
    return "scenario lidar.rate_hz: " + departure_message(rate_hz, expected_hz, where)


@dataclass(frozen=True)
class RateChange:
    departed: bool  # True: the rate left the band; False: it came back into it
    rate_hz: float


class FrameRateWatch:
    """Frame stamps in, a RateChange out when the measured rate leaves or re-enters the band."""

    def __init__(
        self, expected_hz: float, tolerance: float, window: int = WINDOW, every: int = EVERY
    ) -> None:
        if not (expected_hz > 0 and 0 < tolerance < 1 and window >= 2 and every >= 1):
            raise ValueError(
                f"bad frame-rate watch: {expected_hz} Hz, tolerance {tolerance}, window {window}"
            )
        self.expected_hz, self.tolerance, self.every = expected_hz, tolerance, every
        self._stamps: deque[float] = deque(maxlen=window + 1)
        self._since = 0
        self.rate_hz: float | None = None  # the last judgement's; None before the first
        self.departed = False
        self.departures = 0

    def add(self, stamp: float) -> RateChange | None:
        if not math.isfinite(stamp):
            return None
        self._stamps.append(stamp)
        self._since += 1
        if self._since < self.every or len(self._stamps) < (self._stamps.maxlen or 0):
            return None
        self._since = 0
        gaps = np.diff(np.fromiter(self._stamps, dtype=float))
        gaps = gaps[gaps > 0.0]  # a repeated or reordered stamp is no interval
        if gaps.size < len(self._stamps) // 2:
            return None
        self.rate_hz = 1.0 / float(np.median(gaps))
        off = departs(self.rate_hz, self.expected_hz, self.tolerance)
        if off == self.departed:
            return None
        self.departed = off
        self.departures += off
        return RateChange(off, self.rate_hz)
