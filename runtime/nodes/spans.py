"""Stage timing inside a node: perf_counter spans of one event, published beside the contract keys.

A `Spans` is started when a node's callback receives an event; `mark(name)` closes the span since
the previous mark. `doc()` gives the wall time the event entered the node (`t_in`, time.time(), so
that the hop from the previous node can be measured across processes on the same clock) and every
span in ms. Nodes publish them on diag/<node>/spans after their hot-path put, so the timing costs the
pipeline nothing but the perf_counter calls (SpanBuffer batches them); `ugv demo` turns these into
the per-stage table of summary.json (runtime/latency.py).
"""

from __future__ import annotations

import threading
import time
from typing import Any

from runtime.nodes import diag


class Spans:
    """Consecutive spans of one event, in ms, from perf_counter (monotonic, sub-microsecond)."""

    __slots__ = ("_last", "_t0", "ms", "t_in")

    def __init__(self, t_in: float | None = None) -> None:
        self._t0 = self._last = time.perf_counter()
        self.t_in = time.time() if t_in is None else t_in
        self.ms: dict[str, float] = {}

    def mark(self, name: str) -> float:
        """Close the span `name` (since the previous mark); returns its length in ms."""
        now = time.perf_counter()
        ms = (now - self._last) * 1e3
        self.ms[name] = ms
        self._last = now
        return ms

    def wall_now(self) -> float:
        """The wall time of the latest mark (t_in plus the perf_counter time since)."""
        return self.t_in + (self._last - self._t0)

    def doc(self, **extra: Any) -> dict[str, Any]:
        spans = {f"{k}_ms": v for k, v in self.ms.items()}
        return {"t_in": self.t_in, "t_out": self.wall_now(), **spans, **extra}


class SpanBuffer:
    """Span documents of one node, published in batches on diag/<node>/spans as {"spans": [...]}.

    Batched (about once a second, from the node's own idle moments) rather than one put per event:
    a put right after the hot-path put would compete with the next node for the two cores and the
    router just when the pipeline's next stage runs.
    """

    def __init__(self, session: Any, vehicle_id: str, node: str, *, interval_s: float = 1.0) -> None:
        self._session = session
        self._vehicle_id = vehicle_id
        self._node = node
        self.interval_s = interval_s
        self._docs: list[dict[str, Any]] = []
        self._lock = threading.Lock()
        self._last_flush = time.monotonic()

    def add(self, doc: dict[str, Any]) -> None:
        with self._lock:
            self._docs.append(doc)

    def due(self) -> bool:
        return time.monotonic() - self._last_flush >= self.interval_s

    def flush(self) -> None:
        with self._lock:
            docs, self._docs = self._docs, []
        self._last_flush = time.monotonic()
        if docs:
            diag.put(self._session, self._vehicle_id, self._node, "spans", {"spans": docs})
