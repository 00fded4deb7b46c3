"""`ugv record FILE.mcap [--duration S]`: every key under ugv/** (or one vehicle's) into MCAP.

Samples are written from zenoh's callback threads as they arrive (McapRecorder locks); the
liveliness tokens' appearances and disappearances are recorded too, so a replayed recording shows
which nodes were up. The file is finished (summary, index) on the way out, also on SIGINT.
"""

from __future__ import annotations

import threading
import time
from contextlib import suppress
from pathlib import Path

import zenoh

import runtime
from runtime.groundstation.connect import GroundLink, open_with_retry
from runtime.groundstation.mcapfile import McapRecorder

__all__ = ["record"]


def record(
    link: GroundLink,
    path: str | Path,
    stop: threading.Event,
    *,
    vehicle: str = "*",
    duration_s: float | None = None,
    connect_timeout_s: float | None = 30.0,
) -> dict[str, int]:
    """Record until `stop` or `duration_s` (from the first connection); returns the counts."""
    session = open_with_retry(link, stop, deadline_s=connect_timeout_s)
    if session is None:
        raise TimeoutError(f"no router answered within {connect_timeout_s} s")
    prefix = "ugv" if vehicle == "*" else f"ugv/{vehicle}"
    meta = {"recorder": f"ugv-runtime {getattr(runtime, '__version__', '')}".strip(), "keys": f"{prefix}/**"}
    with session, McapRecorder(path, meta) as rec:

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                rec.write(str(sample.key_expr), sample.payload.to_bytes(), time.time())
            except Exception:  # never into zenoh's thread; counted in `skipped`
                rec.skip()

        def on_token(sample: zenoh.Sample) -> None:
            try:
                rec.liveliness(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT, time.time())
            except Exception:
                rec.skip()

        sub = session.declare_subscriber(f"{prefix}/**", on_sample)
        health = "ugv/*/health/*" if vehicle == "*" else f"{prefix}/health/*"
        tokens = session.liveliness().declare_subscriber(health, on_token, history=True)
        try:
            stop.wait(duration_s)
        finally:
            for s in (tokens, sub):
                with suppress(zenoh.ZError):
                    s.undeclare()
        return {"written": rec.written, "skipped": rec.skipped}
