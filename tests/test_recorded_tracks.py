"""Recorded drone tracks: the CSV format, and the real ArduCopter telemetry log in ../shared/data."""

from __future__ import annotations

import hashlib
import re
from pathlib import Path

import numpy as np
import pytest

from runtime.errors import ConfigError
from runtime.scenario.recorded import (
    RecordedTrack,
    TlogFlight,
    load_csv_track,
    load_tlog_track,
    read_tlog,
    tlog_segments,
)

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
TLOG = DATA / "dronekit-flight.tlog"
TLOG_SHA256 = "434c0492f77c3afe99bcfe05c03bd09a65e2125cb0c4407ba9e32577b161adce"

needs_tlog = pytest.mark.skipif(
    not TLOG.is_file(), reason=f"real telemetry log not found at {TLOG} (shared/data beside the checkout)"
)


# --------------------------------------------------------------------------------------------
# CSV


def write(tmp_path: Path, text: str, name: str = "track.csv") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def test_csv_good_file(tmp_path: Path) -> None:
    path = write(
        tmp_path,
        "# a hand-made track\n"
        "\n"
        "label, t, y, x\n"  # any column order, extra columns, spaces
        "a, 2.0, 0.0, 0.0\n"
        "  # a comment between rows\n"
        "b, 2.5, 0.5, 1.0   # a trailing comment\n"
        "c, 3.5, 1.5, 3.0\n",
    )
    track = load_csv_track(path)
    np.testing.assert_allclose(track.t, [0.0, 0.5, 1.5])  # shifted to start at 0
    np.testing.assert_allclose(track.xy, [[0, 0], [1, 0.5], [3, 1.5]])
    assert track.t0 == 2.0 and track.source == str(path) and track.origin is None
    assert len(track) == 3 and track.duration == 1.5
    np.testing.assert_allclose(track.position(1.0), [2.0, 1.0])  # interpolated
    with pytest.raises(ValueError):
        track.xy[0, 0] = 5.0  # frozen means the arrays too


def test_csv_with_byte_order_mark(tmp_path: Path) -> None:
    path = tmp_path / "bom.csv"
    path.write_bytes("t,x,y\n0,0,0\n1,1,1\n".encode("utf-8-sig"))
    assert len(load_csv_track(path)) == 2


@pytest.mark.parametrize(
    ("text", "line", "reason"),
    [
        ("# header missing y\nt,x\n0,0\n1,1\n", 2, "lacks column(s) y"),
        ("t,x,y\n0,0,0\n1,abc,1\n", 3, "'abc' is not a number"),
        ("t,x,y\n0,0,0\n1,nan,1\n", 3, "is not finite"),
        ("t,x,y\n0,0,0\n1,1,inf\n", 3, "is not finite"),
        ("t,x,y\n0,0,0\n1,1\n", 3, "missing value for column 'y'"),
        ("t,x,y\n0,0,0\n1,,1\n", 3, "missing value for column 'x'"),
        ("t,x,y\n0,0,0\n1,1,1\n1,2,2\n", 4, "is repeated (line 3 has t = 1)"),
        ("t,x,y\n0,0,0\n2,1,1\n1,2,2\n", 4, "is decreasing (line 3 has t = 2)"),
        ("t,x,y\n0,0,0\n", 2, "1 data row(s)"),
        ("t,x,y\n# nothing\n", 2, "0 data row(s)"),
        ("# only a comment\n", 1, "no header line"),
        ("", 1, "no header line"),
        ("t,x,y\n-1e308,0,0\n1e308,1,0\n", 3, "not finite"),  # a bare ValueError, no line
    ],
)
def test_csv_bad_files(tmp_path: Path, text: str, line: int, reason: str) -> None:
    path = write(tmp_path, text, "bad.csv")
    with pytest.raises(ConfigError) as info:
        load_csv_track(path)
    message = str(info.value)
    assert message.startswith(f"{path}, line {line}: "), message
    assert reason in message


def test_csv_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="no such file"):
        load_csv_track(tmp_path / "nope.csv")


def test_track_validates_its_arrays() -> None:
    with pytest.raises(ValueError, match="start at 0"):
        RecordedTrack(t=np.array([0.0, 1.0, 1.0]), xy=np.zeros((3, 2)), source="x")
    with pytest.raises(ValueError, match="finite"):
        RecordedTrack(t=np.array([0.0, 1.0]), xy=np.array([[0, 0], [np.nan, 0]]), source="x")
    with pytest.raises(ValueError, match=r"\(N, 2\)"):
        RecordedTrack(t=np.array([0.0, 1.0]), xy=np.zeros((2, 3)), source="x")


# --------------------------------------------------------------------------------------------
# The real log. Parsed once per session: a parse takes ~0.2 s, but most tests only look.


@pytest.fixture(scope="session")
def flight() -> TlogFlight:
    if not TLOG.is_file():
        pytest.skip(f"real telemetry log not found at {TLOG} (shared/data beside the checkout)")
    return read_tlog(TLOG)


@needs_tlog
def test_tlog_is_the_documented_file() -> None:
    assert hashlib.sha256(TLOG.read_bytes()).hexdigest() == TLOG_SHA256
    readme = DATA / "README.md"
    if readme.is_file():
        assert TLOG_SHA256 in readme.read_text()


@needs_tlog
def test_tlog_reader_counts(flight: TlogFlight) -> None:
    s = flight.stats
    assert s.position_messages == 2833
    # The autopilot had no position for its first ~64 s (lat = lon = 0, "PreArm: Need 3D Fix").
    assert s.no_fix == 149
    # A reboot (MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN at ~235 s) sends time_boot_ms back to 0.
    assert s.reboots == 1
    # An intact file: nothing undecodable among the frames read, no copies, no glitches.
    assert (s.bad_messages, s.read_errors, s.duplicates, s.jumps) == (0, 0, 0, 0)
    assert s.armed_known and not s.fallback_reader


@needs_tlog
def test_tlog_has_six_airborne_segments(flight: TlogFlight) -> None:
    segs = flight.segments
    # Six armed flights, all after the reboot; the last is a 2.6 s hop to 1.4 m.
    assert len(segs) == 6
    assert [s.index for s in segs] == list(range(6))
    assert all(s.boot == 1 for s in segs)
    total = sum(s.path_length_m for s in segs)
    assert 950 < total < 1100  # "about 1 km in all"
    for s in segs:
        assert 0.5 <= s.median_speed_m_s <= 10.0, s
        assert s.max_speed_m_s < 10.0, s  # windowed speed: the README's "8 m/s max"
        assert s.max_rel_alt_m > 1.0 and s.n_fixes >= 10
        assert s.end_s > s.start_s and s.duration_s == pytest.approx(s.end_s - s.start_s)
    starts = [s.start_s for s in segs]
    assert starts == sorted(starts)
    # The longest by path length is the RTL flight, ~479 m in ~132 s.
    longest = max(segs, key=lambda s: s.path_length_m)
    assert longest.index == 1 and 470 < longest.path_length_m < 490


@needs_tlog
def test_tlog_disarmed_baro_drift_is_not_flight() -> None:
    # Before the reboot the copter sat disarmed, its barometric relative_alt drifting to 1-1.8 m;
    # by altitude alone that looks like two more "flights" of ~0.3 m/s GPS wander.
    by_alt = read_tlog(TLOG, require_armed=False).segments
    assert len(by_alt) == 8
    extra = [s for s in by_alt if s.boot == 0]
    assert len(extra) == 2 and all(s.max_rel_alt_m < 2.0 for s in extra)


@needs_tlog
def test_tlog_tracks_are_well_formed(flight: TlogFlight) -> None:
    for seg in flight.segments:
        track = flight.track(seg.index)
        assert track.segment == seg.index and len(track) == seg.n_fixes
        assert track.t[0] == 0.0 and np.all(np.diff(track.t) > 0)
        assert np.all(np.isfinite(track.xy)) and track.xy.shape == (seg.n_fixes, 2)
        # The default origin is the segment's first fix, so the track starts at (0, 0).
        assert np.hypot(*track.xy[0]) < 1e-6
        assert track.duration == pytest.approx(seg.duration_s)
        assert track.path_length == pytest.approx(seg.path_length_m)
        # Stays within a few hundred metres of take-off (a small field), not kilometres.
        assert np.abs(track.xy).max() < 300
        # Autopilot clock steps: GLOBAL_POSITION_INT every ~0.2-0.8 s.
        assert np.diff(track.t).min() > 0.15 and np.diff(track.t).max() < 1.0
        assert track.origin is not None and abs(track.origin[0] + 35.36) < 0.01  # Canberra, AU
        assert track.t0 > 1.4e9  # UNIX time of the first fix (2015)


@needs_tlog
def test_tlog_segment_choice_and_origin(flight: TlogFlight) -> None:
    assert flight.track().segment == 1  # None: the longest
    with pytest.raises(ConfigError, match="has 6 airborne segment"):
        flight.track(6)
    with pytest.raises(ConfigError, match="has 6 airborne segment"):
        flight.track(-1)
    # A shared origin puts two segments in one frame: the same fixes, shifted.
    own = flight.track(0)
    shared = flight.track(0, origin=flight.track(1).origin)
    offset = shared.xy - own.xy
    assert np.hypot(*offset[0]) > 1.0
    np.testing.assert_allclose(offset, np.broadcast_to(offset[0], offset.shape), atol=0.01)
    with pytest.raises(ConfigError, match="origin"):
        flight.track(0, origin=(95.0, 0.0, 0.0))
    with pytest.raises(ConfigError, match=r"lat deg in \(-90, 90\)"):
        flight.track(0, origin=(90.0, 0.0, 0.0))  # a pole: it placed fixes 4471 km off


@needs_tlog
def test_tlog_min_speed_trims_hover(flight: TlogFlight) -> None:
    full = flight.track(3)
    trimmed = flight.track(3, min_speed=0.5)
    assert 2 <= len(trimmed) < len(full)  # segment 3 hovers a few seconds before moving
    assert np.hypot(*trimmed.xy[0]) < 1e-6 and trimmed.t[0] == 0.0
    with pytest.raises(ConfigError, match="min_speed"):
        flight.track(3, min_speed=100.0)


@needs_tlog
def test_tlog_gap_splits_segments() -> None:
    # Fixes come every 0.2-0.8 s, so a 0.5 s gap threshold cuts every flight into pieces.
    assert len(tlog_segments(TLOG, gap_s=0.5)) > 6
    with pytest.raises(ConfigError, match="gap_s"):
        tlog_segments(TLOG, gap_s=0.0)


@needs_tlog
def test_load_tlog_track_wrapper() -> None:
    track = load_tlog_track(TLOG, segment=4)
    assert track.segment == 4 and track.stats is not None and track.stats.reboots == 1


@needs_tlog
def test_tlog_corrupted_copy_loads_and_counts_bad_data(tmp_path: Path, flight: TlogFlight) -> None:
    data = bytearray(TLOG.read_bytes())
    # GLOBAL_POSITION_INT frames (MAVLink 1: 0xFE, length 28, seq, system 1, component 1, id 33):
    # flip one latitude byte in every tenth, which the frame's CRC must catch.
    frames = [m.start() for m in re.finditer(rb"\xfe\x1c.\x01\x01\x21", bytes(data), re.DOTALL)]
    # Plus 8 KB of garbage in mid-flight and a file cut off in the middle of a frame.
    garbage = slice(frames[1700], frames[1700] + 8192)
    cut = frames[-5] + 17
    # Count only the flips that the garbage and the cut leave in place (a frame is 36 bytes).
    hit = [ofs for ofs in frames[::10] if (ofs + 36 < garbage.start or ofs > garbage.stop) and ofs + 36 < cut]
    for ofs in hit:
        data[ofs + 6 + 4] ^= 0xFF
    rng = np.random.default_rng(7)
    data[garbage] = rng.integers(0, 256, 8192, dtype=np.uint8).tobytes()
    data = data[:cut]
    path = tmp_path / "corrupt.tlog"
    path.write_bytes(bytes(data))

    bad = read_tlog(path)
    s = bad.stats
    assert s.bad_messages >= len(hit)
    assert s.position_messages < flight.stats.position_messages - len(hit)
    assert 5 <= len(bad.segments) <= 7  # the same flights, one perhaps cut by the garbage
    for seg in bad.segments:
        track = bad.track(seg.index)
        assert np.all(np.diff(track.t) > 0) and np.all(np.isfinite(track.xy))


@needs_tlog
def test_tlog_frames_with_a_damaged_start_byte_are_counted(tmp_path: Path, flight: TlogFlight) -> None:
    """The indexed reader finds frames by their start byte: with it damaged in every tenth
    position frame, 295 fixes were lost and 18 bad frames counted. A log with damage is read
    again sequentially, which loses exactly the damaged frames and counts them."""
    data = bytearray(TLOG.read_bytes())
    frames = [m.start() for m in re.finditer(rb"\xfe\x1c.\x01\x01\x21", bytes(data), re.DOTALL)]
    for ofs in frames[::10]:
        data[ofs] ^= 0x01  # 0xFE -> 0xFF
    path = tmp_path / "magic.tlog"
    path.write_bytes(bytes(data))
    s = read_tlog(path).stats
    assert s.position_messages == flight.stats.position_messages - len(frames[::10])
    assert s.bad_messages >= len(frames[::10]) and s.fallback_reader


@needs_tlog
def test_tlog_a_late_copy_of_an_old_fix_is_not_a_reboot(tmp_path: Path, flight: TlogFlight) -> None:
    """One position message from 10 s earlier, as a second telemetry link delivers it, inside the
    longest flight: it counted as a reboot, split the flight in two and shifted every later
    segment's index (the default track became a 73 s piece of it)."""
    data = TLOG.read_bytes()
    frames = [m.start() for m in re.finditer(rb"\xfe\x1c.\x01\x01\x21", data, re.DOTALL)]
    stamps = [int.from_bytes(data[ofs - 8 : ofs], "big") / 1e6 for ofs in frames]
    at = next(i for i, t in enumerate(stamps) if t - stamps[0] > 650)  # mid segment 1
    old = next(i for i, t in enumerate(stamps) if t - stamps[0] > 640)
    late = data[frames[at] - 8 : frames[at]] + data[frames[old] : frames[old] + 36]  # now's stamp, old fix
    path = tmp_path / "late.tlog"
    path.write_bytes(data[: frames[at] + 36] + late + data[frames[at] + 36 :])
    copy = read_tlog(path)
    assert copy.stats.reboots == flight.stats.reboots == 1
    assert copy.stats.duplicates == flight.stats.duplicates + 1
    assert [g.path_length_m for g in copy.segments] == [g.path_length_m for g in flight.segments]


@needs_tlog
def test_tlog_a_flipped_bit_in_the_first_stamp_does_not_shift_the_segments(
    tmp_path: Path, flight: TlogFlight
) -> None:
    """A tlog's 8-byte receive stamp lies outside the frame's CRC: one flipped bit in the first
    position message's shifted every segment's start and end by 1e6 s, uncounted."""
    data = bytearray(TLOG.read_bytes())
    first = re.search(rb"\xfe\x1c.\x01\x01\x21", bytes(data), re.DOTALL)
    assert first is not None
    data[first.start() - 8 + 2] ^= 0x01  # bit 40 of the big-endian microseconds: ~1.1e6 s
    path = tmp_path / "stamp.tlog"
    path.write_bytes(bytes(data))
    got = read_tlog(path).segments
    assert [g.start_s for g in got] == pytest.approx([g.start_s for g in flight.segments], abs=3.0)


def test_tlog_garbage_and_missing_files(tmp_path: Path) -> None:
    junk = tmp_path / "junk.tlog"
    junk.write_bytes(np.random.default_rng(3).integers(0, 256, 20000, dtype=np.uint8).tobytes())
    with pytest.raises(ConfigError, match="no GLOBAL_POSITION_INT"):
        read_tlog(junk)
    empty = tmp_path / "empty.tlog"
    empty.write_bytes(b"")
    with pytest.raises(ConfigError, match="no GLOBAL_POSITION_INT"):
        read_tlog(empty)
    with pytest.raises(ConfigError, match="no such file"):
        read_tlog(tmp_path / "absent.tlog")
    dataflash = tmp_path / "flight.bin"  # pymavlink reads .bin as a dataflash log, not a tlog
    dataflash.write_bytes(b"x")
    with pytest.raises(ConfigError, match="not a MAVLink telemetry log"):
        read_tlog(dataflash)


@needs_tlog
def test_tlog_sequential_fallback_agrees(monkeypatch: pytest.MonkeyPatch, flight: TlogFlight) -> None:
    # If pymavlink's mmap index fails on a damaged file, the sequential reader takes over.
    from pymavlink import mavutil

    def broken(*_args: object, **_kwargs: object) -> None:
        raise RuntimeError("index failed")

    monkeypatch.setattr(mavutil, "mavlink_connection", broken)
    seq = read_tlog(TLOG)
    assert seq.stats.fallback_reader
    # It decodes every frame, so it also sees the 1314 msgID-142 frames whose CRC does not match
    # today's dialect (that message changed after 2015); the positions are the same.
    assert seq.stats.bad_messages == 1314
    assert [round(s.path_length_m, 6) for s in seq.segments] == [
        round(s.path_length_m, 6) for s in flight.segments
    ]
