"""Ground station cores without a bus: rate meter, monitor state, MCAP files, report metrics."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from runtime.groundstation.mcapfile import McapRecorder, read_records, schema_for
from runtime.groundstation.metrics import summarize, to_series
from runtime.groundstation.rates import RateMeter, expected_rates, within
from runtime.groundstation.state import GroundState, lateral_error
from runtime.messages import KEYS, TargetEstimate, TargetTruth, encode, example


def test_rate_meter_regular_stream_and_stop():
    m = RateMeter(window_s=5.0)
    for k in range(100):
        m.add(10.0 + 0.1 * k)  # 10 Hz for 10 s
    assert m.rate(19.95) == pytest.approx(10.0, rel=1e-9)
    assert m.count == 100
    # The publisher stops: after 3 intervals (>= 0.5 s) the rate falls, and reaches 0 after the window.
    assert m.rate(20.0) == pytest.approx(10.0)
    assert m.rate(21.0) < 10.0
    assert m.rate(25.0) == 0.0
    assert m.age(25.0) == pytest.approx(25.0 - 19.9)


def test_expected_rates_follow_the_deployment():
    from runtime.nodes.settings import Deployment

    base = expected_rates()
    assert base["perception/detection"] == KEYS["perception/detection"].rate_hz
    dep = Deployment.model_validate({"control": {"pose_rate_hz": 25.0}})
    assert expected_rates(dep)["vehicle/pose"] == 25.0
    assert within(9.1, 10.0) and not within(8.9, 10.0) and not within(0.0, 0.0)


def _put(state: GroundState, short: str, msg, t: float) -> None:
    state.on_sample(f"ugv/ugv1/{short}", encode(msg), t)


def test_state_snapshot_contract_liveliness_errors_and_invalid():
    state = GroundState("ugv1", expected_rates(), window_s=2.0)
    state.on_liveliness("ugv/ugv1/health/tracker", True, 0.0)
    state.on_liveliness("ugv/ugv1/health/perception", True, 0.0)
    for k in range(31):  # 3 s of 10 Hz truth on a line y = 0, x = t; estimates 5 cm to the left
        t = 100.0 + 0.1 * k
        _put(state, "target/truth", TargetTruth(stamp=t, x=t - 100.0, y=0.0), t + 0.01)
        est = example("target/estimate").model_copy(update={"stamp": t, "x": t - 100.0, "y": 0.05})
        _put(state, "target/estimate", est, t + 0.005)
    state.on_sample("ugv/ugv1/target/estimate", b'{"schema_version": 1, "stamp": NaN}', 103.0)
    state.on_sample("ugv/other/target/estimate", b"{}", 103.0)  # another vehicle: ignored
    state.on_liveliness("ugv/ugv1/health/perception", False, 102.5)
    snap = json.loads(json.dumps(state.snapshot(103.0)))  # JSON-able as it stands
    assert snap["nodes"]["tracker"]["alive"] is True
    assert snap["nodes"]["perception"]["alive"] is False and snap["nodes"]["perception"]["changes"] == 1
    est = snap["keys"]["ugv/ugv1/target/estimate"]
    assert est["rate_hz"] == pytest.approx(10.0, rel=1e-6) and est["rate_ok"] is True
    assert est["invalid"] == 1
    missing = snap["keys"]["ugv/ugv1/control/command"]  # a contract key never seen
    assert missing["count"] == 0 and missing["rate_ok"] is False
    errors = snap["vehicles"]["ugv1"]["errors"]
    assert errors["estimation_m"] == pytest.approx(0.05, abs=1e-9)
    assert errors["estimation_mean_m"] == pytest.approx(0.05, abs=1e-9)
    assert state.ignored == 1


def test_tracking_error_meets_truth_that_arrives_a_radio_links_delay_late():
    # Truth is stamped at its sample instant and arrives up to ~2.2 s later on the real flight log's
    # link: the poses it is matched to must still be there.
    from runtime.messages import VehiclePose

    state = GroundState("ugv1", expected_rates(), window_s=2.0)
    for k in range(200):  # 4 s of 50 Hz poses at x = t - 100, 0.3 m behind a drone at x = t - 99.7
        t = 100.0 + 0.02 * k
        _put(
            state,
            "vehicle/pose",
            VehiclePose(stamp=t, x=t - 100.0, y=0.0, heading=0.0, speed=1.0, steering=0.0),
            t,
        )
    for k in range(6):  # truth of 100.0-100.5 s, received at 104 s: 3.5-4 s late
        t = 100.0 + 0.1 * k
        _put(state, "target/truth", TargetTruth(stamp=t, x=t - 99.7, y=0.0), 104.0)
    errors = state.snapshot(104.0)["vehicles"]["ugv1"]["errors"]
    assert errors["tracking_m"] == pytest.approx(0.3, abs=1e-9)


def test_state_names_nodes_by_vehicle_once_several_are_seen():
    state = GroundState("*")
    state.on_liveliness("ugv/a/health/tracker", True, 0.0)
    assert set(state.snapshot(1.0)["nodes"]) == {"tracker"}
    state.on_liveliness("ugv/b/health/tracker", True, 0.0)
    assert set(state.snapshot(1.0)["nodes"]) == {"a/tracker", "b/tracker"}


def test_lateral_error_sign():
    # Heading +y: a target at +x is to the UGV's right (negative body y).
    assert lateral_error(np.zeros(2), math.pi / 2, np.array([1.0, 0.0])) == pytest.approx(-1.0)


def test_mcap_round_trip_foxglove_encodings(tmp_path):
    path = tmp_path / "r.mcap"
    est = example("target/estimate")
    with McapRecorder(path, {"test": "1"}) as rec:
        assert rec.write("ugv/ugv1/target/estimate", encode(est), 1.5)
        assert rec.write("ugv/ugv1/diag/can_driver/stats", b'{"commands_sent": 3}', 1.6)
        rec.liveliness("ugv/ugv1/health/tracker", True, 1.7)
        assert not rec.write("ugv/ugv1/target/estimate", b"not json", 1.8)
        assert rec.skipped == 1 and rec.written == 3
    records = list(read_records(path))
    assert [r.key for r in records] == [
        "ugv/ugv1/target/estimate", "ugv/ugv1/diag/can_driver/stats", "ugv/ugv1/health/tracker",
    ]  # fmt: skip
    assert records[0].t == pytest.approx(1.5)
    assert TargetEstimate.model_validate_json(records[0].data) == est
    assert records[2].doc() == {"alive": True}
    from mcap.reader import make_reader

    with path.open("rb") as fh:
        summary = make_reader(fh).get_summary()
    assert {s.encoding for s in summary.schemas.values()} == {"jsonschema"}
    assert {c.message_encoding for c in summary.channels.values()} == {"json"}
    name, schema = schema_for("ugv/ugv1/target/estimate")
    assert name == "ugv.TargetEstimate" and "covariance" in schema["properties"]


def test_metrics_from_a_synthetic_recording(tmp_path):
    path = tmp_path / "s.mcap"
    with McapRecorder(path) as rec:
        for k in range(60):
            t = 0.1 * k
            rec.write("ugv/u/target/truth", encode(TargetTruth(stamp=t, x=t, y=0.0)), t)
            est = example("target/estimate").model_copy(update={"stamp": t, "x": t + 0.03, "y": 0.0})
            rec.write("ugv/u/target/estimate", encode(est), t)
            update = {"stamp": t, "x": t - 0.5, "y": 0.2, "heading": 0.0}
            pose = example("vehicle/pose").model_copy(update=update)
            rec.write("ugv/u/vehicle/pose", encode(pose), t)
    s = summarize(to_series(read_records(path)), stage_of=lambda t: "disturbed" if t < 4.0 else "smooth")
    assert s["estimation_m"]["mean"] == pytest.approx(0.03, abs=1e-9)
    stages = s["stages"]
    assert stages["disturbed"]["estimation_m"]["n"] == 20 and stages["smooth"]["estimation_m"]["n"] == 20
    assert stages["smooth"]["tracking_m"]["mean"] == pytest.approx(math.hypot(0.5, 0.2), abs=1e-9)
    assert s["tracking_m"]["mean"] == pytest.approx(math.hypot(0.5, 0.2), abs=1e-9)
    assert s["tracking_lateral_m"]["mean"] == pytest.approx(-0.2, abs=1e-9)  # the drone is to the right


def test_unreadable_recording_is_a_clear_error(tmp_path):
    from runtime.groundstation.mcapfile import RecordingError

    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap file at all")
    with pytest.raises(RecordingError, match=r"bad\.mcap"):
        list(read_records(bad))
    with pytest.raises(RecordingError, match=r"missing\.mcap"):
        list(read_records(tmp_path / "missing.mcap"))


# -- diag/perception/stats ----------------------------------------------------------------------

PERCEPTION_STATS = {
    "frames": 12,
    "outcomes": {"tracked": 9, "acquired": 1, "no_candidate": 2},
    "losses": 0,
    "unplaced": {"no_pose": 1},
    "overruns": 3,
}


def _view_text(snap) -> str:
    import io

    from rich.console import Console

    from runtime.groundstation.monitor import render

    out = io.StringIO()
    Console(file=out, width=200).print(render(snap))
    return out.getvalue()


def test_perception_stats_are_in_the_snapshot_and_the_view_beside_mavlinks():
    state = GroundState("ugv1")
    state.on_sample("ugv/ugv1/diag/mavlink/stats", b'{"published": 7}', 1.0)
    state.on_sample("ugv/ugv1/diag/perception/stats", json.dumps(PERCEPTION_STATS).encode(), 1.0)
    snap = json.loads(json.dumps(state.snapshot(2.0)))
    veh = snap["vehicles"]["ugv1"]
    assert veh["perception"] == PERCEPTION_STATS and veh["mavlink"] == {"published": 7}
    assert snap["keys"]["ugv/ugv1/diag/perception/stats"]["invalid"] == 0
    text = _view_text(snap)
    row = "frames 12 (tracked 9, no_candidate 2, acquired 1)  losses 0  overruns 3  unplaced 1 (no_pose 1)"
    assert row in text and "MAVLink" in text
    # None received (a node of an older version, or before its first): an empty document, no row.
    quiet = GroundState("ugv1")
    quiet.on_sample("ugv/ugv1/diag/mavlink/stats", b'{"published": 7}', 1.0)
    snap = quiet.snapshot(2.0)
    assert snap["vehicles"]["ugv1"]["perception"] == {} and "frames" not in _view_text(snap)


@pytest.mark.parametrize(
    "doc",
    [
        {k: v for k, v in PERCEPTION_STATS.items() if k != "overruns"},  # a field missing
        PERCEPTION_STATS | {"frames": -1},
        PERCEPTION_STATS | {"losses": 1.5},
        PERCEPTION_STATS | {"overruns": True},
        PERCEPTION_STATS | {"outcomes": [9, 1]},
        PERCEPTION_STATS | {"outcomes": {"tracked": "many"}},
        PERCEPTION_STATS | {"unplaced": None},
        PERCEPTION_STATS | {"unplaced": {"no_pose": {"n": 1}}},
        [PERCEPTION_STATS],
        '{"frames": NaN, "outcomes": {}, "losses": 0, "unplaced": {}, "overruns": 0}',  # not JSON
        "not json at all",
    ],
)
def test_a_malformed_perception_stats_document_is_counted_invalid_and_the_last_good_one_stays(doc):
    state = GroundState("ugv1")
    key = "ugv/ugv1/diag/perception/stats"
    state.on_sample(key, json.dumps(PERCEPTION_STATS).encode(), 1.0)
    state.on_sample(key, (doc if isinstance(doc, str) else json.dumps(doc)).encode(), 1.5)
    snap = json.loads(json.dumps(state.snapshot(2.0)))
    assert snap["keys"][key]["invalid"] == 1 and snap["keys"][key]["count"] == 1
    assert snap["vehicles"]["ugv1"]["perception"] == PERCEPTION_STATS
    assert "frames 12 (" in _view_text(snap) and state.errors == 0


# -- diag/tracker/stats -------------------------------------------------------------------------

TRACKER_STATS = {"reanchored": 2, "rejected": 7, "withheld": 11}


def test_tracker_stats_are_in_the_snapshot_and_the_view():
    state = GroundState("ugv1")
    state.on_sample("ugv/ugv1/diag/tracker/stats", json.dumps(TRACKER_STATS).encode(), 1.0)
    snap = json.loads(json.dumps(state.snapshot(2.0)))
    assert snap["vehicles"]["ugv1"]["tracker"] == TRACKER_STATS
    assert "re-anchored 2  rejected 7  withheld 11" in _view_text(snap)
    quiet = GroundState("ugv1")
    quiet.on_sample("ugv/ugv1/diag/mavlink/stats", b'{"published": 7}', 1.0)
    snap = quiet.snapshot(2.0)
    assert snap["vehicles"]["ugv1"]["tracker"] == {} and "re-anchored" not in _view_text(snap)
    assert "lidar rate" not in _view_text(state.snapshot(2.0))  # an older tracker's document
    newer = GroundState("ugv1")
    newer.on_sample(
        "ugv/ugv1/diag/tracker/stats",
        json.dumps(TRACKER_STATS | {"frame_rate_departures": 1}).encode(),
        1.0,
    )
    assert "withheld 11  lidar rate off the tuned one 1x" in _view_text(newer.snapshot(2.0))


@pytest.mark.parametrize(
    "doc",
    [
        {"reanchored": 2, "rejected": 7},  # a field missing
        TRACKER_STATS | {"withheld": -1},
        TRACKER_STATS | {"rejected": 1.5},
        TRACKER_STATS | {"reanchored": True},
        TRACKER_STATS | {"frame_rate_departures": -1},
        TRACKER_STATS | {"frame_rate_departures": "often"},
        [TRACKER_STATS],
    ],
)
def test_a_malformed_tracker_stats_document_is_counted_invalid_and_the_last_good_one_stays(doc):
    state = GroundState("ugv1")
    key = "ugv/ugv1/diag/tracker/stats"
    state.on_sample(key, json.dumps(TRACKER_STATS).encode(), 1.0)
    state.on_sample(key, json.dumps(doc).encode(), 1.5)
    snap = json.loads(json.dumps(state.snapshot(2.0)))
    assert snap["keys"][key]["invalid"] == 1 and snap["vehicles"]["ugv1"]["tracker"] == TRACKER_STATS
