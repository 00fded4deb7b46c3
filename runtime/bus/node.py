"""The node base: a named participant of one vehicle, alive exactly for its `with` block.

    stop = threading.Event()
    with open_session(config) as session, Node("estimator", vehicle_id, session) as node:
        estimates = node.publisher("target/estimate")
        node.subscribe("perception/detection", on_detection, max_age_s=0.5)
        run_until_stopped(stop)          # SIGTERM / SIGINT set `stop`

- Liveliness: the node holds a token at ugv/<id>/health/<name> from `__enter__` to `__exit__`
  (and zenoh drops it when the process dies, as its TCP link closes).
- Publishing: `publisher(short).put(msg)` numbers the payload (seq), encodes and puts it.
- Receiving: `subscribe(short, callback)` decodes, validates and stamp-checks every sample in
  zenoh's callback thread. A bad payload is counted per key and reason, logged at most once per
  `log_interval_s` per key, and never reaches the callback; nothing raises into zenoh.
- Counters: `drop_report()` is the one source of the diag/<name>/drops document, `{"dropped":
  {short: {reason: n}}, "delivered": {short: n}}` on `drops_key`. Two transports carry it, since
  neither serves both consumers: this node answers queries on the key (exact counts at the moment
  asked, what `ugv chaos` needs before and after a fuzz run; a put is up to a period old and
  carries no time), and `ugv node`'s reporter (runtime/nodes/diag.py) puts it every second for the
  ground station, which may not query (its access control allows subscriptions only,
  deploy/zenoh/vehicle-router.json5), records what it receives, and shows the last document when
  the vehicle goes away. docs/bus.md, "Counters".
"""

from __future__ import annotations

import json
import logging
import signal
import threading
import time
import weakref
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from types import FrameType, TracebackType
from typing import Any, Generic, Self, TypeVar

import zenoh

from runtime.bus.session import BusError
from runtime.messages import (
    MAX_PAYLOAD_BYTES,
    Payload,
    PayloadRejected,
    StampGuard,
    decode,
    diag_key,
    encode,
    health_key,
    key_for,
    spec_of,
)

__all__ = [
    "Node",
    "RateLimitedLog",
    "Subscription",
    "TypedPublisher",
    "handle_stop_signals",
    "run_until_stopped",
    "running_nodes",
]

log = logging.getLogger(__name__)

P = TypeVar("P", bound=Payload)

# The node's own drop reasons (listed in runtime.messages.REASONS with the payload ones).
REASON_DELETE = "delete"  # a DELETE sample on a data key: nobody deletes our keys
REASON_CALLBACK = "callback_error"  # a valid payload whose consumer raised


class RateLimitedLog:
    """At most one record per `interval_s` per key; the next one says how many were suppressed."""

    def __init__(
        self,
        logger: logging.Logger,
        interval_s: float = 5.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._logger = logger
        self.interval_s = interval_s
        self._clock = clock
        self._last: dict[str, float] = {}
        self._suppressed: Counter[str] = Counter()
        self._lock = threading.Lock()

    def warning(self, key: str, msg: str, *, exc_info: bool = False) -> bool:
        """Log `msg` unless `key` was logged within the interval; True if it was logged."""
        now = self._clock()
        with self._lock:
            last = self._last.get(key)
            if last is not None and now - last < self.interval_s:
                self._suppressed[key] += 1
                return False
            self._last[key] = now
            suppressed = self._suppressed.pop(key, 0)
        suffix = f" ({suppressed} more suppressed in the last {self.interval_s:g} s)" if suppressed else ""
        self._logger.warning("%s%s", msg, suffix, exc_info=exc_info)
        return True


class TypedPublisher(Generic[P]):
    """Puts payloads of one key's model, numbering them 0, 1, 2... (the `seq` field)."""

    def __init__(self, session: zenoh.Session, key: str, short: str, model: type[P]) -> None:
        self.key = key
        self.short = short
        self.model = model
        # Congestion control stays DROP (zenoh's default): a stalled subscriber (a SIGSTOPped
        # node) must never block a publisher, nor the router forwarding to everyone else.
        # Not `express`: an express message takes a whole batch slot of the link's queue (two
        # by default), so a burst overflows it and is dropped; batched, a burst of small
        # payloads shares one batch. zenoh batches only while the link is busy, so an idle
        # link sends at once either way.
        self._pub = session.declare_publisher(key, encoding=zenoh.Encoding.APPLICATION_JSON)
        self._seq = 0
        self._lock = threading.Lock()

    @property
    def next_seq(self) -> int:
        return self._seq

    def put(self, msg: P, **updates: Any) -> P:
        """Publish `msg` with the next seq; returns the payload as sent (with its seq).

        `updates`: fields to replace in the same copy that sets the seq (e.g. the bridge's
        `sent` stamp): one copy per put instead of two. Not validated again, like the seq.
        A payload built with this publisher's `next_seq` and no updates is sent as it is: the
        copy costs as much as the encoding on a cold frame (docs/latency.md), and the hot path's
        producers build their payloads with it.
        """
        with self._lock:  # seq order == put order, even with several producer threads
            if not updates and isinstance(msg, self.model) and msg.seq == self._seq:
                sent, data = msg, encode(msg)
            else:
                sent, data = self._encoded(msg, updates)
            try:
                self._pub.put(data)
            except zenoh.ZError as exc:
                raise BusError(f"{self.key}: put failed: {exc}") from exc
            self._seq += 1
        return sent

    def rehearse(self, msg: P, **updates: Any) -> bytes:
        """What `put` does to `msg` before zenoh's put (the copy and the encoding), and nothing
        else: no seq consumed, nothing sent (runtime/nodes/rehearsal.py)."""
        return self._encoded(msg, updates)[1]

    def _encoded(self, msg: P, updates: dict[str, Any]) -> tuple[P, bytes]:
        """The payload with the next seq and `updates`, and its bytes."""
        if not isinstance(msg, self.model):
            raise TypeError(f"{self.short} carries {self.model.__name__}, not {type(msg).__name__}")
        sent = msg.model_copy(update={**updates, "seq": self._seq})
        return sent, encode(sent)

    def matched(self) -> bool:
        """True when at least one subscriber matches (useful to wait for before a burst)."""
        return bool(self._pub.matching_status.matching)

    def wait_matched(self, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while not self.matched():
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.005)
        return True

    def close(self) -> None:
        self._pub.undeclare()


class Subscription(Generic[P]):
    """One validated subscription; created by `Node.subscribe`."""

    def __init__(
        self,
        node: Node,
        short: str,
        callback: Callable[[P], Any],
        guard: StampGuard | None,
    ) -> None:
        self.short = short
        self.key = node.key(short)
        self._node = node
        self._callback = callback
        self.guard = guard
        self._open = True
        # The bytes of the last payload delivered: a rehearsal decodes them again (pure).
        self.last_payload: bytes | None = None
        # A Python callback makes this a "background" subscriber in zenoh-python 1.x: dropping
        # the object does not undeclare it, so close() must.
        self._sub = node.session.declare_subscriber(self.key, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        # Runs in zenoh's callback thread (one per subscriber): never let anything escape.
        if not self._open:
            return
        node = self._node
        try:
            if sample.kind != zenoh.SampleKind.PUT:
                raise PayloadRejected(self.short, REASON_DELETE, "DELETE sample on a data key")
            size = len(sample.payload)
            if size > MAX_PAYLOAD_BYTES:  # before to_bytes(): never copy a hostile blob
                raise PayloadRejected(self.short, "too_large", f"{size} bytes > {MAX_PAYLOAD_BYTES}")
            data = sample.payload.to_bytes()
            msg = decode(self.short, data)
            if self.guard is not None:
                self.guard.admit(msg)
        except PayloadRejected as exc:
            node._drop(self.short, exc.reason, str(exc))
            return
        except Exception as exc:  # a bug of ours: count it, keep the subscription alive
            node._drop(self.short, "invalid", f"{self.short}: {type(exc).__name__}: {exc}", exc_info=True)
            return
        try:
            self._callback(msg)
        except Exception as exc:
            node._drop(self.short, REASON_CALLBACK, f"{self.short}: callback raised {exc!r}", exc_info=True)
            return
        self.last_payload = data
        node._delivered(self.short)

    def rehearse(self) -> Any:
        """Decode the last delivered payload again (no callback, no counting), or None."""
        data = self.last_payload
        return None if data is None else decode(self.short, data)

    def close(self) -> None:
        if self._open:
            self._open = False
            self._sub.undeclare()


class Node:
    """A named node of vehicle `vehicle_id` on an open zenoh session (which it does not own).

    `clock` is the timebase of the payloads' stamps (default: time.time), used for staleness.
    """

    def __init__(
        self,
        name: str,
        vehicle_id: str,
        session: zenoh.Session,
        *,
        clock: Callable[[], float] = time.time,
        log_interval_s: float = 5.0,
        announce: bool = True,
    ) -> None:
        self.health_key = health_key(vehicle_id, name)  # validates both names
        self.drops_key = diag_key(vehicle_id, name, "drops")  # drop_report()'s, on both transports
        self.name = name
        self.vehicle_id = vehicle_id
        self.session = session
        self.clock = clock
        self._log = RateLimitedLog(logging.getLogger(f"{__name__}.{name}"), log_interval_s)
        self._lock = threading.Lock()
        self._drops: Counter[tuple[str, str]] = Counter()
        self._delivered_n: Counter[str] = Counter()
        self._token: zenoh.LivelinessToken | None = None
        self._publishers: list[TypedPublisher[Any]] = []
        self._subscriptions: list[Subscription[Any]] = []
        self._cues: list[Any] = []
        self._counters_q: Any = None
        self._announce_on_enter = announce
        self._entered = False

    # -- lifetime --------------------------------------------------------------------------

    def __enter__(self) -> Self:
        if self._entered:
            raise RuntimeError(f"node {self.name} is already running")
        self._entered = True
        if self._announce_on_enter:
            try:
                self.announce()
            except BaseException:
                self._entered = False
                raise
        return self

    def announce(self) -> None:
        """Declare the node's liveliness token and counters (idempotent).

        `with Node(...)` does it on entry; `Node(..., announce=False)` defers it, for a warm spare
        that subscribes and keeps its state warm in the shadow of the active process (invisible:
        no token, no counters, and it must not publish) until it is promoted.
        """
        if not self._entered:
            raise RuntimeError(f"node {self.name} is not running: use it inside its `with` block")
        if self._token is not None:
            return
        try:
            self._token = self.session.liveliness().declare_token(self.health_key)
        except zenoh.ZError as exc:
            raise BusError(f"{self.health_key}: could not declare the liveliness token: {exc}") from exc
        # Counters on demand (a queryable: no thread, no traffic until asked), for `ugv chaos`:
        # exact at the moment asked (the module's docstring has why the puts do not do for it).
        try:
            self._counters_q = self.session.declare_queryable(self.drops_key, self._reply_counters)
        except zenoh.ZError as exc:  # diagnostics only: the node runs without them
            log.warning("node %s: no counters queryable: %s", self.name, exc)
        log.info("node %s up on %s", self.name, self.health_key)
        _RUNNING.add(self)

    def _reply_counters(self, query: zenoh.Query) -> None:
        try:
            query.reply(self.drops_key, json.dumps(self.drop_report()))
        except zenoh.ZError as exc:
            log.debug("counters reply failed: %s", exc)

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def close(self) -> None:
        """Undeclare subscriptions, publishers, then the token (idempotent).

        The token goes last, so the node never looks dead while it can still publish.
        """
        for sub in self._subscriptions:
            _quietly(sub.close)
        for pub in self._publishers:
            _quietly(pub.close)
        for cue in self._cues:
            _quietly(cue.undeclare)
        self._cues.clear()
        self._subscriptions.clear()
        self._publishers.clear()
        if self._counters_q is not None:
            _quietly(self._counters_q.undeclare)
            self._counters_q = None
        _RUNNING.discard(self)
        self._entered = False
        if self._token is not None:
            _quietly(self._token.undeclare)
            self._token = None
            log.info("node %s down", self.name)

    @property
    def running(self) -> bool:
        """Announced: its liveliness token is up."""
        return self._token is not None

    def _require_running(self) -> None:
        if not self._entered:
            raise RuntimeError(f"node {self.name} is not running: use it inside its `with` block")

    # -- keys, publishing, subscribing -------------------------------------------------------

    def key(self, short: str) -> str:
        return key_for(self.vehicle_id, short)

    def publisher(self, short: str) -> TypedPublisher[Any]:
        self._require_running()
        pub: TypedPublisher[Any] = TypedPublisher(self.session, self.key(short), short, spec_of(short).model)
        self._publishers.append(pub)
        return pub

    def subscribe(
        self,
        short: str,
        callback: Callable[[Any], Any],
        *,
        max_age_s: float | None = None,
        ordered: bool = True,
        max_future_s: float = 0.25,
    ) -> Subscription[Any]:
        """Deliver valid payloads of `short` to `callback` (in zenoh's thread; keep it short).

        ordered: drop out-of-order, duplicate and future stamps (StampGuard); max_age_s: also
        drop payloads older than that on `clock`.
        """
        self._require_running()
        guard = None
        if ordered or max_age_s is not None:
            guard = StampGuard(max_age_s, self.clock, max_future_s=max_future_s, key=short)
        sub: Subscription[Any] = Subscription(self, short, callback, guard)
        self._subscriptions.append(sub)
        return sub

    def cue(self, short: str, callback: Callable[[], Any]) -> None:
        """Call `callback()` when any sample arrives on `short`, without reading it: the payload
        is not decoded and not counted (a rehearsal's cue, runtime/nodes/rehearsal.py; the
        node's own subscription to the key, if any, validates it). Undeclared with the node."""
        self._require_running()

        def on_sample(_sample: zenoh.Sample) -> None:
            try:
                callback()
            except Exception:  # zenoh's thread: nothing escapes
                log.exception("node %s: cue on %s failed", self.name, short)

        self._cues.append(self.session.declare_subscriber(self.key(short), on_sample))

    # -- accounting --------------------------------------------------------------------------

    def count_drop(self, short: str, reason: str, msg: str, *, log: bool = True) -> None:
        """A valid payload on `short` that its consumer cannot use (e.g. a detection no pose can
        place): counted beside the bus's own drops, under the consumer's reason, and logged
        (`log=False`: a driver that logs its own drops, with its own throttle)."""
        self._drop(short, reason, msg, log=log)

    def _drop(self, short: str, reason: str, msg: str, *, exc_info: bool = False, log: bool = True) -> None:
        with self._lock:
            self._drops[(short, reason)] += 1
        if log:  # throttled per key and reason: one noisy reason must not hide another's first line
            self._log.warning(f"{short}:{reason}", f"node {self.name}: dropped {msg}", exc_info=exc_info)

    def _delivered(self, short: str) -> None:
        with self._lock:
            self._delivered_n[short] += 1

    def drop_counts(self) -> dict[str, dict[str, int]]:
        """{short key: {reason: count}} of payloads dropped so far (a copy)."""
        with self._lock:
            return self._drop_counts_locked()

    def delivered_counts(self) -> dict[str, int]:
        """{short key: count} of payloads handed to callbacks without error (a copy)."""
        with self._lock:
            return dict(self._delivered_n)

    def drop_report(self) -> dict[str, Any]:
        """The diag/<name>/drops document, both transports' (the query reply and the 1 Hz put):
        {"dropped": {short: {reason: n}}, "delivered": {short: n}}, one consistent snapshot."""
        with self._lock:  # both counters at one instant: delivered + dropped = received so far
            return {"dropped": self._drop_counts_locked(), "delivered": dict(self._delivered_n)}

    def _drop_counts_locked(self) -> dict[str, dict[str, int]]:
        out: dict[str, dict[str, int]] = {}
        for (short, reason), n in self._drops.items():
            out.setdefault(short, {})[reason] = n
        return out


# The nodes of this process inside their `with` block: the drop reporter of `ugv node`
# (runtime.nodes.diag) publishes their counters without each node program wiring it.
_RUNNING: weakref.WeakSet[Node] = weakref.WeakSet()


def running_nodes() -> list[Node]:
    """The nodes of this process that are running (inside their `with` block)."""
    return list(_RUNNING)


def _quietly(fn: Callable[[], Any]) -> None:
    try:
        fn()
    except zenoh.ZError as exc:  # e.g. the session was closed first: nothing left to undeclare
        log.debug("ignored on close: %s", exc)


# -- stop signals ---------------------------------------------------------------------------------


@contextmanager
def handle_stop_signals(
    stop: threading.Event,
    signals: Sequence[int] = (signal.SIGTERM, signal.SIGINT),
) -> Iterator[threading.Event]:
    """Within the block, SIGTERM / SIGINT set `stop`; the previous handlers come back after.

    A second signal of the same kind gets the previous handler (Ctrl-C twice forces the exit).
    Main thread only (Python's rule for signal handlers).
    """
    if threading.current_thread() is not threading.main_thread():
        raise RuntimeError("signal handlers can only be installed from the main thread")
    previous: dict[int, Any] = {}

    def on_signal(signum: int, frame: FrameType | None) -> None:
        log.info("signal %s: stopping", signal.Signals(signum).name)
        signal.signal(signum, previous[signum])
        # Not stop.set() here: the handler runs in the main thread, possibly while that thread
        # holds the event's internal lock inside stop.wait(), and set() would then deadlock.
        threading.Thread(target=stop.set, name="stop-signal", daemon=True).start()

    for sig in signals:
        previous[sig] = signal.signal(sig, on_signal)
    try:
        yield stop
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def run_until_stopped(
    stop: threading.Event,
    signals: Sequence[int] = (signal.SIGTERM, signal.SIGINT),
) -> None:
    """Block until `stop` is set: by SIGTERM / SIGINT, or by any thread of the program."""
    with handle_stop_signals(stop, signals):
        stop.wait()
