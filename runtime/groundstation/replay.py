"""`ugv replay FILE.mcap`: publish a recording back on Zenoh at its recorded timing.

Every message goes out on its own key with its recorded bytes (stamps and seqs unchanged), at
its recorded time relative to the first one (divided by `speed`). The liveliness changes come
back as tokens, so a monitor shows the recorded nodes. With `keys=SENSOR_KEYS` (`--sensors`)
only the vehicle's inputs are replayed (detections, pose, status, the MAVLink truth, the bench's
epoch): a live tracker (`ugv node tracker`) then recomputes the estimates and predictions.

Which recorded time: `timing="log"` is the arrival at the recorder; `timing="publish"` the
source's publication time (mcapfile: a detection's `sent`, a pose's `stamp`). The sensor replay
uses the publication time by default, because the tracker pairs each detection with the newest
pose it has received: the order in which poses and detections reached the tracker follows their
publication, while the recorder's arrival order also carries its own link's delays (a ground
station over TLS saw a few poses on the other side of a detection than the tracker did, and the
replayed estimation error differed by 10 % instead of 1 %).

Payload stamps stay those of the recording: the tracker checks a detection against its pose by
stamp, and its stamp checks only refuse stamps from the future, so old stamps are fine for it.

Replay onto a bench router (`python -m runtime.bus.router`), not a vehicle's: the vehicle
router's access control refuses every put of the ground station's identity anyway.
"""

from __future__ import annotations

import fnmatch
import threading
import time
from collections.abc import Iterable, Sequence
from contextlib import suppress
from dataclasses import replace
from pathlib import Path

import zenoh

from runtime.groundstation.mcapfile import Record, read_records

__all__ = ["SENSOR_KEYS", "replay", "select"]

# What the vehicle's sensors and the bench produce, i.e. everything upstream of the tracker.
SENSOR_KEYS: tuple[str, ...] = (
    "perception/detection",
    "vehicle/pose",
    "vehicle/status",
    "target/truth",
    "sim/epoch",
)


def select(records: Iterable[Record], keys: Sequence[str] | None) -> list[Record]:
    """The records whose short key matches one of the patterns (fnmatch); all if keys is None."""
    out = []
    for r in records:
        if keys is None or any(fnmatch.fnmatchcase(r.short, k) for k in keys):
            out.append(r)
    return out


def replay(
    session: zenoh.Session,
    path: str | Path,
    stop: threading.Event,
    *,
    keys: Sequence[str] | None = None,
    speed: float = 1.0,
    lead_s: float = 0.5,
    timing: str | None = None,
) -> dict[str, int]:
    """Publish the recording; returns counts. `lead_s`: a pause before the first message, so
    that subscribers that have just connected are matched. `timing`: "log" or "publish"
    (default: "publish" for the sensor keys, else "log")."""
    if not speed > 0:
        raise ValueError(f"speed must be positive, got {speed}")
    timing = timing or ("publish" if keys is not None and set(keys) <= set(SENSOR_KEYS) else "log")
    if timing not in ("log", "publish"):
        raise ValueError(f"timing must be 'log' or 'publish', got {timing!r}")
    records = select(read_records(path), keys)
    if timing == "publish":
        records = [replace(r, t=r.published) for r in records if r.published is not None]
        records.sort(key=lambda r: r.t)  # stable: equal times keep the recorded order
    pubs: dict[str, zenoh.Publisher] = {}
    tokens: dict[str, zenoh.LivelinessToken] = {}
    sent = lateness_ms = 0
    if stop.wait(lead_s) or not records:
        return {"sent": 0, "records": len(records), "max_late_ms": 0}
    t0, start = records[0].t, time.monotonic()
    try:
        for r in records:
            due = start + (r.t - t0) / speed
            delay = due - time.monotonic()
            if delay > 0 and stop.wait(delay):
                break
            lateness_ms = max(lateness_ms, int((time.monotonic() - due) * 1e3))
            if r.schema == "ugv.Liveliness":
                alive = bool(r.doc().get("alive"))
                if alive and r.key not in tokens:
                    tokens[r.key] = session.liveliness().declare_token(r.key)
                elif not alive and r.key in tokens:
                    tokens.pop(r.key).undeclare()
                continue
            if r.key not in pubs:
                pubs[r.key] = session.declare_publisher(r.key, encoding=zenoh.Encoding.APPLICATION_JSON)
            pubs[r.key].put(r.data)
            sent += 1
    finally:
        for obj in [*pubs.values(), *tokens.values()]:
            with suppress(zenoh.ZError):
                obj.undeclare()
    return {"sent": sent, "records": len(records), "max_late_ms": lateness_ms}
