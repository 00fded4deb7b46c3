"""Bus payloads: round trips, strict decoding with a reason for every rejection, the key table,
stamp guarding. Pure: no zenoh here (tests/test_bus.py has the transport)."""

from __future__ import annotations

import itertools
import json
import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from runtime.errors import PayloadError
from runtime.messages import (
    KEYS,
    MAX_PAYLOAD_BYTES,
    MAX_STEER_RAD,
    REASONS,
    ControlCommand,
    Detection,
    PayloadRejected,
    StampGuard,
    TargetEstimate,
    TargetPrediction,
    TargetTruth,
    VehiclePose,
    VehicleStatus,
    decode,
    encode,
    example,
    fleet_key,
    health_key,
    json_schema,
    key_for,
    parse_key,
    vehicle_id,
    vehicle_id_or_all,
)

DESIGN_KEYS = {
    "perception/detection", "vehicle/pose", "vehicle/status", "target/truth", "target/estimate",
    "target/prediction", "control/command",
}  # fmt: skip


def raw(short: str, **changes: Any) -> dict[str, Any]:
    """The JSON object of the key's example, with top-level fields replaced (None-valued: removed)."""
    data = json.loads(encode(example(short)))
    for name, value in changes.items():
        if value is None:
            data.pop(name, None)
        else:
            data[name] = value
    return data


def rejected(short: str, data: Any) -> PayloadRejected:
    payload = data if isinstance(data, bytes) else json.dumps(data).encode()
    with pytest.raises(PayloadRejected) as info:
        decode(short, payload)
    assert info.value.reason in REASONS
    assert isinstance(info.value, PayloadError)
    return info.value


def float_leaves(value: Any, path: tuple[Any, ...] = ()) -> Iterator[tuple[Any, ...]]:
    if isinstance(value, float):
        yield path
    elif isinstance(value, dict):
        for k, v in value.items():
            yield from float_leaves(v, (*path, k))
    elif isinstance(value, list):
        for i, v in enumerate(value):
            yield from float_leaves(v, (*path, i))


def replaced(data: Any, path: tuple[Any, ...], value: Any) -> Any:
    data = json.loads(json.dumps(data))
    node = data
    for p in path[:-1]:
        node = node[p]
    node[path[-1]] = value
    return data


# -- the key table ------------------------------------------------------------------------------


def test_keys_cover_the_design_table():
    assert set(KEYS) == DESIGN_KEYS
    for spec in KEYS.values():
        assert spec.rate_hz > 0
        assert spec.model.model_fields["schema_version"].default >= 1


def test_key_helpers():
    assert key_for("ugv_1", "target/estimate") == "ugv/ugv_1/target/estimate"
    assert health_key("ugv-1", "estimator") == "ugv/ugv-1/health/estimator"
    assert fleet_key("control/command") == "ugv/*/control/command"
    assert fleet_key("health") == "ugv/*/health/*"
    assert parse_key("ugv/a1/vehicle/pose") == ("a1", "vehicle/pose")
    assert parse_key("ugv/a1/health/ctl") == ("a1", "health/ctl")
    for bad in ("", "a/b", "ugv/*", "ugv/x y", "ugv/a/b", "ugv/**", "x" * 65):
        with pytest.raises(ValueError):
            key_for(bad, "vehicle/pose")
    with pytest.raises(ValueError, match="unknown key"):
        key_for("a", "vehicle/nope")
    with pytest.raises(ValueError):
        health_key("a", "bad/name")
    for bad in (
        "ugv/a",
        "ros/a/vehicle/pose",
        "ugv/a/vehicle/nope",
        "ugv/*/vehicle/pose",
        "ugv/a/health/x/y",
    ):
        with pytest.raises(ValueError):
            parse_key(bad)


@pytest.mark.parametrize("short", sorted(DESIGN_KEYS))
def test_json_schema_is_published(short):
    schema = json_schema(short)
    assert "schema_version" in schema["properties"]
    assert schema["additionalProperties"] is False


# -- round trips -----------------------------------------------------------------------------------


@pytest.mark.parametrize("short", sorted(DESIGN_KEYS))
def test_example_round_trips(short):
    msg = example(short)
    data = encode(msg)
    back = decode(short, data)
    assert back == msg and type(back) is KEYS[short].model
    assert encode(back) == data
    assert json.loads(data)["schema_version"] == KEYS[short].model.model_fields["schema_version"].default


def test_producers_may_pass_numpy():
    est = TargetEstimate(
        stamp=np.float64(1.5), x=np.float64(1), y=2, covariance=np.eye(2) * 0.01, status="predicted"
    )
    assert decode("target/estimate", encode(est)) == est
    pred = TargetPrediction(stamp=1.0, t=np.arange(1.1, 2.0, 0.1), x=np.zeros(9), y=np.ones(9), method="cv")
    assert decode("target/prediction", encode(pred)).t == tuple(pred.t)


def test_no_target_is_explicit():
    miss = Detection.miss(2.0)
    assert decode("perception/detection", encode(miss)) == miss
    assert miss.x is None and not miss.detected


# -- rejections -------------------------------------------------------------------------------------


@pytest.mark.parametrize("short", sorted(DESIGN_KEYS))
def test_every_float_rejects_nan_and_inf(short):
    data = raw(short)
    paths = list(float_leaves(data))
    assert paths
    for path in paths:
        for bad in (math.nan, math.inf, -math.inf):
            text = json.dumps(replaced(data, path, bad)).encode()  # NaN / Infinity tokens
            assert b"NaN" in text or b"Infinity" in text
            assert rejected(short, text).reason == "non_finite", path
        assert rejected(short, replaced(data, path, 1e400)).reason == "non_finite", path


@pytest.mark.parametrize("short", sorted(DESIGN_KEYS))
def test_wire_types_are_strict(short):
    data = raw(short)
    for path in float_leaves(data):
        for bad in ("1.0", True, None, [1.0], {"v": 1.0}):
            if bad is None and path[0] in ("vx", "vy", "z", "j_score", "weights", "detection_stamp"):
                continue  # optional fields accept null (paired ones then fail as inconsistent)
            err = rejected(short, replaced(data, path, bad))
            assert err.reason in ("wrong_type", "wrong_shape", "inconsistent", "bad_value"), (path, bad)
    err = rejected(short, raw(short, seq=1.0))
    assert err.reason == "wrong_type"
    assert rejected(short, raw(short, seq="3")).reason == "wrong_type"


@pytest.mark.parametrize("short", sorted(DESIGN_KEYS))
def test_extra_missing_and_version(short):
    assert rejected(short, {**raw(short), "extra": 1}).reason == "extra_field"
    assert rejected(short, raw(short, stamp=None)).reason == "missing_field"
    assert rejected(short, raw(short, schema_version=None)).reason == "version"
    newer = KEYS[short].model.model_fields["schema_version"].default + 1
    assert rejected(short, raw(short, schema_version=newer)).reason == "version"
    # A newer writer adds fields: the version is the reason reported, not the extra field.
    assert rejected(short, {**raw(short, schema_version=newer), "new_field": 0}).reason == "version"
    assert rejected(short, raw(short, schema_version="1")).reason == "version"
    # Equal to 1 but not the integer 1 (a Literal alone lets both through, strict or not).
    assert rejected(short, raw(short, schema_version=True)).reason == "version"
    assert rejected(short, raw(short, schema_version=1.0)).reason == "version"


@pytest.mark.parametrize("short", sorted(DESIGN_KEYS))
def test_bytes_that_are_not_a_payload(short):
    assert rejected(short, b"").reason == "empty"
    assert rejected(short, b"{").reason == "not_json"
    assert rejected(short, b"\xff\xfe\x00").reason == "not_json"
    assert rejected(short, b"[1, 2]").reason == "wrong_type"
    assert rejected(short, b"null").reason == "wrong_type"
    assert rejected(short, b"{}").reason == "missing_field"
    huge = b'{"pad": "' + b"x" * MAX_PAYLOAD_BYTES + b'"}'
    err = rejected(short, huge)
    assert err.reason == "too_large" and "bytes" in err.detail
    assert "x" * 50 not in str(err)  # the input never ends up in the message (logs)


def test_unknown_key():
    assert rejected("vehicle/nope", raw("vehicle/pose")).reason == "unknown_key"


def test_stamp_and_seq_ranges():
    for bad in (-1.0, 1e11):
        assert rejected("vehicle/pose", raw("vehicle/pose", stamp=bad)).reason == "out_of_range"
    assert rejected("vehicle/pose", raw("vehicle/pose", seq=-1)).reason == "out_of_range"
    assert rejected("vehicle/pose", raw("vehicle/pose", seq=2**64)).reason == "out_of_range"


def test_physical_ranges():
    cmd = raw("control/command")
    assert rejected("control/command", {**cmd, "steer": MAX_STEER_RAD + 0.01}).reason == "out_of_range"
    assert rejected("control/command", {**cmd, "speed": 100.0}).reason == "out_of_range"
    assert rejected("control/command", {**cmd, "solve_ms": -1.0}).reason == "out_of_range"
    assert rejected("control/command", {**cmd, "mode": "warp"}).reason == "bad_value"
    assert rejected("control/command", {**cmd, "qp_status": "Bad Status"}).reason == "bad_value"
    assert rejected("control/command", {**cmd, "detection_seq": None}).reason == "inconsistent"
    pose = raw("vehicle/pose")
    assert rejected("vehicle/pose", {**pose, "heading": 3.5}).reason == "out_of_range"
    assert decode("vehicle/pose", json.dumps({**pose, "heading": -math.pi}).encode()).heading == -math.pi
    assert rejected("vehicle/pose", {**pose, "steering": -1.2}).reason == "out_of_range"
    status = raw("vehicle/status")
    assert rejected("vehicle/status", {**status, "counter": 256}).reason == "out_of_range"
    assert rejected("vehicle/status", {**status, "faults": ["ok"] * 33}).reason == "wrong_shape"
    assert rejected("vehicle/status", {**status, "faults": ["Bad-Fault"]}).reason == "bad_value"
    assert decode("vehicle/status", json.dumps({**status, "faults": ["cmd_timeout", "limited"]}).encode())
    assert rejected("vehicle/status", {**status, "mode": "manual"}).reason == "bad_value"
    truth = raw("target/truth")
    assert rejected("target/truth", {**truth, "source": "gps"}).reason == "bad_value"
    assert rejected("target/truth", {**truth, "x": 2e5}).reason == "out_of_range"


def test_detection_consistency():
    det = raw("perception/detection")
    assert rejected("perception/detection", {**det, "detected": False}).reason == "inconsistent"
    assert rejected("perception/detection", {**det, "y": None}).reason == "inconsistent"
    miss = json.loads(encode(Detection.miss(1.0)))
    assert rejected("perception/detection", {**miss, "detected": True}).reason == "inconsistent"
    assert rejected("perception/detection", {**det, "x": 1000.0}).reason == "out_of_range"


def test_covariance_must_be_symmetric_psd_2x2():
    est = raw("target/estimate")
    for bad in ([[1, 0.5], [0.4, 1]], [[1, 2], [2, 1]], [[-1, 0], [0, 1]], [[0, 0], [0, -1e-3]]):
        assert rejected("target/estimate", {**est, "covariance": bad}).reason == "inconsistent", bad
    for bad in ([[1, 0], [0, 1], [0, 0]], [[1, 0, 0], [0, 1, 0]], [[1]], []):
        assert rejected("target/estimate", {**est, "covariance": bad}).reason == "wrong_shape", bad
    assert rejected("target/estimate", {**est, "covariance": [[1e7, 0], [0, 1]]}).reason == "out_of_range"
    assert rejected("target/estimate", {**est, "vy": None}).reason == "inconsistent"
    assert rejected("target/estimate", {**est, "status": "waiting"}).reason == "bad_value"
    # Singular (a target pinned on one axis) is PSD, and rounding noise is tolerated.
    for ok in ([[0, 0], [0, 0]], [[1, 1], [1, 1]], [[4e-4, 2e-4 * (1 + 1e-12)], [2e-4 * (1 + 1e-12), 1e-4]]):
        assert decode("target/estimate", json.dumps({**est, "covariance": ok}).encode())


def test_prediction_arrays():
    pred = raw("target/prediction")
    assert rejected("target/prediction", {**pred, "x": pred["x"][:-1]}).reason == "inconsistent"
    t = list(pred["t"])
    t[3] = t[2]
    assert rejected("target/prediction", {**pred, "t": t}).reason == "inconsistent"
    assert rejected("target/prediction", {**pred, "t": t[::-1]}).reason == "inconsistent"
    assert rejected("target/prediction", {**pred, "t": [], "x": [], "y": []}).reason == "wrong_shape"
    n = 501
    long = {**pred, "t": [1.0 + k for k in range(n)], "x": [0.0] * n, "y": [0.0] * n}
    assert rejected("target/prediction", long).reason == "wrong_shape"
    assert rejected("target/prediction", {**pred, "weights": [0.5]}).reason == "wrong_shape"
    assert rejected("target/prediction", {**pred, "j_score": -1.0}).reason == "out_of_range"


def test_encode_refuses_non_payloads_and_oversize():
    with pytest.raises(TypeError):
        encode({"stamp": 1.0})  # type: ignore[arg-type]
    # model_construct skips validation (never do this in a node): encode still bounds the size.
    big = TargetPrediction.model_construct(
        schema_version=1, stamp=1.0, seq=0, t=tuple(range(5000)), x=(0.0,) * 5000, y=(0.0,) * 5000,
        j_score=None, weights=None, method="atp",
    )  # fmt: skip
    with pytest.raises(PayloadRejected) as info:
        encode(big)
    assert info.value.reason == "too_large"


def test_models_are_frozen():
    msg = example("vehicle/pose")
    with pytest.raises(ValueError):
        msg.x = 3.0  # type: ignore[misc]


# -- properties -------------------------------------------------------------------------------------


def finite(lo: float, hi: float) -> st.SearchStrategy[float]:
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False)


stamps = finite(0.0, 2e9)
seqs = st.integers(0, 2**63 - 1)
pos = finite(-1e5, 1e5)
speeds = finite(-20.0, 20.0)
steers = finite(-MAX_STEER_RAD, MAX_STEER_RAD)
idents = st.from_regex(r"[a-z][a-z0-9_]{0,31}", fullmatch=True)


@st.composite
def estimates(draw: st.DrawFn) -> TargetEstimate:
    # Covariance as L L^T: PSD by construction, the test checks the tolerance of the validator.
    a, b, c = draw(finite(-100, 100)), draw(finite(-100, 100)), draw(finite(-100, 100))
    cov = ((a * a, a * b), (a * b, b * b + c * c))
    vel = draw(st.one_of(st.none(), st.tuples(speeds, speeds)))
    return TargetEstimate(
        stamp=draw(stamps), seq=draw(seqs), x=draw(pos), y=draw(pos),
        vx=None if vel is None else vel[0], vy=None if vel is None else vel[1],
        covariance=cov, status=draw(st.sampled_from(["updated", "predicted", "rejected", "init"])),
    )  # fmt: skip


@st.composite
def predictions(draw: st.DrawFn) -> TargetPrediction:
    n = draw(st.integers(1, 40))
    t0 = draw(finite(0.0, 1e6))
    steps = draw(st.lists(finite(1e-3, 10.0), min_size=n, max_size=n))
    t = list(np.cumsum([t0, *steps[1:]]))
    w = draw(st.one_of(st.none(), st.tuples(finite(-2, 2), finite(-2, 2))))
    return TargetPrediction(
        stamp=draw(stamps), seq=draw(seqs), t=t,
        x=draw(st.lists(pos, min_size=n, max_size=n)), y=draw(st.lists(pos, min_size=n, max_size=n)),
        j_score=draw(st.one_of(st.none(), finite(0.0, 1e6))), weights=w, method=draw(idents),
    )  # fmt: skip


def detections() -> st.SearchStrategy[Detection]:
    r = finite(-500, 500)
    return st.one_of(
        st.builds(Detection.hit, stamps, r, r),
        st.builds(Detection.miss, stamps),
    )


def commands() -> st.SearchStrategy[ControlCommand]:
    return st.builds(
        lambda stamp, seq, v, d, mode, qp, ms, det: ControlCommand(
            stamp=stamp,
            seq=seq,
            speed=v,
            steer=d,
            mode=mode,
            qp_status=qp,
            solve_ms=ms,
            detection_stamp=None if det is None else det[0],
            detection_seq=None if det is None else det[1],
        ),
        stamps,
        seqs,
        speeds,
        steers,
        st.sampled_from(["standby", "auto", "estop"]),
        idents,
        finite(0, 6e4),
        st.one_of(st.none(), st.tuples(stamps, seqs)),
    )


MODELS = {
    "perception/detection": detections(),
    "vehicle/pose": st.builds(
        VehiclePose,
        stamp=stamps,
        seq=seqs,
        x=pos,
        y=pos,
        heading=finite(-math.pi, math.pi),
        speed=speeds,
        steering=steers,
        yaw_rate=finite(-10, 10),
    ),
    "vehicle/status": st.builds(
        VehicleStatus,
        stamp=stamps,
        seq=seqs,
        speed=speeds,
        steer=steers,
        mode=st.sampled_from(["standby", "auto", "estop"]),
        faults=st.lists(idents, max_size=5).map(tuple),
        counter=st.integers(0, 255),
    ),
    "target/truth": st.builds(
        TargetTruth, stamp=stamps, seq=seqs, x=pos, y=pos, z=st.one_of(st.none(), finite(-1e4, 1e4))
    ),
    "target/estimate": estimates(),
    "target/prediction": predictions(),
    "control/command": commands(),
}


def test_strategies_cover_every_key():
    assert set(MODELS) == set(KEYS)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data(), short=st.sampled_from(sorted(MODELS)))
def test_property_round_trip(data, short):
    msg = data.draw(MODELS[short])
    back = decode(short, encode(msg))
    assert back == msg
    assert encode(back) == encode(msg)


json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4),
    max_leaves=12,
)


@settings(max_examples=150, deadline=None)
@given(short=st.sampled_from(sorted(KEYS)), blob=st.binary(max_size=256))
def test_property_arbitrary_bytes_only_raise_payload_rejected(short, blob):
    try:
        decode(short, blob)
    except PayloadRejected as exc:
        assert exc.reason in REASONS


@settings(max_examples=200, deadline=None)
@given(short=st.sampled_from(sorted(KEYS)), field=st.text(max_size=12), value=json_values)
def test_property_mutated_payloads_are_valid_or_rejected(short, field, value):
    data = raw(short)
    name = field if field and not field.startswith("_") else list(data)[len(field) % len(data)]
    data[name] = value
    try:
        msg = decode(short, json.dumps(data).encode())  # NaN/Infinity tokens included
    except PayloadRejected as exc:
        assert exc.reason in REASONS
    else:  # accepted: then it re-encodes to something that decodes the same
        assert decode(short, encode(msg)) == msg
        assert all(math.isfinite(v) for v in _floats(msg.model_dump()))


def _floats(value: Any) -> Iterator[float]:
    if isinstance(value, float):
        yield value
    elif isinstance(value, dict):
        for v in value.values():
            yield from _floats(v)
    elif isinstance(value, list | tuple):
        for v in value:
            yield from _floats(v)


# -- StampGuard -------------------------------------------------------------------------------------


def reason(guard: StampGuard, *args: Any, **kwargs: Any) -> str | None:
    try:
        guard.check(*args, **kwargs)
    except PayloadRejected as exc:
        return exc.reason
    return None


def test_guard_order_and_duplicates():
    g = StampGuard(key="vehicle/pose")
    assert reason(g, 1.0, 0) is None
    assert reason(g, 2.0, 1) is None
    assert reason(g, 1.5, 2) == "out_of_order"
    assert reason(g, 2.0, 1) == "duplicate"  # the same message again (replay)
    assert reason(g, 2.0, 0) == "duplicate"
    assert reason(g, 2.0, 2) is None  # same source time, next message of the publisher
    assert reason(g, 3.0, 0) is None  # publisher restarted: seq back to 0, time forwards
    assert (g.last_stamp, g.last_seq) == (3.0, 0)
    assert reason(g, 3.0) == "duplicate"  # without seq, an equal stamp is a duplicate
    g.reset()
    assert reason(g, 0.5, 9) is None


def test_guard_age_and_future_with_explicit_now():
    g = StampGuard(max_age_s=0.5, max_future_s=0.1)
    assert reason(g, 10.0, 0, now=10.2) is None
    assert reason(g, 10.1, 1, now=10.7) == "stale"
    assert reason(g, 11.0, 2, now=10.7) == "future"
    # Neither rejection moved the guard: a genuine next message is still accepted.
    assert g.last_stamp == 10.0
    assert reason(g, 10.65, 3, now=10.7) is None


def test_guard_resumes_at_once_after_the_clock_steps_back():
    # NTP steps the clock back 5 s: every genuine stamp is then older than the last one accepted.
    # Kept, that memory refused the stream as out of order for the 5 s (the CAN driver forwarded
    # no command, and its watchdog saw none missing).
    g = StampGuard(max_age_s=0.25, max_future_s=0.1, key="control/command")
    for k in range(5):
        assert reason(g, 100.0 + 0.05 * k, k, now=100.0 + 0.05 * k + 0.001) is None
    assert reason(g, 95.25, 5, now=95.251) is None  # the first message after the step
    assert g.clock_steps == 1 and g.last_stamp == 95.25
    assert reason(g, 95.2, 6, now=95.3) == "out_of_order"  # ordering holds again from there
    # A stamp the clock has not reached yet is still refused as from the future, not a step.
    assert reason(g, 96.0, 7, now=95.3) == "future" and g.clock_steps == 1


def test_truth_of_version_1_still_reads_and_version_2_carries_its_receive_time():
    old = (
        b'{"schema_version": 1, "seq": 0, "stamp": 10.0, "x": 1.0, "y": 2.0, "z": null, "source": "mavlink"}'
    )
    assert decode("target/truth", old).received is None  # a recording made before version 2
    new = encode(TargetTruth(stamp=10.0, received=10.4, x=1.0, y=2.0))
    assert json.loads(new)["schema_version"] == 2 and decode("target/truth", new).received == 10.4
    for bad in (
        old.replace(b'"source"', b'"received": 10.4, "source"'),  # a version 1 field set it has not
        encode(TargetTruth(stamp=10.0, x=1.0, y=2.0)).replace(b'"received":null', b'"received":9.0'),
    ):
        with pytest.raises(PayloadRejected):
            decode("target/truth", bad)


@pytest.mark.parametrize("bad", ["ugv1\n", "ugv/1", "*", "", "a" * 65])
def test_a_vehicle_id_is_one_whole_key_chunk(bad: str) -> None:
    with pytest.raises(ValueError):
        key_for(bad, "control/command")
    with pytest.raises(ValueError):
        vehicle_id(bad)
    assert vehicle_id_or_all("*") == "*" and vehicle_id("ugv-1_a") == "ugv-1_a"


def test_guard_admit_uses_its_clock():
    now = [100.0]
    g = StampGuard(max_age_s=1.0, clock=lambda: now[0], key="k")
    g.admit(example("vehicle/pose", stamp=99.5))
    now[0] = 102.0
    with pytest.raises(PayloadRejected, match="k: stale"):
        g.admit(example("vehicle/pose", stamp=100.5))
    no_clock = StampGuard(max_age_s=1.0)  # no time known: ordering checks only
    no_clock.admit(example("vehicle/pose", stamp=1.0))
    no_clock.admit(example("vehicle/pose", stamp=1e9))


def test_guard_parameters():
    for bad in (0.0, -1.0, math.nan, math.inf):
        with pytest.raises(ValueError):
            StampGuard(max_age_s=bad)
    with pytest.raises(ValueError):
        StampGuard(max_future_s=-0.1)


@settings(max_examples=100, deadline=None)
@given(st.lists(st.tuples(finite(0, 100), st.integers(0, 5)), max_size=40))
def test_property_guard_accepts_only_forwards(events):
    g = StampGuard()
    accepted: list[tuple[float, int]] = []
    for stamp, seq in events:
        if reason(g, stamp, seq) is None:
            accepted.append((stamp, seq))
    for (s0, q0), (s1, q1) in itertools.pairwise(accepted):
        assert s1 > s0 or (s1 == s0 and q1 > q0)


def test_docs_key_table_matches_keys():
    doc = (Path(__file__).resolve().parents[1] / "docs" / "bus.md").read_text()
    rows = {}
    for line in doc.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 5 and cells[0] in KEYS:
            rows[cells[0]] = (cells[1].strip("`"), float(cells[2]))
    assert rows == {k: (spec.model.__name__, spec.rate_hz) for k, spec in KEYS.items()}


def test_the_command_lines_take_and_refuse_vehicle_ids() -> None:
    from runtime.cli import vehicle_id as node_vehicle
    from runtime.cli import vehicle_id_or_all as station_vehicle

    assert node_vehicle("ugv1") == "ugv1" and station_vehicle("*") == "*" and station_vehicle("u2") == "u2"
    for bad in ("ugv1\n", "a/b"):
        with pytest.raises(ValueError):
            node_vehicle(bad)
        with pytest.raises(ValueError):
            station_vehicle(bad)
