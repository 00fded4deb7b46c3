"""runtime/predictor/history.py: the forecast history the tracker node and the lockstep loop share.

Until session 23 each kept its own copy (the node's `_History` in runtime/nodes/tracker.py, the
lockstep loop's lists `hist_t`, `hist_xy` in runtime/sim/closed_loop.py `run_tracking`). Both are
restated below as they were at fc8fa70, and random sequences of frames are checked against them
bit for bit.
"""

from __future__ import annotations

import numpy as np
import pytest

from runtime.estimator.kalman import Reanchoring
from runtime.predictor.base import Forecast, History
from runtime.predictor.history import MIN_REJECTIONS, ForecastHistory

# A valid estimate's statuses ("waiting" is not valid: neither caller adds it), updates the likeliest
STATUSES = ("init", "updated", "updated", "updated", "predicted", "rejected")


class OldNodeHistory:
    """runtime/nodes/tracker.py's `_History` at fc8fa70, verbatim but for the name."""

    def __init__(self, maxlen: int) -> None:
        self.maxlen = maxlen
        self._t = np.empty(2 * maxlen)
        self._xy = np.empty((2 * maxlen, 2))
        self._end = 0

    def __len__(self) -> int:
        return min(self._end, self.maxlen)

    def append(self, stamp: float, position: np.ndarray) -> None:
        if self._end == self._t.size:
            keep = self.maxlen - 1
            self._t[:keep] = self._t[self._end - keep : self._end]
            self._xy[:keep] = self._xy[self._end - keep : self._end]
            self._end = keep
        self._t[self._end] = stamp
        self._xy[self._end] = position
        self._end += 1

    def clear(self) -> None:
        self._end = 0

    def replace(self, stamps: np.ndarray, positions: np.ndarray) -> None:
        n = min(len(stamps), self.maxlen)
        self._t[:n] = stamps[len(stamps) - n :]
        self._xy[:n] = positions[len(stamps) - n :]
        self._end = n

    def shift(self, dt: float) -> None:
        self._t[: self._end] += dt

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        start = max(0, self._end - self.maxlen)
        return self._t[start : self._end].copy(), self._xy[start : self._end].copy()


class OldNode:
    """TrackerCore.step_prediction_first's history and last_taken at fc8fa70 (a valid estimate)."""

    def __init__(self, maxlen: int) -> None:
        self.history = OldNodeHistory(maxlen)
        self.last_taken: float | None = None

    def add(self, stamp, position, status, reanchoring) -> None:
        if status == "init":
            self.history.clear()
        elif reanchoring is not None:
            self.history.replace(*reanchoring.rewrite(*self.history.arrays()))
        self.history.append(stamp, position)
        if status in ("updated", "init"):
            self.last_taken = stamp

    def handed(self) -> History:
        return History(*self.history.arrays())


class OldLockstep:
    """run_tracking's lists at fc8fa70 (a valid estimate) and the History it handed the predictor."""

    def __init__(self, history_len: int) -> None:
        self.history_len = history_len
        self.hist_t: list[float] = []
        self.hist_xy: list[np.ndarray] = []

    def add(self, stamp, position, status, reanchoring) -> None:
        hist_t, hist_xy = self.hist_t, self.hist_xy
        if status == "init":
            hist_t.clear()
            hist_xy.clear()
        elif reanchoring is not None:
            old_xy = np.asarray(hist_xy).reshape(-1, 2)
            t_new, xy_new = reanchoring.rewrite(np.asarray(hist_t), old_xy)
            hist_t[:], hist_xy[:] = t_new.tolist(), list(xy_new)
        hist_t.append(stamp)
        hist_xy.append(position)

    def handed(self) -> History:
        lo = max(0, len(self.hist_t) - self.history_len)
        return History(np.asarray(self.hist_t[lo:]), np.asarray(self.hist_xy[lo:]))


def _same(a: History, b: History) -> None:
    assert a.t.dtype == b.t.dtype and a.xy.dtype == b.xy.dtype
    assert a.t.shape == b.t.shape and a.xy.shape == b.xy.shape
    np.testing.assert_array_equal(a.t, b.t, strict=True)
    np.testing.assert_array_equal(a.xy, b.xy, strict=True)


def _frames(rng: np.random.Generator, n: int, stamps: list[float], clock: list[float]):
    """Random frames of a track: (stamp, position, status, reanchoring), the stamps from clock[0]
    on (the caller moves it with a clock step), `stamps` the track's. A re-anchoring says the belief
    drifted after one of the recent stamps and brings 0-4 detections after it (the real one's
    k = max_rejections - 1, with frames without a detection among them dropped)."""
    for _ in range(n):
        clock[0] += float(rng.uniform(0.05, 0.15))
        t = clock[0]
        position = rng.standard_normal(2) * 10.0
        status = STATUSES[int(rng.integers(len(STATUSES)))]
        reanchoring = None
        if status == "updated" and stamps and rng.random() < 0.15:
            back = int(rng.integers(0, min(len(stamps), 12)))
            since = stamps[len(stamps) - 1 - back]
            after = [s for s in stamps if s > since]
            k = int(rng.integers(0, min(len(after), 4) + 1))
            chosen = sorted(rng.choice(len(after), size=k, replace=False)) if k else []
            rt = np.array([after[i] for i in chosen])
            reanchoring = Reanchoring(since, rt, rng.standard_normal((k, 2)).reshape(k, 2))
        stamps.append(t)
        if status == "init":
            stamps[:] = [t]
        yield t, position, status, reanchoring


@pytest.mark.parametrize("maxlen", [1, 2, 5, 20, 150])
@pytest.mark.parametrize("seed", range(4))
def test_the_nodes_history_is_the_old_nodes_frame_for_frame(maxlen, seed):
    """The node's rule (the newest maxlen kept): the History handed to the predictor and last_taken
    equal the old `_History` and TrackerCore's, bit for bit, through new tracks, re-anchorings
    and clock steps."""
    rng = np.random.default_rng([seed, maxlen])
    new, old = ForecastHistory(maxlen), OldNode(maxlen)
    stamps: list[float] = []
    clock = [100.0]
    for stamp, position, status, reanchoring in _frames(rng, 40 * maxlen + 60, stamps, clock):
        new.add(stamp, position, status, reanchoring)
        old.add(stamp, position, status, reanchoring)
        _same(new.history(), old.handed())
        assert len(new) == len(old.history)
        assert new.last_taken == old.last_taken
        if rng.random() < 0.03:  # the frames' clock stepped (TrackerCore.shift_clock)
            dt = float(rng.uniform(-5.0, 5.0))
            new.shift(dt)
            old.history.shift(dt)
            old.last_taken = None if old.last_taken is None else old.last_taken + dt
            stamps[:] = [s + dt for s in stamps]
            clock[0] += dt
            _same(new.history(), old.handed())
            assert new.last_taken == old.last_taken


@pytest.mark.parametrize("history_len", [2, 5, 20, 150])
@pytest.mark.parametrize("seed", range(4))
def test_on_tracks_no_longer_than_history_len_the_lockstep_history_is_the_old_loops(history_len, seed):
    """The old lockstep lists kept the whole track; on a track that never outgrows history_len
    nothing was ever left out of their window, and the History handed to the predictor is theirs,
    bit for bit, through new tracks and re-anchorings."""
    rng = np.random.default_rng([seed, history_len, 1])
    new, old = ForecastHistory(history_len), OldLockstep(history_len)
    stamps: list[float] = []
    clock = [100.0]
    for stamp, position, status, reanchoring in _frames(rng, 20 * history_len + 60, stamps, clock):
        if len(old.hist_t) >= history_len and status != "init":
            status, reanchoring = "init", None  # a new track before this one outgrows the window
            stamps[:] = [stamp]
        new.add(stamp, position, status, reanchoring)
        old.add(stamp, position, status, reanchoring)
        _same(new.history(), old.handed())


@pytest.mark.parametrize("maxlen", [1, 2, 5, 150])
def test_random_appends_replaces_shifts_and_clears_match_the_old_history(maxlen):
    """The primitives against the old `_History`, in random order."""
    rng = np.random.default_rng(maxlen)
    new, old = ForecastHistory(maxlen), OldNodeHistory(maxlen)
    for _ in range(50 * maxlen + 100):
        op = rng.random()
        if op < 0.8:
            stamp, position = float(rng.uniform(0, 100)), rng.standard_normal(2)
            new.append(stamp, position)
            old.append(stamp, position)
        elif op < 0.9:
            n = int(rng.integers(0, 2 * maxlen + 3))
            stamps, positions = np.sort(rng.uniform(0, 100, n)), rng.standard_normal((n, 2))
            new.replace(stamps, positions)
            old.replace(stamps, positions)
        elif op < 0.97:
            dt = float(rng.normal())
            new.shift(dt)
            old.shift(dt)
        else:
            new.clear()
            old.clear()
        assert len(new) == len(old)
        for a, b in zip(new.arrays(), old.arrays(), strict=True):
            np.testing.assert_array_equal(a, b, strict=True)


def test_a_rewrite_that_drops_frames_from_a_longer_track_leaves_the_window_short():
    """Where the old lockstep lists differed from the node (both now keep the node's rule): a
    re-anchoring on a track longer than maxlen whose drifted stretch held frames without a detection
    (dropped by the rewrite). The old lists, keeping the whole track, refilled the window from older
    estimates; kept to maxlen, it is short of them until as many frames more have come."""
    maxlen = 5
    new, old = ForecastHistory(maxlen), OldLockstep(maxlen)
    for k in range(8):
        for h in (new, old):
            h.add(float(k), np.array([k, 0.0]), "init" if k == 0 else "updated", None)
    # Drifted after stamp 4: frames 5 and 6 without a detection, frame 7's rejected; re-anchored at 8
    again = Reanchoring(4.0, np.array([7.0]), np.array([[7.0, 0.1]]))
    for h in (new, old):
        h.add(8.0, np.array([8.0, 0.0]), "updated", again)
    assert new.arrays()[0].tolist() == [3.0, 4.0, 7.0, 8.0]  # frames 5 and 6 gone, nothing before 3
    assert old.handed().t.tolist() == [2.0, 3.0, 4.0, 7.0, 8.0]
    assert new.arrays()[1][2].tolist() == old.handed().xy[3].tolist() == [7.0, 0.1]  # the detection
    for h in (new, old):
        h.add(9.0, np.array([9.0, 0.0]), "updated", None)
    _same(new.history(), old.handed())  # full again: the same


def test_last_taken_is_the_newest_detection_taken_and_moves_with_the_clock():
    h = ForecastHistory(10)
    assert h.last_taken is None
    h.add(1.0, np.zeros(2), "init", None)
    h.add(1.1, np.zeros(2), "updated", None)
    h.add(1.2, np.zeros(2), "predicted", None)
    h.add(1.3, np.zeros(2), "rejected", None)
    assert h.last_taken == 1.1 and len(h) == 4
    h.add(1.4, np.zeros(2), "updated", Reanchoring(1.1, np.array([1.3]), np.zeros((1, 2))))
    assert h.last_taken == 1.4  # a re-anchoring takes its frame's detection
    assert h.arrays()[0].tolist() == [1.0, 1.1, 1.3, 1.4]
    h.shift(-0.5)
    assert h.last_taken == pytest.approx(0.9) and h.arrays()[0][0] == pytest.approx(0.5)
    h.replace(np.array([2.0]), np.zeros((1, 2)))
    assert h.last_taken == pytest.approx(0.9)  # a rewrite is of the estimates, not of what was taken
    h.add(2.1, np.ones(2), "init", None)  # a new track
    assert h.last_taken == 2.1 and h.arrays()[0].tolist() == [2.1]
    h.clear()  # the estimator reset (a divergence)
    assert h.last_taken is None and len(h) == 0
    assert h.history().t.shape == (0,) and h.history().xy.shape == (0, 2)


def test_what_the_predictor_is_handed_is_a_copy():
    h = ForecastHistory(3)
    for k in range(5):
        h.append(float(k), np.array([k, -k], dtype=float))
    handed = h.history()
    handed.t[:] = -1.0
    handed.xy[:] = -1.0
    t, xy = h.arrays()
    assert t.tolist() == [2.0, 3.0, 4.0] and xy[:, 0].tolist() == [2.0, 3.0, 4.0]
    t[:] = 0.0
    assert h.arrays()[0].tolist() == [2.0, 3.0, 4.0]


def test_an_append_writes_into_the_arrays_it_has():
    """The node's hot path: appending to the newest maxlen reuses the two arrays allocated at twice
    that length (a move to the front once in maxlen appends), however long the track."""
    h = ForecastHistory(150)
    buffers = (h._t, h._xy)
    for k in range(10_000):
        h.append(0.1 * k, np.array([k, 0.0]))
    assert h._t is buffers[0] and h._xy is buffers[1] and h._t.size == 300
    assert h.arrays()[0][0] == pytest.approx(0.1 * (10_000 - 150))


def test_maxlen_must_be_positive():
    with pytest.raises(ValueError, match="maxlen"):
        ForecastHistory(0)


class _Recording:
    """A predictor that records how many entries it is given; not ok below `min_points`."""

    def __init__(self, min_points: int = 2) -> None:
        self.min_points = min_points
        self.given: list[int] = []

    def predict(self, history: History, query_t: np.ndarray) -> Forecast:
        self.given.append(len(history))
        xy = np.repeat(history.xy[-1:], query_t.size, axis=0)
        return Forecast(query_t, xy, ok=len(history) >= self.min_points)


def _track(statuses: list[str], maxlen: int = 20) -> ForecastHistory:
    h = ForecastHistory(maxlen)
    for k, status in enumerate(statuses):
        h.add(0.1 * k, np.array([0.1 * k, 0.0]), status, None)
    return h


def test_the_rejections_restart_at_a_detection_taken_and_a_frame_without_one_leaves_them():
    h = ForecastHistory(20)
    counts = []
    for k, status in enumerate(["init", "rejected", "predicted", "rejected", "updated", "rejected", "init"]):
        h.add(0.1 * k, np.zeros(2), status, None)
        counts.append(h.rejections)
    assert counts == [0, 1, 1, 2, 0, 1, 0]
    h.add(0.7, np.zeros(2), "rejected", None)
    h.clear()
    assert h.rejections == 0 and not h.newest_rejected


def test_only_a_second_rejection_on_leaves_out_the_estimates_from_the_last_detection_taken():
    assert MIN_REJECTIONS == 2
    taken = ["init", *["updated"] * 6]  # frames 0-6, the last detection taken at frame 6
    assert _track([*taken, "rejected"]).fitted_span() == 8  # a lone rejection: all of it
    assert _track([*taken, "rejected", "predicted", "rejected"]).fitted_span() == 6  # frames 0-5
    assert _track([*taken, "rejected", "rejected", "rejected"]).fitted_span() == 6
    # the newest frame not a rejection: all of it, whatever came before
    assert _track([*taken, "rejected", "rejected", "predicted"]).fitted_span() == 10
    assert _track([*taken, "rejected", "rejected", "updated"]).fitted_span() == 10
    # nothing before the last detection taken (the track's first): all of it
    assert _track(["init", "rejected", "rejected"]).fitted_span() == 3
    # the window's oldest entries gone: counted within the window
    h = _track([*taken, "rejected", "rejected"], maxlen=5)
    assert h.fitted_span() == 2 and h.arrays()[0][:2].tolist() == pytest.approx([0.4, 0.5])


def test_the_forecast_falls_back_to_the_whole_history_when_the_shorter_one_is_not_ok():
    statuses = ["init", *["updated"] * 6, "rejected", "rejected"]
    query = 0.9 + np.arange(3) * 0.1
    predictor = _Recording()
    fc = _track(statuses).forecast(predictor, query)
    assert predictor.given == [6] and fc.ok and fc.xy[0, 0] == pytest.approx(0.5)
    predictor = _Recording(min_points=7)
    fc = _track(statuses).forecast(predictor, query)
    assert predictor.given == [6, 9] and fc.ok and fc.xy[0, 0] == pytest.approx(0.8)
    predictor = _Recording()
    _track(["init", "updated", "updated"]).forecast(predictor, query)
    assert predictor.given == [3]


def test_lost_s_counts_from_the_newest_detection_taken():
    h = ForecastHistory(10)
    assert h.lost_s(5.0) == float("inf")  # nothing taken on this track
    h.add(1.0, np.zeros(2), "init", None)
    h.add(1.1, np.zeros(2), "predicted", None)
    h.add(1.2, np.zeros(2), "rejected", None)
    assert h.lost_s(1.2) == pytest.approx(0.2)
    h.shift(10.0)  # a clock step moves the newest detection taken with the frames
    assert h.lost_s(11.2) == pytest.approx(0.2)
    h.clear()
    assert h.lost_s(11.3) == float("inf")
