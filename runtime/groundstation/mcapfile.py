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

Creating: the file and the directories of its path that are missing, at once (a path that cannot
be written fails before a recorder waits for its router); `discard` deletes what the recorder
created, the directories too, and so does a failed start: nothing is left behind when nothing
was recorded.

Writing: chunks of CHUNK_SIZE bytes (uncompressed), so a recorder that dies without finishing
the file (killed, power lost) loses the last seconds, not minutes. The first write error (a full
disk) ends the recording: `error` holds it, `failed` is set, and `close()` raises RecordingError.

Reading (`read_records`) validates the chunks' CRCs: a damaged finished file is a RecordingError,
never a silently shorter list. A file without its footer or with a damaged summary (a recorder
that did not finish it) is read by streaming: the messages up to the cut or the first damaged
chunk, with a warning that says how many.
"""

from __future__ import annotations

import io
import json
import logging
import struct
import threading
import zlib
from collections.abc import Callable, Iterator
from contextlib import suppress
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import zstandard
from mcap.exceptions import EndOfFile, InvalidMagic, McapError
from mcap.reader import SeekingReader
from mcap.records import Channel, DataEnd, Footer, Message, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from runtime.errors import RuntimeErrorBase
from runtime.messages import AUX_KEYS, KEYS

__all__ = [
    "CHUNK_SIZE",
    "LIVELINESS_SCHEMA",
    "McapRecorder",
    "Record",
    "RecordingError",
    "read_records",
    "schema_for",
]

log = logging.getLogger(__name__)

# Uncompressed bytes per chunk: what a recorder killed mid-run loses at most. The bench's keys
# come at ~34 KiB/s, so 64 KiB is ~2 s (the library's default, 1 MiB, was ~30 s). Measured on
# 600 s of bench-like payloads (2026-12-23, mcap 1.6): the file is 1.4% larger than with 1 MiB
# chunks and writing as fast (~170k messages/s against the bench's ~160/s).
CHUNK_SIZE = 64 * 1024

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
        # The directories of the path this recorder made (outermost first), and whether it made the
        # file: `discard` removes only these (never a device: /dev/null, nor an earlier directory).
        self._made_dirs: list[Path] = []
        self._created = False
        try:
            missing = [d for d in self.path.parents if not d.exists()]
            for directory in reversed(missing):
                try:
                    directory.mkdir()
                except FileExistsError:
                    if directory.is_dir():  # made meanwhile by someone else: not ours to remove
                        continue
                    raise
                self._made_dirs.append(directory)
        except OSError as exc:  # e.g. a file where a directory of the path should be
            self._remove_made()
            raise RecordingError(
                f"{self.path}: cannot create its directory {self.path.parent}: {exc.strerror}"
            ) from None
        try:
            self._created = not self.path.exists()  # exists() raises too: a name the file system refuses
            self._fh: IO[bytes] = self.path.open("wb")
        except OSError as exc:
            self._created = False
            self._remove_made()
            raise RecordingError(f"{self.path}: cannot create the recording: {exc.strerror}") from None
        self._writer = Writer(self._fh, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD)
        try:
            self._writer.start(profile="", library="ugv-runtime")
            if metadata:
                self._writer.add_metadata("ugv-runtime", dict(metadata))
            self._fh.flush()  # a device that takes no data (a full disk, /dev/full) fails here, not later
        except OSError as exc:
            with suppress(OSError):
                self._fh.close()
            self._remove_made()
            raise RecordingError(f"{self.path}: cannot write the recording: {exc.strerror}") from None
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._lock = threading.Lock()
        self.written = 0
        self.skipped = 0
        self.error: OSError | None = None  # the write error that ended the recording
        self.failed = threading.Event()  # set with `error`: the recorder's owner stops waiting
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
            if self._closed or self.error is not None:
                return False
            try:
                self._writer.add_message(self._channel(key), log_ns, bytes(data), pub_ns, sequence=seq)
            except OSError as exc:
                # The writer's state after a failed chunk write is unknown: nothing more goes into
                # the file, whose complete chunks stay readable (read_records streams a cut file).
                self.error = exc
                self.failed.set()
                return False
            self.written += 1
        return True

    def skip(self) -> None:
        """Count a sample that could not be recorded (the callback failed before `write`)."""
        with self._lock:
            self.skipped += 1

    def liveliness(self, key: str, alive: bool, log_time_s: float) -> None:
        self.write(key, json.dumps({"alive": alive}).encode(), log_time_s)

    def close(self) -> None:
        """Finish the file (summary, index); RecordingError if a write failed (then or before)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            if self.error is None:
                try:
                    self._writer.finish()
                    self._fh.flush()
                except OSError as exc:
                    self.error = exc
                    self.failed.set()
            with suppress(OSError):  # after a failed write, the close's flush fails the same way
                self._fh.close()
        if self.error is not None:
            raise RecordingError(
                f"{self.path}: writing failed after {self.written} messages: {self.error.strerror}; "
                "the file is cut off there (ugv replay and ugv report read the messages before the cut)"
            )

    def discard(self) -> None:
        """Close the file, unfinished, and delete it and the directories made for it, if this
        recorder created them: nothing was recorded (no router answered)."""
        with self._lock:
            self._closed = True
            with suppress(OSError):
                self._fh.close()
            self._remove_made()

    def _remove_made(self) -> None:
        """Delete the file and the directories this recorder created, innermost first; a
        directory something else has written into meanwhile stays."""
        if self._created and self.path.is_file():
            with suppress(OSError):
                self.path.unlink()
        for directory in reversed(self._made_dirs):
            with suppress(OSError):  # not empty: not only ours
                directory.rmdir()
        self._made_dirs = []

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
    """A recording that cannot be read (missing, not MCAP, damaged) or written (a full disk)."""


# What the mcap library and its decompressor raise on a damaged file: its own errors (EndOfFile
# at a cut), a chunk's CRC mismatch (a ValueError), zstandard's, and what its record parsers raise
# on garbage (strings that are not UTF-8, lengths that overflow, ids that no record declared), and
# a MemoryError: one flipped bit in a record's length asks the reader for exabytes in one read.
_DAMAGE: tuple[type[BaseException], ...] = (
    McapError, EOFError, ValueError, OverflowError, KeyError, IndexError, struct.error, zstandard.ZstdError,
    MemoryError,
)  # fmt: skip
_FOOTER_BYTES = 1 + 8 + 8 + 8 + 4  # opcode, length, summary_start, summary_offset_start, summary_crc
_MAGIC_BYTES = 8


def _footer(fh: IO[bytes], size: int) -> Footer | None:
    """The file's footer, None when it has none (a recorder that did not finish the file)."""
    if size < 2 * _MAGIC_BYTES + _FOOTER_BYTES:
        return None
    fh.seek(size - _MAGIC_BYTES - _FOOTER_BYTES)
    try:
        record = next(StreamReader(fh, skip_magic=True).records)
    except (*_DAMAGE, StopIteration):
        return None
    return record if isinstance(record, Footer) else None


def _summary_damage(fh: IO[bytes], size: int, footer: Footer) -> str | None:
    """Why the summary cannot be trusted, None when it can (its CRC matches, or it has none).

    The seeking reader trusts the chunk index: a damaged index would silently skip chunks."""
    if footer.summary_start == 0 or footer.summary_crc == 0:  # no summary, or a writer without CRCs
        return None
    start, end = footer.summary_start, size - _MAGIC_BYTES - 4  # up to the footer's summary_crc
    if not 0 < start < end:
        return "its footer points outside the file"
    fh.seek(start)
    if zlib.crc32(fh.read(end - start)) != footer.summary_crc:
        return "its summary is damaged (CRC mismatch)"
    return None


def _record(schema: Schema | None, channel: Channel, message: Message) -> Record:
    t, published = message.log_time / 1e9, message.publish_time / 1e9
    return Record(t, channel.topic, bytes(message.data), schema.name if schema else "", published)


def _seeking(path: Path, reader: SeekingReader, expected: int | None) -> Iterator[Record]:
    """Through the index, in log-time order; any damage is a RecordingError."""
    n = 0
    try:
        for schema, channel, message in reader.iter_messages(log_time_order=True):
            yield _record(schema, channel, message)
            n += 1
    except _DAMAGE as exc:
        raise RecordingError(
            f"{path}: damaged recording after {n} messages: {type(exc).__name__}: {exc}"
        ) from exc
    if expected is not None and n != expected:
        raise RecordingError(f"{path}: damaged recording: its index counts {expected} messages, read {n}")


def _streaming(path: Path, fh: IO[bytes], why: str | None, warn: Callable[[str], None]) -> Iterator[Record]:
    """Record by record from the start: every message up to the cut or the first damaged chunk
    (a damaged chunk yields none of its messages), sorted into log-time order."""
    fh.seek(0)
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    out: list[Record] = []
    stopped: BaseException | None = None
    try:
        for rec in StreamReader(fh, validate_crcs=True).records:
            if isinstance(rec, Schema):
                schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                channels[rec.id] = rec
            elif isinstance(rec, Message):
                channel = channels[rec.channel_id]
                out.append(_record(schemas.get(channel.schema_id), channel, rec))
            elif isinstance(rec, DataEnd):
                break  # the data section is whole; the summary after it is what `why` may doubt
        else:
            stopped = EOFError("no data end record")
    except _DAMAGE as exc:
        stopped = exc
    if stopped is not None:
        cut = isinstance(stopped, EOFError | EndOfFile)
        where = "the end of the file" if cut else "a damaged record"
        warn(
            f"{path}: {why or 'damaged'}; recovered the {len(out)} messages before {where}"
            + ("" if cut else f" ({type(stopped).__name__}: {stopped})")
        )
    elif why is not None:
        warn(f"{path}: {why}; read all {len(out)} messages of its data section by streaming")
    out.sort(key=lambda r: r.t)  # stable: equal log times keep the file's order, as the index reader
    yield from out


def read_records(path: str | Path, *, warn: Callable[[str], None] | None = None) -> Iterator[Record]:
    """Every message of a recording in log-time order; RecordingError naming the file otherwise.

    A file cut off or with a damaged summary gives the messages before the damage and a warning
    (to `warn`, else logged): see the module's docstring."""
    path = Path(path)
    say = warn if warn is not None else log.warning
    try:
        fh = path.open("rb")
    except OSError as exc:
        raise RecordingError(f"{path}: cannot open the recording: {exc.strerror}") from None
    with fh:
        size = 0
        try:
            size = fh.seek(0, io.SEEK_END)
            fh.seek(0)
            # It reads the leading magic: a file that is not MCAP at all is refused here.
            reader = SeekingReader(fh, validate_crcs=True)
        except (InvalidMagic, *_DAMAGE, OSError) as exc:
            raise RecordingError(f"{path}: not an MCAP recording: {str(exc) or f'{size} bytes'}") from None
        footer = _footer(fh, size)
        why = "no footer: the recorder did not finish it" if footer is None else None
        summary = None
        if footer is not None and (why := _summary_damage(fh, size, footer)) is None:
            try:
                summary = reader.get_summary()  # kept by the reader for its index below
            except _DAMAGE as exc:
                why = f"its summary is unreadable ({type(exc).__name__}: {exc})"
        if summary is not None and summary.chunk_indexes:
            expected = summary.statistics.message_count if summary.statistics is not None else None
            yield from _seeking(path, reader, expected)
        else:  # no footer, a damaged summary, or no index at all (a file of another writer)
            yield from _streaming(path, fh, why, say)
