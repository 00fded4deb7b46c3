"""MAVLink truth: frames and decoding (pure), validation, and the link end to end on loopback UDP.

Network: 127.0.0.1 only. Every receiver binds port 0 (udpin:127.0.0.1:0) and reports the port the
kernel chose, so there is no window in which another process could take it. The emulator CLI
runs as a subprocess that each test ends by its own pid, also when the test fails.
"""

from __future__ import annotations

import itertools
import math
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pymap3d
import pytest

from runtime.drivers.mavlink import (
    SIM_ORIGIN,
    FixSource,
    GeodeticOrigin,
    MavlinkParams,
    MavlinkReceiver,
    Rejection,
    RejectReason,
    TruthDecoder,
    TruthFix,
    decode_global_position_int,
    decode_local_position_ned,
    open_connection,
)
from runtime.drivers.mavlink.decode import CLOCK_WINDOW_S
from runtime.drivers.mavlink.link import check_connection_string
from runtime.errors import ConfigError, DriverError
from runtime.sim.drone_emulator import DroneEmulator

REPO = Path(__file__).resolve().parents[1]
TLOG = Path(__file__).resolve().parents[2] / "shared" / "data" / "dronekit-flight.tlog"

#: GLOBAL_POSITION_INT carries 1e-7 deg: 1.11 cm of latitude, 1.11 cm x cos(lat) of longitude;
#: rounding to the nearest step errs by half of that per axis (0.56 cm), plus 0.5 mm of altitude.
#: 1 cm in 3D bounds it with margin and would still catch any frame or unit error.
GPI_TOL_M = 0.01
#: LOCAL_POSITION_NED is float32: 6e-8 relative, i.e. < 0.01 mm at the tens of metres used here.
LPN_TOL_M = 1e-4
#: GLOBAL_POSITION_INT velocities are whole cm/s: 0.5 cm/s rounding per axis.
GPI_VEL_TOL = 0.01
#: Both position messages, as in simulation: the emulator's EKF origin is the geodetic origin, so
#: LOCAL_POSITION_NED's offset is zero (and must be said: the decoder has no default for it).
BOTH_SOURCES: dict[str, Any] = {"sources": frozenset(FixSource), "local_offset": (0.0, 0.0, 0.0)}


@pytest.fixture(scope="module")
def mav2() -> Any:
    from pymavlink.dialects.v20 import all as dialect

    return dialect


def wire(mav2: Any, msg: Any, system: int = 1, component: int = 1, mavlink1: bool = False) -> Any:
    """`msg` as a receiver gets it: packed with the sender's ids and decoded by pymavlink."""
    enc = mav2.MAVLink(None, srcSystem=system, srcComponent=component)
    return enc.decode(bytearray(msg.pack(enc, force_mavlink1=mavlink1)))


def gpi(mav2: Any, t_ms: int, origin: GeodeticOrigin, x: float, y: float, z: float, system: int = 1) -> Any:
    lat, lon, alt = pymap3d.enu2geodetic(x, y, z, origin.lat, origin.lon, origin.alt)
    m = mav2.MAVLink_global_position_int_message(
        t_ms, round(lat * 1e7), round(lon * 1e7), round(alt * 1e3), round(z * 1e3), 0, 0, 0, 65535
    )
    return wire(mav2, m, system)


def lpn(mav2: Any, t_ms: int, x_ned: float, y_ned: float, z_ned: float, system: int = 1) -> Any:
    msg = mav2.MAVLink_local_position_ned_message(t_ms, x_ned, y_ned, z_ned, 0.1, 0.2, 0.3)
    return wire(mav2, msg, system)


def heartbeat(mav2: Any, base_mode: int, system: int = 1, mav_type: int = 2, autopilot: int = 3) -> Any:
    return wire(mav2, mav2.MAVLink_heartbeat_message(mav_type, autopilot, base_mode, 0, 4, 3), system)


# --------------------------------------------------------------------------------------------
# Frames


@pytest.mark.parametrize(
    "origin", [SIM_ORIGIN, GeodeticOrigin(-35.363261, 149.165230, 584.0), GeodeticOrigin(0.0, 179.9999, 0.0)]
)
def test_geodetic_round_trip(origin: GeodeticOrigin) -> None:
    # Across the dateline too (the last origin): east of it is lon -179.99...
    pts = [(0.0, 0.0, 0.0), (25.0, -40.0, 3.0), (-1500.0, 800.0, 120.0), (0.3, 0.0, 0.0)]
    for x, y, z in pts:
        lat, lon, alt = pymap3d.enu2geodetic(x, y, z, origin.lat, origin.lon, origin.alt)
        assert origin.to_local(lat, lon, alt) == pytest.approx((x, y, z), abs=1e-6)
        assert origin.to_local(*origin.to_geodetic(x, y, z)) == pytest.approx((x, y, z), abs=1e-6)


def test_local_frame_is_east_north_up() -> None:
    o = GeodeticOrigin(45.0, 7.0, 100.0)
    north = o.to_local(45.001, 7.0, 100.0)  # 1e-3 deg of latitude: 111.1 m at 45 deg
    east = o.to_local(45.0, 7.001, 100.0)  # 1e-3 deg of longitude: 78.8 m at 45 deg
    up = o.to_local(45.0, 7.0, 110.0)
    assert north[1] == pytest.approx(111.1, abs=0.2) and abs(north[0]) < 1e-6
    assert east[0] == pytest.approx(78.8, abs=0.2) and abs(east[1]) < 0.01
    assert up == pytest.approx((0.0, 0.0, 10.0), abs=1e-6)


def test_origin_rejects_bad_values() -> None:
    for bad in [(90.0, 0.0, 0.0), (0.0, 181.0, 0.0), (math.nan, 0.0, 0.0), (0.0, 0.0, math.inf)]:
        with pytest.raises(ValueError):
            GeodeticOrigin(*bad)


def test_local_position_ned_maps_to_enu(mav2: Any) -> None:
    s = decode_local_position_ned(lpn(mav2, 1500, 1.0, 2.0, -3.0))  # 1 m north, 2 m east, 3 m up
    assert (s.x, s.y, s.z) == pytest.approx((2.0, 1.0, 3.0))
    assert (s.vx, s.vy, s.vz) == pytest.approx((0.2, 0.1, -0.3))  # NED (0.1, 0.2, 0.3)
    assert s.time_boot_s == 1.5


def test_global_position_int_decodes_within_its_resolution(mav2: Any) -> None:
    o = SIM_ORIGIN
    for x, y, z in [(12.345, -6.789, 3.0), (-300.0, 250.0, 40.0)]:
        s = decode_global_position_int(gpi(mav2, 100, o, x, y, z), o)
        assert math.dist((s.x, s.y, s.z), (x, y, z)) < GPI_TOL_M
    # Velocity: NED cm/s -> ENU m/s.
    m = wire(
        mav2, mav2.MAVLink_global_position_int_message(0, 473977420, 85455940, 488000, 0, 150, -250, 30, 0)
    )
    s = decode_global_position_int(m, o)
    assert (s.vx, s.vy, s.vz) == pytest.approx((-2.5, 1.5, -0.3))


# --------------------------------------------------------------------------------------------
# Validation


def feed_all(dec: TruthDecoder, msgs: list[Any]) -> list[TruthFix | Rejection | None]:
    return [dec.feed(m, now=100.0 + i) for i, m in enumerate(msgs)]


def reasons(results: list[TruthFix | Rejection | None]) -> list[str]:
    return [r.reason.value if isinstance(r, Rejection) else ("fix" if r else "none") for r in results]


def test_decoder_rejects_wrong_system_and_absurd_positions(mav2: Any) -> None:
    o = SIM_ORIGIN
    dec = TruthDecoder(o, expected_system_id=1, max_speed_mps=5.0, **BOTH_SOURCES)
    msgs = [
        gpi(mav2, 100, o, 1.0, 2.0, 3.0),  # fix
        gpi(mav2, 200, o, 1.0, 2.0, 3.0, system=2),  # another system
        wire(mav2, mav2.MAVLink_global_position_int_message(300, 0, 0, 0, 0, 0, 0, 0, 0)),  # 0/0: no GPS yet
        wire(mav2, mav2.MAVLink_global_position_int_message(400, 950000000, 0, 0, 0, 0, 0, 0, 0)),  # lat 95
        gpi(mav2, 500, o, 30_000.0, 0.0, 3.0),  # a real place, but 30 km away
        lpn(mav2, 600, math.nan, 0.0, 0.0),  # not a number
        gpi(mav2, 700, o, 1.1, 2.0, 3.0),  # fix again: nothing above changed the state
    ]
    results = feed_all(dec, msgs)
    assert reasons(results) == [
        "fix",
        "wrong_system",
        "no_fix",
        "out_of_range",
        "out_of_range",
        "bad_message",
        "fix",
    ]
    c = dec.counters
    assert (c.fixes, c.wrong_system, c.no_fix, c.out_of_range, c.bad_message) == (2, 1, 1, 2, 1)
    assert c.rejected == 5
    assert isinstance(results[1], Rejection) and results[1].system_id == 2
    # Something that is not a MAVLink message at all is counted, not raised.
    assert dec.feed(object(), 0.0).reason is RejectReason.BAD_MESSAGE  # type: ignore[arg-type, union-attr]


def test_decoder_rejects_jumps_and_reanchors(mav2: Any) -> None:
    o = SIM_ORIGIN
    dec = TruthDecoder(o, 1, max_speed_mps=5.0, jump_slack_m=0.5)
    msgs = [gpi(mav2, 0, o, 0.0, 0.0, 0.0), gpi(mav2, 100, o, 1.0, 0.0, 0.0)]  # 1 m in 0.1 s: allowed 1.0 m
    # A glitch 100 m away, then back on track: only the glitch goes.
    msgs += [gpi(mav2, 200, o, 100.0, 0.0, 0.0), gpi(mav2, 300, o, 1.5, 0.0, 0.0)]
    assert reasons(feed_all(dec, msgs)) == ["fix", "fix", "jump", "fix"]
    # The drone really is elsewhere (or the reference was the glitch): after 5 jumps in a row the
    # decoder trusts the new place again rather than rejecting the rest of the flight.
    later = [gpi(mav2, 400 + 100 * k, o, 500.0 + 0.1 * k, 0.0, 0.0) for k in range(7)]
    assert reasons(feed_all(dec, later)) == ["jump"] * 5 + ["fix", "fix"]
    assert (dec.counters.jump, dec.counters.reanchors) == (6, 1)


def test_decoder_rejects_time_going_backwards_but_follows_a_reboot(mav2: Any) -> None:
    o = SIM_ORIGIN
    dec = TruthDecoder(o, 1, max_speed_mps=5.0, **BOTH_SOURCES)
    msgs = [
        gpi(mav2, 10_000, o, 0.0, 0.0, 0.0),
        gpi(mav2, 10_100, o, 0.1, 0.0, 0.0),
        gpi(mav2, 10_050, o, 0.05, 0.0, 0.0),  # late copy from the past
        gpi(mav2, 10_100, o, 0.1, 0.0, 0.0),  # duplicate
        # LOCAL_POSITION_NED of the same instant: its own history, not "backwards".
        lpn(mav2, 10_100, 0.0, 0.1, 0.0),
        gpi(mav2, 500, o, 40.0, 0.0, 0.0),  # 9.6 s back: the autopilot rebooted (and was moved)
        gpi(mav2, 600, o, 40.1, 0.0, 0.0),
    ]
    assert reasons(feed_all(dec, msgs)) == [
        "fix",
        "fix",
        "time_backwards",
        "time_backwards",
        "fix",
        "fix",
        "fix",
    ]
    assert (dec.counters.time_backwards, dec.counters.reboots) == (2, 1)


def test_decoder_refuses_what_target_truth_cannot_carry(mav2: Any) -> None:
    # 15 km straight up is within max_range_m (20 km) but beyond target/truth's |z| <= 10 km: the
    # bridge used to build the payload, fail its validation, and end. Horizontally, a max_range_m
    # set beyond the payload's 100 km must not let a fix through either.
    o = SIM_ORIGIN
    dec = TruthDecoder(o, 1, max_speed_mps=5.0)
    results = feed_all(
        dec,
        [
            gpi(mav2, 100, o, 0.0, 0.0, 15_000.0),
            gpi(mav2, 200, o, 0.0, 0.0, -12_000.0),
            gpi(mav2, 300, o, 1.0, 2.0, 9_000.0),
        ],
    )
    assert reasons(results) == ["out_of_range", "out_of_range", "fix"]
    assert "target/truth" in results[0].detail  # type: ignore[union-attr]
    wide = TruthDecoder(o, 1, max_range_m=500_000.0)
    assert reasons([wide.feed(gpi(mav2, 100, o, 150_000.0, 0.0, 3.0), 0.0)]) == ["out_of_range"]
    assert dec.counters.out_of_range == 2 and wide.counters.out_of_range == 1


def test_a_late_datagram_is_not_a_reboot(mav2: Any) -> None:
    # Fixes up to time_boot 600.9 s, then a replayed or late datagram of 597 s, 10 m away, 0.1 s
    # later: it used to pass as a "reboot" (step back > 2 s), skip the jump check and be published.
    o = SIM_ORIGIN
    dec = TruthDecoder(o, 1, max_speed_mps=5.0)
    live = [
        (dec.feed(gpi(mav2, 600_000 + 100 * k, o, 0.01 * k, 0.0, 3.0), now=1000.0 + 0.1 * k))
        for k in range(10)
    ]
    assert reasons(live) == ["fix"] * 10
    late = dec.feed(gpi(mav2, 597_000, o, 10.0, 0.0, 3.0), now=1001.0)
    assert isinstance(late, Rejection) and late.reason is RejectReason.TIME_BACKWARDS
    assert "too late a time for a reboot" in late.detail
    # The stream goes on, its history untouched.
    assert isinstance(dec.feed(gpi(mav2, 601_000, o, 0.1, 0.0, 3.0), now=1001.1), TruthFix)
    # A real reboot: time_boot restarts near 0 after at least as long a silence (the example log:
    # 18.9 s after 18.8 s). Accepted without a jump check (the new boot's altitude datum may differ).
    fix = dec.feed(gpi(mav2, 8_000, o, 40.0, 0.0, 0.2), now=1010.0)
    assert isinstance(fix, TruthFix) and fix.source_time_s == 8.0
    assert (dec.counters.reboots, dec.counters.time_backwards) == (1, 1)
    # A boot older than the silence since the last fix allows (+ 2 s of slack) is no reboot either.
    older = dec.feed(gpi(mav2, 5_000, o, 40.0, 0.0, 0.2), now=1011.0)
    assert isinstance(older, Rejection) and older.reason is RejectReason.TIME_BACKWARDS


def test_a_reboot_seen_through_a_stepped_back_clock_is_followed(mav2: Any) -> None:
    # The receiver's clock stepped back while the drone rebooted: the new boot's times look too
    # late for a reboot. Five in a row, each after the previous, and the decoder follows it rather
    # than refuse the new boot until its time_boot passes the old one's.
    o = SIM_ORIGIN
    dec = TruthDecoder(o, 1, max_speed_mps=5.0)
    assert isinstance(dec.feed(gpi(mav2, 300_000, o, 0.0, 0.0, 3.0), now=5000.0), TruthFix)
    boot = [gpi(mav2, 30_000 + 100 * k, o, 0.0, 0.0, 3.0) for k in range(6)]
    results = [dec.feed(m, now=4000.0 + 0.1 * k) for k, m in enumerate(boot)]
    assert reasons(results) == ["time_backwards"] * 4 + ["fix", "fix"]
    assert dec.counters.reboots == 1
    # Step-backs out of order among themselves do not add up to a reboot.
    dec2 = TruthDecoder(o, 1, max_speed_mps=5.0)
    dec2.feed(gpi(mav2, 300_000, o, 0.0, 0.0, 3.0), now=5000.0)
    times = [30_000, 29_000, 31_000, 28_000, 32_000, 27_000, 33_000]
    back = [dec2.feed(gpi(mav2, t, o, 0.0, 0.0, 3.0), now=5000.1) for t in times]
    assert reasons(back) == ["time_backwards"] * len(times) and dec2.counters.reboots == 0


def test_the_deployment_checks_its_mavlink_section(tmp_path: Path) -> None:
    # The [mavlink] section takes the same checked types as MavlinkParams: a bad value fails when
    # the file is loaded, naming the file and the field, not later in the bridge's run().
    from runtime.nodes.settings import load_deployment

    cases = [
        ('connection = "/bin/sh"', "mavlink.connection", "not one of"),
        ('connection = "udpin:127.0.0.1:99999"', "mavlink.connection", "not one of"),
        ("origin = [95.0, 8.0, 400.0]", "mavlink.origin", "lat must be in"),
        ("origin = [47.0, 8.0, nan]", "mavlink.origin", ""),
    ]
    for line, field, why in cases:
        f = tmp_path / "deployment.toml"
        f.write_text(f"[mavlink]\n{line}\n")
        with pytest.raises(ConfigError) as info:
            load_deployment(f)
        text = str(info.value)
        assert str(f) in text and field in text and why in text, text
    f.write_text('[mavlink]\nconnection = "udpin:0.0.0.0:14550"\norigin = [-35.36, 149.16, 584]\n')
    m = load_deployment(f).mavlink
    assert m.connection == "udpin:0.0.0.0:14550" and m.origin == (-35.36, 149.16, 584.0)


def test_decoder_sources_and_local_offset(mav2: Any) -> None:
    only_global = TruthDecoder(SIM_ORIGIN, 1, sources=frozenset({FixSource.GLOBAL_POSITION_INT}))
    assert only_global.feed(lpn(mav2, 0, 1.0, 2.0, -3.0), 0.0) is None
    assert only_global.counters.ignored == 1
    shifted = TruthDecoder(SIM_ORIGIN, 1, local_offset=(10.0, 20.0, 0.0), sources=frozenset(FixSource))
    fix = shifted.feed(lpn(mav2, 0, 1.0, 2.0, -3.0), 0.0)
    assert isinstance(fix, TruthFix) and (fix.x, fix.y, fix.z) == pytest.approx((12.0, 21.0, 3.0))
    assert fix.source is FixSource.LOCAL_POSITION_NED


def test_local_position_ned_is_off_by_default_and_needs_its_offset(mav2: Any) -> None:
    # LOCAL_POSITION_NED is around the autopilot's EKF origin, which on a vehicle is not ours: with
    # both sources on by default and a zero offset, the truth alternated between two places (6 m
    # apart on the example log). Off by default, and refused without an explicit offset.
    from runtime.config import validate

    dec = TruthDecoder(SIM_ORIGIN, 1)
    assert dec.sources == {FixSource.GLOBAL_POSITION_INT} and dec.local_offset is None
    assert dec.feed(lpn(mav2, 0, 1.0, 2.0, -3.0), 0.0) is None and dec.counters.ignored == 1
    with pytest.raises(ValueError, match="local_offset is not set"):
        TruthDecoder(SIM_ORIGIN, 1, sources=frozenset(FixSource))
    base = {"connection": "udpin:127.0.0.1:0", "origin": [47.0, 8.0, 400.0]}
    assert validate(MavlinkParams, base, "node.toml").sources == ["global_position_int"]
    both = {**base, "sources": ["global_position_int", "local_position_ned"]}
    with pytest.raises(ConfigError) as info:
        validate(MavlinkParams, both, "node.toml")
    text = str(info.value)
    assert "node.toml" in text and "sources" in text and "local_offset is not set" in text, text
    p = validate(MavlinkParams, {**both, "local_offset": [0.0, 0.0, 0.0]}, "node.toml")
    with MavlinkReceiver.from_params(p) as rx:
        assert rx.decoder.sources == frozenset(FixSource) and rx.decoder.local_offset == (0.0, 0.0, 0.0)


def test_an_altitude_datum_step_is_not_a_jump(mav2: Any) -> None:
    # ArduPilot's alt switches from height above home to AMSL once its EKF origin has a GPS
    # altitude: +588 m at once on the example log, no horizontal motion. Checked in 3-D, the next
    # 5 (correct) fixes were jumps. Truth is used in the plane: the jump rule is horizontal, and a
    # vertical step only counted.
    o = SIM_ORIGIN
    dec = TruthDecoder(o, 1, max_speed_mps=5.0)
    zs = [0.2] * 4 + [588.2] * 6
    steps = [dec.feed(gpi(mav2, 100 * k, o, 0.1 * k, 0.0, z), now=10.0 + 0.1 * k) for k, z in enumerate(zs)]
    assert reasons(steps) == ["fix"] * 10
    assert steps[4].z == pytest.approx(588.2, abs=0.01)  # type: ignore[union-attr]
    c = dec.counters
    assert (c.jump, c.reanchors, c.altitude_steps) == (0, 0, 1)
    # A horizontal glitch is still a jump, whatever the altitude does.
    glitch = dec.feed(gpi(mav2, 1000, o, 100.0, 0.0, 588.2), now=11.0)
    assert isinstance(glitch, Rejection) and glitch.reason is RejectReason.JUMP
    assert "horizontally" in glitch.detail
    assert isinstance(dec.feed(gpi(mav2, 1100, o, 1.1, 0.0, 300.0), now=11.1), TruthFix)
    assert (dec.counters.jump, dec.counters.altitude_steps) == (1, 2)


def test_fixes_are_stamped_at_their_sample_instant_not_on_receipt(mav2: Any) -> None:
    # The boot began at 1000 s on our clock; 2 Hz fixes, a link whose least latency is 0.05 s and
    # whose datagrams mostly wait longer (a radio's buffering). Stamped on receipt, each truth
    # carried its own datagram's wait; mapped by the boot's clock offset, every fix from the first
    # 0.05 s one on is stamped at its sample instant + 0.05 s, whatever its own wait.
    o = SIM_ORIGIN
    dec = TruthDecoder(o, 1, max_speed_mps=5.0)
    waits = [0.45, 0.3, 0.05, 0.5, 0.4, 0.05, 0.5, 0.2, 0.45, 0.05]
    fixes = []
    for k, wait in enumerate(waits):
        t = 10.0 + 0.5 * k
        fix = dec.feed(gpi(mav2, round(t * 1000), o, 0.1 * k, 0.0, 3.0), now=1000.0 + t + wait)
        assert isinstance(fix, TruthFix)
        fixes.append(fix)
    assert [f.received for f in fixes] == pytest.approx([1010.0 + 0.5 * k + w for k, w in enumerate(waits)])
    for f in fixes[2:]:
        assert f.stamp == pytest.approx(1000.05 + f.source_time_s, abs=1e-9)
    # Before it, the least latency seen so far: never later than the receipt.
    assert fixes[0].stamp == fixes[0].received and fixes[1].stamp == pytest.approx(1000.3 + 10.5)
    assert all(f.stamp <= f.received for f in fixes)
    assert all(a.stamp < b.stamp for a, b in itertools.pairwise(fixes))


def test_stamps_follow_a_receiver_clock_stepped_forward(mav2: Any) -> None:
    # NTP steps the receiver's clock 30 s forward (a computer without a battery-backed clock
    # setting its time after boot): every later datagram seems to take 30 s more. The offset is the
    # least over CLOCK_WINDOW_S, not over the whole boot, so the stamps follow once the window has
    # passed rather than stay on the old clock for the rest of the flight; never backwards.
    o = SIM_ORIGIN
    dec = TruthDecoder(o, 1, max_speed_mps=5.0)
    fixes = []
    for k in range(200):  # 1 Hz for 200 s, a constant 0.1 s latency, the step at t = 50 s
        now = 500.1 + k + (30.0 if k >= 50 else 0.0)
        fix = dec.feed(gpi(mav2, 1000 * k, o, 0.0, 0.0, 3.0), now=now)
        assert isinstance(fix, TruthFix)
        fixes.append(fix)
    lag = np.array([f.received - f.stamp for f in fixes])
    t = np.array([f.source_time_s for f in fixes])
    assert np.allclose(lag[t < 50], 0.0)
    # Meanwhile the old clock's, for one window: the price of remembering the least latency.
    assert np.allclose(lag[(t >= 50) & (t < 50 + CLOCK_WINDOW_S - 10.0)], 30.0)
    assert np.allclose(lag[t >= 50 + CLOCK_WINDOW_S], 0.0)
    assert np.all(np.diff([f.stamp for f in fixes]) > 0)


def test_heartbeat_armed_flag_and_link_health(mav2: Any) -> None:
    dec = TruthDecoder(SIM_ORIGIN, 1)
    assert dec.heartbeat is None and not dec.link_alive(0.0)
    # base_mode values from the example log: 81 (0x51) on the bench, 209 (0xD1) in flight.
    assert dec.feed(heartbeat(mav2, 81), now=10.0) is None
    assert dec.heartbeat is not None and not dec.heartbeat.armed
    dec.feed(heartbeat(mav2, 209), now=11.0)
    hb = dec.heartbeat
    assert hb is not None and hb.armed and hb.count == 2 and hb.stamp == 11.0
    assert (hb.system_id, hb.component_id, hb.mav_type, hb.autopilot) == (1, 1, 2, 3)
    # A ground station's heartbeat (MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID) is not the drone's.
    dec.feed(heartbeat(mav2, 0, system=255, mav_type=6, autopilot=8), now=12.0)
    # Another vehicle's is a wrong system and leaves our state alone.
    r = dec.feed(heartbeat(mav2, 81, system=2), now=12.5)
    assert isinstance(r, Rejection) and r.reason is RejectReason.WRONG_SYSTEM
    assert dec.heartbeat is hb
    assert dec.link_alive(15.9, timeout_s=5.0) and not dec.link_alive(16.1, timeout_s=5.0)
    c = dec.counters
    assert (c.heartbeats, c.ignored, c.wrong_system) == (2, 1, 1)


def test_a_regular_file_under_dev_is_no_serial_port() -> None:
    """pymavlink reads a regular file as a log, or runs it: a serial port is a character device."""
    import os
    import uuid

    from runtime.drivers.mavlink.link import open_connection

    if not os.path.isdir("/dev/shm") or not os.access("/dev/shm", os.W_OK):
        pytest.skip("no writable /dev/shm to place a regular file under /dev")
    target = f"/dev/shm/ugv-test-{uuid.uuid4().hex}"
    with open(target, "w") as fh:
        fh.write("x")
    try:
        with pytest.raises(ConfigError, match="is a regular file, not a serial port"):
            open_connection(target)
    finally:
        os.unlink(target)


def test_connection_strings_are_checked() -> None:
    for ok in ["udpin:0.0.0.0:14550", "udpout:127.0.0.1:14550", "tcp:127.0.0.1:5760", "/dev/ttyUSB0,57600"]:
        assert check_connection_string(ok) == ok
    # A bare path would make pymavlink read a log, or execute a program under /bin/.
    for bad in ["/bin/ls", "flight.tlog", "udp:127.0.0.1:14550", "udpin:14550", "udpin:127.0.0.1:x"]:
        with pytest.raises(ConfigError, match="not one of"):
            check_connection_string(bad)
    # Under /dev/ as written only: "/dev/../tmp/x/bin/p" passed the prefix and pymavlink ran it.
    for bad in ["/dev/../tmp/p/bin/marker", "/dev//../bin/sh", "/dev/x/bin/y", "/dev/fw.elf,57600"]:
        with pytest.raises(ConfigError, match="not one of"):
            check_connection_string(bad)
    with pytest.raises(ConfigError):
        from runtime.config import validate

        validate(MavlinkParams, {"connection": "/bin/sh", "origin": [47.0, 8.0, 400.0]}, "test")
    p = MavlinkParams(connection="udpin:127.0.0.1:0", origin=(47.0, 8.0, 400.0), system_id=3)
    with MavlinkReceiver.from_params(p) as rx:
        assert rx.decoder.expected_system_id == 3 and rx.decoder.origin == GeodeticOrigin(47.0, 8.0, 400.0)


def test_an_ipv6_host_is_refused_as_pymavlink_would_refuse_it_at_open() -> None:
    """pymavlink splits HOST:PORT at every ':' and opens IPv4 sockets: `udpin:::1:14550` passed the
    check and the config loaded, then the bridge failed at open ("UDP ports must be specified as
    host:port")."""
    for bad in [
        "udpin:::1:14550",
        "udpin:[::1]:14550",
        "udpout:[::1]:14550",
        "tcp:::1:5760",
        "tcpin:::1:5760",
    ]:
        with pytest.raises(ConfigError, match=r"is not an IPv4 address or a host name.*\(no IPv6\)"):
            check_connection_string(bad)
    from runtime.config import validate

    with pytest.raises(ConfigError, match=r"connection.*HOST '::1'"):
        validate(MavlinkParams, {"connection": "udpin:::1:14550", "origin": [47.0, 8.0, 400.0]}, "test")
    assert check_connection_string("udpin:localhost:14550") == "udpin:localhost:14550"  # a name is a host


def test_open_failure_is_a_driver_error() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:  # no SO_REUSEADDR: exclusive
        taken.bind(("127.0.0.1", 0))
        with pytest.raises(DriverError, match="cannot open"):
            open_connection(f"udpin:127.0.0.1:{taken.getsockname()[1]}")


# --------------------------------------------------------------------------------------------
# End to end on loopback


def circle(t: float) -> tuple[float, float, float]:
    """1 m/s on a 20 m circle around (5, -3), 3 m up: curved, so every axis and sign is exercised."""
    a = t / 20.0
    return 5.0 + 20.0 * math.cos(a), -3.0 + 20.0 * math.sin(a), 3.0


def elsewhere(t: float) -> tuple[float, float, float]:
    return 300.0 + t, 300.0, 10.0


@pytest.fixture
def receiver() -> Iterator[MavlinkReceiver]:
    rx = MavlinkReceiver("udpin:127.0.0.1:0", TruthDecoder(SIM_ORIGIN, 1, max_speed_mps=5.0, **BOTH_SOURCES))
    try:
        yield rx
    finally:
        rx.close()


def target(rx: MavlinkReceiver) -> str:
    addr = rx.local_address
    assert addr is not None
    return f"udpout:127.0.0.1:{addr[1]}"


def collect(
    rx: MavlinkReceiver, until: Callable[[list[TruthFix]], bool], deadline_s: float = 3.0
) -> list[TruthFix]:
    """Poll until the condition holds on what arrived, or fail at the deadline (no fixed sleeps)."""
    fixes: list[TruthFix] = []
    end = time.monotonic() + deadline_s
    while not until(fixes):
        if time.monotonic() > end:
            pytest.fail(f"timed out after {deadline_s} s with {len(fixes)} fixes; {rx.counters}")
        fixes += rx.poll(0.1)
    return fixes


def count(source: FixSource, n: int) -> Callable[[list[TruthFix]], bool]:
    return lambda fixes: sum(f.source is source for f in fixes) >= n


def check_against_truth(fixes: list[TruthFix], truth: Callable[[float], tuple[float, float, float]]) -> None:
    for f in fixes:
        tol = GPI_TOL_M if f.source is FixSource.GLOBAL_POSITION_INT else LPN_TOL_M
        assert math.dist((f.x, f.y, f.z), truth(f.source_time_s)) < tol, f
        # Velocity: the truth's derivative (central difference, exact enough on a 20 m circle).
        h = 1e-3
        a, b = truth(f.source_time_s - h), truth(f.source_time_s + h)
        v = [(q - p) / (2 * h) for p, q in zip(a, b, strict=True)]
        vtol = GPI_VEL_TOL if f.source is FixSource.GLOBAL_POSITION_INT else 1e-3
        assert math.dist((f.vx, f.vy, f.vz), v) < vtol, f


@pytest.mark.parametrize("mavlink1", [False, True], ids=["mavlink2", "mavlink1"])
def test_emulator_to_receiver_fixes_match_the_truth(receiver: MavlinkReceiver, mavlink1: bool) -> None:
    t_wall = time.time()
    with DroneEmulator(target(receiver), 1, SIM_ORIGIN, circle, rate_hz=25.0, mavlink1=mavlink1) as emu:
        emu.start()
        fixes = collect(
            receiver,
            lambda f: (
                count(FixSource.GLOBAL_POSITION_INT, 8)(f) and count(FixSource.LOCAL_POSITION_NED, 8)(f)
            ),
        )
    check_against_truth(fixes, circle)
    assert all(t_wall <= f.stamp <= time.time() and f.system_id == 1 for f in fixes)
    times = [f.source_time_s for f in fixes if f.source is FixSource.GLOBAL_POSITION_INT]
    assert times == sorted(times) and times[0] < 0.1  # t = 0 is the emulator's start
    hb = receiver.heartbeat
    assert hb is not None and hb.armed and receiver.link_alive()
    c = receiver.counters
    assert c.dropped == 0 and c.decoder.fixes == len(fixes)


def test_emulator_wire_protocol(mav2: Any) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sniff:
        sniff.bind(("127.0.0.1", 0))
        sniff.settimeout(2.0)
        port = sniff.getsockname()[1]
        for mavlink1, magic in [(False, 0xFD), (True, 0xFE)]:
            with DroneEmulator(f"udpout:127.0.0.1:{port}", 9, SIM_ORIGIN, circle, mavlink1=mavlink1) as emu:
                emu.send_heartbeat()
                data = sniff.recv(512)
            assert data[0] == magic
            hb = mav2.MAVLink(None).decode(bytearray(data))
            assert (hb.get_type(), hb.get_srcSystem(), hb.get_srcComponent()) == ("HEARTBEAT", 9, 1)


def test_bad_crc_frames_are_counted_and_ignored(receiver: MavlinkReceiver, mav2: Any) -> None:
    port = receiver.local_address[1]  # type: ignore[index]
    # A frame that is perfect but for its checksum, from the right system, at an absurd place: if
    # the CRC were not checked, the jump rule might still catch it; with it, it never gets there.
    enc = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
    lat, lon, alt = SIM_ORIGIN.to_geodetic(900.0, 900.0, 3.0)
    good = mav2.MAVLink_global_position_int_message(
        50, round(lat * 1e7), round(lon * 1e7), round(alt * 1e3), 3000, 0, 0, 0, 0
    ).pack(enc)
    corrupt = bytearray(good)
    corrupt[-1] ^= 0x5A
    n_bad = 5
    with (
        DroneEmulator(target(receiver), 1, SIM_ORIGIN, circle, rate_hz=25.0) as emu,
        socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as inject,
    ):
        emu.start()
        collect(receiver, count(FixSource.GLOBAL_POSITION_INT, 2))
        for _ in range(n_bad):
            inject.sendto(bytes(corrupt), ("127.0.0.1", port))
        inject.sendto(b"\x00\x01not mavlink\x02", ("127.0.0.1", port))  # no start marker at all
        after = collect(
            receiver,
            lambda f: receiver.counters.bad_crc == n_bad and count(FixSource.GLOBAL_POSITION_INT, 5)(f),
        )
    c = receiver.counters
    assert c.bad_crc == n_bad and c.bad_data >= 1
    assert c.decoder.rejected == 0  # nothing bad reached the decoder
    check_against_truth(after, circle)  # the stream goes on, and only the truth came through


def test_second_system_is_rejected(receiver: MavlinkReceiver) -> None:
    with (
        DroneEmulator(target(receiver), 1, SIM_ORIGIN, circle, rate_hz=25.0) as ours,
        DroneEmulator(target(receiver), 2, SIM_ORIGIN, elsewhere, rate_hz=25.0) as theirs,
    ):
        ours.start()
        theirs.start()
        fixes = collect(receiver, lambda f: len(f) >= 20 and receiver.counters.decoder.wrong_system >= 10)
    assert {f.system_id for f in fixes} == {1}
    check_against_truth(fixes, circle)
    hb = receiver.heartbeat
    assert hb is not None and hb.system_id == 1
    assert receiver.last_rejection is not None and receiver.last_rejection.system_id == 2


def test_poll_timeout_and_close(receiver: MavlinkReceiver) -> None:
    t0 = time.monotonic()
    assert receiver.poll(0.2) == []
    assert 0.15 <= time.monotonic() - t0 < 0.6
    receiver.close()
    receiver.close()  # idempotent
    with pytest.raises(DriverError, match="closed"):
        receiver.poll(0.1)


# --------------------------------------------------------------------------------------------
# The emulator as a process (the distributed bench's drone)


def _emulator_cmd(rx: MavlinkReceiver, *extra: str) -> list[str]:
    return [
        sys.executable,
        "-m",
        "runtime.sim.drone_emulator",
        "--connect",
        target(rx),
        "--scenario",
        str(REPO / "deploy" / "scenarios" / "paper.toml"),
        "--seed",
        "1",
        "--rate",
        "10",
        *extra,
    ]


def _end(proc: subprocess.Popen[bytes]) -> None:
    """End the process this test started, by its pid, whatever happened in the test."""
    if proc.poll() is None:
        proc.kill()
    proc.wait(5.0)


def test_emulator_process_sends_the_scenario_truth_and_stops_on_sigterm(
    receiver: MavlinkReceiver, paper_scenario: Any
) -> None:
    from runtime.sim.world import make_world

    world = make_world(paper_scenario, 1)

    def truth(t: float) -> tuple[float, float, float]:
        x, y = world.drone_position(t)
        return float(x), float(y), 3.0  # DEFAULT_ALTITUDE_M

    proc = subprocess.Popen(_emulator_cmd(receiver), cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        fixes = collect(receiver, count(FixSource.GLOBAL_POSITION_INT, 5), deadline_s=10.0)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=5.0)
        assert proc.returncode == 0, err.decode()
    finally:
        _end(proc)
    # The world's velocity has 1-2 Hz jitter, which the emulator's 40 ms central difference and
    # this check's 2 ms one see differently: compare positions only.
    for f in fixes:
        tol = GPI_TOL_M if f.source is FixSource.GLOBAL_POSITION_INT else LPN_TOL_M
        assert math.dist((f.x, f.y, f.z), truth(f.source_time_s)) < tol, f
    assert b"SIGTERM: stopping" in err


def test_emulator_process_ends_after_its_duration(receiver: MavlinkReceiver) -> None:
    proc = subprocess.Popen(
        _emulator_cmd(receiver, "--duration", "0.5"), cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE
    )
    try:
        _, err = proc.communicate(timeout=10.0)
        assert proc.returncode == 0, err.decode()
    finally:
        _end(proc)
    fixes = receiver.poll(0.0)  # already queued in the socket
    gpi_times = [f.source_time_s for f in fixes if f.source is FixSource.GLOBAL_POSITION_INT]
    # 10 Hz for 0.5 s: t = 0, 0.1, ..., 0.4 (one slot may be skipped on a loaded machine).
    assert 4 <= len(gpi_times) <= 5 and max(gpi_times) < 0.5


# --------------------------------------------------------------------------------------------
# A real flight log through the same decoder


needs_tlog = pytest.mark.skipif(not TLOG.is_file(), reason=f"{TLOG} not present")
Tlog = tuple[list[Any], GeodeticOrigin]


@pytest.fixture(scope="module")
def tlog() -> Tlog:
    """The log's positions (both messages) and heartbeats in order, and an origin on the flight."""
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(str(TLOG), robust_parsing=True)
    try:
        msgs = []
        types = ["GLOBAL_POSITION_INT", "LOCAL_POSITION_NED", "HEARTBEAT"]
        while (m := conn.recv_match(type=types)) is not None:
            msgs.append(m)
    finally:
        conn.close()
    # Origin: the log's last fix (ArduPilot reports alt as height above home until its EKF origin
    # has a GPS altitude, then AMSL: a late fix has the real datum).
    last = next(m for m in reversed(msgs) if m.get_type() == "GLOBAL_POSITION_INT")
    return msgs, GeodeticOrigin(last.lat * 1e-7, last.lon * 1e-7, last.alt * 1e-3)


def decode_tlog(tlog: Tlog) -> tuple[TruthDecoder, list[TruthFix]]:
    """The log through a decoder of the drone's system (id 1), each message received at its log
    stamp: the decoder (its counters) and the fixes."""
    msgs, origin = tlog
    dec = TruthDecoder(origin, expected_system_id=1, max_speed_mps=25.0)
    return dec, [r for m in msgs if isinstance(r := dec.feed(m, m._timestamp), TruthFix)]


def boots(fixes: list[TruthFix]) -> np.ndarray:
    """Each fix's boot index (time_boot steps back at a reboot)."""
    return np.concatenate([[0], np.cumsum(np.diff([f.source_time_s for f in fixes]) < 0)])


@needs_tlog
def test_real_flight_log_decodes_to_plausible_speeds(tlog: Tlog) -> None:
    dec, fixes = decode_tlog(tlog)
    c = dec.counters
    # The log (shared/data/README.md): ~2800 positions at ~3 Hz; fixes of lat = lon = 0 before the
    # first GPS lock; one autopilot reboot; the ground station's heartbeats (system 255) ignored.
    assert len(fixes) == c.fixes > 2500
    assert c.no_fix > 100 and c.reboots == 1 and c.wrong_system == 0 and c.bad_message == 0
    assert c.heartbeats > 1000 and c.ignored > 1000
    t = np.array([f.source_time_s for f in fixes])
    xy = np.array([(f.x, f.y) for f in fixes])
    boot = boots(fixes)
    speeds = []
    for b in np.unique(boot):  # ground speed over >= 2 s windows: GPS noise averages out
        tb, pb = t[boot == b], xy[boot == b]
        j = np.searchsorted(tb, tb + 2.0)
        i = np.flatnonzero(j < tb.size)
        speeds.append(np.hypot(*(pb[j[i]] - pb[i]).T) / (tb[j[i]] - tb[i]))
    s = np.concatenate(speeds)
    # README: segment medians 0.8-3.5 m/s, 8 m/s at most; the log also has minutes on the ground.
    assert np.median(s) < 3.5 and 4.0 < s.max() < 10.0
    assert max(math.hypot(f.vx, f.vy) for f in fixes) < 10.0  # the autopilot's own velocity field


@needs_tlog
def test_real_flight_log_altitude_datum_switch_loses_no_fix(tlog: Tlog) -> None:
    # ArduPilot reports alt as height above home until its EKF origin has a GPS altitude, then
    # AMSL: about +588 m at once, once per boot, with no horizontal motion. A 3-D jump check
    # rejected the first 5 correct fixes after it each time (2-2.6 s of truth per boot), then
    # re-anchored. Checked horizontally, the step is counted and nothing is lost.
    msgs, _ = tlog
    dec, fixes = decode_tlog(tlog)
    c = dec.counters
    assert (c.jump, c.reanchors, c.altitude_steps) == (0, 0, 2)
    positions = sum(m.get_type() == "GLOBAL_POSITION_INT" for m in msgs)
    assert c.fixes + c.no_fix == positions  # every position with a GPS fix became a truth
    z = np.array([f.z for f in fixes])
    assert sum(abs(np.diff(z)) > 500.0) == 3  # the two switches, and the reboot back to the old datum


@needs_tlog
def test_real_flight_log_default_sources_make_one_track(tlog: Tlog) -> None:
    # The log carries LOCAL_POSITION_NED too, around the autopilot's EKF origin, not ours: with
    # both sources on by default and a zero local_offset the two sat 6 m apart and the truth
    # alternated between them (step speeds: median 7 m/s, max 528 m/s). The default is now
    # GLOBAL_POSITION_INT only, and LOCAL_POSITION_NED cannot be enabled without its offset.
    msgs, origin = tlog
    assert any(m.get_type() == "LOCAL_POSITION_NED" for m in msgs)
    _, fixes = decode_tlog(tlog)
    assert {f.source for f in fixes} == {FixSource.GLOBAL_POSITION_INT}
    t = np.array([f.source_time_s for f in fixes])
    d = np.hypot(*np.diff([(f.x, f.y) for f in fixes], axis=0).T)
    step = np.diff(t) > 0  # within a boot
    speed = d[step] / np.diff(t)[step]
    assert np.median(speed) < 1.0 and speed.max() < 15.0  # GPS noise between 3 Hz fixes: 13 m/s at most
    with pytest.raises(ValueError, match="local_offset"):
        TruthDecoder(origin, 1, sources=frozenset(FixSource))


@needs_tlog
def test_real_flight_log_truth_is_stamped_at_its_sample_instant(tlog: Tlog) -> None:
    # The log's receive stamps lag the autopilot's time_boot by the radio link's latency, which
    # varies by up to 2.2 s beyond its least: stamped on receipt, the truth was misplaced in time
    # (p95 0.8 / 1.0 s, i.e. 0.6 / 2.4 m at the drone's speed). Mapped by the boot's clock offset,
    # a fix is stamped at its sample instant plus the link's least latency.
    msgs, _ = tlog
    _, fixes = decode_tlog(tlog)
    assert {f.received for f in fixes} <= {m._timestamp for m in msgs}
    boot = boots(fixes)
    for b in np.unique(boot):
        fb = [f for f, k in zip(fixes, boot, strict=True) if k == b]
        tb = np.array([f.source_time_s for f in fb])
        stamp, rx = np.array([f.stamp for f in fb]), np.array([f.received for f in fb])
        least = np.min(rx - tb)
        lag_before, lag_after = rx - tb - least, stamp - tb - least
        assert np.percentile(lag_before, 95) > 0.7  # the log's jitter (the figures above)
        assert np.percentile(lag_after, 95) < 0.2 and lag_after.max() < 0.35, np.percentile(lag_after, 95)
        assert np.all(stamp <= rx) and np.all(np.diff(stamp) > 0)
    stamps = [f.stamp for f in fixes]
    assert stamps == sorted(stamps)  # across the reboot too


def test_a_datagram_of_the_previous_boot_after_a_reboot_is_refused(mav2: Any) -> None:
    # After a reboot the old boot's late copies have later time_boots than the new boot's fixes,
    # so they look in order; their epoch (receive time - time_boot) gives them away: they were
    # sent before the new boot began.
    o = SIM_ORIGIN
    dec = TruthDecoder(o, 1, max_speed_mps=5.0)
    for k in range(10):  # the old boot, up to time_boot 600.9 s
        assert isinstance(
            dec.feed(gpi(mav2, 600_000 + 100 * k, o, 0.01 * k, 0.0, 3.0), now=1000.0 + 0.1 * k), TruthFix
        )
    new = [
        dec.feed(gpi(mav2, 19_000 + 100 * k, o, 40.0, 0.1 * k, 0.2), now=1020.0 + 0.1 * k) for k in range(3)
    ]
    assert reasons(new) == ["fix"] * 3 and dec.counters.reboots == 1
    late = dec.feed(gpi(mav2, 600_500, o, 0.05, 0.0, 3.0), now=1020.35)
    assert isinstance(late, Rejection) and late.reason is RejectReason.TIME_BACKWARDS
    assert "before this boot began" in late.detail
    # The new boot goes on as if nothing had come.
    assert isinstance(dec.feed(gpi(mav2, 19_400, o, 40.0, 0.4, 0.2), now=1020.4), TruthFix)
    assert dec.counters.reboots == 1


def test_fixes_in_order_through_a_clock_stepped_back_are_followed(mav2: Any) -> None:
    # The receiver's clock steps back 10 s: in-order fixes now look sent before the boot began.
    # REBOOT_CONFIRM_AFTER in a row, and the decoder re-anchors the boot's epoch.
    o = SIM_ORIGIN
    dec = TruthDecoder(o, 1, max_speed_mps=5.0)
    for k in range(5):
        assert isinstance(
            dec.feed(gpi(mav2, 100_000 + 100 * k, o, 0.0, 0.0, 3.0), now=2000.0 + 0.1 * k), TruthFix
        )
    after = [dec.feed(gpi(mav2, 100_500 + 100 * k, o, 0.0, 0.0, 3.0), now=1990.5 + 0.1 * k) for k in range(7)]
    assert reasons(after) == ["time_backwards"] * 4 + ["fix"] * 3
    # The stamps follow the receiver's clock back at once (a constant latency: stamp = receipt).
    assert all(f.stamp == pytest.approx(f.received) for f in after[4:])  # type: ignore[union-attr]
