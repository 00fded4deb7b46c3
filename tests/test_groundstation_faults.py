"""The ground station's tools against bad input: malformed documents and records, damaged, cut-off
and unwritable recordings, a missing credentials file. Loopback only (an in-process router on a
free port, multicast scouting off); the child processes end by themselves, under a timeout."""

from __future__ import annotations

import io
import json
import random
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from runtime.bus.auth import apply_auth, check_private
from runtime.bus.session import load_config
from runtime.demo import DEPLOY, free_port
from runtime.errors import ConfigError
from runtime.groundstation.connect import GroundLink
from runtime.groundstation.mcapfile import CHUNK_SIZE, McapRecorder, RecordingError, read_records
from runtime.groundstation.monitor import render, view
from runtime.groundstation.state import GroundState
from runtime.messages import encode, example

CLIENT = DEPLOY / "zenoh" / "client.json5"  # a client of the router named by --connect; no multicast
REPO = Path(__file__).resolve().parents[1]


def _text(renderable) -> str:
    from rich.console import Console

    out = io.StringIO()
    Console(file=out, width=200).print(renderable)
    return out.getvalue()


def _recording(path: Path, n: int = 600) -> int:
    """n frames of five contract keys (valid payloads, stamps 0.02 s apart); returns the count."""
    with McapRecorder(path) as rec:
        for k in range(n):
            t = 1000.0 + 0.02 * k
            for short in ("target/truth", "target/estimate", "vehicle/pose", "control/command"):
                assert rec.write(f"ugv/u/{short}", encode(example(short, t)), t)
        return rec.written


# -- monitor ------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "doc",
    [
        {"dropped": {"vehicle/pose": 3}},
        {"dropped": [1, 2]},
        {"dropped": None},
        {"dropped": {"k": {"r": "x"}}},
        {"dropped": {"k": {"r": True}}},
        {"dropped": {}, "delivered": {"k": "many"}},
        '{"dropped": {}, "delivered": {"k": NaN}}',  # not JSON: `--json` printed it
        '{"dropped": {}, "rate": Infinity}',
    ],
)
def test_monitor_counts_a_malformed_drops_document_as_invalid(doc):
    state = GroundState("*")
    state.on_liveliness("ugv/ugv1/health/tracker", True, 1.0)
    good = {"dropped": {"vehicle/pose": {"stale": 2}}, "delivered": {"vehicle/pose": 10}}
    state.on_sample("ugv/ugv1/diag/tracker/drops", json.dumps(good).encode(), 1.0)
    state.on_sample(
        "ugv/ugv1/diag/tracker/drops", (doc if isinstance(doc, str) else json.dumps(doc)).encode(), 1.5
    )
    snap = json.loads(json.dumps(state.snapshot(2.0)))  # the --json path: it used to raise here
    node = snap["nodes"]["tracker"]
    assert node["dropped"] == good["dropped"] and node["dropped_total"] == 2  # the last good one stays
    assert snap["keys"]["ugv/ugv1/diag/tracker/drops"]["invalid"] == 1
    assert "vehicle/pose: 2" in _text(render(snap))


def test_monitor_refuses_a_truth_from_far_ahead_and_a_late_one():
    """One truth stamped 9.9e9 s blanked the errors for good (every later truth was older) and
    stopped the truth's trimming; a truth 3 s late raised the estimation error 70-fold."""
    from runtime.messages import TargetTruth

    state = GroundState("*")

    def truth(stamp: float, x: float | None = None) -> bytes:
        return encode(TargetTruth(stamp=stamp, x=stamp if x is None else x, y=0.0))

    def estimate(stamp: float) -> bytes:
        return encode(example("target/estimate").model_copy(update={"stamp": stamp, "x": stamp, "y": 0.0}))

    for k in range(50):
        t = 1000.0 + 0.1 * k
        state.on_sample("ugv/u/target/truth", truth(t), t)
        if k == 20:
            state.on_sample("ugv/u/target/truth", truth(9.9e9, 0.0), t)
        if k == 40:
            state.on_sample("ugv/u/target/truth", truth(t - 3.0), t)
        state.on_sample("ugv/u/target/estimate", estimate(t - 0.05), t)
    snap = state.snapshot(1005.0)
    errors = snap["vehicles"]["u"]["errors"]
    assert errors["estimation_m"] == pytest.approx(0.0, abs=1e-9)
    assert errors["estimation_mean_m"] == pytest.approx(0.0, abs=1e-9)
    assert snap["keys"]["ugv/u/target/truth"]["invalid"] == 2


def test_live_view_survives_a_state_it_cannot_draw():
    state = GroundState("*")

    def broken(now: float):
        raise TypeError("a bug")

    state.snapshot = broken  # type: ignore[method-assign]
    assert "the view failed: TypeError: a bug" in _text(view(state, "connected"))


# -- report -------------------------------------------------------------------------------------


def test_report_skips_and_counts_records_the_bus_would_refuse(tmp_path):
    from runtime.groundstation.report import make_report

    path = tmp_path / "bad.mcap"
    with McapRecorder(path) as rec:
        for k in range(60):
            t = 1.0 + 0.1 * k  # example() builds a command 0.03 s before its stamp: not at 0
            rec.write("ugv/u/target/truth", encode(example("target/truth", t)), t)
            est = example("target/estimate", t).model_copy(update={"x": 4.03})
            rec.write("ugv/u/target/estimate", encode(est), t)
        truth = json.loads(encode(example("target/truth", 7.0)))
        del truth["x"]
        rec.write("ugv/u/target/truth", json.dumps(truth).encode(), 7.0)
        command = json.loads(encode(example("control/command", 7.0)))
        del command["solve_ms"]
        rec.write("ugv/u/control/command", json.dumps(command).encode(), 7.0)
        pred = json.loads(encode(example("target/prediction", 7.0))) | {"t": [], "x": [], "y": []}
        rec.write("ugv/u/target/prediction", json.dumps(pred).encode(), 7.0)
    summary = make_report(path, tmp_path / "report")
    assert summary["invalid"] == {"target/truth": 1, "control/command": 1, "target/prediction": 1}
    assert summary["estimation_m"]["n"] == 40 and summary["estimation_m"]["mean"] == pytest.approx(0.03)
    assert summary["qp_status"] == {} and summary["prediction_final_m"] == {"n": 0}
    assert "invalid payloads" in (tmp_path / "report" / "summary.md").read_text()


def test_a_report_of_nothing_is_an_error_that_names_what_there_is(tmp_path):
    """A mistyped vehicle id and an empty recording both gave an all-zero report and exit 0."""
    from runtime.groundstation.report import make_report

    path = tmp_path / "r.mcap"
    _recording(path, 5)
    with pytest.raises(RecordingError, match=r"no records of vehicle 'nosuch' \(the recording has u\)"):
        make_report(path, tmp_path / "report", "nosuch")
    empty = tmp_path / "empty.mcap"
    with McapRecorder(empty):
        pass
    with pytest.raises(RecordingError, match=r"no ugv/<vehicle>/\.\.\. records in 0 messages"):
        make_report(empty, tmp_path / "report2")
    assert make_report(path, tmp_path / "report3", "u")["vehicle"] == "u"


# -- reading recordings -------------------------------------------------------------------------


def test_a_cut_off_recording_gives_the_messages_before_the_cut_and_a_warning(tmp_path):
    from mcap.reader import make_reader

    full = tmp_path / "full.mcap"
    n = _recording(full)
    data = full.read_bytes()
    with full.open("rb") as fh:
        chunks = make_reader(fh).get_summary().chunk_indexes
    assert len(chunks) >= 4
    cut = tmp_path / "cut.mcap"
    last = n
    for c in (chunks[-1], chunks[len(chunks) // 2], chunks[1]):  # cut in the middle of each
        cut.write_bytes(data[: c.chunk_start_offset + c.chunk_length // 2])
        warnings: list[str] = []
        records = list(read_records(cut, warn=warnings.append))
        assert 0 < len(records) < last  # the complete chunks before the cut, no more
        assert [r.t for r in records] == sorted(r.t for r in records)
        assert len(warnings) == 1 and "no footer" in warnings[0]
        assert f"the {len(records)} messages" in warnings[0]
        last = len(records)


def test_damage_is_an_error_or_a_warning_never_a_silently_shorter_recording(tmp_path):
    path = tmp_path / "r.mcap"
    n = _recording(path)
    intact = [(r.t, r.key, r.data) for r in read_records(path)]
    assert len(intact) == n
    data = path.read_bytes()
    rng = random.Random(7)
    seen = set()
    for trial in range(40):
        b = bytearray(data)
        at = rng.randrange(len(b) - 64)
        b[at : at + 16] = rng.randbytes(16)
        bad = tmp_path / f"bad{trial}.mcap"
        bad.write_bytes(b)
        warnings: list[str] = []
        try:
            got = [(r.t, r.key, r.data) for r in read_records(bad, warn=warnings.append)]
        except RecordingError as exc:
            assert str(bad) in str(exc)
            seen.add("error")
            continue
        if got == intact:
            seen.add("intact")  # the damage hit bytes the reader does not use (message indexes)
        else:
            assert warnings, f"trial {trial}: {len(got)} of {n} messages without a word"
            assert set(got) <= set(intact)
            seen.add("warned")
    assert "error" in seen


def test_a_chunk_length_flipped_to_exabytes_is_damage_not_a_crash(tmp_path):
    """One bit of a chunk's records length asked the reader for 2^56 bytes in one read: a
    MemoryError out of `ugv report`, with a traceback."""
    import struct

    path = tmp_path / "r.mcap"
    n = _recording(path, 100)
    data = bytearray(path.read_bytes())
    at = 8  # after the magic: opcode, u64 length, content; the first chunk (opcode 0x06)
    while data[at] != 0x06:
        at += 9 + struct.unpack_from("<Q", data, at + 1)[0]
    content = at + 9  # start, end, uncompressed size (u64 each), CRC (u32), then the compression
    compression = content + 28
    records_length = compression + 4 + struct.unpack_from("<I", data, compression)[0]
    data[records_length + 7] ^= 0x01  # the length's top byte
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    warnings: list[str] = []
    try:
        got = list(read_records(bad, warn=warnings.append))
    except RecordingError as exc:
        assert "damaged recording" in str(exc) and str(bad) in str(exc)
    else:
        assert warnings and len(got) < n


def test_a_damaged_summary_is_read_by_streaming(tmp_path):
    path = tmp_path / "r.mcap"
    n = _recording(path)
    data = bytearray(path.read_bytes())
    data[-100] ^= 0xFF  # inside the summary (the footer is the last 37 bytes)
    path.write_bytes(data)
    warnings: list[str] = []
    assert len(list(read_records(path, warn=warnings.append))) == n
    assert "summary" in warnings[0] and f"all {n} messages" in warnings[0]


# -- writing recordings -------------------------------------------------------------------------


def _child(code: str, timeout_s: float = 60.0) -> dict:
    """Run `code` in a child python (it ends by itself; killed by its own pid on the timeout)."""
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=timeout_s, check=True
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_a_killed_recorder_loses_at_most_its_last_chunk(tmp_path):
    path = tmp_path / "killed.mcap"
    code = f"""
import json, os
from runtime.groundstation.mcapfile import McapRecorder
from runtime.messages import encode, example
rec = McapRecorder({str(path)!r})
for k in range(3000):
    data = encode(example("vehicle/pose", 1000.0 + 0.02 * k))
    rec.write("ugv/u/vehicle/pose", data, 1000.0 + 0.02 * k)
print(json.dumps({{"written": rec.written, "payload_bytes": len(data)}}), flush=True)
os._exit(0)  # as SIGKILL: no finish, nothing flushed
"""
    child = _child(code)
    warnings: list[str] = []
    got = list(read_records(path, warn=warnings.append))
    assert "no footer" in warnings[0]
    # At most one unfinished chunk lost: fewer messages than its size in payloads alone (each
    # message record adds its own header on top, so the true bound is tighter still).
    assert child["written"] - len(got) <= CHUNK_SIZE // child["payload_bytes"] + 1
    assert len(got) > 0.8 * child["written"]


def test_a_failed_write_ends_the_recording_with_an_error_and_keeps_what_was_written(tmp_path):
    path = tmp_path / "full-disk.mcap"
    code = f"""
import json, resource, signal
from runtime.groundstation.mcapfile import McapRecorder, RecordingError
from runtime.messages import encode, example
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # over the limit, write() fails with EFBIG instead
resource.setrlimit(resource.RLIMIT_FSIZE, (200_000, resource.RLIM_INFINITY))
rec = McapRecorder({str(path)!r})
k = 0
while not rec.failed.is_set() and k < 100_000:
    rec.write("ugv/u/vehicle/pose", encode(example("vehicle/pose", 1000.0 + 0.02 * k)), 1000.0 + 0.02 * k)
    k += 1
late = rec.write("ugv/u/vehicle/pose", encode(example("vehicle/pose", 5000.0)), 5000.0)
try:
    rec.close()
    error = None
except RecordingError as exc:
    error = str(exc)
print(json.dumps({{"written": rec.written, "tried": k, "late": late, "error": error}}), flush=True)
"""
    child = _child(code)
    assert child["tried"] < 100_000 and child["late"] is False
    assert child["error"].startswith(f"{path}: writing failed after {child['written']} messages")
    warnings: list[str] = []
    got = list(read_records(path, warn=warnings.append))
    assert 0 < len(got) <= child["written"] and warnings


def test_record_refuses_an_unwritable_path_before_connecting(tmp_path):
    from runtime.groundstation.record import record

    (tmp_path / "afile").write_text("")
    link = GroundLink(config=CLIENT, connect=(f"tcp/127.0.0.1:{free_port()}",))
    start = time.monotonic()
    with pytest.raises(RecordingError, match="afile"):
        record(link, tmp_path / "afile" / "r.mcap", threading.Event(), connect_timeout_s=30.0)
    if Path("/dev/full").exists():
        with pytest.raises(RecordingError, match="No space left"):
            record(link, "/dev/full", threading.Event(), connect_timeout_s=30.0)
    assert time.monotonic() - start < 2.0  # not after the connect timeout


def test_record_without_a_router_leaves_no_file(tmp_path):
    from runtime.groundstation.record import record

    link = GroundLink(config=CLIENT, connect=(f"tcp/127.0.0.1:{free_port()}",))
    with pytest.raises(TimeoutError):
        record(link, tmp_path / "r.mcap", threading.Event(), connect_timeout_s=0.1)
    assert not (tmp_path / "r.mcap").exists()


def test_record_stops_at_the_first_failed_write(tmp_path, monkeypatch):
    import zenoh

    from runtime.bus.router import open_router
    from runtime.groundstation import mcapfile
    from runtime.groundstation.record import record

    calls = [0]
    add = mcapfile.Writer.add_message

    def filling(self, *args, **kwargs):  # the disk fills at the 20th message
        calls[0] += 1
        if calls[0] >= 20:
            raise OSError(28, "No space left on device")
        return add(self, *args, **kwargs)

    monkeypatch.setattr(mcapfile.Writer, "add_message", filling)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    path = tmp_path / "r.mcap"
    result: list[BaseException | dict] = []

    def run() -> None:
        try:
            result.append(record(GroundLink(config=CLIENT, connect=(endpoint,)), path, threading.Event()))
        except BaseException as exc:
            result.append(exc)

    with open_router(endpoint), zenoh.open(load_config(CLIENT, connect=[endpoint])) as pub_session:
        th = threading.Thread(target=run, daemon=True)
        th.start()
        pose = encode(example("vehicle/pose"))
        end = time.monotonic() + 10.0
        while th.is_alive() and time.monotonic() < end:
            pub_session.put("ugv/u/vehicle/pose", pose)
            time.sleep(0.005)
        th.join(5.0)
    assert not th.is_alive(), "record() kept waiting after the failed write"
    assert isinstance(result[0], RecordingError) and "No space left on device" in str(result[0])
    assert "after 19 messages" in str(result[0])


def test_cli_reports_os_errors_in_one_line(tmp_path, capsys):
    from runtime.cli import main

    path = tmp_path / "r.mcap"
    _recording(path, 10)
    (tmp_path / "afile").write_text("")
    assert main(["report", str(path), "--out", str(tmp_path / "afile" / "out")]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("ugv report: ") and "afile" in err and "\n" not in err


# -- credentials --------------------------------------------------------------------------------


def test_a_missing_credentials_file_is_a_config_error_naming_it(tmp_path):
    missing = tmp_path / "nope.credentials"
    with pytest.raises(ConfigError, match=r"nope\.credentials"):
        check_private(missing)
    with pytest.raises(ConfigError, match=r"nope\.credentials"):
        apply_auth(load_config(CLIENT), credentials=missing)


def test_a_record_that_times_out_leaves_an_earlier_recording_as_it_was(tmp_path):
    """No router answers: an existing file at the path is untouched (a new one is removed again:
    test_record_without_a_router_leaves_no_file)."""
    from runtime.groundstation.record import record

    old = tmp_path / "old.mcap"
    old.write_bytes(b"an earlier recording")
    link = GroundLink(config=CLIENT, connect=(f"tcp/127.0.0.1:{free_port()}",))
    with pytest.raises(TimeoutError):
        record(link, old, threading.Event(), connect_timeout_s=0.2)
    assert old.read_bytes() == b"an earlier recording"


def test_a_discarded_recording_never_deletes_what_it_did_not_create(tmp_path):
    # (What the recorder did not create may be a device such as /dev/null: not tried here.)
    there = tmp_path / "there.mcap"
    there.write_bytes(b"")
    McapRecorder(there).discard()
    assert there.exists()
    made = tmp_path / "made.mcap"
    McapRecorder(made).discard()
    assert not made.exists()


def test_a_replay_skips_what_zenoh_cannot_carry_and_liveliness_that_is_not_ours():
    """A recording from another writer: a ROS topic ("/tf") raised zenoh's key error out of the
    replay, a liveliness body that is not {"alive": bool} an AttributeError or a JSON error."""
    from runtime.groundstation.mcapfile import Record
    from runtime.groundstation.replay import playable

    pose = encode(example("vehicle/pose"))
    good = [
        Record(1.0, "ugv/u/vehicle/pose", pose, "ugv.VehiclePose"),
        Record(1.1, "ugv/u/health/world", b'{"alive": true}', "ugv.Liveliness"),
        Record(1.2, "ugv/u/health/world", b'{"alive": false}', "ugv.Liveliness"),
    ]
    bad = [
        Record(1.3, "/tf", pose, "tf2_msgs/TFMessage"),
        Record(1.4, "ugv//pose", pose, "ugv.VehiclePose"),
        Record(1.5, "ugv/u/health/x", b"[true]", "ugv.Liveliness"),
        Record(1.6, "ugv/u/health/x", b"alive", "ugv.Liveliness"),
        Record(1.7, "ugv/u/health/x", b'{"alive": 1}', "ugv.Liveliness"),
    ]
    kept, skipped = playable([good[0], bad[0], good[1], *bad[1:], good[2]])
    assert kept == good and skipped == len(bad)


def test_report_neither_interpolates_across_a_truth_outage_nor_counts_a_sample_twice(tmp_path):
    """A drone circling (radius 5 m, 1 m/s) with a perfect estimator and its truth silent from
    20 to 40 s: the report interpolated the truth straight across the circle (mean 1.87 m, max
    7.71 m, no warning). And the last 50 estimates recorded twice weighed double in the mean."""
    import math

    from runtime.groundstation.metrics import summarize, to_series
    from runtime.messages import TargetTruth

    def on_circle(t: float) -> tuple[float, float]:
        return 5.0 * math.cos(t / 5.0), 5.0 * math.sin(t / 5.0)

    path = tmp_path / "gap.mcap"
    with McapRecorder(path) as rec:
        for k in range(600):
            t = 0.1 * k
            x, y = on_circle(t)
            if not 20.0 <= t <= 40.0:
                rec.write("ugv/u/target/truth", encode(TargetTruth(stamp=t, x=x, y=y)), t)
            est = example("target/estimate").model_copy(update={"stamp": t, "x": x, "y": y, "seq": k})
            rec.write("ugv/u/target/estimate", encode(est), t)
            if k >= 550:
                rec.write("ugv/u/target/estimate", encode(est), t + 0.01)
    s = summarize(to_series(read_records(path)), stage_of=lambda t: "smooth")
    assert s["estimation_m"]["max"] == pytest.approx(0.0, abs=0.003)  # the chord's sag within a step
    assert s["estimation_m"]["n"] == 600 - 20 - 201  # the 2 s warm-up, the estimates inside the outage
    assert s["duplicates"] == {"target/estimate": 50}


def test_the_recorder_clock_does_not_step_back_with_the_wall_clock():
    """Log times order a recording; on the wall clock a step back of 60 s mid-recording put the
    minute after it before the minute ahead of it."""
    from runtime.groundstation.record import arrival_clock

    wall, mono = [1000.0], [5.0]
    now = arrival_clock(lambda: wall[0], lambda: mono[0])
    stamps = []
    for k in range(10):
        mono[0] += 0.1
        wall[0] += 0.1 if k != 5 else -60.0  # NTP steps the wall clock back
        stamps.append(now())
    assert stamps == pytest.approx([1000.1 + 0.1 * k for k in range(10)])
