"""The forecast history of one track: the newest estimates a predictor is handed, frame by frame.

The tracker node (runtime/nodes/tracker.py) and the lockstep closed loop (runtime/sim/closed_loop.py)
keep it the same way, through this one class, so that a rule added to one is the other's too:

- a new track (the estimator's status "init": after rejections in a row far from its estimate, or
  a gap longer than its max_dt) starts it anew: the old estimates are of another object, and
  fitted across the jump they put a target standing still 2 km away;
- after a re-anchoring (a gated filter that drifted off its own target re-initialised on it, the
  track kept: runtime/estimator/kalman.py) the estimates of the drifted frames are replaced by the
  detections the filter turned away meanwhile (`Reanchoring.rewrite`): fitted, those estimates put
  the next forecasts' ends 0.3-0.9 m off (session 22);
- then the frame's estimate is appended, and `last_taken` is the stamp of the newest frame whose
  detection the estimator took (status "updated", a re-anchoring's too, or "init");
- the frame's forecast (`forecast`): on a frame whose detection is the `MIN_REJECTIONS`-th (2) or
  later rejected since the last one taken, it is fitted to the history before that detection
  taken. A gated filter that took an outlier runs ahead of its target and turns away the good
  detections after it until it re-anchors; fitted to the estimates it published meanwhile, those
  frames' forecasts ended 0.5-0.97 m off and drove the vehicle. Fitted without them (the update
  that may have taken the outlier included), the forecast is the track's from before it. From the
  second rejection because a lone one is most often an outlier turned away by a filter still on
  its target: refitted there, the forecast only lost the newest update (with 5 % outliers on the
  tuning seeds, RMS up 2 %, seeds 1-5's worst max 0.429 -> 0.514 m). docs/estimators.md "The
  forecast on a rejected frame" has the figures.

Both callers withhold a forecast whose newest detection taken is older than
`tracking.forecast_max_lost_s` (`lost_s`): the node publishes none, the lockstep loop hands its
controller a forecast that is not ok (it brakes on one), as the node's controller stops on the
silence.

Pure: no I/O, no clock; stamps are the frames' own, float seconds.
"""

from __future__ import annotations

import math
from typing import Protocol

import numpy as np

from runtime.predictor.base import Forecast, History, TrajectoryPredictor

# The statuses whose frame's detection the estimator took (runtime/estimator/base.py `Estimate`).
TAKEN_STATUSES = ("updated", "init")
# The rejections since the last detection taken from which a frame's forecast leaves out the
# estimates from that detection on (module docstring).
MIN_REJECTIONS = 2


class Rewrite(Protocol):
    """What a re-anchoring says of the history (runtime.estimator.kalman.Reanchoring): the track's
    stamps t (N,) and positions xy (N, 2), oldest first, with its drifted entries replaced."""

    def rewrite(self, t: np.ndarray, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...


class ForecastHistory:
    """The newest `maxlen` (stamp, position) estimates of the track, as arrays.

    Why twice the length is allocated: the node's hot path appends every frame, and with the spare
    half an append is a write, not a rebuild of the arrays; once in `maxlen` appends the newest
    `maxlen - 1` move to the front. `arrays()` and `history()` return copies (a predictor may keep
    what it is given).

    A re-anchoring's rewrite sees the newest `maxlen` only, in both callers: where it drops frames
    (those without a detection in the drifted stretch) from a longer track, the predictor's window
    is short of them until as many frames more have come. Until session 23 the lockstep loop kept
    the whole track and refilled the window from older estimates (seeds 1001-1008 with the dropout
    shift: 3 of 2866 windows 1-2 entries shorter now; the tracking figures and `bench paper`
    unchanged: the shipped predictor does not read a window's oldest entries).
    """

    def __init__(self, maxlen: int) -> None:
        if maxlen < 1:
            raise ValueError(f"maxlen must be at least 1, not {maxlen}")
        self.maxlen = maxlen
        self._t = np.empty(2 * maxlen)
        self._xy = np.empty((2 * maxlen, 2))
        self._end = 0
        self.last_taken: float | None = None  # the stamp of the newest frame whose detection was taken
        self.rejections = 0  # detections rejected since then
        self.newest_rejected = False  # whether the newest frame's detection was rejected

    def __len__(self) -> int:
        return min(self._end, self.maxlen)

    def add(self, stamp: float, position: np.ndarray, status: str, reanchoring: Rewrite | None) -> None:
        """A frame's estimate of the track (module docstring): `status` the estimator's,
        `reanchoring` the re-anchoring its step made (None: it made none)."""
        if status == "init":
            self.clear()
        elif reanchoring is not None:
            self.replace(*reanchoring.rewrite(*self.arrays()))
        self.append(stamp, position)
        if status in TAKEN_STATUSES:
            self.last_taken = stamp
            self.rejections = 0
        self.newest_rejected = status == "rejected"
        self.rejections += self.newest_rejected

    def append(self, stamp: float, position: np.ndarray) -> None:
        if self._end == self._t.size:  # full: keep the newest maxlen - 1 at the front
            keep = self.maxlen - 1
            self._t[:keep] = self._t[self._end - keep : self._end]
            self._xy[:keep] = self._xy[self._end - keep : self._end]
            self._end = keep
        self._t[self._end] = stamp
        self._xy[self._end] = position
        self._end += 1

    def clear(self) -> None:
        """Forget the track: its estimates, the newest detection taken, the rejections since."""
        self._end = 0
        self.last_taken = None
        self.rejections = 0
        self.newest_rejected = False

    def replace(self, stamps: np.ndarray, positions: np.ndarray) -> None:
        """Every entry anew, oldest first (the newest `maxlen` kept); `last_taken` stays."""
        n = min(len(stamps), self.maxlen)
        self._t[:n] = stamps[len(stamps) - n :]
        self._xy[:n] = positions[len(stamps) - n :]
        self._end = n

    def shift(self, dt: float) -> None:
        """Every stamp by dt, `last_taken` too (the frames' clock stepped: the track carries on)."""
        self._t[: self._end] += dt
        if self.last_taken is not None:
            self.last_taken += dt

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """Copies of the newest `maxlen` stamps (N,) and positions (N, 2), oldest first."""
        start = max(0, self._end - self.maxlen)
        return self._t[start : self._end].copy(), self._xy[start : self._end].copy()

    def lost_s(self, stamp: float) -> float:
        """Seconds from the newest detection taken to `stamp` (inf: none taken on this track)."""
        return stamp - self.last_taken if self.last_taken is not None else math.inf

    def history(self) -> History:
        """The predictor's input (`arrays()` as a History)."""
        return History(*self.arrays())

    def fitted_span(self) -> int:
        """How many of `arrays()`' oldest entries the newest frame's forecast is fitted to: those
        before the last detection taken when the frame's detection was the `MIN_REJECTIONS`-th or
        later rejected since; all of them otherwise, and when none would be left."""
        n = len(self)
        if not self.newest_rejected or self.rejections < MIN_REJECTIONS or self.last_taken is None:
            return n
        start = max(0, self._end - self.maxlen)
        kept = int(np.searchsorted(self._t[start : self._end], self.last_taken, side="left"))
        return kept if kept > 0 else n

    def forecast(self, predictor: TrajectoryPredictor, query_t: np.ndarray) -> Forecast:
        """The newest frame's forecast at `query_t` (module docstring): `predictor` on the
        `fitted_span` oldest entries, or on all of them when that forecast is not ok (too few left
        for the predictor: a forecast on the drifted estimates beats none, which stops the vehicle)."""
        t, xy = self.arrays()
        n = self.fitted_span()
        if n < t.shape[0]:
            shorter = predictor.predict(History(t[:n], xy[:n]), query_t)
            if shorter.ok:
                return shorter
        return predictor.predict(History(t, xy), query_t)
