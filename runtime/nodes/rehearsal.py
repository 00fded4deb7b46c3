"""Rehearsal: a node's hot path run on a twin just before its real input is due.

Why (docs/latency.md, "Rehearsal"): on these machines a code path run after tens of milliseconds
of other work costs two to four times its hot time: every interpreter path, numpy entry point,
numba kernel and piqp call pays again for its code, data and page translations. The hot-path
nodes run once per lidar frame, so every frame's work ran cold (the controller's tick ~0.8 ms,
~0.2-0.3 ms right after the same code ran). Each node can know that its input is about to come:
the lidar frame that starts a pipeline cycle reaches every node about a millisecond before its own
input does (the perception bridge and the tracker have to compute first). On that cue the node
runs its step on a *twin* (a second instance of its core, fed the inputs it already had), so that
the real step finds the code warm.

What keeps it harmless:
- the twin is a separate instance with its own memory (filter, solver, counters); its results are
  discarded and nothing of it is published; the node's real state is never touched;
- it runs in its own thread, at a SCHED_FIFO priority below the node's when the node is real-time
  (`control.rehearsal_priority`, 9 under the hot path's 10: only the hot path preempts it), under
  the default scheduler otherwise. Measured on two cores (docs/latency.md): at priority 1 the
  rehearsal was preempted by everything else (the simulated hardware at 5 included), ran long and
  more often still held the interpreter lock when the input came; at 9 the sensor-to-bridge time
  is unchanged (the frame has been sent when the cue arrives). With the tracker rehearsing too,
  three jobs share the two cores at a frame's arrival (the bridge's work, both rehearsals); the
  controller's then runs one priority lower, after the tracker's, whose input comes first;
- it starts at once: a cue is skipped when the real input has already come since it (late), or
  when the last rehearsal is less than `min_interval_s` old (a burst of cues cannot burn a core);
  a failing rehearsal is counted and logged at most once per interval, never raised. Starting
  later, to end closer to the input (the warmth fades within a millisecond of sleep), was
  measured and is worse: more rehearsals still run when the input comes, and the input's
  callback then shares the interpreter lock with the rest of the rehearsal.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable, Iterable
from types import TracebackType
from typing import Any, Self

log = logging.getLogger(__name__)

__all__ = ["FRAME_CUES", "Rehearsal"]

# The raw lidar frame, the perception bridge's input: it reaches every node about a millisecond
# before the bridge's detection has gone through the tracker. (With clouds, a cue's subscriber
# makes zenoh deliver each cloud to that node too: one more loopback copy per frame, unread.)
FRAME_CUES = ("sensor/detections", "sensor/points")


class Rehearsal:
    """Runs `act` in its own thread after each `cue()`; `served()` marks the real input's arrival.

    `act` must only touch the twin and pure functions (decoding, encoding without a put); it
    returns False when it had nothing to rehearse on (counted apart from the runs). `act=None`:
    the node does not rehearse (`control.rehearse`); every method is then a no-op and no thread
    runs, so a node calls them the same way either way.
    """

    def __init__(
        self,
        name: str,
        act: Callable[[], bool | None] | None,
        *,
        min_interval_s: float = 0.02,
        priority: int = 9,
    ) -> None:
        if not 1 <= priority <= 98:
            raise ValueError(f"a rehearsal's SCHED_FIFO priority must be within 1..98, got {priority}")
        self.name = name
        self.priority = priority
        self._act = act
        self.min_interval_s = min_interval_s
        self._cue = threading.Event()
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._served = 0  # real inputs served so far
        self._cued_at = 0  # the value of _served when the pending cue came
        self._last_start = -1e9
        self._last_log = -1e9
        self._own_priority: int | None = None  # the SCHED_FIFO priority this thread last set itself
        self.runs = 0
        self.skipped = {"late": 0, "too_soon": 0, "nothing": 0}
        self.last_cue = 0.0  # time.time() of the last cue
        self.errors = 0
        self.last_end = 0.0  # time.time() of the last rehearsal's end (the real step's span reports it)
        self.last_ms = 0.0
        self._thread: threading.Thread | None = None
        if act is not None:
            self._thread = threading.Thread(target=self._loop, name=f"rehearsal-{name}", daemon=True)
            self._thread.start()

    @property
    def enabled(self) -> bool:
        return self._thread is not None

    def cue_on(self, node: Any, shorts: Iterable[str]) -> None:
        """Cue this rehearsal on every sample of these keys of `node` (runtime.bus.Node.cue)."""
        if self.enabled:
            for short in shorts:
                node.cue(short, self.cue)

    # -- from zenoh's callback threads: cheap, never raise -------------------------------------

    def cue(self, *_: object) -> None:
        """Real input is on its way (a raw sample's arrival; its content is never read)."""
        now = time.time()
        with self._lock:
            self._cued_at = self._served
            self.last_cue = now
        self._cue.set()

    def served(self) -> None:
        """The real input arrived: a cue from before it is stale."""
        with self._lock:
            self._served += 1

    def span_fields(self, t_in: float) -> dict[str, float]:
        """For the real step's span (docs/latency.md): how long before its input (`t_in`, wall
        time) the last rehearsal ended and its cue came, and how long the rehearsal took."""
        if not self.enabled:
            return {}
        return {
            "rehearsed_ms_ago": (t_in - self.last_end) * 1e3,
            "cued_ms_ago": (t_in - self.last_cue) * 1e3,
            "rehearsal_ms": self.last_ms,
        }

    # -- the rehearsal thread -------------------------------------------------------------------

    def _loop(self) -> None:
        while not self._stop.is_set():
            if not self._cue.wait(0.5):
                continue
            self._cue.clear()
            if self._stop.is_set():
                return
            with self._lock:
                late = self._served != self._cued_at
            now = time.monotonic()
            if late:
                self.skipped["late"] += 1
                continue
            if now - self._last_start < self.min_interval_s:
                self.skipped["too_soon"] += 1
                continue
            self._last_start = now
            self._below_the_hot_path()
            t0 = time.perf_counter()
            assert self._act is not None
            try:
                rehearsed = self._act()
            except Exception:
                self.errors += 1
                if now - self._last_log >= 5.0:
                    self._last_log = now
                    log.warning("rehearsal %s failed (%d so far)", self.name, self.errors, exc_info=True)
                continue
            if rehearsed is False:  # nothing to rehearse on yet (no input so far, a shadow spare)
                self.skipped["nothing"] += 1
                continue
            elapsed = time.perf_counter() - t0
            self.last_ms = elapsed * 1e3
            self.last_end = time.time()
            self.runs += 1

    def _below_the_hot_path(self) -> None:
        """SCHED_FIFO `priority` (below the node's), if the node is real-time. Checked at every run:
        the node turns real-time after this thread started (a promoted spare only on promotion),
        and that moves every thread of the process, this one included."""
        if not hasattr(os, "sched_getscheduler"):
            return
        try:
            if os.sched_getscheduler(0) != os.SCHED_FIFO:
                return
            prio = os.sched_getparam(0).sched_priority
            if prio != self._own_priority:
                own = max(1, min(self.priority, prio - 1))
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(own))
                self._own_priority = own
        except OSError:
            pass  # best effort: the rehearsal is correct at any priority

    def stats(self) -> dict[str, object]:
        return {"runs": self.runs, "skipped": dict(self.skipped), "errors": self.errors}

    def close(self) -> None:
        if self._thread is None or self._stop.is_set():
            return
        self._stop.set()
        self._cue.set()
        if self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        log.info("rehearsal %s: %s", self.name, self.stats())

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
