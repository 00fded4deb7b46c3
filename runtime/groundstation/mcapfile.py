"""Recordings as MCAP files that Foxglove opens: one channel per key, JSON messages, JSON schemas.

- Topic: the full key (`ugv/ugv1/target/estimate`); message encoding `json`; schema encoding
  `jsonschema`, the payload model's own schema (`runtime.messages.json_schema`), named
  `ugv.<Model>` (e.g. `ugv.TargetEstimate`). Diagnostics (`diag/...`, free-form JSON documents)
  get a permissive object schema `ugv.Diag`; liveliness changes of `health/<node>` are messages
  `{"alive": bool}` of schema `ugv.Liveliness` on the token's key.
- log_time: the arrival time at the recorder (ns, wall clock); publish_time: the best known
  time the source published it: the payload's `sent` when it has one (the perception bridge's
  publication time), else its `stamp` (for the sensor-side keys, the publication time), else the
  arrival time; sequence: the payload's `seq`. Replay follows either (runtime.groundstation.replay).
- A metadata record `ugv-runtime` holds the recorder's version and what it watched.

A sample that is not a JSON object cannot go on a json channel (Foxglove would reject the file):
it is counted in `skipped` and not written.
"""

from __future__ import annotations

import json
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from runtime.errors import RuntimeErrorBase
from runtime.messages import AUX_KEYS, KEYS

__all__ = ["LIVELINESS_SCHEMA", "McapRecorder", "Record", "RecordingError", "read_records", "schema_for"]

DIAG_SCHEMA: dict[str, Any] = {
    "title": "Diag",
    "description": "a node's diagnostics document (counters, latency records)",
    "type": "object",
}
LIVELINESS_SCHEMA: dict[str, Any] = {
    "title": "Liveliness",
    "description": "a node's liveliness token appeared (alive) or went",
    "type": "object",
    "properties": {"alive": {"type": "boolean"}},
    "required": ["alive"],
}


def _short(key: str) -> str:
    parts = key.split("/", 2)
    return parts[2] if len(parts) == 3 and parts[0] == "ugv" else key


def schema_for(key: str) -> tuple[str, dict[str, Any]]:
    """(schema name, JSON schema) of a key's channel."""
    short = _short(key)
    spec = KEYS.get(short) or AUX_KEYS.get(short)
    if spec is not None:
        return f"ugv.{spec.model.__name__}", spec.model.model_json_schema()
    if short.startswith("health/"):
        return "ugv.Liveliness", LIVELINESS_SCHEMA
    return "ugv.Diag", DIAG_SCHEMA


class McapRecorder:
    """Writes samples to an MCAP file from any thread (zenoh's callbacks); `close()` finishes it."""

    def __init__(self, path: str | Path, metadata: dict[str, str] | None = None) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh: IO[bytes] = self.path.open("wb")
        self._writer = Writer(self._fh, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library="ugv-runtime")
        if metadata:
            self._writer.add_metadata("ugv-runtime", dict(metadata))
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._lock = threading.Lock()
        self.written = 0
        self.skipped = 0
        self._closed = False

    def _channel(self, key: str) -> int:
        if key not in self._channels:
            name, schema = schema_for(key)
            if name not in self._schemas:
                data = json.dumps(schema).encode()
                self._schemas[name] = self._writer.register_schema(name, "jsonschema", data)
            self._channels[key] = self._writer.register_channel(key, "json", self._schemas[name])
        return self._channels[key]

    def write(self, key: str, data: bytes, log_time_s: float) -> bool:
        """Record one sample; False (and counted in `skipped`) if it is not a JSON object."""
        try:
            doc = json.loads(data)
        except ValueError:
            doc = None
        if not isinstance(doc, dict):
            with self._lock:
                self.skipped += 1
            return False
        log_ns = int(log_time_s * 1e9)
        pub_ns = log_ns
        for field in ("sent", "stamp"):
            value = doc.get(field)
            if isinstance(value, int | float) and not isinstance(value, bool) and 0 <= value < 1e10:
                pub_ns = int(value * 1e9)
                break
        seq = doc.get("seq")
        seq = seq if isinstance(seq, int) and 0 <= seq < 2**32 else 0
        with self._lock:
            if self._closed:
                return False
            self._writer.add_message(self._channel(key), log_ns, bytes(data), pub_ns, sequence=seq)
            self.written += 1
        return True

    def skip(self) -> None:
        """Count a sample that could not be recorded (the callback failed before `write`)."""
        with self._lock:
            self.skipped += 1

    def liveliness(self, key: str, alive: bool, log_time_s: float) -> None:
        self.write(key, json.dumps({"alive": alive}).encode(), log_time_s)

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._writer.finish()
            self._fh.close()

    def __enter__(self) -> McapRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass(frozen=True)
class Record:
    """One recorded message."""

    t: float  # log time, s (arrival at the recorder)
    key: str
    data: bytes
    schema: str
    published: float | None = None  # publish time, s (the source's, see the module's doc)

    @property
    def short(self) -> str:
        return _short(self.key)

    def doc(self) -> dict[str, Any]:
        return json.loads(self.data)


class RecordingError(RuntimeErrorBase):
    """A recording that cannot be read (missing, not MCAP, truncated)."""


def read_records(path: str | Path) -> Iterator[Record]:
    """Every message of a recording in log-time order; RecordingError naming the file otherwise."""
    try:
        with Path(path).open("rb") as fh:
            reader = make_reader(fh)
            for schema, channel, message in reader.iter_messages(log_time_order=True):
                name = schema.name if schema else ""
                t, published = message.log_time / 1e9, message.publish_time / 1e9
                yield Record(t, channel.topic, bytes(message.data), name, published)
    except (OSError, McapError, EOFError) as exc:
        raise RecordingError(f"{path}: not a readable MCAP recording: {exc}") from exc
