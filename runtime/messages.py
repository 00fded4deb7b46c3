"""Bus payloads: one pydantic v2 model per key of DESIGN.md's table, JSON on the wire.

Every payload carries
- `schema_version`: a Literal of the model's current version. Readers accept exactly their own
  version (TargetTruth: also its version 1); any change to a model bumps it (docs/bus.md,
  "Versioning").
- `stamp`: float seconds on the source's clock (the sensor's frame time, the estimate's time...),
  not the time of publication, so that latency and staleness are measured from the source.
- `seq`: a counter per publisher (runtime.bus.node assigns it), for duplicate/replay detection.

Decoding is strict (no "1.5" -> 1.5, no true -> 1.0), finite floats only, unknown fields
rejected, size-limited before parsing. Every failure is a `PayloadRejected` (a PayloadError) with
a short machine-readable `reason`, so that nodes count drops per key and reason (docs/bus.md).

Frames (DESIGN.md, "Frames and units"): SI units, radians; positions are in the global frame
Sigma_G unless the model says otherwise (the detection is in the turntable frame Sigma_T).
"""

from __future__ import annotations

import math
import operator
import re
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Annotated, Any, Literal, TypeVar

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from runtime.errors import PayloadError

__all__ = [
    "IDENT_PATTERN",
    "KEYS",
    "MAX_PAYLOAD_BYTES",
    "REASONS",
    "ControlCommand",
    "Detection",
    "EstopRequest",
    "KeySpec",
    "Payload",
    "PayloadRejected",
    "StampGuard",
    "TargetEstimate",
    "TargetPrediction",
    "TargetTruth",
    "VehiclePose",
    "VehicleStatus",
    "decode",
    "encode",
    "example",
    "fleet_key",
    "health_key",
    "health_keys",
    "json_schema",
    "key_for",
    "parse_key",
]

# -- limits -------------------------------------------------------------------------------------
# Bounds are sanity limits against garbage, far outside anything this vehicle class does; the
# vehicle's own limits (deploy/vehicle/*.toml) are enforced by the controller and the ECU.

MAX_PAYLOAD_BYTES = 64 * 1024  # the largest legal payload (a 500-point prediction) is ~27 KB
MAX_STAMP_S = 1.0e10  # year 2286 in epoch seconds; sim time starts at 0
MAX_SEQ = 2**63 - 1
MAX_POSITION_M = 1.0e5  # the local frame around the configured origin: 100 km
MAX_RANGE_M = 500.0  # turntable-frame detections: beyond any automotive lidar's range
MAX_ALTITUDE_M = 1.0e4
MAX_SPEED_MPS = 20.0
MAX_STEER_RAD = 1.0  # ~57 deg road-wheel angle: beyond any steering rack
MAX_YAW_RATE_RPS = 10.0
MAX_COVARIANCE = 1.0e6  # m^2 (a 1 km standard deviation: the estimate is meaningless anyway)
MAX_PREDICTION_POINTS = 500
MAX_SOLVE_MS = 60_000.0
MAX_FAULTS = 32

IDENT_PATTERN = r"^[a-z][a-z0-9_]{0,31}$"  # method, QP status and fault names: registry-style identifiers
# Vehicle ids and node names (one key chunk each); matched whole (fullmatch: `$` admits a final
# newline, and "ugv1\n" would run a node under another vehicle's keys). The config files' vehicle
# ids are validated by the same pattern (ID_FIELD_PATTERN: pydantic's regex ends at `$`).
ID_PATTERN = r"[A-Za-z0-9_-]{1,64}"
ID_FIELD_PATTERN = f"^{ID_PATTERN}$"
_ID_RE = re.compile(ID_PATTERN)

Stamp = Annotated[float, Field(ge=0.0, le=MAX_STAMP_S, description="source time, s")]
Seq = Annotated[int, Field(ge=0, le=MAX_SEQ)]
GlobalM = Annotated[float, Field(ge=-MAX_POSITION_M, le=MAX_POSITION_M)]
RangeM = Annotated[float, Field(ge=-MAX_RANGE_M, le=MAX_RANGE_M)]
SpeedMps = Annotated[float, Field(ge=-MAX_SPEED_MPS, le=MAX_SPEED_MPS)]
SteerRad = Annotated[float, Field(ge=-MAX_STEER_RAD, le=MAX_STEER_RAD)]
Ident = Annotated[str, Field(pattern=IDENT_PATTERN)]
CovM2 = Annotated[float, Field(ge=-MAX_COVARIANCE, le=MAX_COVARIANCE)]

# The CAN frames' Mode signal (deploy/can/ugv.dbc; runtime.drivers.can.codec.Mode by lower-case
# name): requested in control/command, applied by the ECU in vehicle/status.
DriveMode = Literal["standby", "auto", "estop"]
EstimateStatus = Literal["updated", "predicted", "rejected", "init"]


# -- errors -------------------------------------------------------------------------------------

# Reasons are a small closed set so drop counters stay bounded whatever an attacker sends.
# The last two are the node's (runtime.bus.node): a DELETE sample on a data key, and a valid
# payload whose consumer raised.
REASONS = (
    "empty", "too_large", "not_json", "wrong_type", "missing_field", "extra_field", "non_finite",
    "out_of_range", "wrong_shape", "bad_value", "inconsistent", "version", "unknown_key",
    "stale", "future", "out_of_order", "duplicate", "invalid", "delete", "callback_error",
)  # fmt: skip

_PYDANTIC_REASON = {
    "json_invalid": "not_json",
    "json_type": "not_json",
    "missing": "missing_field",
    "extra_forbidden": "extra_field",
    "finite_number": "non_finite",
    "greater_than": "out_of_range",
    "greater_than_equal": "out_of_range",
    "less_than": "out_of_range",
    "less_than_equal": "out_of_range",
    "too_long": "wrong_shape",
    "too_short": "wrong_shape",
    "literal_error": "bad_value",
    "string_pattern_mismatch": "bad_value",
    "value_error": "inconsistent",
    "assertion_error": "inconsistent",
}


class PayloadRejected(PayloadError):
    """A payload refused on receipt: `reason` is one of REASONS, `detail` is for humans."""

    def __init__(self, key: str, reason: str, detail: str = "") -> None:
        self.key = key
        self.reason = reason
        self.detail = detail
        super().__init__(f"{key or '<payload>'}: {reason}" + (f": {detail}" if detail else ""))


def _reason_of(err: ValidationError) -> str:
    errors = err.errors(include_input=False)
    # A newer writer's payload usually fails on its new fields too; the version is the cause.
    if any(e["loc"][:1] == ("schema_version",) for e in errors):
        return "version"
    kind, loc = errors[0]["type"], errors[0]["loc"]
    if kind == "missing" and loc and isinstance(loc[-1], int):
        return "wrong_shape"  # pydantic reports a too-short fixed tuple as a missing item
    if kind in _PYDANTIC_REASON:
        return _PYDANTIC_REASON[kind]
    if kind.endswith(("_type", "_parsing")):
        return "wrong_type"
    return "invalid"


def _detail_of(err: ValidationError, limit: int = 300) -> str:
    # Never echo the input: it may be huge or hostile, and it ends up in logs.
    parts = [
        f"{'.'.join(str(p) for p in e['loc']) or '<root>'}: {e['msg']}"
        for e in err.errors(include_input=False, include_url=False)[:3]
    ]
    if err.error_count() > 3:
        parts.append(f"(+{err.error_count() - 3} more)")
    return "; ".join(parts)[:limit]


# -- models -------------------------------------------------------------------------------------


class Payload(BaseModel):
    """Base of every bus payload: frozen, unknown fields rejected, finite floats only.

    Construction from Python is lax (numpy arrays and numpy floats are accepted, so producers
    can pass core outputs directly); decoding from the wire is strict (see `decode`).
    """

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    schema_version: int
    stamp: Stamp
    seq: Seq = 0

    @field_validator("schema_version", mode="before")
    @classmethod
    def _version_is_an_int(cls, value: object) -> object:
        # A Literal matches by equality even in strict mode, and true == 1 == 1.0.
        if type(value) is not int:
            raise ValueError(f"schema_version must be an integer, not {type(value).__name__}")
        return value


def _both_or_neither(a: object, b: object, names: str) -> None:
    if (a is None) != (b is None):
        raise ValueError(f"{names}: give both or neither")


class Detection(Payload):
    """perception/detection: the target in the turntable frame Sigma_T at the lidar frame's stamp.

    A frame without a target is published too (`detected=False`, no x/y), so consumers can
    tell "no target in this frame" from "no frame".
    """

    schema_version: Literal[1] = 1
    detected: bool
    x: RangeM | None = None  # m, Sigma_T (body x forward: theta_T = theta_B, Sec. II-B)
    y: RangeM | None = None  # m, Sigma_T (left)
    sent: Stamp | None = None  # wall time the bridge published it (latency accounting)

    @model_validator(mode="after")
    def _check(self) -> Detection:
        has_xy = self.x is not None and self.y is not None
        _both_or_neither(self.x, self.y, "x, y")
        if self.detected != has_xy:
            raise ValueError("detected=True needs x and y; detected=False must have neither")
        return self

    @classmethod
    def hit(cls, stamp: float, x: float, y: float) -> Detection:
        return cls(stamp=stamp, detected=True, x=x, y=y)

    @classmethod
    def miss(cls, stamp: float) -> Detection:
        return cls(stamp=stamp, detected=False)


class VehiclePose(Payload):
    """vehicle/pose: the UGV's reference point (mid-wheelbase) in Sigma_G."""

    schema_version: Literal[1] = 1
    x: GlobalM
    y: GlobalM
    # (-pi, pi] by convention; -pi itself is accepted because atan2 returns it.
    heading: Annotated[float, Field(ge=-math.pi, le=math.pi)]
    speed: SpeedMps  # m/s, body x
    steering: SteerRad  # rad, front road-wheel angle (rear = -steering, Eq. 2)
    yaw_rate: Annotated[float, Field(ge=-MAX_YAW_RATE_RPS, le=MAX_YAW_RATE_RPS)] = 0.0


class VehicleStatus(Payload):
    """vehicle/status: the ECU's status frame, decoded (the CAN driver publishes every frame)."""

    schema_version: Literal[1] = 1
    speed: SpeedMps  # m/s, measured
    steer: SteerRad  # rad, measured front road-wheel angle
    mode: DriveMode  # the mode the ECU applies (standby after a command timeout)
    # Active faults by lower-case name of the DBC's fault bits: cmd_timeout, estop, cmd_invalid,
    # limited. Names, not a bit mask, so consumers need not know the frame layout.
    faults: Annotated[tuple[Ident, ...], Field(max_length=MAX_FAULTS)] = ()
    counter: Annotated[int, Field(ge=0, le=255)]  # the frame's rolling counter


class TargetTruth(Payload):
    """target/truth: the drone's own position from its telemetry, in Sigma_G (ground truth).

    `stamp` is the instant the drone measured it (its autopilot's clock mapped onto ours: the
    MAVLink bridge's BootClock); `received`, when the bridge received it. Version 2 added
    `received`; version 1 (the same without it: its stamp was the receive time) is still read, so
    that recordings made before it replay (docs/bus.md, "Versioning"), and a reader older than
    version 2 refuses a new truth as `version`, not as an unknown field.
    """

    schema_version: Literal[1, 2] = 2
    x: GlobalM
    y: GlobalM
    z: Annotated[float, Field(ge=-MAX_ALTITUDE_M, le=MAX_ALTITUDE_M)] | None = None  # m, up
    source: Literal["mavlink"] = "mavlink"
    received: Stamp | None = None  # s, receiver's clock: stamp + the link's lag beyond its least

    @model_validator(mode="after")
    def _check(self) -> TargetTruth:
        if self.received is not None and self.received < self.stamp:
            raise ValueError("received before stamp: a truth cannot arrive before it was measured")
        if self.schema_version == 1 and self.received is not None:
            raise ValueError("received is a field of version 2")
        return self


class TargetEstimate(Payload):
    """target/estimate: the estimator's target position (+ velocity if it has one) in Sigma_G."""

    schema_version: Literal[1] = 1
    x: GlobalM
    y: GlobalM
    vx: SpeedMps | None = None
    vy: SpeedMps | None = None
    # Position covariance, row-major [[xx, xy], [yx, yy]], m^2: symmetric positive semi-definite.
    covariance: tuple[tuple[CovM2, CovM2], tuple[CovM2, CovM2]]
    status: EstimateStatus

    @model_validator(mode="after")
    def _check(self) -> TargetEstimate:
        _both_or_neither(self.vx, self.vy, "vx, vy")
        (a, b), (b2, d) = self.covariance
        scale = max(abs(a), abs(b), abs(b2), abs(d))
        tol = 1e-9 * scale + 1e-15
        if abs(b - b2) > tol:
            raise ValueError("covariance is not symmetric")
        # PSD for a symmetric 2x2: both diagonal entries and the determinant non-negative.
        if a < -tol or d < -tol or a * d - b * b2 < -1e-9 * scale * scale - 1e-30:
            raise ValueError("covariance is not positive semi-definite")
        return self


class TargetPrediction(Payload):
    """target/prediction: predicted target positions in Sigma_G at absolute times t (s).

    `stamp` is the time of the newest estimate the prediction was made from. A predictor that
    cannot predict publishes nothing: consumers treat silence as staleness.
    """

    schema_version: Literal[1] = 1
    t: Annotated[tuple[Stamp, ...], Field(min_length=1, max_length=MAX_PREDICTION_POINTS)]
    x: Annotated[tuple[GlobalM, ...], Field(min_length=1, max_length=MAX_PREDICTION_POINTS)]
    y: Annotated[tuple[GlobalM, ...], Field(min_length=1, max_length=MAX_PREDICTION_POINTS)]
    j_score: Annotated[float, Field(ge=0.0)] | None = None  # ATP's disturbance score J_LM (Eq. 12)
    weights: tuple[float, float] | None = None  # ATP's (CLAV, CV) weights (Eq. 18)
    method: Ident  # the predictor's registry name, e.g. "atp"
    detection_seq: Seq | None = None  # the detection this prediction was made on (stamp = its stamp)

    @model_validator(mode="after")
    def _check(self) -> TargetPrediction:
        if not len(self.t) == len(self.x) == len(self.y):
            raise ValueError(f"t, x, y lengths differ: {len(self.t)}, {len(self.x)}, {len(self.y)}")
        # map(operator.lt, ...) iterates in C: the generator cost twice as much on a cold frame
        if not all(map(operator.lt, self.t, self.t[1:])):
            raise ValueError("t must be strictly increasing")
        return self


class ControlCommand(Payload):
    """control/command: what the controller asks of the vehicle, with its solver's report.

    `detection_stamp` / `detection_seq` name the newest detection behind this command (None
    before the first), for end-to-end latency accounting (issue 5's detection_age).
    """

    schema_version: Literal[1] = 1
    speed: SpeedMps  # m/s setpoint
    steer: SteerRad  # rad, front road-wheel angle (rear = -steer)
    mode: DriveMode  # "standby" asks the ECU to stop and hold; "estop" latches in the ECU
    qp_status: Ident  # "solved", "late", "max_iter", ...; "none" for controllers without a QP
    solve_ms: Annotated[float, Field(ge=0.0, le=MAX_SOLVE_MS)]
    detection_stamp: Stamp | None = None
    detection_seq: Seq | None = None
    # How long the newest prediction waited for this control tick (the deliberate part of the
    # detection's age); None before the first prediction.
    wait_ms: Annotated[float, Field(ge=0.0, le=10_000.0)] | None = None

    @model_validator(mode="after")
    def _check(self) -> ControlCommand:
        _both_or_neither(self.detection_stamp, self.detection_seq, "detection_stamp, detection_seq")
        return self


# -- the key table ------------------------------------------------------------------------------


@dataclass(frozen=True)
class KeySpec:
    """One row of DESIGN.md's key table: the payload model, the nominal rate and the publisher."""

    model: type[Payload]
    rate_hz: float  # nominal rate for monitoring; the node that publishes the key must honour it
    publisher: str
    doc: str
    encoding: str = "json"  # "binary": not a JSON payload (its module decodes it; see doc)


KEYS: Mapping[str, KeySpec] = {
    "perception/detection": KeySpec(Detection, 10.0, "perception bridge", "lidar frame rate"),
    "vehicle/pose": KeySpec(VehiclePose, 50.0, "localization (sim: world)", "pose of the UGV"),
    "vehicle/status": KeySpec(VehicleStatus, 50.0, "CAN driver", "one per ECU status frame"),
    "target/truth": KeySpec(TargetTruth, 10.0, "MAVLink bridge", "one per GLOBAL_POSITION_INT"),
    "target/estimate": KeySpec(TargetEstimate, 10.0, "tracker", "one per lidar frame"),
    "target/prediction": KeySpec(TargetPrediction, 10.0, "tracker", "one per estimate"),
    "control/command": KeySpec(ControlCommand, 20.0, "controller", "one per control tick (dt 0.05 s)"),
}


class Detection3D(BaseModel):
    """One object of an external 3-D detector, in the lidar (turntable) frame."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)
    x: RangeM
    y: RangeM
    z: Annotated[float, Field(ge=-MAX_ALTITUDE_M, le=MAX_ALTITUDE_M)]
    score: Annotated[float, Field(ge=0.0, le=1.0)] = 1.0
    size: Annotated[float, Field(ge=0.0, le=100.0)] | None = None  # m, largest extent


class SensorDetections(Payload):
    """sensor/detections: a 3-D detector's output for one lidar frame (possibly empty)."""

    schema_version: Literal[1] = 1
    objects: Annotated[tuple[Detection3D, ...], Field(max_length=64)] = ()


class PointCloudHeader(Payload):
    """sensor/points: the header of a binary point-cloud frame (runtime/perception/cloud.py layout).

    Not JSON on the wire: 32 header bytes (magic, version, columns, stamp, seq, n) then n rows of
    float32 x, y, z[, intensity]. This model documents the header's fields; `decode` refuses the key.
    """

    schema_version: Literal[1] = 1
    columns: Literal[3, 4] = 4
    n_points: Annotated[int, Field(ge=0, le=500_000)] = 0


class EstopRequest(Payload):
    """operator/estop: an operator's e-stop request (`ugv estop [--release]`), acted on by the CAN driver.

    `engage` stops the vehicle and latches the ECU's e-stop whatever its stamp; `release` releases
    it only when fresh, newer than every engage, and once the vehicle is at rest (the rules:
    runtime/drivers/can/estop.py, docs/can.md "The e-stop"). A key of its own, so that no other
    publisher's stamps can drop an engage (one stamp guard serves all of control/command).
    """

    schema_version: Literal[1] = 1
    action: Literal["engage", "release"]
    operator: Ident  # who asked (a login name): the CAN driver logs it


class SimEpoch(Payload):
    """sim/epoch: the virtual bench's time origin (wall clock of the world's t = 0)."""

    schema_version: Literal[1] = 1
    epoch: Stamp


# Keys beside DESIGN.md's table: the raw sensor input of the perception bridge, the virtual
# bench's own (the ECU's true vehicle state for the world; the world's time origin), and the
# operator's e-stop requests.
AUX_KEYS: Mapping[str, KeySpec] = {
    "sensor/detections": KeySpec(SensorDetections, 10.0, "3-D detector (sim: world)", "one per lidar frame"),
    "sensor/points": KeySpec(
        PointCloudHeader, 10.0, "lidar driver (sim: world)", "one binary cloud per lidar frame", "binary"
    ),
    "sim/vehicle_truth": KeySpec(VehiclePose, 100.0, "simulated ECU", "the simulated vehicle's true state"),
    "sim/epoch": KeySpec(SimEpoch, 2.0, "world", "the bench's t = 0 (every 0.5 s)"),
    # An event key: no nominal rate (0), published only while `ugv estop` asks (5 Hz until confirmed)
    "operator/estop": KeySpec(EstopRequest, 0.0, "operator (`ugv estop`)", "an e-stop engage or release"),
}

ROOT = "ugv"
HEALTH = "health"


def _check_id(value: str, what: str) -> str:
    if not isinstance(value, str) or not _ID_RE.fullmatch(value):
        raise ValueError(f"invalid {what} {value!r}: use 1-64 characters of [A-Za-z0-9_-]")
    return value


def vehicle_id(value: str) -> str:
    """`value` if it is a vehicle id (one key chunk: 1-64 of [A-Za-z0-9_-]), else ValueError; an
    argparse `type` (its error names the option)."""
    return _check_id(value, "vehicle id")


def vehicle_id_or_all(value: str) -> str:
    """A vehicle id, or '*' for every vehicle (the ground station's selections)."""
    return value if value == "*" else vehicle_id(value)


def _spec(short: str) -> KeySpec:
    try:
        return KEYS[short] if short in KEYS else AUX_KEYS[short]
    except (KeyError, TypeError):
        raise ValueError(f"unknown key {short!r}; known: {', '.join([*KEYS, *AUX_KEYS])}") from None


def spec_of(short: str) -> KeySpec:
    """The KeySpec of a short key, from DESIGN.md's table or the auxiliary keys."""
    return _spec(short)


def key_for(vehicle_id: str, short: str) -> str:
    """`ugv/<vehicle_id>/<short>` for a key of KEYS."""
    _spec(short)
    return f"{ROOT}/{_check_id(vehicle_id, 'vehicle id')}/{short}"


def health_key(vehicle_id: str, node: str) -> str:
    """The liveliness key of a node: `ugv/<vehicle_id>/health/<node>`."""
    return f"{ROOT}/{_check_id(vehicle_id, 'vehicle id')}/{HEALTH}/{_check_id(node, 'node name')}"


def health_keys(vehicle_id: str) -> str:
    """Every node's liveliness key of a vehicle: `ugv/<vehicle_id>/health/*`."""
    return f"{ROOT}/{_check_id(vehicle_id, 'vehicle id')}/{HEALTH}/*"


def diag_key(vehicle_id: str, node: str, what: str) -> str:
    """A node's diagnostics document (counters, spans: plain JSON, not a validated payload):
    `ugv/<vehicle_id>/diag/<node>/<what>`."""
    return (
        f"{ROOT}/{_check_id(vehicle_id, 'vehicle id')}/diag/{_check_id(node, 'node name')}"
        f"/{_check_id(what, 'diagnostics name')}"
    )


def fleet_key(short: str) -> str:
    """A key expression matching `short` on every vehicle (ground-station tools): `ugv/*/<short>`."""
    if short != HEALTH:
        _spec(short)
    return f"{ROOT}/*/{short}" + ("/*" if short == HEALTH else "")


def parse_key(key: str) -> tuple[str, str]:
    """`ugv/<id>/<short>` -> (vehicle_id, short); short is a key of KEYS or `health/<node>`."""
    parts = str(key).split("/")
    if len(parts) < 3 or parts[0] != ROOT or not _ID_RE.fullmatch(parts[1]):
        raise ValueError(f"not a ugv/<vehicle_id>/... key: {key!r}")
    short = "/".join(parts[2:])
    if short in KEYS or (len(parts) == 4 and parts[2] == HEALTH and _ID_RE.fullmatch(parts[3])):
        return parts[1], short
    raise ValueError(f"unknown key {short!r} in {key!r}")


# -- codec --------------------------------------------------------------------------------------

P = TypeVar("P", bound=Payload)


def encode(msg: Payload) -> bytes:
    """The JSON bytes of a payload; PayloadError if it exceeds MAX_PAYLOAD_BYTES."""
    if not isinstance(msg, Payload):
        raise TypeError(f"not a bus payload: {type(msg).__name__}")
    data = msg.model_dump_json().encode()
    if len(data) > MAX_PAYLOAD_BYTES:
        raise PayloadRejected("", "too_large", f"{len(data)} bytes > {MAX_PAYLOAD_BYTES}")
    return data


def decode(short: str, data: bytes | bytearray | memoryview) -> Payload:
    """Validate the bytes received on `short` into its model, or raise PayloadRejected."""
    spec = (KEYS.get(short) or AUX_KEYS.get(short)) if isinstance(short, str) else None
    if spec is None:
        raise PayloadRejected(str(short), "unknown_key", f"known: {', '.join([*KEYS, *AUX_KEYS])}")
    if spec.encoding != "json":
        raise PayloadRejected(short, "not_json", "a binary key: decode it with runtime.perception.cloud")
    size = len(data)
    if size == 0:
        raise PayloadRejected(short, "empty")
    # Checked before parsing: a huge payload must cost nothing but this comparison.
    if size > MAX_PAYLOAD_BYTES:
        raise PayloadRejected(short, "too_large", f"{size} bytes > {MAX_PAYLOAD_BYTES}")
    try:
        msg = spec.model.model_validate_json(bytes(data), strict=True)
    except ValidationError as exc:
        raise PayloadRejected(short, _reason_of(exc), _detail_of(exc)) from None
    # The field has a default for producers' convenience, but on the wire a payload that does
    # not say its version is not trusted to be ours.
    if "schema_version" not in msg.model_fields_set:
        raise PayloadRejected(short, "version", "schema_version missing")
    return msg


def example(short: str, stamp: float = 100.0) -> Payload:
    """A valid payload of `short`: for docs, as seeds of payload fuzzing, and for tests."""
    _spec(short)
    cov = ((0.0004, 0.00005), (0.00005, 0.0003))
    examples: dict[str, Payload] = {
        "perception/detection": Detection.hit(stamp, 3.2, -0.4),
        "vehicle/pose": VehiclePose(stamp=stamp, x=1.0, y=2.0, heading=0.1, speed=1.0, steering=0.05),
        "vehicle/status": VehicleStatus(stamp=stamp, speed=1.0, steer=0.05, mode="auto", counter=7),
        "target/truth": TargetTruth(stamp=stamp, x=4.0, y=1.5, z=3.0),
        "target/estimate": TargetEstimate(
            stamp=stamp, x=4.0, y=1.5, vx=1.0, vy=0.0, covariance=cov, status="updated"
        ),
        "target/prediction": TargetPrediction(
            stamp=stamp,
            t=tuple(stamp + 0.1 * k for k in range(1, 11)),
            x=tuple(4.0 + 0.1 * k for k in range(1, 11)),
            y=(1.5,) * 10,
            j_score=2.5,
            weights=(0.3, 0.7),
            method="atp",
        ),
        "control/command": ControlCommand(
            stamp=stamp, speed=1.0, steer=0.05, mode="auto", qp_status="solved", solve_ms=1.2,
            detection_stamp=stamp - 0.03, detection_seq=41,
        ),
    }  # fmt: skip
    return examples[short]


def json_schema(short: str) -> dict[str, Any]:
    """The JSON schema of a key's payload (for recordings: MCAP channels carry it)."""
    return _spec(short).model.model_json_schema()


# -- stale / out-of-order / duplicate detection -------------------------------------------------

# The reader's wall clock moving back against its monotonic clock by more than this since the last
# acceptance is a step (NTP, chrony, date), and a stamp may lie this much further behind the last
# accepted one than the step and still be taken across it. Why so small: on Linux slewing moves the
# monotonic clock with the wall clock (only a step moves one against the other), so what else moves
# them is the reads' skew (microseconds between reading the two, unless preempted); and the stamps
# of one machine step by exactly the step, give or take their rounding (1 ms for a source stamping
# in milliseconds, the MAVLink autopilot's boot time).
STEP_SLACK_S = 1e-3
# How long after a step back the last accepted stamp is still taken to be on the clock before it:
# a stamp made before the step may arrive after it (a prediction carries its lidar frame's stamp,
# made 30 ms to a frame before; after a stall, up to 0.5 s: runtime/nodes/stamp_step.py STALL_S),
# and the stream's first stamp on the new clock is then older than that late one by up to the step.
STEP_SETTLE_S = 0.5


class StampGuard:
    """Accepts a stream of stamps only forwards in time, and optionally only fresh ones.

    Rejects (PayloadRejected, reason in parentheses), in this order:
    - a stamp more than `max_future_s` ahead of now (future): accepting it would make every
      later, genuine message look out of order;
    - a stamp older than now - `max_age_s` (stale);
    - a stamp older than the last accepted one (out_of_order), unless the reader's clock stepped
      back by at least as much (below);
    - the last accepted stamp again with a seq not above the last one (duplicate). A lower seq
      with a newer stamp is accepted: that is a restarted publisher, not a replay.

    Now-based checks need a time: `check(..., now=t)` or a `clock` given at construction
    (`admit`). Without one, only the ordering checks run. With one, a last accepted stamp more
    than `max_future_s` ahead of now means the clock was stepped back: the memory is dropped
    (`clock_steps`), so the stream resumes at once instead of after the step.

    A smaller step back (less than `max_future_s` plus the last stamp's age: ntpd steps from
    128 ms) is followed on the `monotonic` clock, read with `now` (or given: `check`'s `mono`).
    `now` is this machine's wall clock, and a publisher on the machine stamps on it too: after the
    wall clock moved back by s against the monotonic clock, every genuine stamp is up to s older
    than the last accepted one, which refused them all as out of order until the clock re-reached
    it (six 0.09 s steps back 45 ms apart: 10 commands at 20 Hz, 0.55 s without one; the ECU stops
    after 0.2 s). So a stamp behind the last by no more than the net step back since the clock the
    last stamp was taken on (+ STEP_SLACK_S), with a seq above the last one's (an older payload
    replayed has a lower one), is accepted across the step (counted in `clock_steps`), and from it
    the stream is ordered on the new clock. A stamp made before a step may arrive after it (the
    lidar frame's, which a prediction carries), so for STEP_SETTLE_S after a step back the stamps
    have not shown, the last one is still taken on the clock before it. A publisher on another
    machine, whose clock did not step, sends no older stamps: nothing changes for it; a sender's
    clock stepping alone is refused as before. No `now`, or `monotonic=None` (for a `now` that is
    not this machine's wall clock: simulated or recorded time): no step is followed.

    The state advances only on acceptance, so a rejected payload never changes what is accepted
    next. Not thread-safe: one guard per subscription (zenoh calls one subscription's callback
    from one thread).
    """

    def __init__(
        self,
        max_age_s: float | None = None,
        clock: Callable[[], float] | None = None,
        *,
        max_future_s: float = 0.25,
        key: str = "",
        monotonic: Callable[[], float] | None = time.monotonic,
    ) -> None:
        if max_age_s is not None and not (math.isfinite(max_age_s) and max_age_s > 0):
            raise ValueError(f"max_age_s must be a positive number or None, got {max_age_s!r}")
        if not (math.isfinite(max_future_s) and max_future_s >= 0):
            raise ValueError(f"max_future_s must be a non-negative number, got {max_future_s!r}")
        self.max_age_s = max_age_s
        self.max_future_s = max_future_s
        self.key = key
        self._clock = clock
        self._monotonic = monotonic
        self.last_stamp: float | None = None
        self.last_seq: int | None = None
        # The times the guard followed its clock back: the memory dropped because the clock went
        # back past it, or a stamp taken across a step back.
        self.clock_steps = 0
        # now - mono of the clock last_stamp is taken to be on (None: not known)
        self._offset: float | None = None
        # the monotonic time an acceptance first saw a step back since then that the stamps did not show
        self._stepped_at: float | None = None

    def check(
        self, stamp: float, seq: int | None = None, now: float | None = None, mono: float | None = None
    ) -> None:
        """Accept (and remember) `stamp`, or raise PayloadRejected. Pure apart from that memory
        (and reading `monotonic` when `now` comes without its `mono`)."""
        clocks: tuple[float, float] | None = None  # (now - mono, mono)
        if now is not None:
            if mono is None and self._monotonic is not None:
                mono = self._monotonic()
            if mono is not None:
                clocks = (now - mono, mono)
            if self.last_stamp is not None and self.last_stamp > now + self.max_future_s:
                # The last accepted stamp lies in our future: the clock was stepped back (NTP).
                # Every genuine stamp is now older than it; kept, it would refuse them all as
                # out of order for the length of the step. Forget it (counted: `clock_steps`).
                self.clock_steps += 1
                self.reset()
            if stamp > now + self.max_future_s:
                raise PayloadRejected(self.key, "future", f"stamp {stamp:.6f} > now {now:.6f}")
            if self.max_age_s is not None and now - stamp > self.max_age_s:
                raise PayloadRejected(self.key, "stale", f"age {now - stamp:.3f} s > {self.max_age_s:.3f} s")
        back = self._stepped_back(clocks)
        across = False
        if self.last_stamp is not None:
            if stamp < self.last_stamp:
                across = bool(back) and self.last_stamp - stamp <= back + STEP_SLACK_S
                across = across and (seq is None or self.last_seq is None or seq > self.last_seq)
                if not across:
                    raise PayloadRejected(
                        self.key, "out_of_order", f"stamp {stamp:.6f} < last {self.last_stamp:.6f}"
                    )
            elif stamp == self.last_stamp and (seq is None or self.last_seq is None or seq <= self.last_seq):
                raise PayloadRejected(self.key, "duplicate", f"stamp {stamp:.6f} seq {seq}")
        self.last_stamp, self.last_seq = stamp, seq
        if across:
            self.clock_steps += 1
        self._follow(clocks, back, across)

    def _stepped_back(self, clocks: tuple[float, float] | None) -> float:
        """How far the reader's wall clock moved back against the monotonic one since the clock the
        last stamp is on (0.0 for less than STEP_SLACK_S, forwards, or not known)."""
        if clocks is None or self._offset is None:
            return 0.0
        back = self._offset - clocks[0]
        return back if back > STEP_SLACK_S else 0.0  # NaN: no step

    def _follow(self, clocks: tuple[float, float] | None, back: float, across: bool) -> None:
        """The clock the stamp just accepted is taken to be on: the reader's now, unless a step back
        came that the stamps have not shown (the stamp may have been made before it, in flight):
        then the one before the step, until STEP_SETTLE_S after it."""
        if clocks is None:
            self._offset = self._stepped_at = None
            return
        offset, mono = clocks
        if back and not across and (self._stepped_at is None or mono - self._stepped_at <= STEP_SETTLE_S):
            if self._stepped_at is None:
                self._stepped_at = mono
            return
        self._offset, self._stepped_at = offset, None

    def admit(self, msg: Payload) -> None:
        """`check` a payload against the guard's clock (if any)."""
        self.check(msg.stamp, msg.seq, self._clock() if self._clock is not None else None)

    def reset(self) -> None:
        self.last_stamp = self.last_seq = None
        self._offset = self._stepped_at = None
