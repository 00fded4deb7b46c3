"""`ugv chaos`: the fuzz generator, the evidence checks, and a short fuzz + fault run (CI)."""

from __future__ import annotations

import json
import time
from collections import Counter

import pytest

from runtime.chaos.evidence import check_can, check_outputs
from runtime.chaos.fuzz import FUZZ_KEYS, KINDS, MARK_COMMAND, STAMP_KINDS, TAG_SEQ_BASE, FuzzGenerator
from runtime.messages import PayloadRejected, StampGuard, decode

NOW = 1.8e9


def test_every_structural_malformation_is_rejected_by_decode():
    gen = FuzzGenerator(7)
    kinds: Counter[tuple[str, str]] = Counter()
    for _ in range(6000):
        m = gen.next(NOW, {})
        kinds[(m.short, m.kind)] += 1
        if m.data is None or m.kind in STAMP_KINDS:
            continue
        with pytest.raises(PayloadRejected):
            decode(m.short, m.data)
    # every key got every kind (the round robin and the weights cover the table)
    assert {k for k, _ in kinds} == set(FUZZ_KEYS)
    assert {kind for _, kind in kinds} >= set(KINDS) - {"replay"}  # no recent payloads given: none


def test_stamp_malformations_decode_but_fail_a_live_streams_guard():
    gen = FuzzGenerator(3)
    for short in FUZZ_KEYS:
        for kind in ("future", "out_of_order"):
            m = gen.make(short, kind, NOW, {})
            msg = decode(short, m.data)  # well-formed...
            guard = StampGuard(None, max_future_s=0.25, key=short)
            guard.check(NOW - 0.01, 1, now=NOW)  # ...but the subscriber has seen the live stream
            with pytest.raises(PayloadRejected) as err:
                guard.check(msg.stamp, msg.seq, now=NOW)
            assert err.value.reason in ("future", "out_of_order")


def test_generator_is_deterministic_and_tags_its_payloads():
    g1, g2 = FuzzGenerator(11), FuzzGenerator(11)
    a = [g1.next(NOW, {}) for _ in range(300)]
    b = [g2.next(NOW, {}) for _ in range(300)]
    assert a == b
    tagged = [json.loads(m.data) for m in a if m.data and m.kind in ("extra_field", "future")]
    assert tagged and all(d.get("seq", 0) >= TAG_SEQ_BASE for d in tagged)


def _est(stamp: float, x: float = 1.0) -> bytes:
    cov = [[1e-3, 0.0], [0.0, 1e-3]]
    return json.dumps({"stamp": stamp, "x": x, "y": 0.0, "covariance": cov, "status": "updated"}).encode()


def test_can_fuzz_frames_are_rejected_by_the_codec_and_counter_check():
    from runtime.chaos.fuzz import CanFuzzGenerator
    from runtime.drivers.can.codec import CanCodec, CounterCheck, Frame, Rejected

    codec = CanCodec()
    gen = CanFuzzGenerator(2, codec)
    for _ in range(400):
        last = {codec.command_id: 3, codec.status_id: 9}
        f = gen.next(last)
        got = codec.decode(Frame(arbitration_id=f.arbitration_id, data=f.data))
        if f.kind == "counter_jump":  # decodes (valid CRC); the receiver's counter check refuses it
            check = CounterCheck(2)
            check.check(f.arbitration_id, last[f.arbitration_id])
            assert check.check(f.arbitration_id, got.counter) is not None
        else:
            assert isinstance(got, Rejected), f


def test_evidence_sees_a_malformed_input_in_the_outputs():
    tags = {"perception/detection": {NOW + 0.0123}}
    clean = [(0.0, "target/estimate", _est(NOW)), (0.1, "target/estimate", _est(NOW + 0.1))]
    assert check_outputs(clean, tags) == []
    tagged = [*clean, (0.2, "target/estimate", _est(NOW + 0.0123))]
    found = check_outputs(tagged, tags)
    assert any("malformed perception/detection" in f.what for f in found)  # its stamp came through
    assert any("went back" in f.what for f in found)  # and it was older than the last one
    far = check_outputs([(0.0, "target/estimate", _est(NOW, x=77_000.0))], {})
    assert [f.what for f in far] == ["estimate from a malformed pose"]
    cmd = json.dumps({"stamp": NOW, "mode": "auto", "detection_stamp": NOW - 1.0, "detection_seq": 3})
    assert check_outputs([(0.0, "control/command", cmd.encode())], {}, prediction_timeout_s=0.5)
    tx = json.dumps({"t_send": NOW, "command_stamp": NOW - 0.6, "detection_seq": TAG_SEQ_BASE + 4})
    found = check_outputs([(0.0, "diag/can_driver/tx", tx.encode())], {}, command_timeout_s=0.25)
    assert {f.what for f in found} == {"tagged detection_seq", "stale command sent on CAN"}
    assert len(check_can([(0.0, *MARK_COMMAND), (0.1, 1.0, 0.05)])) == 1


# -- the short run in CI: one bench, fuzz then faults -------------------------------------------


@pytest.mark.slow
def test_short_fuzz_and_fault_run(tmp_path):
    from runtime.chaos.bench import Bench
    from runtime.chaos.fuzz import base_document
    from runtime.chaos.harness import NODES, run_faults, run_fuzz

    plan = [
        ("controller", "kill"),
        ("can_driver", "kill"),
        ("tracker", "kill"),
        ("can_driver", "kill_cold"),
        ("controller", "pause"),
        ("can_driver", "pause"),
        ("router", "router"),
    ]
    with Bench(tmp_path) as bench:
        fuzz, fuzz_detail = run_fuzz(bench, 2000, seed=5)
        faults, faults_detail = run_faults(bench, plan)
        # Positive control: a *valid* tagged sensor frame is used by the perception bridge, and
        # the evidence checks must see that (else invalid_acted_on = 0 would prove nothing).
        bench.wait_moving(10.0)
        t0 = time.time()
        stamp = t0 + 0.01
        bench.put_raw("sensor/detections", json.dumps(base_document("sensor/detections", stamp, 1)).encode())
        time.sleep(0.5)
        from runtime.chaos.harness import _findings

        control = _findings(bench, t0, {"sensor/detections": {stamp}})
    (tmp_path / "result.json").write_text(json.dumps([fuzz, fuzz_detail, faults, faults_detail], default=str))
    # fuzz: the keys, every node alive, nothing acted on, drops counted by the consumers
    assert set(fuzz) == {"payloads_sent", "nodes_alive", "invalid_acted_on", "dropped_by_node"}
    assert fuzz["payloads_sent"] == 2000
    assert set(fuzz["nodes_alive"]) == set(NODES) and all(fuzz["nodes_alive"].values()), fuzz
    assert fuzz["invalid_acted_on"] == 0, fuzz_detail["findings"]
    for node, key in (("perception", "sensor/detections"), ("tracker", "perception/detection"),
                      ("controller", "target/prediction"), ("can_driver", "control/command")):  # fmt: skip
        assert sum(fuzz["dropped_by_node"][node][key].values()) > 100, (node, key)
    assert control, "the evidence checks did not see a valid tagged payload being used"
    # CAN: the injected frames were refused by both ends, and the ECU accepted no more frames
    # than the CAN driver sent
    can = fuzz_detail["can_receivers"]
    assert sum(fuzz_detail["can_frames_sent"].values()) == 2000 // 80
    assert can["excess"] == 0 and sum(can["ecu_rejected_by_reason"].values()) > 0, can
    assert any(d["warm_spare"] for d in faults_detail["faults"])  # a promotion was exercised
    # faults: the keys and targets
    assert set(faults) == {"faults", "router_restart_recovered_s", "invalid_acted_on"}
    for f, d in zip(faults["faults"], faults_detail["faults"], strict=True):
        assert set(f) == {"node", "kind", "vehicle_stopped_s", "recovered_s"}
        if f["kind"] == "kill":
            # Within 3 s with a warm spare; a cold restart (imports and all) is reported, and only
            # bounded here: on these shared 2-core machines it takes 1-5 s with the load.
            limit = 3.0 if d["warm_spare"] else 10.0
            assert f["recovered_s"] is not None and f["recovered_s"] < limit, faults_detail
        if f["kind"] in ("kill", "pause"):
            # The vehicle stops within 0.5 s, unless a warm spare took over within that budget
            # (the ECU's 0.2 s timeout plus the braking): then it brakes at most and drives on.
            bridged = d["warm_spare"] and f["recovered_s"] < 0.5
            stopped = f["vehicle_stopped_s"]
            assert bridged or (stopped is not None and stopped < 0.5), faults_detail
        if f["node"] == "tracker" and d["warm_spare"]:
            # Its spare ran in the shadow (runtime/nodes/tracker.py): warm filter and history, so
            # its forecasts go on at once. A tracker started fresh withholds them for ATP's
            # warm-up, past the controller's prediction timeout: the vehicle stopped (0.61-0.65 s).
            assert f["vehicle_stopped_s"] is None, faults_detail
    assert faults["router_restart_recovered_s"] is not None and faults["router_restart_recovered_s"] < 5.0
    assert faults["invalid_acted_on"] == 0, faults_detail["findings"]


def test_standby_needs_a_node_process():
    from runtime.launch.spec import ProcessSpec

    assert ProcessSpec(name="c", node="controller", standby=True).standby
    with pytest.raises(ValueError, match="standby"):
        ProcessSpec(name="x", command=["true"], standby=True)


@pytest.mark.parametrize(
    "argv",
    [
        ["fuzz", "--count", "-5"],  # reported -5 payloads sent and passed
        ["fuzz", "--rate", "0"],  # divided by zero once the bench was up
        ["faults", "--pause", "nan"],  # raised right after SIGSTOP
        ["faults", "--pause", "-1"],
        ["soak", "--minutes", "0"],
    ],
)
def test_chaos_numbers_are_checked_before_any_bench(argv, tmp_path, capsys):
    from runtime.cli import main

    with pytest.raises(SystemExit) as exc:
        main(["chaos", *argv, "--out", str(tmp_path / "out")])
    assert exc.value.code == 2 and "must be a finite number above 0" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_chaos_faults_refuses_a_node_the_plan_lacks(tmp_path):
    from runtime.cli import main

    with pytest.raises(SystemExit, match="--only controler: not in the plan"):  # an empty plan passed
        main(["chaos", "faults", "--only", "controler", "--out", str(tmp_path / "out")])
    assert not (tmp_path / "out").exists()


def test_bench_process_env_must_name_processes_of_the_launch(tmp_path):
    from runtime.chaos.bench import Bench

    with pytest.raises(ValueError, match="nope"):
        Bench(tmp_path, process_env={"controller": {"X": "1"}, "nope": {"X": "1"}})
