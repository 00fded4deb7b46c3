"""MAVLink telemetry -> the drone's position in the project's global frame: pure, no sockets.

The global frame Sigma_G (DESIGN.md, "Frames and units") is a local tangent plane: x east, y north,
z up, around a configured geodetic origin; headings count counter-clockwise from x (east). MAVLink
speaks two other frames, converted here:

- GLOBAL_POSITION_INT: WGS84 latitude/longitude in 1e-7 deg, altitude in mm, velocity in cm/s
  north/east/down. Converted with pymap3d (geodetic -> ENU around the origin).
- LOCAL_POSITION_NED: metres in the autopilot's local NED frame (x north, y east, z down) around
  the autopilot's own EKF origin. ENU is (x, y, z) = (y_ned, x_ned, -z_ned), plus the ENU offset of
  that EKF origin in our frame (`local_offset`; zero in simulation, where the emulator uses our
  origin).

`TruthDecoder` validates every message before it becomes a `TruthFix`: a message from another
system, an absurd position, a jump faster than the drone can fly or a time going backwards is a
typed `Rejection`, counted by reason; a caller logs and drops it and keeps running. It also tracks
the drone's HEARTBEAT (armed flag, last time seen) for link health.

A fix is stamped with the instant the autopilot measured it, on the receiver's clock: its
time_boot mapped by the boot's clock offset (`BootClock`), not with its receive time, which lags
by the link's latency and its jitter (on the example log up to 2.2 s beyond its minimum). The
receive time is kept beside it (`TruthFix.received`).

Nothing here imports pymavlink: messages are duck-typed (`MavMessage`), so the cores and their
tests stay light, and any object with the same attributes (a replayed log, a hand-built fake) works.
"""

from __future__ import annotations

import math
from collections import Counter, deque
from dataclasses import dataclass, field, fields
from enum import StrEnum
from typing import Any, Protocol

import pymap3d

from runtime.messages import MAX_ALTITUDE_M, MAX_POSITION_M

#: MAV_MODE_FLAG_SAFETY_ARMED (common.xml): bit 7 of HEARTBEAT.base_mode.
MAV_MODE_FLAG_SAFETY_ARMED = 128
#: MAV_TYPE_GCS: ground stations send heartbeats too; they say nothing about the drone.
MAV_TYPE_GCS = 6
#: MAV_AUTOPILOT_INVALID: what components that are not flight controllers (gimbals, companion
#: computers, ground stations) put in HEARTBEAT.autopilot.
MAV_AUTOPILOT_INVALID = 8
#: GLOBAL_POSITION_INT.hdg when the heading is unknown (UINT16_MAX, common.xml).
HDG_UNKNOWN = 65535

#: A drone whose HEARTBEAT has not been seen for this long is taken as disconnected. MAVLink leaves
#: the number to the channel; on 1 Hz RF links "four or five missed heartbeats" is the convention
#: (mavlink.io, heartbeat protocol), and dronekit warns after 5 s too.
DEFAULT_HEARTBEAT_TIMEOUT_S = 5.0
#: time_boot_ms stepping back by more than this may be an autopilot reboot (its clock restarted at
#: 0); a smaller step back (two telemetry links, a reordered datagram) is always rejected. Same
#: figure as the tlog reader (runtime/scenario/recorded.py), which sees both on the example log.
REBOOT_BACKSTEP_S = 2.0
#: A larger step back is a reboot only if the new boot can have started after our last fix of the
#: source: its time_boot at most the receive time since that fix plus this slack (the two fixes'
#: link latencies differ). A late or replayed datagram of the same boot (time_boot 597 s after
#: fixes up to 600.9 s, a second later) fails it and is `time_backwards`. The example log's reboot:
#: time_boot 18.9 s after an 18.8 s silence.
REBOOT_CLOCK_SLACK_S = 2.0
#: ... unless this many step-back fixes in a row, each after the previous one, say otherwise: the
#: receiver's clock was stepped back (NTP) while the drone rebooted, and the new boot would be
#: refused until its time_boot passed the old one's. The same escape as JUMP_REANCHOR_AFTER's.
REBOOT_CONFIRM_AFTER = 5
#: A boot's epoch (receive time - time_boot: when it began, plus the link's latency) only grows
#: with latency. A datagram in time order whose epoch lies more than this before the boot's
#: earliest is from an earlier boot (a late copy arriving after a reboot: its time_boot is later
#: than the new boot's) and is `time_backwards`. REBOOT_CONFIRM_AFTER in a row re-anchor the
#: epoch instead: the receiver's clock was stepped back. 2 s covers hours of a crystal's drift.
BOOT_EPOCH_SLACK_S = 2.0
#: After this many consecutive jump rejections, the reference fix is taken to be the bad one and
#: the decoder re-anchors on the current fix; otherwise one glitch would reject every later fix.
JUMP_REANCHOR_AFTER = 5
#: A fix's stamp is time_boot + the smallest (receive time - time_boot) of the boot's fixes over
#: about this long (`BootClock`): the sample instant plus the link's least latency. Not the
#: smallest of the whole boot, so that a receiver clock stepped forward (NTP on a computer without
#: a battery-backed clock) or a drone crystal slower than ours is followed within this window
#: rather than never. On the example log's two boots the stamps' lag beyond the link's least
#: latency is p95 0.06 / 0.17 s with 120 s (the whole boot's minimum: 0.06 / 0.14 s; 60 s:
#: 0.06 / 0.18 s; 30 s: 0.08 / 0.21 s; the receive time: 0.80 / 0.97 s).
CLOCK_WINDOW_S = 120.0
#: The window is kept as per-bucket minima (by time_boot): memory stays CLOCK_WINDOW_S /
#: CLOCK_BUCKET_S entries whatever the message rate, and the window is 110-120 s long.
CLOCK_BUCKET_S = 10.0

#: Why LOCAL_POSITION_NED needs an explicit local_offset (TruthDecoder and MavlinkParams say it).
LOCAL_OFFSET_REQUIRED = (
    "sources has local_position_ned but local_offset is not set: LOCAL_POSITION_NED is around the"
    " autopilot's EKF origin (where it first had GPS), not the configured origin, so give its ENU"
    " position in the global frame as local_offset ((0, 0, 0) only in simulation), or use"
    ' sources = ["global_position_int"]'
)

#: The simulation's geodetic origin: PX4 SITL's default home (Zurich, 488 m AMSL). Any fixed point
#: works; a well-known one makes sim logs open at a recognisable place in ground-station tools.
SIM_ORIGIN_LAT_LON_ALT = (47.397742, 8.545594, 488.0)


class MavMessage(Protocol):
    """What the decoder needs of a pymavlink message (MAVLink_message): type and source ids."""

    def get_type(self) -> str: ...
    def get_srcSystem(self) -> int: ...
    def get_srcComponent(self) -> int: ...


# --------------------------------------------------------------------------------------------
# Frames


@dataclass(frozen=True)
class GeodeticOrigin:
    """The geodetic point (WGS84 lat/lon in degrees, altitude in m) where Sigma_G has (0, 0, 0).

    `alt` must be in the same vertical datum as the altitudes converted with it: MAVLink's
    GLOBAL_POSITION_INT.alt is above mean sea level, pymap3d's is ellipsoidal. Using AMSL for both
    shifts everything by the local geoid undulation, which is constant over a site (its change
    across a few km is centimetres), so the local frame is unaffected.
    """

    lat: float
    lon: float
    alt: float = 0.0

    def __post_init__(self) -> None:
        if not all(math.isfinite(v) for v in (self.lat, self.lon, self.alt)):
            raise ValueError(f"origin must be finite, got {self}")
        if not (-90.0 < self.lat < 90.0) or not (-180.0 <= self.lon <= 180.0):
            # The poles are excluded: east and north are undefined there.
            raise ValueError(f"origin lat must be in (-90, 90) and lon in [-180, 180] deg, got {self}")

    def to_local(self, lat: float, lon: float, alt: float) -> tuple[float, float, float]:
        """Geodetic (deg, deg, m) -> (x east, y north, z up) in m around this origin."""
        e, n, u = pymap3d.geodetic2enu(lat, lon, alt, self.lat, self.lon, self.alt)
        return float(e), float(n), float(u)

    def to_geodetic(self, x: float, y: float, z: float) -> tuple[float, float, float]:
        """(x east, y north, z up) in m around this origin -> geodetic (lat deg, lon deg, alt m)."""
        lat, lon, alt = pymap3d.enu2geodetic(x, y, z, self.lat, self.lon, self.alt)
        return float(lat), float(lon), float(alt)


SIM_ORIGIN = GeodeticOrigin(*SIM_ORIGIN_LAT_LON_ALT)


# --------------------------------------------------------------------------------------------
# Results


class FixSource(StrEnum):
    """Which MAVLink message a fix came from."""

    GLOBAL_POSITION_INT = "global_position_int"
    LOCAL_POSITION_NED = "local_position_ned"


class RejectReason(StrEnum):
    WRONG_SYSTEM = "wrong_system"  # source system id is not the configured drone's
    NO_FIX = "no_fix"  # lat = lon = 0: the autopilot's "no position yet"
    # lat/lon off the globe, farther than max_range_m from the origin, or beyond target/truth's
    # bounds (|x|, |y| <= MAX_POSITION_M, |z| <= MAX_ALTITUDE_M: a fix must be publishable)
    OUT_OF_RANGE = "out_of_range"
    JUMP = "jump"  # moved farther (horizontally) than max_speed_mps allows since the source's last fix
    TIME_BACKWARDS = "time_backwards"  # time_boot_ms not after the source's last fix (copy, reordering)
    BAD_MESSAGE = "bad_message"  # a field is missing, not a number, or not finite


class DecodeError(ValueError):
    """A message that cannot become a fix; `reason` says which rule it broke."""

    def __init__(self, reason: RejectReason, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


@dataclass(frozen=True)
class LocalSample:
    """One position message in Sigma_G (m, m/s; x east, y north, z up) at the drone's boot time (s)."""

    time_boot_s: float
    x: float
    y: float
    z: float
    vx: float
    vy: float
    vz: float


@dataclass(frozen=True)
class TruthFix:
    """The drone's position from its own telemetry, in Sigma_G.

    Three times: `source_time_s` is the autopilot's time_boot_ms (the sample instant, on the
    drone's clock); `stamp` is that instant on the receiver's clock (what the rest of the runtime
    compares against: `BootClock`), i.e. the measurement time plus the link's least latency;
    `received` is when the message arrived, on the receiver's clock. `stamp <= received` always;
    the difference is the latency beyond the link's least (0 on loopback, up to 2.2 s on the
    example log's radio link).
    """

    stamp: float
    x: float
    y: float
    z: float
    source: FixSource
    source_time_s: float
    system_id: int
    vx: float
    vy: float
    vz: float
    received: float


@dataclass(frozen=True)
class Rejection:
    """A message the decoder refused, and why (for counters and rate-limited logs)."""

    stamp: float
    reason: RejectReason
    detail: str
    msg_type: str
    system_id: int


@dataclass(frozen=True)
class HeartbeatState:
    """The drone's last autopilot HEARTBEAT."""

    stamp: float  # receive time of the last heartbeat (receiver's clock), s
    system_id: int
    component_id: int
    armed: bool  # base_mode & MAV_MODE_FLAG_SAFETY_ARMED
    mav_type: int  # MAV_TYPE (2 = quadrotor)
    autopilot: int  # MAV_AUTOPILOT (3 = ArduPilot, 12 = PX4)
    base_mode: int
    custom_mode: int
    system_status: int  # MAV_STATE (4 = active)
    count: int  # heartbeats accepted so far


@dataclass(frozen=True)
class TruthCounters:
    """What the decoder did with the messages it was fed."""

    fixes: int = 0
    heartbeats: int = 0
    ignored: int = 0  # other message types, heartbeats of non-autopilot components, disabled sources
    reboots: int = 0  # time_boot_ms restarted (a new boot): the source's history was reset, fix kept
    reanchors: int = 0  # the jump reference was replaced after JUMP_REANCHOR_AFTER jumps in a row
    # accepted fixes that moved farther vertically than max_speed_mps allows (horizontally they
    # did not): the autopilot's altitude datum switching (ArduPilot: +588 m on the example log)
    altitude_steps: int = 0
    wrong_system: int = 0
    no_fix: int = 0
    out_of_range: int = 0
    jump: int = 0
    time_backwards: int = 0
    bad_message: int = 0

    @property
    def rejected(self) -> int:
        return sum(getattr(self, r.value) for r in RejectReason)

    def as_dict(self) -> dict[str, int]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


# --------------------------------------------------------------------------------------------
# Pure message decoders


def _field(msg: Any, name: str) -> float:
    try:
        value = float(getattr(msg, name))
    except (AttributeError, TypeError, ValueError):
        raise DecodeError(RejectReason.BAD_MESSAGE, f"field {name!r} missing or not a number") from None
    if not math.isfinite(value):
        raise DecodeError(RejectReason.BAD_MESSAGE, f"field {name!r} is {value}")
    return value


def decode_global_position_int(msg: Any, origin: GeodeticOrigin) -> LocalSample:
    """GLOBAL_POSITION_INT -> Sigma_G. Raises DecodeError for 0/0, off-globe or malformed fields.

    Resolution: 1e-7 deg is 1.1 cm of latitude (less of longitude away from the equator), 1 mm of
    altitude, 1 cm/s of velocity.
    """
    t_ms = _field(msg, "time_boot_ms")
    lat_e7, lon_e7, alt_mm = _field(msg, "lat"), _field(msg, "lon"), _field(msg, "alt")
    vn, ve, vd = _field(msg, "vx"), _field(msg, "vy"), _field(msg, "vz")
    if lat_e7 == 0 and lon_e7 == 0:
        # ArduPilot and PX4 send zeros before their first GPS fix. Only both zero: a real position
        # on the equator or the prime meridian has one of them 0.
        raise DecodeError(RejectReason.NO_FIX, "lat = lon = 0 (no position yet)")
    lat, lon = lat_e7 * 1e-7, lon_e7 * 1e-7
    if abs(lat) > 90.0 or abs(lon) > 180.0:
        raise DecodeError(RejectReason.OUT_OF_RANGE, f"lat {lat:.7f}, lon {lon:.7f} deg is off the globe")
    x, y, z = origin.to_local(lat, lon, alt_mm * 1e-3)
    # NED velocity (cm/s) -> ENU (m/s).
    return LocalSample(t_ms * 1e-3, x, y, z, ve * 1e-2, vn * 1e-2, -vd * 1e-2)


def decode_local_position_ned(msg: Any) -> LocalSample:
    """LOCAL_POSITION_NED -> ENU around the autopilot's local origin: x = y_ned (east),
    y = x_ned (north), z = -z_ned (up); velocities likewise. Raises DecodeError on bad fields."""
    t_ms = _field(msg, "time_boot_ms")
    xn, ye, zd = _field(msg, "x"), _field(msg, "y"), _field(msg, "z")
    vxn, vye, vzd = _field(msg, "vx"), _field(msg, "vy"), _field(msg, "vz")
    return LocalSample(t_ms * 1e-3, ye, xn, -zd, vye, vxn, -vzd)


# --------------------------------------------------------------------------------------------
# The validating decoder


class BootClock:
    """Maps one boot's time_boot onto the receiver's clock: stamp = time_boot + offset.

    The offset is the smallest receive time - time_boot seen over the last CLOCK_WINDOW_S of
    time_boot: when the boot began plus the link's least latency. Every fix's stamp is then its
    sample instant plus that least latency, whatever the latency of its own datagram; the receive
    time would add the jitter (on the example log p95 0.8 / 1.0 s). Pure, O(1) memory.

    Stamps never exceed the receive time (the offset includes the current fix's), and they
    increase with time_boot as long as the receiver's clock does: the offset only decreases when
    the current fix sets it, and then the stamp is that fix's receive time, after every earlier
    stamp. A receiver clock stepped forward is followed once the window has passed.
    """

    def __init__(self) -> None:
        self._buckets: deque[tuple[int, float]] = deque()  # (time_boot // CLOCK_BUCKET_S, least offset)

    def stamp(self, time_boot_s: float, received: float) -> float:
        """Take one fix (in time_boot order) into the offset and return its stamp."""
        k = math.floor(time_boot_s / CLOCK_BUCKET_S)
        offset = received - time_boot_s
        b = self._buckets
        if b and b[-1][0] >= k:  # same bucket (time_boot only grows within a boot)
            b[-1] = (b[-1][0], min(b[-1][1], offset))
        else:
            b.append((k, offset))
        while b[0][0] <= k - round(CLOCK_WINDOW_S / CLOCK_BUCKET_S):
            b.popleft()
        return time_boot_s + min(o for _, o in b)


@dataclass
class _SourceTrack:
    """Per-source memory: the last in-order fix (its time_boot and receive time), the jump
    reference, the current run of jumps, and the current run of reboot-like step-backs."""

    last_t: float | None = None
    last_now: float = 0.0  # receive time of the message that set last_t
    ref: tuple[float, float, float, float] | None = None  # (t, x, y, z) of the jump reference
    jump_run: int = 0
    back_t: float | None = None  # time_boot of the last step-back rejected as not a reboot
    back_run: int = 0  # such step-backs in a row, each after the previous
    epoch: float | None = None  # the boot's earliest receive time - time_boot (BOOT_EPOCH_SLACK_S)
    early_run: int = 0  # datagrams in a row rejected as from before the boot's epoch
    # Stamps. Apart from `epoch`: that one is the whole boot's minimum, so that a late datagram
    # of an earlier boot is told apart however long ago; this one forgets, to follow the clocks.
    clock: BootClock = field(default_factory=BootClock)


class TruthDecoder:
    """Validates telemetry of one drone and turns its position messages into `TruthFix`es.

    Feed every received message to `feed(msg, now)`; it returns a `TruthFix`, a `Rejection`, or
    None for a message that is consumed (HEARTBEAT) or not ours to use. Each position source keeps
    its own time and jump history: GLOBAL_POSITION_INT and LOCAL_POSITION_NED of the same instant
    carry the same time_boot_ms and would otherwise reject each other as "time backwards".

    Parameters:
        origin: geodetic origin of Sigma_G.
        expected_system_id: the drone's MAVLink system id (1..255); anything else is rejected.
        max_speed_mps: the fastest the drone can move; a horizontal jump implying more is
            rejected, a vertical one only counted (`altitude_steps`: see `feed`).
        jump_slack_m: distance always allowed between fixes on top of max_speed * dt, so that
            position noise between closely spaced fixes (GPS: decimetres) is not a "jump".
        max_range_m: farthest plausible distance from the origin; beyond it a position is absurd
            (and a tangent plane is no longer a good map of the ground).
        sources: which position messages produce fixes. GLOBAL_POSITION_INT only by default:
            LOCAL_POSITION_NED is around the autopilot's EKF origin, which on a vehicle is not ours.
        local_offset: ENU position (m) of the autopilot's LOCAL_POSITION_NED origin in Sigma_G;
            required when `sources` has LOCAL_POSITION_NED (ValueError otherwise), as no default
            is right: (0, 0, 0) holds only in simulation, and on the example log puts the two
            sources 6 m apart, so the published track alternated between them.
        reboot_backstep_s: see REBOOT_BACKSTEP_S.
    """

    def __init__(
        self,
        origin: GeodeticOrigin,
        expected_system_id: int,
        max_speed_mps: float = 30.0,
        *,
        jump_slack_m: float = 0.5,
        max_range_m: float = 20_000.0,
        local_offset: tuple[float, float, float] | None = None,
        sources: frozenset[FixSource] = frozenset({FixSource.GLOBAL_POSITION_INT}),
        reboot_backstep_s: float = REBOOT_BACKSTEP_S,
    ) -> None:
        if not 1 <= expected_system_id <= 255:
            raise ValueError(f"expected_system_id must be 1..255, got {expected_system_id}")
        for name, value in (
            ("max_speed_mps", max_speed_mps),
            ("max_range_m", max_range_m),
            ("reboot_backstep_s", reboot_backstep_s),
        ):
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number, got {value}")
        if not (math.isfinite(jump_slack_m) and jump_slack_m >= 0):
            raise ValueError(f"jump_slack_m must be >= 0, got {jump_slack_m}")
        sources = frozenset(FixSource(s) for s in sources)
        if not sources:
            raise ValueError("sources must name at least one position message")
        if local_offset is not None and (
            len(local_offset) != 3 or not all(math.isfinite(v) for v in local_offset)
        ):
            raise ValueError(f"local_offset must be 3 finite numbers, got {local_offset}")
        if FixSource.LOCAL_POSITION_NED in sources and local_offset is None:
            raise ValueError(LOCAL_OFFSET_REQUIRED)
        self.origin = origin
        self.expected_system_id = expected_system_id
        self.max_speed_mps = max_speed_mps
        self.jump_slack_m = jump_slack_m
        self.max_range_m = max_range_m
        self.local_offset = None if local_offset is None else tuple(float(v) for v in local_offset)
        self.sources = sources
        self.reboot_backstep_s = reboot_backstep_s
        self._tracks = {s: _SourceTrack() for s in FixSource}
        self._counts: Counter[str] = Counter()
        self._heartbeat: HeartbeatState | None = None

    # -- state -------------------------------------------------------------------------------

    @property
    def counters(self) -> TruthCounters:
        return TruthCounters(**self._counts)

    @property
    def heartbeat(self) -> HeartbeatState | None:
        """The drone's last autopilot heartbeat, or None before the first one."""
        return self._heartbeat

    def link_alive(self, now: float, timeout_s: float = DEFAULT_HEARTBEAT_TIMEOUT_S) -> bool:
        """True when the drone's heartbeat was received within `timeout_s` before `now`."""
        hb = self._heartbeat
        return hb is not None and now - hb.stamp <= timeout_s

    # -- input -------------------------------------------------------------------------------

    def feed(self, msg: MavMessage, now: float) -> TruthFix | Rejection | None:
        """Decode one message received at `now` (the receiver's clock, s)."""
        try:
            mtype = msg.get_type()
            system_id = int(msg.get_srcSystem())
        except Exception:  # not a MAVLink message at all: count it, never crash the caller
            return self._reject(now, RejectReason.BAD_MESSAGE, "not a MAVLink message", "?", -1)
        if mtype == "HEARTBEAT":
            return self._heartbeat_msg(msg, now, system_id)
        source = _SOURCES.get(mtype)
        if source is None or source not in self.sources:
            self._counts["ignored"] += 1
            return None
        if system_id != self.expected_system_id:
            return self._reject(
                now,
                RejectReason.WRONG_SYSTEM,
                f"system {system_id}, expected {self.expected_system_id}",
                mtype,
                system_id,
            )
        try:
            sample = self._decode(msg, source)
        except DecodeError as err:
            return self._reject(now, err.reason, err.detail, mtype, system_id)
        track = self._tracks[source]
        t = sample.time_boot_s
        if (
            track.epoch is not None
            and t > (track.last_t or 0.0)
            and now - t < track.epoch - BOOT_EPOCH_SLACK_S
        ):
            track.early_run += 1
            if track.early_run < REBOOT_CONFIRM_AFTER:
                return self._reject(
                    now,
                    RejectReason.TIME_BACKWARDS,
                    f"time_boot {t:.3f} s: sent {track.epoch - (now - t):.1f} s before this boot began"
                    " (a datagram of an earlier boot)",
                    mtype,
                    system_id,
                )
            track.epoch = now - t  # our clock was stepped back: the boot goes on from here
        if track.last_t is not None and t <= track.last_t:
            if self._rebooted(track, t, now):
                # The autopilot restarted: its clock and its EKF start afresh, so must our history
                # (the clock offset of the stamps too). No jump check against the old boot's fix:
                # time_boot restarted, so the old fix's time bounds nothing (the drone may have been
                # carried elsewhere during the silence), and the clock rule above already refused
                # an old datagram. The new boot's fixes are checked against each other as usual.
                self._counts["reboots"] += 1
                self._tracks[source] = track = _SourceTrack()
            else:
                detail = f"time_boot {t:.3f} s not after the last fix's {track.last_t:.3f} s"
                if t < track.last_t - self.reboot_backstep_s:
                    detail += f", {now - track.last_now:.1f} s ago (too late a time for a reboot)"
                return self._reject(now, RejectReason.TIME_BACKWARDS, detail, mtype, system_id)
        vertical_step = False
        if track.ref is not None:
            # Horizontal distance only: the truth is used in the plane (the tracker, the ground
            # station's errors), and the autopilot's altitude can step with no motion at all:
            # ArduPilot reports height above home until its EKF origin has a GPS altitude, then
            # AMSL, +588 m once per boot on the example log. A 3-D check rejected the first 5
            # correct fixes after it (2-2.6 s of truth per boot), then re-anchored. The vertical
            # step is counted (`altitude_steps`) and the fix kept: its horizontal position is good.
            t0, x0, y0, z0 = track.ref
            dist = math.hypot(sample.x - x0, sample.y - y0)
            allowed = self.max_speed_mps * (t - t0) + self.jump_slack_m
            vertical_step = abs(sample.z - z0) > allowed
            if dist > allowed:
                if track.jump_run < JUMP_REANCHOR_AFTER:
                    track.jump_run += 1
                    # last_t still advances: the message is in time order, only its position is bad.
                    track.last_t, track.last_now = t, now
                    track.back_run = 0
                    return self._reject(
                        now,
                        RejectReason.JUMP,
                        f"{dist:.1f} m horizontally in {t - t0:.3f} s (allowed {allowed:.1f} m at "
                        f"{self.max_speed_mps:g} m/s)",
                        mtype,
                        system_id,
                    )
                # Several jumps in a row agree with each other, not with the reference: re-anchor.
                self._counts["reanchors"] += 1
        if vertical_step:
            self._counts["altitude_steps"] += 1
        track.last_t, track.last_now = t, now
        track.epoch = now - t if track.epoch is None else min(track.epoch, now - t)
        track.ref = (t, sample.x, sample.y, sample.z)
        track.jump_run = track.back_run = track.early_run = 0
        self._counts["fixes"] += 1
        stamp = track.clock.stamp(t, now)
        return TruthFix(
            stamp, sample.x, sample.y, sample.z, source, t, system_id, sample.vx, sample.vy, sample.vz, now
        )

    # -- internals ---------------------------------------------------------------------------

    def _rebooted(self, track: _SourceTrack, t: float, now: float) -> bool:
        """Whether time_boot `t`, not after the track's last fix, starts a new boot (see
        REBOOT_BACKSTEP_S, REBOOT_CLOCK_SLACK_S, REBOOT_CONFIRM_AFTER)."""
        assert track.last_t is not None
        if t >= track.last_t - self.reboot_backstep_s:
            return False  # a duplicate or a reordered datagram
        if t <= now - track.last_now + REBOOT_CLOCK_SLACK_S:
            return True  # the new boot began after the last fix arrived
        # Too late a time for a reboot: most likely an old datagram. Several in a row, in order
        # among themselves, are a new boot seen through a clock that was stepped back.
        run_goes_on = track.back_t is not None and track.back_run > 0 and t > track.back_t
        track.back_run = track.back_run + 1 if run_goes_on else 1
        track.back_t = t
        return track.back_run >= REBOOT_CONFIRM_AFTER

    def _decode(self, msg: Any, source: FixSource) -> LocalSample:
        if source is FixSource.GLOBAL_POSITION_INT:
            s = decode_global_position_int(msg, self.origin)
        else:
            raw = decode_local_position_ned(msg)
            assert self.local_offset is not None  # __init__ requires it with this source
            ox, oy, oz = self.local_offset
            s = LocalSample(raw.time_boot_s, raw.x + ox, raw.y + oy, raw.z + oz, raw.vx, raw.vy, raw.vz)
        r = math.sqrt(s.x * s.x + s.y * s.y + s.z * s.z)
        if r > self.max_range_m:
            raise DecodeError(
                RejectReason.OUT_OF_RANGE, f"{r:.0f} m from the origin (max_range_m {self.max_range_m:g})"
            )
        # target/truth's own bounds, which max_range_m (20 km by default, any size if configured)
        # does not imply: z within +-10 km. A fix that passed here and failed there would end the
        # bridge instead of being counted.
        if max(abs(s.x), abs(s.y)) > MAX_POSITION_M or abs(s.z) > MAX_ALTITUDE_M:
            raise DecodeError(
                RejectReason.OUT_OF_RANGE,
                f"({s.x:.0f}, {s.y:.0f}, {s.z:.0f}) m is beyond target/truth's bounds"
                f" (|x|, |y| <= {MAX_POSITION_M:g} m, |z| <= {MAX_ALTITUDE_M:g} m)",
            )
        return s

    def _heartbeat_msg(self, msg: Any, now: float, system_id: int) -> Rejection | None:
        try:
            mav_type, autopilot = int(msg.type), int(msg.autopilot)
            base_mode, custom_mode, status = int(msg.base_mode), int(msg.custom_mode), int(msg.system_status)
            component = int(msg.get_srcComponent())
        except (AttributeError, TypeError, ValueError):
            return self._reject(now, RejectReason.BAD_MESSAGE, "malformed HEARTBEAT", "HEARTBEAT", system_id)
        if mav_type == MAV_TYPE_GCS or autopilot == MAV_AUTOPILOT_INVALID:
            # A ground station, gimbal or companion computer: alive or not, it is not the drone.
            self._counts["ignored"] += 1
            return None
        if system_id != self.expected_system_id:
            return self._reject(
                now,
                RejectReason.WRONG_SYSTEM,
                f"system {system_id}, expected {self.expected_system_id}",
                "HEARTBEAT",
                system_id,
            )
        count = (self._heartbeat.count if self._heartbeat else 0) + 1
        self._heartbeat = HeartbeatState(
            stamp=now,
            system_id=system_id,
            component_id=component,
            armed=bool(base_mode & MAV_MODE_FLAG_SAFETY_ARMED),
            mav_type=mav_type,
            autopilot=autopilot,
            base_mode=base_mode,
            custom_mode=custom_mode,
            system_status=status,
            count=count,
        )
        self._counts["heartbeats"] += 1
        return None

    def _reject(self, now: float, reason: RejectReason, detail: str, mtype: str, system_id: int) -> Rejection:
        self._counts[reason.value] += 1
        return Rejection(now, reason, detail, mtype, system_id)


_SOURCES = {s.name: s for s in FixSource}

__all__ = [
    "CLOCK_WINDOW_S",
    "DEFAULT_HEARTBEAT_TIMEOUT_S",
    "LOCAL_OFFSET_REQUIRED",
    "SIM_ORIGIN",
    "BootClock",
    "DecodeError",
    "FixSource",
    "GeodeticOrigin",
    "HeartbeatState",
    "LocalSample",
    "MavMessage",
    "RejectReason",
    "Rejection",
    "TruthCounters",
    "TruthDecoder",
    "TruthFix",
    "decode_global_position_int",
    "decode_local_position_ned",
]
