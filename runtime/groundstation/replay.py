"""`ugv replay FILE.mcap`: publish a recording back on Zenoh at its recorded timing.

Every message goes out on its own key with its recorded bytes (stamps and seqs unchanged), at
its recorded time relative to the first one (divided by `speed`). The liveliness changes come
back as tokens, so a monitor shows the recorded nodes. With `keys=SENSOR_KEYS` (`--sensors`)
only the vehicle's inputs are replayed (detections, pose, status, the MAVLink truth, the bench's
epoch): a live tracker (`ugv node tracker`) then recomputes the estimates and predictions.

The timing is the arrival at the recorder (MCAP log_time). Replayed into a tracker, that order
reproduces the run: the tracker places each detection with the poses it has received by then
(interpolated at the detection's stamp, dead-reckoned past the newest: runtime/nodes/pose_history.py),
and a recorder on the same router sees poses and detections in nearly the tracker's order (when the
tracker still took the newest pose as it was, the demo's recording in log order gave the node's
estimates exactly for the first 22 frames and for half of all frames, 166 of 333; ordered by the
sources' stamps instead, they differed from the second frame). What breaks a replay is a tracker
that misses its first inputs: `wait_for` holds the replay until those keys have a subscriber
(`--wait-for perception/detection vehicle/pose`).

Payload stamps stay those of the recording: the tracker checks a detection against its pose by
stamp, and its stamp checks only refuse stamps from the future, so old stamps are fine for it.

Replay onto a bench router (`python -m runtime.bus.router`), not a vehicle's: the vehicle
router's access control refuses every put of the ground station's identity anyway.
"""

from __future__ import annotations

import fnmatch
import logging
import threading
import time
from collections.abc import Iterable, Sequence
from contextlib import suppress
from pathlib import Path

import zenoh

from runtime.groundstation.mcapfile import Record, read_records

log = logging.getLogger(__name__)

__all__ = ["SENSOR_KEYS", "ReplayError", "playable", "replay", "select", "unknown_wait_for"]

# What the vehicle's sensors and the bench produce, i.e. everything upstream of the tracker.
SENSOR_KEYS: tuple[str, ...] = (
    "perception/detection",
    "vehicle/pose",
    "vehicle/status",
    "target/truth",
    "sim/epoch",
)


class ReplayError(ValueError):
    """The recording cannot be replayed as asked: a `wait_for` key it does not carry."""


def unknown_wait_for(records: Iterable[Record], wait_for: Sequence[str]) -> list[str]:
    """The `wait_for` short keys that no replayed (non-liveliness) record's key ends with: the
    replay would wait for nothing on them."""
    keys = {r.key for r in records if r.schema != "ugv.Liveliness"}
    return [w for w in wait_for if not any(k.endswith("/" + w) for k in keys)]


def select(records: Iterable[Record], keys: Sequence[str] | None) -> list[Record]:
    """The records whose short key matches one of the patterns (fnmatch); all if keys is None."""
    out = []
    for r in records:
        if keys is None or any(fnmatch.fnmatchcase(r.short, k) for k in keys):
            out.append(r)
    return out


def _alive(r: Record) -> bool | None:
    """A liveliness record's state, None when it is not one of ours ({"alive": true or false})."""
    try:
        doc = r.doc()
    except ValueError:  # not JSON, not UTF-8
        return None
    alive = doc.get("alive") if isinstance(doc, dict) else None
    return alive if isinstance(alive, bool) else None


def playable(records: Iterable[Record]) -> tuple[list[Record], int]:
    """The records a replay can put back, and how many it skips: a key that is no zenoh key
    expression (a ROS topic such as "/tf", from another writer) or a liveliness record that is
    not ours. Each raised out of the replay (zenoh's error, an AttributeError, a JSON error)."""
    out, skipped = [], 0
    for r in records:
        if r.schema == "ugv.Liveliness":
            ok = _alive(r) is not None
        else:
            try:
                zenoh.KeyExpr(r.key)
                ok = True
            except zenoh.ZError:
                ok = False
        if ok:
            out.append(r)
        else:
            skipped += 1
    return out, skipped


def replay(
    session: zenoh.Session,
    path: str | Path,
    stop: threading.Event,
    *,
    keys: Sequence[str] | None = None,
    speed: float = 1.0,
    lead_s: float = 0.5,
    wait_for: Sequence[str] = (),
    wait_timeout_s: float = 30.0,
) -> dict[str, int]:
    """Publish the recording; returns counts. `lead_s`: a pause before the first message.
    `wait_for`: short keys whose publishers must have a subscriber before the replay starts
    (waited for up to `wait_timeout_s`; TimeoutError after)."""
    if not speed > 0:
        raise ValueError(f"speed must be positive, got {speed}")
    records, skipped = playable(select(read_records(path), keys))
    if skipped:
        log.warning("%s: %d records skipped (not a key zenoh carries, or not our liveliness)", path, skipped)
    # Each one checked, before any publisher: a typo beside a right key waited for the right one only
    if missing := unknown_wait_for(records, wait_for):
        shorts = sorted({r.short for r in records if r.schema != "ugv.Liveliness"})
        diag = sum(s.startswith("diag/") for s in shorts)
        known = ", ".join(s for s in shorts if not s.startswith("diag/")) or "none"
        known += f"; and {diag} diag/ keys" if diag else ""
        raise ReplayError(f"{path}: wait for {', '.join(missing)}: not among the replayed keys ({known})")
    pubs: dict[str, zenoh.Publisher] = {}
    tokens: dict[str, zenoh.LivelinessToken] = {}
    sent = lateness_ms = 0
    for r in records:  # declared up front: subscribers match them before the first message
        if r.schema != "ugv.Liveliness" and r.key not in pubs:
            pubs[r.key] = session.declare_publisher(r.key, encoding=zenoh.Encoding.APPLICATION_JSON)
    waiting = [p for key, p in pubs.items() if any(key.endswith("/" + w) for w in wait_for)]
    end = time.monotonic() + wait_timeout_s
    while not all(p.matching_status.matching for p in waiting):
        if time.monotonic() > end:
            raise TimeoutError(f"no subscriber for {list(wait_for)} within {wait_timeout_s} s")
        if stop.wait(0.01):
            break
    if stop.wait(lead_s) or not records:
        return {"sent": 0, "records": len(records), "max_late_ms": 0, "skipped": skipped}
    t0, start = records[0].t, time.monotonic()
    try:
        for r in records:
            due = start + (r.t - t0) / speed
            delay = due - time.monotonic()
            if delay > 0 and stop.wait(delay):
                break
            lateness_ms = max(lateness_ms, int((time.monotonic() - due) * 1e3))
            if r.schema == "ugv.Liveliness":
                alive = _alive(r)
                if alive and r.key not in tokens:
                    tokens[r.key] = session.liveliness().declare_token(r.key)
                elif not alive and r.key in tokens:
                    tokens.pop(r.key).undeclare()
                continue
            pubs[r.key].put(r.data)
            sent += 1
    finally:
        for obj in [*pubs.values(), *tokens.values()]:
            with suppress(zenoh.ZError):
                obj.undeclare()
    return {"sent": sent, "records": len(records), "max_late_ms": lateness_ms, "skipped": skipped}
