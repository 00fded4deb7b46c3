"""The MAVLink link: a pymavlink connection opened from config, read with timeouts, fed to TruthDecoder.

This is the thin I/O adapter around `decode.TruthDecoder`. `MavlinkReceiver.poll(timeout)` returns
the validated fixes received within the timeout; everything refused (frames with a bad CRC, other
undecodable bytes, messages from another system, absurd positions, ...) is counted in `counters`
and logged at most once per `LOG_INTERVAL_S` per kind, and the receiver keeps running.

Why the parser is replaced after opening: pymavlink's mavutil picks the wire protocol from a
process-wide switch (the MAVLINK20 environment variable, read when mavutil is imported), and a
receiving connection flips that switch for the whole process when its first byte is a MAVLink 2
frame. `open_connection` gives each connection its own MAVLink 2 protocol object instead (the same
thing mavutil's auto-switch does, without the global side effects): it sends MAVLink 2 and parses
MAVLink 1 and 2 alike, whatever else the process has imported, and whatever the env says.
"""

from __future__ import annotations

import logging
import math
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Annotated, Any, Literal

from pydantic import AfterValidator, Field, ValidationInfo, field_validator

from runtime.config import Frozen
from runtime.drivers.mavlink.decode import (
    DEFAULT_HEARTBEAT_TIMEOUT_S,
    LOCAL_OFFSET_REQUIRED,
    FixSource,
    GeodeticOrigin,
    HeartbeatState,
    Rejection,
    RejectReason,
    TruthCounters,
    TruthDecoder,
    TruthFix,
)
from runtime.errors import ConfigError, DriverError

log = logging.getLogger(__name__)

#: Connection strings we accept, as pymavlink spells them. mavutil.mavlink_connection also takes
#: bare paths, which it opens as logs, serial ports, or even runs as programs (a file under /bin/):
#: a config value must not be able to do that, so anything else is a ConfigError.
CONNECTION_FORMS = {
    "udpin:HOST:PORT": "listen for UDP datagrams (vehicle: udpin:0.0.0.0:14550; sim: udpin:127.0.0.1:P)",
    "udpout:HOST:PORT": "send to / receive from one UDP peer",
    "tcp:HOST:PORT": "connect to a TCP server (e.g. MAVProxy, SITL)",
    "tcpin:HOST:PORT": "accept one TCP client",
    "/dev/DEVICE[,BAUD]": "a serial port (telemetry radio); BAUD overrides `baud`",
}
_PREFIXES = ("udpin:", "udpout:", "tcp:", "tcpin:")
#: Rejections and bad frames of one kind are logged at most this often (the first one at once).
LOG_INTERVAL_S = 5.0
#: poll() returns after this many messages even if more are waiting, so that a flood (fuzzing, a
#: babbling radio) cannot keep the caller from its other work.
MAX_MESSAGES_PER_POLL = 1000
#: Every reason the receiver hands its `on_drop` sink: the decoder's rejections and the link's own.
#: A closed set, so that per-reason drop counters stay bounded whatever arrives.
DROP_REASONS = (*(r.value for r in RejectReason), "bad_crc", "bad_data", "unknown", "read_error")


def network_parts(connection: str) -> tuple[str, str, str] | None:
    """(form, host, port as written) of a network connection string ("udpin:127.0.0.1:14550"),
    split as pymavlink splits it (the port after the last ':'); None for any other form."""
    if not connection.startswith(_PREFIXES):
        return None
    form, _, host_port = connection.partition(":")
    host, _, port = host_port.rpartition(":")
    return form, host, port


def check_connection_string(connection: str) -> str:
    """Return `connection` if it is one of CONNECTION_FORMS, else raise ConfigError naming them."""
    parts = network_parts(connection)
    if parts is not None:
        _, host, port = parts
        if ":" in host:
            # pymavlink splits HOST:PORT at every ':' and opens IPv4 sockets: it refuses an IPv6
            # address at open ("UDP ports must be specified as host:port"), bracketed or not
            raise ConfigError(
                f"MAVLink connection {connection!r}: HOST {host!r} is not an IPv4 address or a host"
                " name, the only hosts pymavlink opens (no IPv6)"
            )
        if host and port.isdigit() and 0 <= int(port) <= 65535:
            return connection
    elif connection.startswith("/dev/") and len(connection) > 5:
        device = connection.split(",", 1)[0]
        # Only a path that stays under /dev/ as written: "/dev/../tmp/x/bin/p" passed the prefix
        # and pymavlink ran the file (a regular file with "/bin/" in its path is run, not opened)
        if os.path.normpath(device) == device and "/bin/" not in device and not device.endswith(".elf"):
            return connection
    forms = "; ".join(f"{k} ({v})" for k, v in CONNECTION_FORMS.items())
    raise ConfigError(f"MAVLink connection {connection!r} is not one of: {forms}")


def _dialect() -> Any:
    # Imported on first use: pymavlink's generated dialects take ~0.15 s to import, which code
    # that only decodes (or never opens a link) should not pay. "all" is a superset of common.xml
    # plus ArduPilot's and others' messages, so autopilot chatter decodes instead of piling up as
    # UNKNOWN_<id>. Pinned here, not read from MAVLINK_DIALECT: config comes from files, not env.
    from pymavlink.dialects.v20 import all as mavlink2

    if mavlink2.MAVLINK_IGNORE_CRC:
        # MAV_IGNORE_CRC in the environment (any value, even "0") turns CRC checking off in
        # pymavlink: corrupted frames would be decoded as data. Refuse rather than run unprotected.
        raise DriverError(
            "MAV_IGNORE_CRC is set in the environment, so pymavlink would not check CRCs; unset it"
        )
    return mavlink2


def open_connection(
    connection: str,
    *,
    source_system: int = 255,
    source_component: int = 0,
    baud: int = 57600,
) -> Any:
    """Open a pymavlink connection (a `mavutil.mavfile`) speaking MAVLink 2, robust parsing on.

    `source_system`/`source_component` are the ids our own frames carry. Raises ConfigError for a
    connection string outside CONNECTION_FORMS, DriverError when the port cannot be opened.
    """
    check_connection_string(connection)
    device = connection.split(",", 1)[0]
    if device.startswith("/dev/") and os.path.isfile(device):
        # A serial port is a character device; pymavlink reads a regular file as a log (or runs it)
        raise ConfigError(f"MAVLink connection {connection!r}: {device} is a regular file, not a serial port")
    mavlink2 = _dialect()
    from pymavlink import mavutil

    try:
        conn = mavutil.mavlink_connection(
            connection,
            baud=baud,
            source_system=source_system,
            source_component=source_component,
            robust_parsing=True,
        )
    except (OSError, ValueError, ImportError) as exc:
        # bind/connect/serial failures (pyserial's SerialException is an OSError); ImportError:
        # a serial port without pyserial installed.
        raise DriverError(f"cannot open MAVLink connection {connection!r}: {exc}") from exc
    # See the module docstring: a per-connection MAVLink 2 protocol object, no global auto-switch.
    conn.mav = mavlink2.MAVLink(conn, srcSystem=source_system, srcComponent=source_component)
    conn.mav.robust_parsing = True  # undecodable bytes become BAD_DATA messages instead of exceptions
    conn.WIRE_PROTOCOL_VERSION = mavlink2.WIRE_PROTOCOL_VERSION
    conn.first_byte = False
    return conn


@dataclass(frozen=True)
class LinkCounters:
    """What the receiver saw on the link, and what its decoder did with the decodable part."""

    messages: int  # everything the parser returned, BAD_DATA included
    bad_crc: int  # frames whose checksum did not match (pymavlink: BAD_DATA "invalid MAVLink CRC")
    bad_data: int  # other undecodable bytes: bad prefix, bad length, bad signature, ...
    unknown: int  # well-formed frames of a message id the dialect does not know
    read_errors: int  # exceptions raised by the reader, skipped
    decoder: TruthCounters

    @property
    def dropped(self) -> int:
        return self.bad_crc + self.bad_data + self.unknown + self.read_errors + self.decoder.rejected

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["decoder"] = self.decoder.as_dict()
        return d


class _Throttle:
    """At most one log line per key per interval; says how many were suppressed in between."""

    def __init__(self, interval_s: float) -> None:
        self.interval_s = interval_s
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}

    def __call__(self, key: str, now: float) -> int | None:
        """None: stay quiet; else the number suppressed since the last line for this key."""
        last = self._last.get(key)
        if last is not None and now - last < self.interval_s:
            self._suppressed[key] = self._suppressed.get(key, 0) + 1
            return None
        self._last[key] = now
        return self._suppressed.pop(key, 0)


class MavlinkReceiver:
    """Reads a MAVLink link and returns validated truth fixes (see module docstring).

    `clock` gives the receive times (`TruthFix.received`, heartbeat times), onto which the decoder
    maps the autopilot's time_boot for `TruthFix.stamp`: wall time by default, so that stamps
    compare across the runtime's processes. Timeouts use a monotonic clock.

    `on_drop(reason, detail)`, if given, is called for every message dropped (reason one of
    DROP_REASONS), beside the counters and the throttled log: e.g. a node's `count_drop`.
    """

    def __init__(
        self,
        connection: str,
        decoder: TruthDecoder,
        *,
        source_system: int = 255,
        source_component: int = 0,
        baud: int = 57600,
        heartbeat_timeout_s: float = DEFAULT_HEARTBEAT_TIMEOUT_S,
        clock: Callable[[], float] = time.time,
        on_drop: Callable[[str, str], None] | None = None,
    ) -> None:
        self.connection = connection
        self.decoder = decoder
        self.on_drop = on_drop
        self.heartbeat_timeout_s = heartbeat_timeout_s
        self._clock = clock
        self._throttle = _Throttle(LOG_INTERVAL_S)
        self._messages = self._bad_crc = self._bad_data = self._unknown = self._read_errors = 0
        self.last_rejection: Rejection | None = None
        self._conn: Any = open_connection(
            connection, source_system=source_system, source_component=source_component, baud=baud
        )

    @classmethod
    def from_params(
        cls,
        params: MavlinkParams,
        *,
        clock: Callable[[], float] = time.time,
        on_drop: Callable[[str, str], None] | None = None,
    ) -> MavlinkReceiver:
        decoder = TruthDecoder(
            GeodeticOrigin(*params.origin),
            params.system_id,
            params.max_speed_mps,
            jump_slack_m=params.jump_slack_m,
            max_range_m=params.max_range_m,
            local_offset=params.local_offset,
            sources=frozenset(FixSource(s) for s in params.sources),
        )
        return cls(
            params.connection,
            decoder,
            baud=params.baud,
            heartbeat_timeout_s=params.heartbeat_timeout_s,
            clock=clock,
            on_drop=on_drop,
        )

    # -- lifetime ----------------------------------------------------------------------------

    def close(self) -> None:
        """Close the port. Idempotent."""
        conn, self._conn = self._conn, None
        if conn is not None:
            conn.close()

    @property
    def closed(self) -> bool:
        return self._conn is None

    def __enter__(self) -> MavlinkReceiver:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def local_address(self) -> tuple[str, int] | None:
        """(host, port) the socket is bound to, e.g. the port chosen for udpin:127.0.0.1:0."""
        sock = getattr(self._conn, "port", None)
        try:
            host, port = sock.getsockname()[:2]
        except (AttributeError, OSError, TypeError, ValueError):  # serial port, closed socket
            return None
        return str(host), int(port)

    # -- state -------------------------------------------------------------------------------

    @property
    def counters(self) -> LinkCounters:
        return LinkCounters(
            self._messages,
            self._bad_crc,
            self._bad_data,
            self._unknown,
            self._read_errors,
            self.decoder.counters,
        )

    @property
    def heartbeat(self) -> HeartbeatState | None:
        return self.decoder.heartbeat

    def link_alive(self) -> bool:
        """True while the drone's heartbeat is younger than `heartbeat_timeout_s`."""
        return self.decoder.link_alive(self._clock(), self.heartbeat_timeout_s)

    # -- reading -----------------------------------------------------------------------------

    def poll(self, timeout: float) -> list[TruthFix]:
        """Wait up to `timeout` s for a fix; then also take whatever else is already waiting.

        Returns the fixes in arrival order (empty after a quiet timeout). Returns early once a fix
        has arrived and the socket is drained, so a caller looping on poll() publishes each fix
        with no added delay.
        """
        if self._conn is None:
            raise DriverError(f"MAVLink connection {self.connection!r} is closed")
        if not math.isfinite(timeout) or timeout < 0:
            raise ValueError(f"timeout must be a finite number >= 0, got {timeout}")
        deadline = time.monotonic() + timeout
        fixes: list[TruthFix] = []
        for _ in range(MAX_MESSAGES_PER_POLL):
            remaining = 0.0 if fixes else deadline - time.monotonic()
            msg = self._recv(remaining)
            if msg is None:
                if fixes or remaining <= 0:
                    break
                continue
            fix = self._handle(msg)
            if fix is not None:
                fixes.append(fix)
        return fixes

    def _recv(self, wait_s: float) -> Any:
        try:
            if wait_s > 0:
                return self._conn.recv_match(blocking=True, timeout=wait_s)
            return self._conn.recv_match(blocking=False)
        except OSError as exc:  # the socket itself failed: nothing to skip, the caller must know
            raise DriverError(f"MAVLink connection {self.connection!r}: {exc}") from exc
        except Exception as exc:  # a reader bug on some odd frame must not stop the link: count, skip
            self._read_errors += 1
            self._dropped("read_error", f"reader raised {type(exc).__name__}: {exc}")
            return None

    def _handle(self, msg: Any) -> TruthFix | None:
        self._messages += 1
        now = self._clock()
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            reason = str(getattr(msg, "reason", ""))
            if "CRC" in reason:  # pymavlink: "invalid MAVLink CRC in msgID ..."
                self._bad_crc += 1
                self._dropped("bad_crc", reason)
            else:
                self._bad_data += 1
                self._dropped("bad_data", reason)
            return None
        if mtype.startswith("UNKNOWN_"):
            self._unknown += 1
            if self.on_drop is not None:  # autopilot chatter, not a fault: counted, never logged
                self.on_drop("unknown", mtype)
            return None
        result = self.decoder.feed(msg, now)
        if isinstance(result, Rejection):
            self.last_rejection = result
            what = f"{result.msg_type} from system {result.system_id}: {result.detail}"
            self._dropped(result.reason.value, what)
            return None
        return result

    def _dropped(self, reason: str, text: str) -> None:
        if self.on_drop is not None:
            self.on_drop(reason, text)
        self._log(reason, text)

    def _log(self, key: str, text: str) -> None:
        suppressed = self._throttle(key, time.monotonic())
        if suppressed is not None:
            more = f" ({suppressed} more since the last report)" if suppressed else ""
            log.warning("%s: dropped (%s): %s%s", self.connection, key, text, more)


# --------------------------------------------------------------------------------------------
# Config


def _valid_connection(value: str) -> str:
    try:
        return check_connection_string(value)
    except ConfigError as exc:
        raise ValueError(str(exc)) from None


def _valid_origin(value: tuple[float, float, float]) -> tuple[float, float, float]:
    GeodeticOrigin(*value)  # raises ValueError with the reason
    return value


FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
#: A connection string of CONNECTION_FORMS. Shared with the deployment's [mavlink] section
#: (runtime/nodes/settings.py), so a bad one fails when the file is loaded, naming it.
ConnectionString = Annotated[str, AfterValidator(_valid_connection)]
#: (lat deg, lon deg, alt m) that GeodeticOrigin accepts; shared likewise.
OriginLatLonAlt = Annotated[tuple[FiniteFloat, FiniteFloat, FiniteFloat], AfterValidator(_valid_origin)]


class MavlinkParams(Frozen):
    """The MAVLink bridge's configuration (one table of a node's config file)."""

    connection: ConnectionString = Field(
        description="pymavlink connection string: vehicle udpin:0.0.0.0:14550, sim udpin:127.0.0.1:P"
    )
    system_id: int = Field(1, ge=1, le=255, description="the drone's MAVLink system id; others are rejected")
    origin: OriginLatLonAlt = Field(
        description="geodetic origin of the global frame: lat deg, lon deg, alt m (AMSL, as MAVLink's alt)"
    )
    max_speed_mps: float = Field(
        30.0,
        gt=0,
        allow_inf_nan=False,
        description="fastest plausible drone speed; faster jumps are rejected, m/s",
    )
    jump_slack_m: float = Field(
        0.5,
        ge=0,
        allow_inf_nan=False,
        description="distance always allowed between fixes (position noise), m",
    )
    max_range_m: float = Field(
        20_000.0, gt=0, allow_inf_nan=False, description="farthest plausible distance from the origin, m"
    )
    local_offset: tuple[FiniteFloat, FiniteFloat, FiniteFloat] | None = Field(
        None,
        description="ENU position of the autopilot's LOCAL_POSITION_NED origin, m; required with that source",
    )
    sources: list[Literal["global_position_int", "local_position_ned"]] = Field(
        default_factory=lambda: ["global_position_int"],
        min_length=1,
        description="position messages that produce fixes",
    )
    heartbeat_timeout_s: float = Field(
        DEFAULT_HEARTBEAT_TIMEOUT_S,
        gt=0,
        allow_inf_nan=False,
        description="link counts as lost after this long without heartbeat, s",
    )
    baud: int = Field(57600, gt=0, description="serial connections only: baud rate")

    @field_validator("sources")
    @classmethod
    def _local_needs_its_offset(cls, value: list[str], info: ValidationInfo) -> list[str]:
        # At load time, naming the field, rather than when the bridge builds its decoder. A
        # local_offset that failed its own validation is absent from info.data: reported there.
        offset = info.data.get("local_offset", ())
        if "local_position_ned" in value and offset is None:
            raise ValueError(LOCAL_OFFSET_REQUIRED)
        return value


__all__ = [
    "CONNECTION_FORMS",
    "DROP_REASONS",
    "ConnectionString",
    "LinkCounters",
    "MavlinkParams",
    "MavlinkReceiver",
    "OriginLatLonAlt",
    "check_connection_string",
    "open_connection",
]
