"""`ugv record FILE.mcap [--duration S]`: every key under ugv/** (or one vehicle's) into MCAP.

Samples are written from zenoh's callback threads as they arrive (McapRecorder locks); the
liveliness tokens' appearances and disappearances are recorded too, so a replayed recording shows
which nodes were up. The file is finished (summary, index) on the way out, also on SIGINT.

A new file is created before the wait for the router, so a path that cannot be written fails at
once (RecordingError), not after the connect timeout; it is deleted again if no router answers.
An existing file (an earlier recording) is checked for writing before the wait and replaced only
once connected: a timeout leaves it as it was.
The first write error (a full disk) ends the recording with a RecordingError: what was written
before it stays readable (read_records streams a file without its footer).

Log times (arrival at the recorder) are wall-clock seconds from the recorder's monotonic clock,
anchored to the wall clock once at the start (`arrival_clock`): readers order a recording by log
time, and on the wall clock itself a step back mid-recording (NTP) put the minute after the step
before the minute ahead of it, and a replay played them so.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable
from contextlib import suppress
from pathlib import Path

import zenoh

import runtime
from runtime.groundstation.connect import GroundLink, open_with_retry
from runtime.groundstation.mcapfile import McapRecorder, RecordingError

__all__ = ["record"]


def arrival_clock(
    wall: Callable[[], float] = time.time, monotonic: Callable[[], float] = time.monotonic
) -> Callable[[], float]:
    """Wall-clock seconds that never step: `wall()` read once, then `monotonic()`'s advance."""
    wall0, mono0 = wall(), monotonic()
    return lambda: wall0 + (monotonic() - mono0)


def record(
    link: GroundLink,
    path: str | Path,
    stop: threading.Event,
    *,
    vehicle: str = "*",
    duration_s: float | None = None,
    connect_timeout_s: float | None = 30.0,
) -> dict[str, int]:
    """Record until `stop` or `duration_s` (from the first connection); returns the counts.

    RecordingError when the file cannot be created or a write fails (see the module's doc)."""
    prefix = "ugv" if vehicle == "*" else f"ugv/{vehicle}"
    meta = {"recorder": f"ugv-runtime {getattr(runtime, '__version__', '')}".strip(), "keys": f"{prefix}/**"}
    # A new file is created before connecting (a bad path fails at once, not after the wait) and
    # removed again if no router answers. An existing one, an earlier recording perhaps, is only
    # checked before: it is replaced once there is something to record, never lost to a timeout.
    target = Path(path)
    rec = None if target.is_file() else McapRecorder(target, meta)
    if rec is None and not os.access(target, os.W_OK):
        raise RecordingError(f"{target}: cannot replace it: not writable")
    try:
        session = open_with_retry(link, stop, deadline_s=connect_timeout_s)
    except BaseException:
        if rec is not None:
            rec.discard()
        raise
    if session is None:
        if rec is not None:
            rec.discard()
        raise TimeoutError(f"no router answered within {connect_timeout_s} s")
    if rec is None:
        try:
            rec = McapRecorder(target, meta)
        except BaseException:
            session.close()
            raise
    with session, rec:
        now = arrival_clock()

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                rec.write(str(sample.key_expr), sample.payload.to_bytes(), now())
            except Exception:  # never into zenoh's thread; counted in `skipped`
                rec.skip()

        def on_token(sample: zenoh.Sample) -> None:
            try:
                rec.liveliness(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT, now())
            except Exception:
                rec.skip()

        sub = session.declare_subscriber(f"{prefix}/**", on_sample)
        health = "ugv/*/health/*" if vehicle == "*" else f"{prefix}/health/*"
        tokens = session.liveliness().declare_subscriber(health, on_token, history=True)
        end = None if duration_s is None else time.monotonic() + duration_s
        try:
            # Polled: a failed write (rec.failed, set from zenoh's thread) must end the wait too.
            while not rec.failed.is_set():
                left = 0.1 if end is None else min(0.1, end - time.monotonic())
                if left <= 0 or stop.wait(left):
                    break
        finally:
            for s in (tokens, sub):
                with suppress(zenoh.ZError):
                    s.undeclare()
        return {"written": rec.written, "skipped": rec.skipped}  # rec.close() raises on a failed write
