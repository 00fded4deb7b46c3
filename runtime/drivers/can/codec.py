"""UGV CAN frames: pure encode/decode against deploy/can/ugv.dbc, with an end-to-end (E2E) trailer.

The DBC is the single source of truth for ids, layout, scaling and ranges; this module only names
the messages and signals it relies on (checked once, when the DBC is loaded) and adds what a DBC
cannot express:

* **Rolling counter** (signal ``Counter``, 4 bits): the sender adds 1 mod 16 per frame
  (:class:`RollingCounter`). The receiver (:class:`CounterCheck`) computes
  ``delta = (counter - previous) mod 16`` per frame id: ``delta == 0`` is a *repeat* (a stuck or
  replaying sender) and is rejected; ``1 <= delta <= max_delta`` is accepted (``delta - 1``
  frames were lost and are counted); anything larger is a *jump* (frames lost, reordered, or a
  sender restart) and is rejected, after which the receiver resynchronises on that counter so the
  next consecutive frame is accepted again. The first frame after start is accepted as reference.
* **Checksum** (signal ``Checksum``, byte 7): CRC-8/SAE-J1850 (poly 0x1D, init 0xFF, not reflected,
  xorout 0xFF; check value of b"123456789" is 0x4B) over the frame id as two little-endian bytes
  followed by every payload byte except the checksum byte itself. Covering the id (as AUTOSAR
  E2E does with its data id) means a payload that is valid for one frame is never accepted under
  another id.

Encoding clamps finite values into the DBC range (and says so), and refuses NaN and infinities
with ``ValueError``: a NaN has no safe clamped value, so it is the caller's bug to handle.

Decoding never raises for bad input: it returns a typed :class:`Rejected` with a
:class:`RejectReason`. :class:`FrameReceiver` adds the counter check and counts outcomes; it raises
:class:`FrameRejectedError` only when built with ``strict=True``.

No I/O here (besides reading the DBC once): frames are :class:`Frame` values, and the python-can
adapter lives in ``driver.py``.
"""

from __future__ import annotations

import math
from collections import Counter as _Tally
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from enum import IntEnum, IntFlag, StrEnum
from functools import lru_cache
from pathlib import Path
from typing import Generic, TypeVar

import cantools
from cantools.database.can import Database, Message, Signal

from runtime.errors import ConfigError, PayloadError

DEFAULT_DBC = Path(__file__).resolve().parents[3] / "deploy" / "can" / "ugv.dbc"

COMMAND = "UGV_Command"
STATUS = "UGV_Status"
COUNTER_MODULO = 16

# Signals the code relies on, per message. A DBC without them fails at load with a ConfigError.
_REQUIRED = {
    COMMAND: ("SpeedSetpoint", "SteerFront", "SteerRear", "Mode", "Counter", "Checksum"),
    STATUS: (
        "SpeedMeasured",
        "SteerMeasured",
        "FaultCmdTimeout",
        "FaultEstop",
        "FaultCmdInvalid",
        "FaultLimited",
        "Mode",
        "Counter",
        "Checksum",
    ),
}


class Mode(IntEnum):
    """Driving mode, requested in UGV_Command and applied (reported) in UGV_Status.

    RELEASE (the DBC's EstopRelease) is requested only: it asks the ECU to release a latched
    e-stop, which it does only at rest, and is a Standby otherwise (docs/can.md, "The e-stop").
    No ECU applies it, so UGV_Status never carries it (its Mode range ends at Estop).
    """

    STANDBY = 0
    AUTO = 1
    ESTOP = 2
    RELEASE = 3


# The modes an ECU applies and reports in UGV_Status.
APPLIED_MODES = (Mode.STANDBY, Mode.AUTO, Mode.ESTOP)


class Fault(IntFlag):
    """Fault bits of UGV_Status (one 1-bit DBC signal each)."""

    NONE = 0
    CMD_TIMEOUT = 1
    ESTOP = 2
    CMD_INVALID = 4
    LIMITED = 8


_FAULT_SIGNALS = {
    Fault.CMD_TIMEOUT: "FaultCmdTimeout",
    Fault.ESTOP: "FaultEstop",
    Fault.CMD_INVALID: "FaultCmdInvalid",
    Fault.LIMITED: "FaultLimited",
}
_ALL_FAULTS = Fault.CMD_TIMEOUT | Fault.ESTOP | Fault.CMD_INVALID | Fault.LIMITED


class RejectReason(StrEnum):
    """Why a received frame was not accepted (the values are stable keys for counters and JSON)."""

    UNKNOWN_ID = "unknown_id"  # not in the DBC, or not a frame this receiver consumes
    WRONG_FORMAT = "wrong_format"  # extended id, remote, error or CAN FD frame
    WRONG_LENGTH = "wrong_length"  # DLC differs from the DBC's length
    BAD_CHECKSUM = "bad_checksum"
    OUT_OF_RANGE = "out_of_range"  # a value outside its DBC range, or an undefined mode
    INCONSISTENT = "inconsistent"  # SteerRear is not -SteerFront
    COUNTER_REPEAT = "counter_repeat"
    COUNTER_JUMP = "counter_jump"


# ---------------------------------------------------------------------------------------------
# Frames and decoded values


@dataclass(frozen=True, slots=True)
class Frame:
    """A classic CAN frame as bytes, independent of python-can (driver.py converts)."""

    arbitration_id: int
    data: bytes
    is_extended_id: bool = False
    is_remote_frame: bool = False
    is_error_frame: bool = False
    is_fd: bool = False


@dataclass(frozen=True, slots=True)
class CommandFrame:
    """A decoded UGV_Command."""

    speed: float  # m/s, positive forward
    steer_front: float  # rad, positive left
    steer_rear: float  # rad, = -steer_front (counter phase)
    mode: Mode
    counter: int


@dataclass(frozen=True, slots=True)
class StatusFrame:
    """A decoded UGV_Status."""

    speed: float  # measured, m/s
    steer: float  # measured front angle, rad
    mode: Mode
    faults: Fault
    counter: int


@dataclass(frozen=True, slots=True)
class Rejected:
    """A frame that was not accepted, and why. `stamp` is filled in by receivers that know it."""

    reason: RejectReason
    arbitration_id: int
    detail: str
    stamp: float = math.nan


F = TypeVar("F", CommandFrame, StatusFrame)


@dataclass(frozen=True, slots=True)
class Received(Generic[F]):
    """An accepted frame with its receive stamp (bus clock, s)."""

    frame: F
    stamp: float


@dataclass(frozen=True, slots=True)
class Encoded:
    """An encoded frame; `clamped` names the signals whose value was limited to the DBC range."""

    frame: Frame
    clamped: tuple[str, ...] = ()


class FrameRejectedError(PayloadError):
    """Raised by a strict :class:`FrameReceiver` instead of returning a :class:`Rejected`."""

    def __init__(self, rejected: Rejected) -> None:
        super().__init__(
            f"CAN frame 0x{rejected.arbitration_id:03X} rejected: {rejected.reason}: {rejected.detail}"
        )
        self.rejected = rejected


# ---------------------------------------------------------------------------------------------
# CRC-8/SAE-J1850


def _crc8_table(poly: int) -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


_CRC8_J1850 = _crc8_table(0x1D)


def crc8_sae_j1850(data: bytes | bytearray | Iterable[int]) -> int:
    """CRC-8/SAE-J1850: poly 0x1D, init 0xFF, not reflected, xorout 0xFF (check: 0x4B)."""
    crc = 0xFF
    for byte in data:
        crc = _CRC8_J1850[crc ^ byte]
    return crc ^ 0xFF


def frame_checksum(arbitration_id: int, data: bytes, checksum_byte: int) -> int:
    """The E2E checksum: CRC over the id (2 bytes, little-endian) and the payload minus its CRC byte."""
    covered = bytes((arbitration_id & 0xFF, (arbitration_id >> 8) & 0xFF))
    covered += data[:checksum_byte] + data[checksum_byte + 1 :]
    return crc8_sae_j1850(covered)


# ---------------------------------------------------------------------------------------------
# Counters


class RollingCounter:
    """The sender's 4-bit rolling counter: 0, 1, ..., 15, 0, ..."""

    def __init__(self, start: int = 0) -> None:
        self._next = start % COUNTER_MODULO

    def peek(self) -> int:
        """The counter the next frame will carry."""
        return self._next

    def advance(self) -> int:
        """Return the current counter and move on (call once per frame actually sent)."""
        value = self._next
        self._next = (value + 1) % COUNTER_MODULO
        return value


class CounterCheck:
    """The receiver's counter check, per frame id (see the module docstring for the rules)."""

    def __init__(self, max_delta: int = 2) -> None:
        if not 1 <= max_delta < COUNTER_MODULO - 1:
            raise ValueError(f"max_delta must be in [1, {COUNTER_MODULO - 2}], got {max_delta}")
        self.max_delta = max_delta
        self._last: dict[int, int] = {}
        self.frames_lost = 0

    def check(self, arbitration_id: int, counter: int) -> RejectReason | None:
        """None if the counter is acceptable; the state moves on either way except on a repeat."""
        last = self._last.get(arbitration_id)
        if last is None:
            self._last[arbitration_id] = counter
            return None
        delta = (counter - last) % COUNTER_MODULO
        if delta == 0:
            return RejectReason.COUNTER_REPEAT
        # Resynchronise on jumps too: after a sender restart only one frame is lost, not 15.
        self._last[arbitration_id] = counter
        if delta > self.max_delta:
            return RejectReason.COUNTER_JUMP
        self.frames_lost += delta - 1
        return None

    def reset(self, arbitration_id: int | None = None) -> None:
        """Forget the reference counter (of one id, or all): the next frame is accepted as first."""
        if arbitration_id is None:
            self._last.clear()
        else:
            self._last.pop(arbitration_id, None)


# ---------------------------------------------------------------------------------------------
# The codec


@dataclass(frozen=True, slots=True)
class SignalRange:
    """A signal's physical range and resolution, read from the DBC."""

    minimum: float
    maximum: float
    scale: float

    def clamp(self, value: float) -> float:
        return min(max(value, self.minimum), self.maximum)

    def contains(self, value: float) -> bool:
        # Half an LSB of slack: a value at the limit must survive the round trip through raw.
        slack = 0.5 * self.scale
        return self.minimum - slack <= value <= self.maximum + slack


def _range(signal: Signal) -> SignalRange:
    if signal.minimum is None or signal.maximum is None:
        raise ConfigError(f"DBC signal {signal.name} needs a [min|max] range")
    return SignalRange(float(signal.minimum), float(signal.maximum), float(signal.scale))


def _finite(name: str, value: float) -> float:
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return value


@lru_cache(maxsize=8)
def _load_dbc(path: str) -> Database:
    # Cached per path: every codec in a process shares one parsed database.
    try:
        db = cantools.database.load_file(path)
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such DBC file") from None
    except Exception as exc:  # cantools raises a zoo of parser errors
        raise ConfigError(f"{path}: not a valid DBC: {exc}") from exc
    if not isinstance(db, Database):
        raise ConfigError(f"{path}: not a CAN database")
    return db


class CanCodec:
    """Encode and decode the UGV frames. Stateless after construction; safe to share."""

    def __init__(self, dbc_path: str | Path = DEFAULT_DBC) -> None:
        self.dbc_path = Path(dbc_path)
        db = _load_dbc(str(self.dbc_path))
        self._messages: dict[str, Message] = {}
        for name, signals in _REQUIRED.items():
            try:
                msg = db.get_message_by_name(name)
            except KeyError:
                raise ConfigError(f"{dbc_path}: message {name} missing") from None
            missing = [s for s in signals if s not in {sig.name for sig in msg.signals}]
            if missing:
                raise ConfigError(f"{dbc_path}: {name} lacks signals {missing}")
            if msg.is_extended_frame or msg.is_fd:
                raise ConfigError(f"{dbc_path}: {name} must be a classic frame with an 11-bit id")
            # decode names every Mode in range, so the range must lie within the enum
            lo, hi = msg.get_signal_by_name("Mode").minimum, msg.get_signal_by_name("Mode").maximum
            if lo is None or hi is None or not 0 <= lo <= hi <= max(Mode):
                raise ConfigError(f"{dbc_path}: {name}.Mode range must lie within 0..{int(max(Mode))}")
            crc = msg.get_signal_by_name("Checksum")
            if crc.length != 8 or crc.start % 8 or crc.byte_order != "little_endian":
                raise ConfigError(f"{dbc_path}: {name}.Checksum must be one whole byte")
            self._messages[name] = msg
        self._by_id = {m.frame_id: m for m in self._messages.values()}
        self._crc_byte = {
            m.frame_id: m.get_signal_by_name("Checksum").start // 8 for m in self._by_id.values()
        }
        self._ranges = {
            (m.name, s.name): _range(s)
            for m in self._messages.values()
            for s in m.signals
            if s.minimum is not None
        }
        # The command frame goes out once per control tick on the hot path: packed directly
        # (cantools' encode is ~10 layers of Python, 0.1-0.2 ms on a cold cache; docs/latency.md).
        self._packers = {COMMAND: packer} if (packer := _IntelPacker.of(self._messages[COMMAND])) else {}

    # -- introspection -------------------------------------------------------------------------

    @property
    def command_id(self) -> int:
        return self._messages[COMMAND].frame_id

    @property
    def status_id(self) -> int:
        return self._messages[STATUS].frame_id

    def range(self, message: str, signal: str) -> SignalRange:
        """Physical range of a signal, e.g. ``codec.range("UGV_Command", "SpeedSetpoint")``."""
        return self._ranges[(message, signal)]

    def message(self, name: str) -> Message:
        return self._messages[name]

    # -- encode --------------------------------------------------------------------------------

    def _encode(self, name: str, values: Mapping[str, float | int], clamp: Iterable[str]) -> Encoded:
        msg = self._messages[name]
        physical = dict(values)
        clamped = []
        for sig in clamp:
            rng = self._ranges[(name, sig)]
            value = rng.clamp(physical[sig])
            if value != physical[sig]:
                clamped.append(sig)
            physical[sig] = value
        physical["Checksum"] = 0
        packer = self._packers.get(name)
        if packer is not None:
            data = packer.pack(physical)
        else:
            data = bytearray(msg.encode(physical, scaling=True, padding=False, strict=True))
        crc_byte = self._crc_byte[msg.frame_id]
        data[crc_byte] = frame_checksum(msg.frame_id, bytes(data), crc_byte)
        return Encoded(Frame(msg.frame_id, bytes(data)), tuple(clamped))

    def encode_command(self, speed: float, steer_front: float, mode: Mode | int, counter: int) -> Encoded:
        """UGV_Command; the rear angle is -steer_front. NaN/inf -> ValueError; finite values clamped."""
        speed = _finite("speed", speed)
        steer = _finite("steer_front", steer_front)
        mode = Mode(mode)  # ValueError for an undefined mode
        counter = _check_counter(counter)
        # Clamp the front angle into what both axles' ranges allow *before* negating it, so that the
        # rear angle is exactly its negative after rounding (the receiver checks that).
        front, rear = self._ranges[(COMMAND, "SteerFront")], self._ranges[(COMMAND, "SteerRear")]
        limited = min(max(steer, front.minimum, -rear.maximum), front.maximum, -rear.minimum)
        values = {
            "SpeedSetpoint": speed,
            "SteerFront": limited,
            "SteerRear": -limited,
            "Mode": int(mode),
            "Counter": counter,
        }
        enc = self._encode(COMMAND, values, clamp=("SpeedSetpoint",))
        return enc if limited == steer else Encoded(enc.frame, (*enc.clamped, "SteerFront"))

    def encode_status(
        self, speed: float, steer: float, mode: Mode | int, faults: Fault | int, counter: int
    ) -> Encoded:
        """UGV_Status. NaN/inf, or a mode no ECU applies (RELEASE) -> ValueError; finite values
        clamped to the DBC range."""
        if Mode(mode) not in APPLIED_MODES:
            raise ValueError(f"UGV_Status reports an applied mode, not {Mode(mode).name}")
        values: dict[str, float | int] = {
            "SpeedMeasured": _finite("speed", speed),
            "SteerMeasured": _finite("steer", steer),
            "Mode": int(Mode(mode)),
            "Counter": _check_counter(counter),
        }
        if int(faults) & ~int(_ALL_FAULTS):
            raise ValueError(f"faults 0x{int(faults):X} has bits the DBC does not define")
        faults = Fault(faults)
        for bit, sig in _FAULT_SIGNALS.items():
            values[sig] = 1 if faults & bit else 0
        return self._encode(STATUS, values, clamp=("SpeedMeasured", "SteerMeasured"))

    # -- decode --------------------------------------------------------------------------------

    def decode(self, frame: Frame) -> CommandFrame | StatusFrame | Rejected:
        """Check format, length, checksum and ranges; never raises. Counters are not checked here."""
        fid = frame.arbitration_id
        if frame.is_error_frame or frame.is_remote_frame or frame.is_fd or frame.is_extended_id:
            kind = [
                k
                for k, on in (
                    ("error", frame.is_error_frame),
                    ("remote", frame.is_remote_frame),
                    ("fd", frame.is_fd),
                    ("extended", frame.is_extended_id),
                )
                if on
            ]
            return Rejected(RejectReason.WRONG_FORMAT, fid, f"{'/'.join(kind)} frame")
        msg = self._by_id.get(fid)
        if msg is None:
            return Rejected(RejectReason.UNKNOWN_ID, fid, "id not in the DBC")
        if len(frame.data) != msg.length:
            return Rejected(
                RejectReason.WRONG_LENGTH, fid, f"{len(frame.data)} bytes, {msg.name} has {msg.length}"
            )
        crc_byte = self._crc_byte[fid]
        expected = frame_checksum(fid, frame.data, crc_byte)
        if frame.data[crc_byte] != expected:
            return Rejected(
                RejectReason.BAD_CHECKSUM, fid, f"got 0x{frame.data[crc_byte]:02X}, expected 0x{expected:02X}"
            )
        try:
            values = msg.decode(frame.data, decode_choices=False, scaling=True)
        except Exception as exc:  # cannot happen for a full-length frame, but never raise into a loop
            return Rejected(RejectReason.WRONG_LENGTH, fid, f"cantools: {exc}")
        for sig in msg.signals:
            rng = self._ranges.get((msg.name, sig.name))
            value = float(values[sig.name])  # type: ignore[arg-type]
            if rng is not None and not rng.contains(value):
                return Rejected(
                    RejectReason.OUT_OF_RANGE,
                    fid,
                    f"{sig.name}={value:g} outside [{rng.minimum:g}, {rng.maximum:g}]",
                )
        mode = Mode(int(values["Mode"]))  # in range, so defined (checked at load: within the enum)
        counter = int(values["Counter"])
        if msg.name == COMMAND:
            front, rear = float(values["SteerFront"]), float(values["SteerRear"])
            # One LSB apart is allowed (the DBC's rule): a sender that rounds each axle's angle
            # on its own may land there; two LSB is not a rounding.
            if abs(front + rear) > 1.5 * self._ranges[(COMMAND, "SteerRear")].scale:
                return Rejected(
                    RejectReason.INCONSISTENT, fid, f"SteerRear={rear:g} is not -SteerFront={-front:g}"
                )
            return CommandFrame(float(values["SpeedSetpoint"]), front, rear, mode, counter)
        faults = Fault.NONE
        for bit, sig_name in _FAULT_SIGNALS.items():
            if values[sig_name]:
                faults |= bit
        return StatusFrame(
            float(values["SpeedMeasured"]), float(values["SteerMeasured"]), mode, faults, counter
        )


@dataclass(frozen=True)
class _PackedSignal:
    name: str
    start: int
    mask: int
    to_raw: Callable[[float], int | float]  # cantools' own conversion: the same rounding
    minimum: float | None
    maximum: float | None


class _IntelPacker:
    """`Message.encode(values, scaling=True, padding=False, strict=True)` for a message whose
    signals are all little-endian integers: the same raw values (cantools' conversion objects),
    the same range check, shifted into one integer. tests/test_can.py checks it against cantools."""

    def __init__(self, msg: Message, signals: tuple[_PackedSignal, ...]) -> None:
        self.name, self.length, self.signals = msg.name, msg.length, signals

    @classmethod
    def of(cls, msg: Message) -> _IntelPacker | None:
        """The packer, or None when a signal is outside what it handles (cantools then encodes)."""
        out = []
        for sig in msg.signals:
            if sig.byte_order != "little_endian" or sig.conversion.is_float or sig.multiplexer_ids:
                return None
            out.append(
                _PackedSignal(
                    sig.name,
                    sig.start,
                    (1 << sig.length) - 1,
                    sig.conversion.numeric_scaled_to_raw,
                    sig.minimum,
                    sig.maximum,
                )
            )
        return cls(msg, tuple(out))

    def pack(self, values: Mapping[str, float | int]) -> bytearray:
        word = 0
        for sig in self.signals:
            value = values[sig.name]
            if (sig.minimum is not None and value < sig.minimum) or (
                sig.maximum is not None and value > sig.maximum
            ):
                raise ValueError(f"{self.name}.{sig.name}={value!r} outside [{sig.minimum}, {sig.maximum}]")
            word |= (int(sig.to_raw(value)) & sig.mask) << sig.start  # two's complement for signed
        return bytearray(word.to_bytes(self.length, "little"))


def _check_counter(counter: int) -> int:
    if not isinstance(counter, int) or not 0 <= counter < COUNTER_MODULO:
        raise ValueError(f"counter must be an int in [0, {COUNTER_MODULO - 1}], got {counter!r}")
    return counter


# ---------------------------------------------------------------------------------------------
# A counted receiver


@dataclass
class ReceiveStats:
    """What a receiver saw. `rejected` is keyed by :class:`RejectReason` value."""

    accepted: int = 0
    rejected: _Tally[str] = field(default_factory=_Tally)
    frames_lost: int = 0  # gaps inside the accepted counter delta

    @property
    def rejected_total(self) -> int:
        return sum(self.rejected.values())

    def as_dict(self) -> dict[str, object]:
        return {
            "accepted": self.accepted,
            "rejected": self.rejected_total,
            "rejected_by_reason": {r.value: self.rejected.get(r.value, 0) for r in RejectReason},
            "frames_lost": self.frames_lost,
        }


class FrameReceiver:
    """Decode + counter check for the frames one node consumes; counts every outcome.

    `accept` lists the frame ids this node consumes (the ECU: the command id; the controller: the
    status id). Any other id, even one in the DBC, is rejected as UNKNOWN_ID: a command frame seen
    by the controller means a second sender on the bus, which is worth counting.
    """

    def __init__(
        self, codec: CanCodec, accept: Iterable[int], *, max_counter_delta: int = 2, strict: bool = False
    ) -> None:
        self.codec = codec
        self.accept = frozenset(accept)
        self.counters = CounterCheck(max_counter_delta)
        self.strict = strict
        self.stats = ReceiveStats()

    def receive(self, frame: Frame, stamp: float = math.nan) -> Received | Rejected:
        """The outcome for one frame. Raises FrameRejectedError only if `strict`."""
        outcome = self._receive(frame, stamp)
        if isinstance(outcome, Rejected):
            self.stats.rejected[outcome.reason.value] += 1
            if self.strict:
                raise FrameRejectedError(outcome)
        else:
            self.stats.accepted += 1
        return outcome

    def _receive(self, frame: Frame, stamp: float) -> Received | Rejected:
        if frame.arbitration_id not in self.accept and not (
            frame.is_error_frame or frame.is_remote_frame or frame.is_fd or frame.is_extended_id
        ):
            known = frame.arbitration_id in {self.codec.command_id, self.codec.status_id}
            detail = "DBC frame not consumed by this node" if known else "id not in the DBC"
            return Rejected(RejectReason.UNKNOWN_ID, frame.arbitration_id, detail, stamp)
        decoded = self.codec.decode(frame)
        if isinstance(decoded, Rejected):
            return Rejected(decoded.reason, decoded.arbitration_id, decoded.detail, stamp)
        lost_before = self.counters.frames_lost
        reason = self.counters.check(frame.arbitration_id, decoded.counter)
        self.stats.frames_lost += self.counters.frames_lost - lost_before
        if reason is not None:
            return Rejected(reason, frame.arbitration_id, f"counter {decoded.counter}", stamp)
        return Received(decoded, stamp)
