"""Seeded malformed payloads for every key of DESIGN.md's table (and the lidar's sensor key).

Each payload starts from a valid document of the key, with *tags* that let the harness see
whether a node acted on it (runtime.chaos.evidence):

- `seq` = TAG_SEQ_BASE + index (real publishers count from 0 and never get near it), and where a
  payload names the detection it came from (`detection_seq`), the same tag;
- a unique `stamp` near the current time, recorded, so that an output stamped with it (an
  estimate takes its detection's stamp, a command its prediction's) betrays its input;
- marker values: a detection at (123.456, -65.4321) m, a pose at (77777, -77777) m, a command of
  2.2222 m/s and 0.4321 rad (looked for on the CAN bus).

Then exactly one defect, chosen by weight (KINDS). Every kind is invalid by the rules of
docs/bus.md on its own: the structural kinds fail decoding (tests check `decode` rejects each),
`future`, `out_of_order` and `replay` decode but fail the stamp checks of every subscriber that
has already seen the key's live stream, and `delete` is a DELETE sample on a data key.
"""

from __future__ import annotations

import json
import math
import random
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from runtime.messages import (
    KEYS,
    MAX_PAYLOAD_BYTES,
    Detection3D,
    SensorDetections,
    example,
    spec_of,
)

TAG_SEQ_BASE = 4_000_000_000_000  # far above any real seq (20 Hz for 6000 years), below MAX_SEQ
MARK_DETECTION = (123.456, -65.4321)  # m, Sigma_T
MARK_POSE = (77_777.0, -77_777.0)  # m, Sigma_G: an estimate this far away means a pose was used
MARK_COMMAND = (2.2222, 0.4321)  # m/s, rad

# Keys fuzzed: DESIGN.md's table and the perception bridge's input.
FUZZ_KEYS: tuple[str, ...] = (*KEYS, "sensor/detections")

# kind -> weight. "stamp kinds" decode fine and are refused by the subscribers' stamp guards.
KINDS: Mapping[str, int] = {
    "empty": 3,
    "not_json": 8,
    "huge": 1,
    "wrong_type": 12,
    "missing_field": 10,
    "extra_field": 8,
    "non_finite": 12,
    "out_of_range": 12,
    "bad_value": 8,
    "inconsistent": 8,
    "wrong_shape": 6,
    "future": 4,
    "out_of_order": 4,
    "replay": 4,
    "delete": 2,
}
STAMP_KINDS = frozenset({"future", "out_of_order", "replay"})

_BIG = 2.0e5  # beyond every position bound (turntable 500 m, global 1e5 m)
_OUT_OF_RANGE: Mapping[str, tuple[float | int, ...]] = {
    "stamp": (1e12, -1.0),
    "sent": (1e12, -1.0),
    "t": (1e12, -1.0),
    "epoch": (1e12, -1.0),
    "detection_stamp": (1e12, -1.0),
    "seq": (-1, 2**64),
    "detection_seq": (-1, 2**64),
    "counter": (256, -1),
    "x": (_BIG, -_BIG),
    "y": (_BIG, -_BIG),
    "z": (2e4, -2e4),
    "heading": (4.0, -4.0),
    "speed": (25.0, -25.0),
    "vx": (25.0, -25.0),
    "vy": (25.0, -25.0),
    "steer": (1.5, -1.5),
    "steering": (1.5, -1.5),
    "yaw_rate": (11.0, -11.0),
    "covariance": (2e6, -2e6),
    "j_score": (-1.0,),
    "solve_ms": (-1.0, 7e4),
    "wait_ms": (-1.0, 2e4),
    "score": (1.5, -0.1),
    "size": (-1.0, 101.0),
}
_BAD_VALUE: Mapping[str, tuple[Any, ...]] = {
    "mode": ("fly", "AUTO", ""),
    "qp_status": ("Bad-Value!", "", "x" * 40),
    "method": ("ATP", "9lives", ""),
    "status": ("bogus", ""),
    "source": ("gps",),
    "faults": (["Not An Ident"],),
    "schema_version": (0, 3, 99),  # no model reads these (TargetTruth reads 1 and 2)
}
_NON_FINITE = ("NaN", "Infinity", "-Infinity", "1e999", "-1e999")


@dataclass(frozen=True, slots=True)
class Malformed:
    """One malformed payload: bytes to put on `short` (None: a DELETE sample)."""

    index: int
    short: str
    kind: str
    data: bytes | None
    stamp: float | None  # the tag stamp it carries (None: no tag, e.g. garbage bytes)


def base_document(short: str, stamp: float, seq: int) -> dict[str, Any]:
    """A valid document of `short` with the tags and marker values."""
    if short == "sensor/detections":
        obj = Detection3D(x=MARK_DETECTION[0], y=MARK_DETECTION[1], z=3.0, score=0.9)
        doc = json.loads(SensorDetections(stamp=stamp, objects=(obj,)).model_dump_json())
    else:
        doc = json.loads(example(short, stamp).model_dump_json())
    doc["seq"] = seq
    if short == "perception/detection":
        doc.update(x=MARK_DETECTION[0], y=MARK_DETECTION[1], sent=stamp)
    elif short == "vehicle/pose":
        doc.update(x=MARK_POSE[0], y=MARK_POSE[1])
    elif short == "control/command":
        doc.update(speed=MARK_COMMAND[0], steer=MARK_COMMAND[1], detection_stamp=stamp, detection_seq=seq)
    elif short == "target/prediction":
        doc["detection_seq"] = seq
    return doc


def _leaves(doc: Any, path: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    """Paths of every scalar (not dict/list) in a JSON document."""
    if isinstance(doc, dict):
        return [p for k, v in doc.items() for p in _leaves(v, (*path, k))]
    if isinstance(doc, list):
        return [p for i, v in enumerate(doc) for p in _leaves(v, (*path, i))]
    return [path]


def _set(doc: Any, path: Sequence[Any], value: Any) -> None:
    for p in path[:-1]:
        doc = doc[p]
    doc[path[-1]] = value


def _get(doc: Any, path: Sequence[Any]) -> Any:
    for p in path:
        doc = doc[p]
    return doc


def _field_name(path: Sequence[Any]) -> str:
    names = [p for p in path if isinstance(p, str)]
    return names[-1] if names else ""


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


class FuzzGenerator:
    """`next(short, now, recent)` -> one Malformed; deterministic for a seed and call sequence."""

    def __init__(self, seed: int, keys: Sequence[str] = FUZZ_KEYS) -> None:
        for k in keys:
            spec_of(k)  # unknown key: ValueError now, not mid-run
        self.rng = random.Random(seed)
        self.keys = tuple(keys)
        self.index = 0
        self._kinds = list(KINDS)
        self._weights = [KINDS[k] for k in self._kinds]

    def next(self, now: float, recent: Mapping[str, Sequence[bytes]] | None = None) -> Malformed:
        short = self.keys[self.index % len(self.keys)]  # round robin: every key gets its share
        kind = self.rng.choices(self._kinds, self._weights)[0]
        out = self.make(short, kind, now, recent or {})
        self.index += 1
        return out

    def make(self, short: str, kind: str, now: float, recent: Mapping[str, Sequence[bytes]]) -> Malformed:
        rng, i = self.rng, self.index
        # A unique stamp within +-50 ms of now: inside every freshness window, never a real one.
        stamp = round(now, 3) + rng.uniform(-0.05, 0.05) + 1e-7 * (i % 1000) + 3.3e-9
        doc = base_document(short, stamp, TAG_SEQ_BASE + i)
        text: str | None = None
        if kind == "empty":
            return Malformed(i, short, kind, b"", None)
        if kind == "delete":
            return Malformed(i, short, kind, None, None)
        if kind == "not_json":
            return Malformed(i, short, kind, self._garbage(doc), None)
        if kind == "huge":
            doc["padding"] = "x" * (MAX_PAYLOAD_BYTES + rng.randint(1, 4096))
        elif kind == "wrong_type":
            path = rng.choice(_leaves(doc))
            old = _get(doc, path)
            choices: list[Any] = [{"k": 1}]
            choices.append(1.5 if isinstance(old, str) else ("true" if isinstance(old, bool) else "1.5"))
            _set(doc, path, rng.choice(choices))
        elif kind == "missing_field":
            model = spec_of(short).model
            required = [n for n, f in model.model_fields.items() if f.is_required()] + ["schema_version"]
            del doc[rng.choice(required)]
        elif kind == "extra_field":
            target = doc["objects"][0] if short == "sensor/detections" and rng.random() < 0.5 else doc
            target[f"zz_{rng.randrange(10**6)}"] = rng.choice([1, "x", None, [1, 2]])
        elif kind == "non_finite":
            floats = [p for p in _leaves(doc) if isinstance(_get(doc, p), float)]
            _set(doc, rng.choice(floats), "@@NONFINITE@@")
            text = json.dumps(doc).replace('"@@NONFINITE@@"', rng.choice(_NON_FINITE))
        elif kind == "out_of_range":
            paths = [p for p in _leaves(doc) if _is_number(_get(doc, p)) and _field_name(p) in _OUT_OF_RANGE]
            path = rng.choice(paths)
            _set(doc, path, rng.choice(_OUT_OF_RANGE[_field_name(path)]))
        elif kind == "bad_value":
            fields = [f for f in _BAD_VALUE if f in doc]
            f = rng.choice(fields)
            doc[f] = rng.choice(_BAD_VALUE[f])
        elif kind == "inconsistent":
            self._inconsistent(short, doc)
        elif kind == "wrong_shape":
            self._wrong_shape(short, doc)
        elif kind == "future":
            doc["stamp"] = now + rng.uniform(5.0, 1e5)
        elif kind == "out_of_order":
            doc["stamp"] = now - rng.uniform(2.0, 60.0)
        elif kind == "replay":
            old = list(recent.get(short, ()))
            if old:
                return Malformed(i, short, kind, rng.choice(old), None)
            doc["stamp"] = now - rng.uniform(2.0, 60.0)  # nothing seen yet: an old stamp instead
            kind = "out_of_order"
        else:
            raise ValueError(f"unknown kind {kind!r}; known: {', '.join(KINDS)}")
        if short == "target/prediction" and kind in ("future", "out_of_order"):
            doc["t"] = [doc["stamp"] + 0.1 * (k + 1) for k in range(len(doc["t"]))]
        if text is None:
            text = json.dumps(doc)
        tag = doc.get("stamp") if isinstance(doc.get("stamp"), float) else None
        return Malformed(i, short, kind, text.encode(), tag)

    def _garbage(self, doc: dict[str, Any]) -> bytes:
        rng = self.rng
        valid = json.dumps(doc).encode()
        variant = rng.randrange(5)
        if variant == 0:
            return bytes(rng.randrange(256) for _ in range(rng.randint(1, 200)))
        if variant == 1:
            return valid[: rng.randint(1, len(valid) - 1)]  # truncated
        if variant == 2:
            return rng.choice([b"null", b"[1, 2]", b'"text"', b"42", b"true", b"{}"])
        if variant == 3:
            return b"\xff\xfe" + valid  # not UTF-8
        return valid.replace(b":", b"=", 1)

    def _inconsistent(self, short: str, doc: dict[str, Any]) -> None:
        rng = self.rng
        if short == "perception/detection":
            if rng.random() < 0.5:
                doc["detected"] = False  # a miss with a position
            else:
                doc["y"] = None  # x without y
        elif short == "target/estimate":
            choice = rng.randrange(3)
            if choice == 0:
                doc["covariance"] = [[1.0, 0.5], [0.1, 1.0]]  # not symmetric
            elif choice == 1:
                doc["covariance"] = [[1.0, 2.0], [2.0, 1.0]]  # not positive semi-definite
            else:
                doc["vy"] = None  # vx without vy
        elif short == "target/prediction":
            if rng.random() < 0.5:
                doc["t"] = list(reversed(doc["t"]))  # time going backwards
            else:
                doc["x"] = doc["x"][:-1]  # lengths differ
        elif short == "control/command":
            doc["detection_seq"] = None  # a detection stamp without its seq
        else:
            doc["schema_version"] = 99
        return None

    def _wrong_shape(self, short: str, doc: dict[str, Any]) -> None:
        rng = self.rng
        if short == "target/estimate":
            doc["covariance"] = rng.choice([[[1.0, 0.0, 0.0]] * 3, [[1.0]], [1.0, 0.0]])
        elif short == "target/prediction":
            n = rng.choice([0, 501])
            doc["t"] = [doc["stamp"] + 0.01 * (k + 1) for k in range(n)]
            doc["x"] = [1.0] * n
            doc["y"] = [1.0] * n
        elif short == "sensor/detections":
            doc["objects"] = [doc["objects"][0]] * 65
        elif short == "vehicle/status":
            doc["faults"] = ["limited"] * 33
        else:  # no container field: a scalar where a list would not go
            doc[rng.choice([k for k in doc if k not in ("schema_version",)])] = [1.0, 2.0]
        return None


def is_stamp_kind(kind: str) -> bool:
    return kind in STAMP_KINDS


def finite_or_none(x: Any) -> float | None:
    return float(x) if _is_number(x) and math.isfinite(float(x)) else None


# -- CAN frames ---------------------------------------------------------------------------------

MARK_STATUS_SPEED = 3.333  # m/s: a vehicle/status with this speed came from an injected frame
CAN_KINDS: Mapping[str, int] = {"unknown_id": 3, "wrong_length": 3, "bad_checksum": 4, "counter_jump": 2}


@dataclass(frozen=True, slots=True)
class MalformedFrame:
    kind: str
    target: str  # "ecu" (a UGV_Command) or "can_driver" (a UGV_Status)
    arbitration_id: int
    data: bytes


class CanFuzzGenerator:
    """Malformed CAN frames for both ends of the simulated bus, with the command/status markers.

    unknown_id: an 11-bit id the DBC does not define; wrong_length: a known id with another DLC;
    bad_checksum: a marker frame whose CRC byte is wrong; counter_jump: a marker frame with a valid
    CRC whose rolling counter jumps (+5) from the last one seen on the bus.
    """

    def __init__(self, seed: int, codec: Any) -> None:
        self.rng = random.Random(seed)
        self.codec = codec
        self._kinds = list(CAN_KINDS)
        self._weights = [CAN_KINDS[k] for k in self._kinds]

    def next(self, last_counter: Mapping[int, int]) -> MalformedFrame:
        from runtime.drivers.can.codec import Mode

        rng, codec = self.rng, self.codec
        kind = rng.choices(self._kinds, self._weights)[0]
        target = rng.choice(["ecu", "can_driver"])
        fid = codec.command_id if target == "ecu" else codec.status_id
        counter = (last_counter.get(fid, 0) + 5) % 16
        if target == "ecu":
            good = codec.encode_command(MARK_COMMAND[0], MARK_COMMAND[1], Mode.AUTO, counter).frame
        else:
            good = codec.encode_status(MARK_STATUS_SPEED, 0.1, Mode.AUTO, 0, counter).frame
        data = bytes(good.data)
        if kind == "unknown_id":
            known = {codec.command_id, codec.status_id}
            fid = rng.choice([i for i in range(0x7FF) if i not in known and abs(i - 0x100) < 0x80])
            data = bytes(rng.randrange(256) for _ in range(rng.randint(0, 8)))
        elif kind == "wrong_length":
            n = rng.choice([k for k in range(9) if k != len(data)])
            data = (data + bytes(8))[:n]
        elif kind == "bad_checksum":
            crc_at = len(data) - 1
            data = data[:crc_at] + bytes([data[crc_at] ^ rng.randint(1, 255)])
        return MalformedFrame(kind, target, fid, data)
