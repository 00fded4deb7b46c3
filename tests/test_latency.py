"""Latency accounting: the per-stage table from the nodes' spans, and the controller's wait_ms."""

from __future__ import annotations

import math

import pytest

from runtime.latency import STAGES, rehearsal_report, stage_rows, stage_table, tick_report
from runtime.messages import TargetPrediction, VehiclePose
from runtime.nodes.controller import ControllerCore
from runtime.nodes.spans import Spans

T0 = 1000.0


def _docs(n: int = 5):
    """n detections through the pipeline with known stage times (ms): 0.5, 0.7, 0.9, 0.4, wait 0.1,
    1.0, 0.3, 0.2; the second command of each detection must not count."""
    dets, trk, ctl, tx = [], [], [], []
    for k in range(n):
        sent = T0 + 0.1 * k
        dets.append({"seq": k, "sent": sent, "stamp": sent - 0.001})
        t_in = sent + 0.5e-3
        trk.append(
            {"detection_seq": k, "t_in": t_in, "estimator_ms": 0.7, "step_ms": 1.4, "put_prediction_ms": 0.2}
        )
        arrival = t_in + 1.6e-3 + 0.4e-3
        c_in = arrival + 0.1e-3
        ctl.append({"seq": 2 * k, "t_in": c_in, "arrival": arrival, "step_ms": 0.9, "put_ms": 0.1})
        ctl.append({"seq": 2 * k + 1, "t_in": c_in + 0.05, "arrival": arrival, "step_ms": 0.9, "put_ms": 0.1})
        can_in = c_in + 1.0e-3 + 0.3e-3
        for cseq, extra in ((2 * k, 0.0), (2 * k + 1, 0.05)):
            tx.append(
                {
                    "detection_seq": k,
                    "command_seq": cseq,
                    "t_in": can_in + extra,
                    "send_ms": 0.2,
                    "t_send": can_in + extra + 0.2e-3,
                    "wait_ms": 0.0 if cseq % 2 == 0 else 50.0,
                }
            )
    return dets, trk, ctl, tx


def test_stage_rows_recover_known_stage_times():
    rows = stage_rows(*_docs())
    assert len(rows) == 5  # one per detection: its first command frame only
    expected = {
        "hop_bridge_tracker": 0.5,
        "tracker_estimator": 0.7,
        "tracker_predictor": 0.9,
        "hop_tracker_ctl": 0.4,
        "wait": 0.1,
        "controller": 1.0,
        "hop_ctl_can": 0.3,
        "can_send": 0.2,
    }
    for row in rows:
        for name, ms in expected.items():
            assert row[name] == pytest.approx(ms, abs=1e-6), name
        # wait_ms 0 (nothing deliberate): the whole tick start delay counts, so stages sum up.
        assert row["pipeline"] == pytest.approx(sum(expected.values()), abs=1e-6)
    table = stage_table(rows)
    assert set(table) == {*STAGES, "pipeline"}
    assert table["pipeline"]["share_of_p50"] == pytest.approx(1.0)


def test_stage_rows_skip_detections_with_missing_spans():
    dets, trk, ctl, tx = _docs(3)
    rows = stage_rows(dets, trk[1:], ctl, tx)  # the tracker's span of detection 0 was lost
    assert len(rows) == 2
    assert stage_rows([], trk, ctl, tx) == []
    assert math.isnan(stage_table([])["pipeline"]["p50"])


def test_rehearsal_report_counts_the_rehearsals_that_ran_ahead():
    dets, trk, ctl, tx = _docs(4)
    for k, d in enumerate(trk):  # ahead by 0.5 ms, except one that ran after the previous frame
        d["rehearsed_ms_ago"] = 0.5 if k != 2 else 99.5
    for d in ctl:
        d["rehearsed_ms_ago"] = 0.7
    rows = stage_rows(dets, trk, ctl, tx)
    report = rehearsal_report(rows)
    assert set(report) == {"tracker", "controller"}  # the CAN driver did not rehearse
    assert report["tracker"] == {"ahead_share": 0.75, "gap_p50_ms": 0.5, "n": 4}
    assert report["controller"] == {"ahead_share": 1.0, "gap_p50_ms": 0.7, "n": 4}
    assert rehearsal_report(stage_rows(*_docs(2))) == {}  # no rehearsal: no entry


def test_tick_report_rate_and_reasons():
    docs = [{"t_in": T0 + 0.05 * k, "reason": "arrival" if k % 2 == 0 else "follow"} for k in range(41)]
    rep = tick_report(docs)
    assert rep["rate_hz"] == pytest.approx(20.0)
    assert rep["interval_ms"]["p50"] == pytest.approx(50.0)
    assert rep["reasons"] == {"arrival": 21, "follow": 20}
    assert math.isnan(tick_report([])["rate_hz"])


class _Stub:
    """A controller that always answers: the tick's accounting is under test, not the control law."""

    def step(self, state, forecast):
        from runtime.controller.base import Command, ControlOutput

        return ControlOutput(Command(0.5, 0.0), "ok", {})


def _inputs(now: float):
    pose = VehiclePose(stamp=now, x=0.0, y=0.0, heading=0.0, speed=0.0, steering=0.0)
    pred = TargetPrediction(
        stamp=now - 0.003, t=(now, now + 0.1), x=(1.0, 1.1), y=(0.0, 0.0), method="atp", detection_seq=3
    )
    return pose, pred


def test_only_the_scheduled_wait_is_deliberate():
    core = ControllerCore(_Stub(), prediction_timeout_s=1.0, pose_timeout_s=1.0)
    now = T0
    pose, pred = _inputs(now)
    # Arrival tick: due at the arrival itself, started 0.2 ms later: nothing deliberate.
    assert core.tick(now + 0.2e-3, pose, pred, now, due=now).wait_ms == pytest.approx(0.0)
    # Follow-up due 47 ms after the arrival, started 0.5 ms late: 47 ms deliberate.
    assert core.tick(now + 0.0475, pose, pred, now, due=now + 0.047).wait_ms == pytest.approx(47.0)
    # Without a schedule (the old fixed clock), the whole wait counts as deliberate.
    assert core.tick(now + 0.01, pose, pred, now).wait_ms == pytest.approx(10.0)


def test_spans_mark_consecutive_intervals():
    s = Spans(t_in=T0)
    a = s.mark("a")
    b = s.mark("b")
    doc = s.doc(extra=1)
    assert doc["a_ms"] == a and doc["b_ms"] == b and doc["extra"] == 1
    assert doc["t_out"] == pytest.approx(T0 + (a + b) / 1e3, abs=1e-6)


@pytest.mark.parametrize("maxlen", [1, 2, 5, 150])
def test_tracker_history_keeps_the_newest_pairs_like_a_deque(maxlen):
    from collections import deque

    import numpy as np

    from runtime.predictor.history import ForecastHistory

    rng = np.random.default_rng(maxlen)
    hist, ref = ForecastHistory(maxlen), deque(maxlen=maxlen)
    for k in range(3 * maxlen + 7):
        p = rng.standard_normal(2)
        hist.append(float(k), p)
        ref.append((float(k), p))
        t, xy = hist.arrays()
        assert len(hist) == len(ref)
        np.testing.assert_array_equal(t, [a for a, _ in ref])
        np.testing.assert_array_equal(xy, np.array([b for _, b in ref]))
    t[:] = -1.0  # the arrays are copies: a predictor may keep or change them
    assert hist.arrays()[0][-1] == 3 * maxlen + 6


def test_detection_age_counts_only_while_the_sensor_runs():
    """After the last frame the controller keeps commanding on old data: those are not ages."""
    import json

    from runtime.demo import Recorder, summarize

    rec = Recorder("ugv1")
    put = lambda t, short, doc: rec.samples.append((t, f"ugv/ugv1/{short}", json.dumps(doc).encode()))  # noqa: E731
    put(T0, "sim/epoch", {"stamp": T0, "epoch": T0})
    for k in range(10):
        sent = T0 + 0.1 * k
        put(sent, "perception/detection", {"seq": k, "sent": sent, "stamp": sent})
        for j, dt in enumerate((0.004, 0.050)):
            put(
                sent + dt,
                "diag/can_driver/tx",
                {"detection_seq": k, "t_send": sent + dt, "wait_ms": 0.0, "command_seq": 2 * k + j},
            )
    for j in range(1, 11):  # 0.5 s of coasting after the last frame (seq 9)
        put(
            T0 + 0.9 + 0.05 * (j + 1),
            "diag/can_driver/tx",
            {"detection_seq": 9, "t_send": T0 + 0.9 + 0.05 * (j + 1), "wait_ms": 0.0},
        )
    age = summarize(rec)["latency_ms"]["detection_age"]
    assert (
        age["n"] == 20 + 1
    )  # the 20 commands of the frames, and the first coast tick (within a frame interval)
    assert age["max"] == pytest.approx(100.0, abs=1e-6)


@pytest.mark.parametrize(
    ("driver", "says"), [("none", "constrains nothing"), ("haltpoll", "cpuidle driver: haltpoll")]
)
def test_bench_latency_reports_the_cpuidle_driver(tmp_path, monkeypatch, capsys, driver, says):
    """The figures depend on what the CPU latency request can act on: the bench records the
    kernel's cpuidle driver beside them (the floors and the virtual bench are stubbed here)."""
    import json

    from runtime.bench import latency
    from runtime.cli import main

    hop = {"hop_p50_ms": 0.2, "hop_p99_ms": 0.3, "pace_ms": 50.0}
    stat = {"p50": 1.0, "p99": 2.0, "max": 3.0}
    lat = {"pipeline": stat, "detection_age": stat, "detection_age_first_frame": stat, "stages": {}}
    summary = {"latency_ms": lat, "ticks": {}, "tracking": {}}
    monkeypatch.setattr(latency, "zenoh_round_trip", lambda: hop)
    monkeypatch.setattr(latency, "paced_round_trip", lambda: hop)
    monkeypatch.setattr(latency, "run_demo", lambda *a, **k: summary)
    monkeypatch.setattr(latency, "cpuidle_driver", lambda: driver)
    assert main(["bench", "latency", "--duration", "1", "--out", str(tmp_path)]) == 0
    assert says in capsys.readouterr().out
    assert json.loads((tmp_path / "latency.json").read_text())["cpuidle_driver"] == driver
