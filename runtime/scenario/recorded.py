"""Recorded drone ground tracks for scenarios: a plain CSV format and real MAVLink telemetry logs.

A track is what a scenario replays as the drone's ground position: times from 0 and planar
positions in metres, x east and y north. For a telemetry log the plane is the local ENU tangent
plane around an origin (by default the first fix of the chosen segment); a scenario uses it
directly as the simulator's global frame Sigma_G (DESIGN.md, "Frames and units"), so x is east,
y is north and headings are counter-clockwise from east.

Everything here is file loading (I/O); the cores never call it. A bad file raises ConfigError
naming the file, the line (CSV) and the reason.
"""

from __future__ import annotations

import csv
import logging
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pymap3d

from runtime.errors import ConfigError

log = logging.getLogger(__name__)

#: Fixes above this relative altitude (m) count as airborne. ArduCopter's relative_alt is
#: barometric and drifts by a few decimetres on the ground, so 1 m keeps ground drift out.
DEFAULT_MIN_REL_ALT_M = 1.0
#: A horizontal jump implying more than this speed (m/s) is a bad fix, not flight: a small
#: multicopter does not exceed ~25 m/s, and GPS glitches produce jumps of hundreds of metres.
MAX_PLAUSIBLE_SPEED_M_S = 50.0
#: time_boot_ms going back by more than this (ms) is an autopilot reboot; a smaller step back is
#: a duplicate or a late copy of an old message (two telemetry links), which is dropped.
REBOOT_BACKSTEP_MS = 2000
#: A receive stamp further than this from its fix's anchored time is corrupt, not a link's delay
#: (the example log's delays: up to ~2.2 s).
MAX_STAMP_DELAY_S = 10.0
#: After this many consecutive fixes rejected as jumps, the reference fix itself is taken to be
#: the bad one and the filter re-anchors on the current fix (otherwise one glitch at the start
#: would reject the whole log).
JUMP_REANCHOR_AFTER = 5
#: A vehicle heartbeat (and so its armed flag) arrives at about 1 Hz; a fix counts as armed if
#: the last heartbeat before it, or the next one within this window, says armed, so that the
#: 1 Hz sampling of the flag does not trim the first fix of a take-off.
ARMED_LOOKAHEAD_S = 1.5
#: Window (s) of the ground-speed estimate used to trim hovering with `min_speed`: per-fix
#: differences of GPS positions at ~3 Hz are dominated by decimetre noise.
SPEED_WINDOW_S = 2.0

_MAV_TYPE_GCS = 6
_MAV_AUTOPILOT_INVALID = 8
_MAV_MODE_FLAG_SAFETY_ARMED = 128


# --------------------------------------------------------------------------------------------
# The track


@dataclass(frozen=True, eq=False)
class RecordedTrack:
    """A drone ground track: `t` (N,) s from 0, strictly increasing; `xy` (N, 2) m, x east, y north.

    `eq=False`: dataclass equality would compare numpy arrays elementwise and fail; identity
    equality (and hashing) is what a frozen value holding arrays can offer. The arrays are made
    read-only so that frozen means frozen.
    """

    t: np.ndarray
    xy: np.ndarray
    source: str
    #: Geodetic origin (lat deg, lon deg, alt m) of the local frame; None for a CSV track.
    origin: tuple[float, float, float] | None = None
    #: Index of the log's airborne segment this track came from (tlog only).
    segment: int | None = None
    #: Time of t = 0 on the source's own clock: UNIX seconds for a tlog, the file's first t for a CSV.
    t0: float = 0.0
    #: Per-fix altitude above the origin (m, ENU up), when the source has one.
    z: np.ndarray | None = None
    #: What the tlog reader skipped and why (tlog only).
    stats: TlogStats | None = None

    def __post_init__(self) -> None:
        t = np.array(self.t, dtype=float)
        xy = np.array(self.xy, dtype=float)
        if t.ndim != 1 or xy.shape != (t.size, 2):
            raise ValueError(f"{self.source}: t must be (N,) and xy (N, 2); got {t.shape} and {xy.shape}")
        if t.size < 2:
            raise ValueError(f"{self.source}: a track needs at least 2 points, got {t.size}")
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(xy))):
            raise ValueError(f"{self.source}: t and xy must be finite")
        if t[0] != 0.0 or np.any(np.diff(t) <= 0.0):
            raise ValueError(f"{self.source}: t must start at 0 and increase strictly")
        arrays = {"t": t, "xy": xy}
        if self.z is not None:
            z = np.array(self.z, dtype=float)
            if z.shape != t.shape:
                raise ValueError(f"{self.source}: z must be (N,), got {z.shape}")
            arrays["z"] = z
        for name, arr in arrays.items():
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    def __len__(self) -> int:
        return int(self.t.size)

    @property
    def duration(self) -> float:
        return float(self.t[-1])

    @property
    def path_length(self) -> float:
        """Length of the polyline through the points (m)."""
        return float(np.sum(np.hypot(*np.diff(self.xy, axis=0).T)))

    def position(self, t: float | np.ndarray) -> np.ndarray:
        """Linearly interpolated position at time(s) `t`, held at the ends: (2,) or (M, 2)."""
        tq = np.asarray(t, dtype=float)
        return np.stack([np.interp(tq, self.t, self.xy[:, 0]), np.interp(tq, self.t, self.xy[:, 1])], -1)


# --------------------------------------------------------------------------------------------
# CSV


def load_csv_track(path: str | Path) -> RecordedTrack:
    """Read a CSV track: a header naming at least t, x, y (s, m, m); other columns are ignored.

    '#' starts a comment anywhere on a line (the format never quotes a '#'); blank lines are
    skipped. t must increase strictly; it is shifted to start at 0 (the file's first t is kept as
    `t0`). Every problem is a ConfigError "<file>, line <n>: <reason>".
    """
    path = Path(path)
    try:
        # utf-8-sig: spreadsheets write a byte-order mark that would otherwise glue onto "t".
        with path.open(newline="", encoding="utf-8-sig") as fh:
            lines = fh.readlines()
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read: {exc}") from exc

    def fail(lineno: int, reason: str) -> ConfigError:
        return ConfigError(f"{path}, line {lineno}: {reason}")

    columns: dict[str, int] | None = None
    header_line = 0
    rows: list[tuple[float, float, float]] = []
    last_t: tuple[float, int] | None = None
    for lineno, raw in enumerate(lines, start=1):
        text = raw.split("#", 1)[0].strip()
        if not text:
            continue
        cells = [c.strip() for c in next(csv.reader([text]))]
        if columns is None:
            header_line = lineno
            names = [c.lower() for c in cells]
            missing = [c for c in ("t", "x", "y") if c not in names]
            if missing:
                raise fail(lineno, f"header {cells} lacks column(s) {', '.join(missing)} (need t, x, y)")
            columns = {c: names.index(c) for c in ("t", "x", "y")}
            continue
        values: list[float] = []
        for name in ("t", "x", "y"):
            idx = columns[name]
            if idx >= len(cells) or cells[idx] == "":
                raise fail(lineno, f"missing value for column {name!r}")
            try:
                v = float(cells[idx])
            except ValueError:
                raise fail(lineno, f"column {name!r}: {cells[idx]!r} is not a number") from None
            if not math.isfinite(v):
                raise fail(lineno, f"column {name!r}: {cells[idx]!r} is not finite")
            values.append(v)
        t, x, y = values
        if last_t is not None and t <= last_t[0]:
            kind = "repeated" if t == last_t[0] else "decreasing"
            raise fail(
                lineno, f"t = {t:g} is {kind} (line {last_t[1]} has t = {last_t[0]:g}); t must increase"
            )
        last_t = (t, lineno)
        rows.append((t, x, y))

    if columns is None:
        raise fail(max(len(lines), 1), "no header line (need columns t, x, y)")
    if len(rows) < 2:
        end = len(lines) if lines else header_line
        raise fail(end, f"{len(rows)} data row(s) after the header on line {header_line}; need at least 2")
    data = np.array(rows)
    with np.errstate(over="ignore"):  # checked below
        t = data[:, 0] - data[0, 0]
    if not np.all(np.isfinite(t)):  # each t finite, their span not (-1e308 to 1e308)
        raise fail(
            last_t[1] if last_t else 1, f"the times span {t[-1]:g} s from t = {data[0, 0]:g}: not finite"
        )
    return RecordedTrack(t=t, xy=data[:, 1:], source=str(path), t0=float(data[0, 0]))


# --------------------------------------------------------------------------------------------
# MAVLink telemetry logs


@dataclass(frozen=True)
class TlogStats:
    """What reading a telemetry log skipped, by reason (counts of messages or fixes)."""

    position_messages: int = 0  # GLOBAL_POSITION_INT decoded, of the chosen system
    heartbeats: int = 0  # vehicle HEARTBEATs of the chosen system
    bad_messages: int = 0  # frames that failed to decode (CRC, length, prefix): BAD_DATA
    read_errors: int = 0  # exceptions raised by the reader, skipped
    other_systems: int = 0  # position messages from another system id, ignored
    duplicates: int = 0  # repeated or backward time_boot_ms within a boot (copies, late arrivals)
    no_fix: int = 0  # lat or lon exactly 0: the autopilot has no position yet
    out_of_range: int = 0  # lat/lon outside the globe
    jumps: int = 0  # a jump from the last good fix implying > MAX_PLAUSIBLE_SPEED_M_S
    reboots: int = 0  # time_boot_ms went back: the autopilot restarted
    fallback_reader: bool = False  # the mmap index failed and the log was read sequentially
    armed_known: bool = False  # vehicle heartbeats were present, so armed state was used

    @property
    def rejected_fixes(self) -> int:
        return self.duplicates + self.no_fix + self.out_of_range + self.jumps


@dataclass(frozen=True)
class SegmentInfo:
    """One airborne segment of a log. Times are seconds since the log's first position message.

    Start and end are the autopilot's clock (time_boot_ms, anchored per boot); the reference is
    that first message's receive stamp, so they read like the timeline of other tlog tools.
    """

    index: int
    start_s: float
    end_s: float
    duration_s: float
    path_length_m: float
    median_speed_m_s: float  # ground speed over a SPEED_WINDOW_S window, median over the fixes
    max_speed_m_s: float  # the same, maximum
    n_fixes: int
    max_rel_alt_m: float
    boot: int  # which autopilot boot (0 = before the first reboot in the log)


@dataclass(frozen=True, eq=False)
class TlogFlight:
    """A parsed telemetry log: the kept fixes, their airborne segments and the reader's counts.

    Arrays are over kept fixes (in time order). `t` is UNIX seconds: the autopilot's
    time_boot_ms, anchored per boot to the log's receive clock (see `_anchor_boots`).
    """

    source: str
    t: np.ndarray
    lat: np.ndarray
    lon: np.ndarray
    alt: np.ndarray  # m above mean sea level (GLOBAL_POSITION_INT.alt)
    rel_alt: np.ndarray  # m above home (GLOBAL_POSITION_INT.relative_alt)
    boot: np.ndarray
    airborne: np.ndarray  # bool per fix
    t_log0: float  # UNIX receive stamp of the log's first position message: SegmentInfo times count from it
    stats: TlogStats
    segments: list[SegmentInfo] = field(default_factory=list)
    slices: list[slice] = field(default_factory=list)

    def track(
        self,
        segment: int | None = None,
        *,
        origin: tuple[float, float, float] | None = None,
        min_speed: float | None = None,
    ) -> RecordedTrack:
        """The ground track of one segment (None: the longest by path length).

        `origin` (lat deg, lon deg, alt m) fixes the ENU frame, e.g. so that several segments share
        one frame; by default it is the first fix of the returned track, which then starts at
        (0, 0). `min_speed` (m/s) trims the hover before take-off and after landing: leading and
        trailing fixes whose ground speed over a SPEED_WINDOW_S window is below it. Interior slow
        parts are kept: cutting them out would bend the timing of the replay.
        """
        if not self.segments:
            raise ConfigError(f"{self.source}: no airborne segment found (see tlog_segments)")
        if segment is None:
            segment = max(self.segments, key=lambda s: s.path_length_m).index
        if not 0 <= segment < len(self.segments):
            raise ConfigError(
                f"{self.source}: segment {segment} does not exist; the log has {len(self.segments)} "
                f"airborne segment(s), indices 0..{len(self.segments) - 1}"
            )
        sl = self.slices[segment]
        t, lat, lon, alt = self.t[sl], self.lat[sl], self.lon[sl], self.alt[sl]
        if min_speed is not None:
            e, n, _ = pymap3d.geodetic2enu(lat, lon, alt, lat[0], lon[0], alt[0])
            speed = _window_speed(t, np.column_stack([e, n]), SPEED_WINDOW_S)
            moving = np.flatnonzero(speed >= min_speed)
            if moving.size < 2:
                median = self.segments[segment].median_speed_m_s
                raise ConfigError(
                    f"{self.source}: segment {segment} has fewer than 2 fixes at or above min_speed "
                    f"{min_speed:g} m/s (its median speed is {median:.2f} m/s)"
                )
            keep = slice(int(moving[0]), int(moving[-1]) + 1)
            t, lat, lon, alt = t[keep], lat[keep], lon[keep], alt[keep]
        if origin is None:
            origin = (float(lat[0]), float(lon[0]), float(alt[0]))
        else:
            origin = _check_origin(self.source, origin)
        # GLOBAL_POSITION_INT.alt is above mean sea level, pymap3d wants ellipsoidal height; the
        # geoid offset (tens of metres) changes east/north by ~1e-5 relative: negligible here.
        e, n, u = pymap3d.geodetic2enu(lat, lon, alt, *origin)
        return RecordedTrack(
            t=t - t[0],
            xy=np.column_stack([e, n]),
            source=f"{self.source}#segment{segment}",
            origin=origin,
            segment=segment,
            t0=float(t[0]),
            z=np.asarray(u, dtype=float),
            stats=self.stats,
        )


def read_tlog(
    path: str | Path,
    *,
    gap_s: float = 5.0,
    min_rel_alt: float = DEFAULT_MIN_REL_ALT_M,
    require_armed: bool = True,
) -> TlogFlight:
    """Parse a MAVLink telemetry log (.tlog) into fixes and airborne segments.

    A fix is airborne when relative_alt > `min_rel_alt` and (with `require_armed`, when the log
    has vehicle heartbeats) the vehicle is armed: a disarmed copter on the bench shows a metre of
    barometric drift (the example log does, before its reboot). Segments split where a fix is not
    airborne, at a reboot, and at gaps longer than `gap_s`.
    """
    if gap_s <= 0 or not math.isfinite(gap_s):
        raise ConfigError(f"{path}: gap_s must be a positive number of seconds, got {gap_s!r}")
    if not math.isfinite(min_rel_alt):
        raise ConfigError(f"{path}: min_rel_alt must be a finite number of metres, got {min_rel_alt!r}")
    path = Path(path)
    if not path.is_file():
        # mavlink_connection treats a string that is not a file as a serial device: check first.
        raise ConfigError(f"{path}: no such file")
    try:
        raw, counts = _read_messages(path)
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc}") from exc
    return _build_flight(
        str(path), raw, counts, gap_s=gap_s, min_rel_alt=min_rel_alt, require_armed=require_armed
    )


def tlog_segments(path: str | Path, *, gap_s: float = 5.0) -> list[SegmentInfo]:
    """The airborne segments of a log, so that a user can choose one for `load_tlog_track`."""
    return read_tlog(path, gap_s=gap_s).segments


def load_tlog_track(
    path: str | Path,
    *,
    segment: int | None = None,
    origin: tuple[float, float, float] | None = None,
    min_speed: float | None = None,
    gap_s: float = 5.0,
) -> RecordedTrack:
    """One airborne segment of a telemetry log as a ground track (see `TlogFlight.track`)."""
    return read_tlog(path, gap_s=gap_s).track(segment, origin=origin, min_speed=min_speed)


# --------------------------------------------------------------------------------------------
# tlog internals


@dataclass
class _Raw:
    """Decoded messages in file order, before any filtering."""

    # GLOBAL_POSITION_INT: (log time, src system, time_boot_ms, lat 1e7, lon 1e7, alt mm, rel_alt mm)
    gpi: list[tuple[float, int, int, int, int, int, int]] = field(default_factory=list)
    # vehicle HEARTBEAT: (log time, src system, armed)
    hb: list[tuple[float, int, bool]] = field(default_factory=list)


def _read_messages(path: Path) -> tuple[_Raw, dict[str, Any]]:
    # Imported here: pymavlink loads a large generated dialect, which CSV users need not pay for.
    from pymavlink import mavutil

    counts: dict[str, Any] = {"bad": 0, "errors": 0, "fallback": False}

    def on_message(_conn: object, msg: Any) -> None:
        # Every decoded frame passes the message hooks, the undecodable ones as BAD_DATA; counting
        # here sees the bad frames that recv_match silently skips.
        if msg.get_type() == "BAD_DATA":
            counts["bad"] += 1

    try:
        # On a file, mavlink_connection returns the mmap reader: it indexes frames by type first,
        # so reading only two message types of a 2.7 MB log takes a fraction of a second.
        conn = mavutil.mavlink_connection(os.fspath(path), robust_parsing=True)
    except Exception as exc:  # the indexer assumes well-formed frames; any failure -> fallback
        log.warning("%s: mmap index failed (%s: %s); reading sequentially", path, type(exc).__name__, exc)
        counts["fallback"] = True
        # The plain log reader parses every frame in order: slower, but it resynchronises on any
        # garbage (robust_parsing turns undecodable bytes into BAD_DATA).
        conn = mavutil.mavlogfile(os.fspath(path), robust_parsing=True)
    if not isinstance(conn, mavutil.mavlogfile):
        # mavlink_connection picks its reader by suffix: .bin/.log are dataflash logs, no tlog.
        conn.close()
        kind = type(conn).__name__
        raise ConfigError(f"{path}: not a MAVLink telemetry log (pymavlink opened it as {kind})")

    def read(conn: Any) -> _Raw:
        conn.message_hooks.append(on_message)
        raw = _Raw()
        try:
            _drain(conn, raw, counts, path)
        finally:
            conn.close()
        return raw

    raw = read(conn)
    if (counts["bad"] or counts["errors"]) and not counts["fallback"]:
        # Damage seen through the index: it finds frames by their start byte, so a frame whose
        # start byte is damaged is lost without a word (every tenth damaged: 295 fixes lost,
        # 18 counted). The sequential reader resynchronises on every byte and counts each one.
        log.warning("%s: damaged frames in the log; reading it again sequentially to count them", path)
        counts.update(bad=0, errors=0, fallback=True)
        raw = read(mavutil.mavlogfile(os.fspath(path), robust_parsing=True))
    return raw, counts


def _drain(conn: Any, raw: _Raw, counts: dict[str, Any], path: Path) -> None:
    consecutive_errors = 0
    while True:
        try:
            msg = conn.recv_match(type=["GLOBAL_POSITION_INT", "HEARTBEAT"])
        except Exception as exc:  # a corrupt frame must not end the read: count it, go on
            counts["errors"] += 1
            consecutive_errors += 1
            if consecutive_errors > 1000:  # no progress: the rest of the file is unreadable
                log.warning("%s: giving up after %d read errors in a row (%s)", path, consecutive_errors, exc)
                return
            continue
        consecutive_errors = 0
        if msg is None:
            return
        mtype = msg.get_type()
        ts = float(getattr(msg, "_timestamp", float("nan")))
        if mtype == "GLOBAL_POSITION_INT":
            raw.gpi.append(
                (ts, msg.get_srcSystem(), msg.time_boot_ms, msg.lat, msg.lon, msg.alt, msg.relative_alt)
            )
        elif mtype == "HEARTBEAT" and msg.type != _MAV_TYPE_GCS and msg.autopilot != _MAV_AUTOPILOT_INVALID:
            # Ground stations and companion computers send heartbeats too; only the autopilot's
            # armed flag says whether the vehicle can be flying.
            armed = bool(msg.base_mode & _MAV_MODE_FLAG_SAFETY_ARMED)
            raw.hb.append((ts, msg.get_srcSystem(), armed))


def _build_flight(
    source: str,
    raw: _Raw,
    counts: dict[str, Any],
    *,
    gap_s: float,
    min_rel_alt: float,
    require_armed: bool,
) -> TlogFlight:
    if not raw.gpi:
        raise ConfigError(f"{source}: no GLOBAL_POSITION_INT message in the log")
    # A log can hold several vehicles; follow the one that sent the most positions.
    systems, n_per = np.unique([g[1] for g in raw.gpi], return_counts=True)
    sysid = int(systems[np.argmax(n_per)])
    gpi = np.array([g for g in raw.gpi if g[1] == sysid], dtype=float)
    other_systems = len(raw.gpi) - len(gpi)
    ts, tboot, lat_i, lon_i, alt_mm, rel_mm = gpi[:, 0], gpi[:, 2], gpi[:, 3], gpi[:, 4], gpi[:, 5], gpi[:, 6]

    # 1. Boots and duplicates, on time_boot_ms (the autopilot's clock: exact sample times, where
    #    the log's receive stamps carry radio and queueing jitter of a few hundred ms).
    keep = np.zeros(len(gpi), dtype=bool)
    boot = np.zeros(len(gpi), dtype=int)
    duplicates = reboots = 0
    last: float | None = None
    for i, tb in enumerate(tboot):
        # A reboot's clock goes on from its new value; a late copy of an old message (a second
        # telemetry link) is followed by the current boot's clock again. Taken for a reboot, one
        # late copy split a flight in two and shifted every later segment's index.
        late_copy = i + 1 < len(tboot) and tboot[i + 1] >= (last or 0.0) - REBOOT_BACKSTEP_MS
        if last is not None and tb < last - REBOOT_BACKSTEP_MS and not late_copy:
            reboots += 1
        elif last is not None and tb <= last:
            duplicates += 1
            continue
        boot[i] = reboots
        keep[i] = True
        last = tb
    t = _anchor_boots(ts, tboot, boot, keep)
    # Boots must not overlap in time; if a bad anchor made them, drop the overlap.
    order_ok = np.ones(len(gpi), dtype=bool)
    t_last = -math.inf
    for i in np.flatnonzero(keep):
        if t[i] <= t_last:
            order_ok[i] = False
            duplicates += 1
        else:
            t_last = t[i]
    keep &= order_ok
    # Segment times count from the first position message's receive stamp, so that they match the
    # timeline other tlog tools show; the anchored time stands in if that stamp is unusable: not
    # finite, or off its anchored time by more than any link delay (a tlog's 8-byte stamp is
    # outside the frame's CRC: one flipped bit in it shifted every segment by up to 1e6 s).
    first = int(np.flatnonzero(keep)[0])
    usable = math.isfinite(ts[first]) and abs(ts[first] - t[first]) <= MAX_STAMP_DELAY_S
    t_log0 = float(ts[first]) if usable else float(t[first])

    # 2. Absurd fixes.
    lat, lon = lat_i * 1e-7, lon_i * 1e-7
    no_fix_mask = keep & ((lat_i == 0) | (lon_i == 0))
    range_mask = keep & ~no_fix_mask & ((np.abs(lat) > 90) | (np.abs(lon) > 180))
    keep &= ~(no_fix_mask | range_mask)
    jumps = 0
    idx = np.flatnonzero(keep)
    if idx.size:
        # Horizontal distances in one tangent plane around the first fix: a few km of flight.
        e, n, _ = pymap3d.geodetic2enu(
            lat[idx], lon[idx], alt_mm[idx] * 1e-3, lat[idx[0]], lon[idx[0]], alt_mm[idx[0]] * 1e-3
        )
        ref, run = 0, 0
        for k in range(1, idx.size):
            dt = t[idx[k]] - t[idx[ref]]
            dist = math.hypot(e[k] - e[ref], n[k] - n[ref])
            if dist > MAX_PLAUSIBLE_SPEED_M_S * dt and run < JUMP_REANCHOR_AFTER:
                keep[idx[k]] = False
                jumps += 1
                run += 1
                continue
            ref, run = k, 0

    # 3. Armed state, joined on the anchored fix time (robust to a corrupt receive stamp).
    hb = [(h[0], h[2]) for h in raw.hb if h[1] == sysid and math.isfinite(h[0])]
    armed_known = require_armed and bool(hb)
    sel = np.flatnonzero(keep)
    t_k = t[sel]
    if armed_known:
        hb.sort()
        hb_t = np.array([h[0] for h in hb])
        hb_armed = np.array([h[1] for h in hb])
        prev = np.searchsorted(hb_t, t_k, side="right") - 1
        nxt = prev + 1
        armed_prev = (prev >= 0) & hb_armed[np.clip(prev, 0, None)]
        nxt_c = np.clip(nxt, None, hb_t.size - 1)
        armed_next = (nxt < hb_t.size) & (hb_t[nxt_c] - t_k <= ARMED_LOOKAHEAD_S) & hb_armed[nxt_c]
        armed = armed_prev | armed_next
    else:
        armed = np.ones(sel.size, dtype=bool)

    rel_alt = rel_mm[sel] * 1e-3
    flight_lat, flight_lon, flight_alt = lat[sel], lon[sel], alt_mm[sel] * 1e-3
    flight_boot = boot[sel]
    airborne = (rel_alt > min_rel_alt) & armed

    # 4. Segments: runs of airborne fixes, cut at non-airborne fixes, reboots and time gaps.
    slices: list[slice] = []
    start: int | None = None
    for k in range(sel.size + 1):
        cut = (
            k == sel.size
            or not airborne[k]
            or (start is not None and (flight_boot[k] != flight_boot[k - 1] or t_k[k] - t_k[k - 1] > gap_s))
        )
        if cut and start is not None:
            if k - start >= 2:  # a single fix is not a track
                slices.append(slice(start, k))
            start = None
        if k < sel.size and airborne[k] and start is None:
            start = k

    segments: list[SegmentInfo] = []
    for i, sl in enumerate(slices):
        e, n, _ = pymap3d.geodetic2enu(
            flight_lat[sl],
            flight_lon[sl],
            flight_alt[sl],
            flight_lat[sl.start],
            flight_lon[sl.start],
            flight_alt[sl.start],
        )
        step = np.hypot(np.diff(e), np.diff(n))
        # Speed over a SPEED_WINDOW_S window, not per step: at ~0.4 s steps decimetre GPS noise
        # alone makes per-step "speeds" of 10+ m/s on this kind of log.
        speed = _window_speed(t_k[sl], np.column_stack([e, n]), SPEED_WINDOW_S)
        segments.append(
            SegmentInfo(
                index=i,
                start_s=float(t_k[sl.start] - t_log0),
                end_s=float(t_k[sl.stop - 1] - t_log0),
                duration_s=float(t_k[sl.stop - 1] - t_k[sl.start]),
                path_length_m=float(step.sum()),
                median_speed_m_s=float(np.median(speed)),
                max_speed_m_s=float(speed.max()),
                n_fixes=sl.stop - sl.start,
                max_rel_alt_m=float(rel_alt[sl].max()),
                boot=int(flight_boot[sl.start]),
            )
        )

    stats = TlogStats(
        position_messages=len(gpi),
        heartbeats=len(hb),
        bad_messages=int(counts["bad"]),
        read_errors=int(counts["errors"]),
        other_systems=other_systems,
        duplicates=duplicates,
        no_fix=int(no_fix_mask.sum()),
        out_of_range=int(range_mask.sum()),
        jumps=jumps,
        reboots=reboots,
        fallback_reader=bool(counts["fallback"]),
        armed_known=armed_known,
    )
    return TlogFlight(
        source=source,
        t=t_k,
        lat=flight_lat,
        lon=flight_lon,
        alt=flight_alt,
        rel_alt=rel_alt,
        boot=flight_boot,
        airborne=airborne,
        t_log0=t_log0,
        stats=stats,
        segments=segments,
        slices=slices,
    )


def _anchor_boots(ts: np.ndarray, tboot: np.ndarray, boot: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """UNIX time of each message: time_boot_ms plus a per-boot offset to the log's receive clock.

    The offset is the median of (receive stamp - boot time) over the boot: receive delays vary by
    a few hundred ms, the median ignores them and any corrupt stamp; clock drift over a flight
    (measured < 600 ppm on the example log) stays below that.
    """
    t = np.full(ts.shape, np.nan)
    for b in np.unique(boot[keep]):
        m = keep & (boot == b)
        offsets = ts[m] - tboot[m] * 1e-3
        offsets = offsets[np.isfinite(offsets)]
        offset = float(np.median(offsets)) if offsets.size else 0.0
        t[m] = tboot[m] * 1e-3 + offset
    return t


def _window_speed(t: np.ndarray, xy: np.ndarray, window: float) -> np.ndarray:
    """Ground speed at each fix from the displacement across [t - window/2, t + window/2]."""
    lo = np.clip(t - window / 2, t[0], t[-1])
    hi = np.clip(t + window / 2, t[0], t[-1])
    span = hi - lo
    p_lo = np.column_stack([np.interp(lo, t, xy[:, 0]), np.interp(lo, t, xy[:, 1])])
    p_hi = np.column_stack([np.interp(hi, t, xy[:, 0]), np.interp(hi, t, xy[:, 1])])
    with np.errstate(invalid="ignore", divide="ignore"):
        speed = np.hypot(*(p_hi - p_lo).T) / span
    return np.nan_to_num(speed, nan=0.0)


def _check_origin(source: str, origin: tuple[float, float, float]) -> tuple[float, float, float]:
    try:
        lat0, lon0, alt0 = (float(v) for v in origin)
    except (TypeError, ValueError):
        raise ConfigError(f"{source}: origin must be (lat deg, lon deg, alt m), got {origin!r}") from None
    # The poles excluded, as GeodeticOrigin's: east and north are undefined there (an origin at
    # 90 deg placed a flight's fixes up to 4471 km from it)
    if not (math.isfinite(alt0) and abs(lat0) < 90 and abs(lon0) <= 180):
        raise ConfigError(
            f"{source}: origin {origin!r} is not a valid"
            " (lat deg in (-90, 90), lon deg in [-180, 180], alt m)"
        )
    return (lat0, lon0, alt0)


__all__ = [
    "RecordedTrack",
    "SegmentInfo",
    "TlogFlight",
    "TlogStats",
    "load_csv_track",
    "load_tlog_track",
    "read_tlog",
    "tlog_segments",
]
