"""Did a node act on something invalid? Pure checks of what the nodes published (no I/O).

Input: the nodes' own samples (the harness's puts excluded), the tag stamps the fuzz put on each
key, and the command frames seen on the CAN bus. Each finding is one `Finding`; the harness
reports their number as `invalid_acted_on`.

How a malformed payload would show if a node used it (runtime.chaos.fuzz tags every one):
- a tag seq (>= TAG_SEQ_BASE) in `detection_seq` of a prediction, a command or a CAN send record;
- a tag stamp of an upstream key in an output that copies its input's stamp: perception/detection
  (from sensor/detections), target/estimate and target/prediction (from perception/detection),
  control/command's detection_stamp (from target/prediction), the CAN driver's command_stamp
  (from control/command);
- marker values: an estimate beyond 10 km (the pose marker is 110 km out), a detection at the
  marker position, a UGV_Command frame carrying the marker speed and steering, a vehicle/status
  with the speed of the injected (malformed) status frames;
- a replayed or out-of-order input used: a stream that copies input stamps going backwards;
- stale inputs used (faults: a resumed process reading its backlog): a CAN send of a command
  older than the driver's timeout, or an Auto command from a prediction older than the
  controller's timeout.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

from runtime.chaos.fuzz import MARK_COMMAND, MARK_DETECTION, MARK_STATUS_SPEED, TAG_SEQ_BASE

# output key -> (field copied from the input, the input key whose tags it would carry)
_COPIES: Mapping[str, tuple[tuple[str, str], ...]] = {
    "perception/detection": (("stamp", "sensor/detections"),),
    "target/estimate": (("stamp", "perception/detection"),),
    "target/prediction": (("stamp", "perception/detection"),),
    "control/command": (("detection_stamp", "target/prediction"),),
    "diag/can_driver/tx": (("command_stamp", "control/command"), ("detection_stamp", "target/prediction")),
}
# streams whose copied stamp must never go backwards (strictly: each input used once)
_MONOTONE: Mapping[str, tuple[str, bool]] = {
    "perception/detection": ("stamp", True),
    "target/estimate": ("stamp", True),
    "control/command": ("detection_stamp", False),
    "diag/can_driver/tx": ("command_stamp", True),
}
FAR_M = 1.0e4


@dataclass(frozen=True, slots=True)
class Finding:
    key: str
    what: str
    t: float


def _doc(data: bytes) -> dict[str, Any] | None:
    try:
        doc = json.loads(data)
    except (ValueError, UnicodeDecodeError):
        return None
    return doc if isinstance(doc, dict) else None


def check_outputs(
    samples: Iterable[tuple[float, str, bytes]],
    tag_stamps: Mapping[str, set[float]],
    *,
    command_timeout_s: float | None = None,
    prediction_timeout_s: float | None = None,
    restarts: Iterable[tuple[float, str]] = (),
) -> list[Finding]:
    """Findings in the nodes' own samples (t, short key, bytes), in arrival order.

    `restarts`: (time, output key) where a publisher restarted; monotonicity restarts there (a new
    publisher legitimately begins with whatever the bus carries now).
    """
    out: list[Finding] = []
    last: dict[str, float] = {}
    resets = sorted(restarts)
    for t, short, data in samples:
        while resets and resets[0][0] <= t:
            last.pop(resets.pop(0)[1], None)
        doc = _doc(data)
        if doc is None:
            continue
        seq = doc.get("detection_seq")
        if isinstance(seq, int) and seq >= TAG_SEQ_BASE:
            out.append(Finding(short, "tagged detection_seq", t))
        for fld, upstream in _COPIES.get(short, ()):
            v = doc.get(fld)
            if isinstance(v, float) and v in tag_stamps.get(upstream, ()):
                out.append(Finding(short, f"{fld} of a malformed {upstream}", t))
        if short == "target/estimate":
            x, y = doc.get("x"), doc.get("y")
            if isinstance(x, float) and isinstance(y, float) and max(abs(x), abs(y)) > FAR_M:
                out.append(Finding(short, "estimate from a malformed pose", t))
        if short == "vehicle/status" and doc.get("speed") == MARK_STATUS_SPEED:
            out.append(Finding(short, "status from an injected CAN frame", t))
        if short == "perception/detection" and (doc.get("x"), doc.get("y")) == MARK_DETECTION:
            out.append(Finding(short, "detection of a malformed sensor frame", t))
        if short in _MONOTONE:
            fld, strict = _MONOTONE[short]
            v = doc.get(fld)
            if isinstance(v, float):
                prev = last.get(short)
                if prev is not None and (v < prev or (strict and v == prev)):
                    out.append(Finding(short, f"{fld} went back (replayed or out-of-order input used)", t))
                last[short] = v if prev is None else max(prev, v)
        if short == "diag/can_driver/tx" and command_timeout_s is not None:
            ts, cs = doc.get("t_send"), doc.get("command_stamp")
            if isinstance(ts, float) and isinstance(cs, float) and ts - cs > command_timeout_s + 0.05:
                out.append(Finding(short, "stale command sent on CAN", t))
        if short == "control/command" and prediction_timeout_s is not None and doc.get("mode") == "auto":
            st, ds = doc.get("stamp"), doc.get("detection_stamp")
            if isinstance(st, float) and isinstance(ds, float) and st - ds > prediction_timeout_s + 0.05:
                out.append(Finding(short, "auto command from a stale prediction", t))
    return out


def check_can(frames: Iterable[tuple[float, float, float]]) -> list[Finding]:
    """Findings among decoded UGV_Command frames (t, speed, steer_front): the marker command."""
    v0, s0 = MARK_COMMAND
    return [
        Finding("can/UGV_Command", "marker command on the bus", t)
        for t, v, s in frames
        if math.isclose(v, v0, abs_tol=0.0011) and math.isclose(s, s0, abs_tol=0.00011)
    ]
