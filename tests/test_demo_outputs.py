"""What `ugv demo` writes, checked without running the bench: summary.json strict JSON, the
recording as MCAP that `ugv report` reads (runtime/demo.py), and a recorder that gives up leaving
no directory behind (runtime/groundstation/mcapfile.py). One real run's files:
tests/test_distributed.py::test_the_demos_files_are_strict_json_and_a_recording_report_reads."""

from __future__ import annotations

import json
import math
from pathlib import Path

from runtime.demo import Recorder, summarize, write_mcap, write_summary
from runtime.groundstation.mcapfile import McapRecorder, read_records
from runtime.latency import STAGES, stage_table
from runtime.messages import SimEpoch, encode, example


def strict(text: str):
    """json.loads that refuses NaN and Infinity, as jq, JavaScript and Go do."""

    def refuse(constant: str):
        raise ValueError(f"not JSON: {constant}")

    return json.loads(text, parse_constant=refuse)


def bench_like(vid: str = "ugv1", n: int = 200) -> Recorder:
    """A recording of the bench's keys, 10 s at 20 Hz from epoch 1000 s, and an emptied cloud."""
    rec = Recorder(vid)
    root = f"ugv/{vid}/"
    rec.samples.append((1000.0, root + "sim/epoch", encode(SimEpoch(stamp=1000.0, epoch=1000.0))))
    for k in range(n):
        t = 1000.0 + 0.05 * k
        for short in ("target/truth", "target/estimate", "vehicle/pose"):
            rec.samples.append((t, root + short, encode(example(short, t))))
    rec.samples.append((1001.0, root + "sensor/points", b""))  # a cloud: counted, not kept
    return rec


def test_the_summary_of_a_run_without_figures_is_strict_json_with_null(tmp_path: Path):
    """Every demo's summary.json had `"share_of_p50": NaN` (the wait stage), and a run without
    detections NaN percentiles: Python reads that, strict JSON readers refuse the file."""
    summary = summarize(Recorder("ugv1"))
    assert math.isnan(summary["latency_ms"]["pipeline"]["p50"])  # in memory: the table prints nan
    write_summary(tmp_path / "summary.json", summary)
    on_disk = strict((tmp_path / "summary.json").read_text())
    assert on_disk["latency_ms"]["pipeline"]["p50"] is None
    assert on_disk["latency_ms"]["stages"]["wait"]["share_of_p50"] is None


def test_the_wait_stage_has_no_share_and_the_table_dumps_as_strict_json():
    row = {name: 1.0 for name in STAGES} | {"pipeline": 4.0}
    table = stage_table([row, row])
    assert table["wait"]["share_of_p50"] is None  # NaN on the old code
    assert table["controller"]["share_of_p50"] == 0.25
    strict(json.dumps(table, allow_nan=False))


def test_the_demos_recording_is_mcap_that_the_ground_station_reads(tmp_path: Path):
    """The demo wrote only recording.jsonl, which `ugv report` and `ugv replay` refuse (not MCAP)."""
    from runtime.cli import main

    rec = bench_like()
    counts = write_mcap(tmp_path / "recording.mcap", rec)
    assert counts == {"written": len(rec.samples) - 1, "skipped": 1}  # the emptied cloud
    records = list(read_records(tmp_path / "recording.mcap"))
    assert [(r.t, r.key, r.data) for r in records] == [s for s in rec.samples if s[2]]
    assert {r.schema for r in records} >= {"ugv.TargetEstimate", "ugv.VehiclePose", "ugv.SimEpoch"}
    assert main(["report", str(tmp_path / "recording.mcap"), "--out", str(tmp_path / "report")]) == 0
    assert strict((tmp_path / "report" / "summary.json").read_text())


def test_a_recorder_that_gives_up_leaves_no_directory_it_made(tmp_path: Path):
    """`ugv record /nonexistent/dir/x.mcap` with no router made the directories, deleted its file
    and left them; one that existed before stays, and so does one something else wrote into."""
    McapRecorder(tmp_path / "a" / "b" / "x.mcap").discard()
    assert list(tmp_path.iterdir()) == []
    (tmp_path / "kept").mkdir()
    rec = McapRecorder(tmp_path / "kept" / "new" / "x.mcap")
    (tmp_path / "kept" / "new" / "other.txt").write_text("not the recorder's")
    rec.discard()
    assert sorted(p.name for p in (tmp_path / "kept").rglob("*")) == ["new", "other.txt"]


def test_a_recording_that_cannot_start_leaves_no_directory_it_made(tmp_path: Path):
    """Its directories made, the file itself refused (a name longer than the file system takes)."""
    import pytest

    from runtime.groundstation.mcapfile import RecordingError

    with pytest.raises(RecordingError, match="cannot create the recording"):
        McapRecorder(tmp_path / "a" / "b" / ("x" * 300 + ".mcap"))
    assert list(tmp_path.iterdir()) == []
