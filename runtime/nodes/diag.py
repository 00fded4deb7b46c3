"""Diagnostics beside the contract keys: small JSON documents on ugv/<id>/diag/<node>/<what>.

Not validated payloads: they carry counters and latency records for the ground station and the
demo's summary, and nothing on the vehicle acts on them.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from collections.abc import Callable
from typing import Any

from runtime.messages import diag_key

log = logging.getLogger(__name__)


def put(session: Any, vehicle_id: str, node: str, what: str, doc: dict[str, Any]) -> None:
    session.put(diag_key(vehicle_id, node, what), json.dumps(doc))


def logged_at(n: int) -> bool:
    """Whether the n-th of a recurring event is logged: the 1st, 10th, 100th and every 1000th, so
    that a log shows it happening and how often without one line each."""
    return n in (1, 10, 100) or n % 1000 == 0


class PeriodicDoc:
    """A node's counters document on ugv/<id>/diag/<node>/<what>: at once, then every `period_s`,
    and once more on the way out (`put`). From a loop with other work, `tick` on each round (the
    MAVLink bridge's poll loop); from a thread with nothing else to do, `until` (the perception
    node's main thread).

    `make` builds the document when it goes out: cumulative counts, so a document lost on the way
    costs nothing and the ground station shows the newest it has (the last one stays after the
    node goes). Put whether anything happened or not: counters that stand still are news too (a
    MAVLink link on which everything is refused, a detector that gets no clouds). `clock` is
    monotonic: a wall clock stepped back would hold the next document back for the step.
    """

    def __init__(
        self,
        session: Any,
        vehicle_id: str,
        node: str,
        what: str,
        make: Callable[[], dict[str, Any]],
        *,
        period_s: float = 1.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.session = session
        self.key = diag_key(vehicle_id, node, what)
        self.make = make
        self.period_s = period_s
        self.clock = clock
        self._next = -math.inf  # the first tick puts

    def tick(self) -> bool:
        """Put the document if `period_s` has passed since the last one (the first tick does)."""
        now = self.clock()
        if now < self._next:
            return False
        self._next = now + self.period_s
        self.put()
        return True

    def until(self, stop: threading.Event) -> None:
        """Put the document at once and every `period_s` until `stop` is set."""
        self.put()
        while not stop.wait(self.period_s):
            self.put()

    def put(self) -> dict[str, Any]:
        """Put the document now (the last one, on the way out: the final counts); returns it."""
        doc = self.make()
        self.session.put(self.key, json.dumps(doc))
        return doc


def start_drop_reporter(stop: threading.Event, period_s: float = 1.0) -> threading.Thread:
    """Every `period_s`, put each running node's `drop_report()` on its `drops_key`
    (ugv/<id>/diag/<node>/drops, the key its queryable answers on); a daemon thread, ended by `stop`.

    The ground station's feed (`ugv monitor`, `ugv record`): it may only subscribe, and keeps the
    last document when the vehicle goes. The same document also answers queries on the same key,
    from the node itself, for `ugv chaos`'s exact counts (runtime/bus/node.py has the decision).
    """
    from runtime.bus.node import running_nodes

    def loop() -> None:
        while not stop.wait(period_s):
            for node in running_nodes():
                try:
                    node.session.put(node.drops_key, json.dumps(node.drop_report()))
                except Exception as exc:  # a closing session: the next round, or none, will do
                    log.debug("drop report of %s skipped: %s", node.name, exc)

    th = threading.Thread(target=loop, name="drop-reporter", daemon=True)
    th.start()
    return th
