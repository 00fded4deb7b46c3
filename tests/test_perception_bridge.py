"""The perception node's adapter around the bridge: stamps, drop accounting, sizes, every frame a result.

Pure tests of `BridgeAdapter` and the raw cloud callback (fake clock, fake samples), and one of the
node as a process: an in-process router on a free loopback port, the node a child process in its
own process group (tests/node_process.py ends it by its pid), multicast scouting off.
"""

from __future__ import annotations

import logging
import threading
import time

import numpy as np
import pytest
from pydantic import ValidationError

from runtime.bus.node import RateLimitedLog
from runtime.messages import MAX_RANGE_M, Detection3D, SensorDetections
from runtime.nodes.perception import MAX_BYTES, BridgeAdapter, LatestMailbox, cloud_callback
from runtime.nodes.settings import PerceptionSection
from runtime.perception.bridge import BridgeOutput
from runtime.perception.cloud import MAX_CLOUD_BYTES, CloudRejected, encode_cloud
from runtime.perception.detections import object_candidates
from runtime.perception.detector import DetectorConfig
from runtime.perception.pointcloud2 import MAX_POINTCLOUD2_BYTES, decode_pointcloud2, encode_pointcloud2
from runtime.perception.target import TargetResult
from runtime.perception.transform import SensorExtrinsic
from tests.waiting import wait_for

NOW = 1000.0


def drone(seed: int = 1) -> np.ndarray:
    """A target-like cluster the selector acquires (close above the sensor)."""
    rng = np.random.default_rng(seed)
    return (np.array([0.2, 0.1, 2.2]) + 0.1 * rng.uniform(-1, 1, (30, 3))).astype(np.float32)


class Sink:
    """Records what the adapter counts (Node.count_drop's signature)."""

    def __init__(self) -> None:
        self.drops: list[tuple[str, str]] = []

    def __call__(self, key: str, reason: str, msg: str) -> None:
        assert msg.startswith(f"{key}: {reason}")
        self.drops.append((key, reason))


def adapter(sink: Sink | None = None, **section) -> BridgeAdapter:
    return BridgeAdapter(PerceptionSection(**section), clock=lambda: NOW, on_drop=sink)


def encode(kind: str, stamp: float, seq: int) -> bytes:
    if kind == "points":
        return encode_cloud(stamp, drone(seq), seq=seq)
    return encode_pointcloud2(stamp, drone(seq))


# -- stamps ------------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["points", "ros"])
def test_a_future_cloud_is_refused_and_later_genuine_clouds_still_pass(kind):
    sink = Sink()
    ad = adapter(sink, ros_topic="points")
    # Far in the future (a ROS stamp is int32 seconds: 2e9 is 2033).
    assert ad.on_cloud_bytes(encode(kind, 2.0e9, 1), kind) is None
    assert ad.on_cloud_bytes(encode(kind, NOW + 0.3, 2), kind) is None  # past the 0.25 s limit
    for k in range(3):  # it did not poison the ordering: genuine frames keep coming through
        det = ad.on_cloud_bytes(encode(kind, NOW - 1.0 + 0.1 * k, 3 + k), kind)
        assert det is not None and det.detected and det.stamp == pytest.approx(NOW - 1.0 + 0.1 * k)
    assert ad.on_cloud_bytes(encode(kind, NOW + 0.2, 9), kind) is not None  # within the limit
    key = {"points": "sensor/points", "ros": "points"}[kind]
    assert sink.drops == [(key, "future"), (key, "future")]
    assert ad.drops == {f"{kind}:future": 2}


@pytest.mark.parametrize("kind", ["points", "ros"])
def test_a_cloud_older_than_the_sensor_age_limit_is_a_counted_stale_drop(kind):
    """The sensor's clock 100 s behind this computer's (a step on one side): every frame was
    detected and published, and only the controller's stop said something was wrong."""
    sink = Sink()
    ad = adapter(sink, ros_topic="points")
    assert ad.on_cloud_bytes(encode(kind, NOW - 100.0, 1), kind) is None
    assert ad.on_cloud_bytes(encode(kind, NOW - 2.5, 2), kind) is None  # the default 2 s limit
    det = ad.on_cloud_bytes(encode(kind, NOW - 1.5, 3), kind)
    assert det is not None and det.detected
    key = {"points": "sensor/points", "ros": "points"}[kind]
    assert sink.drops == [(key, "stale"), (key, "stale")]
    replay = adapter(Sink(), ros_topic="points", sensor_max_age_s=None)  # a replay's recorded stamps
    assert replay.on_cloud_bytes(encode(kind, NOW - 100.0, 1), kind) is not None


# -- drop accounting ---------------------------------------------------------------------------


def test_every_cloud_drop_is_counted_by_key_and_reason_where_the_node_reports_drops():
    sink = Sink()
    ad = adapter(sink, ros_topic="lidar/points")
    good = encode_cloud(NOW - 1.0, drone(), seq=5)
    bad_magic = b"XXXX" + good[4:]
    cases = [
        (b"garbage", "points"),
        (bad_magic, "points"),
        (good[:-4], "points"),
        (good, "points"),  # accepted
        (good, "points"),  # the same frame again
        (encode_cloud(NOW - 2.0, drone(), seq=6), "points"),
        (b"\x00\x01\x00\x00\xff", "ros"),
    ]
    out = [ad.on_cloud_bytes(data, kind) for data, kind in cases]
    assert [d is not None for d in out] == [False, False, False, True, False, False, False]
    assert sink.drops == [
        ("sensor/points", "truncated"),
        ("sensor/points", "magic"),
        ("sensor/points", "size"),
        ("sensor/points", "duplicate"),
        ("sensor/points", "out_of_order"),
        ("lidar/points", "cdr"),
    ]
    assert sum(ad.drops.values()) == len(sink.drops)


# -- sizes -------------------------------------------------------------------------------------


class _Payload:
    """A zenoh payload that knows its length and must not be copied."""

    def __init__(self, size: int, data: bytes = b"") -> None:
        self.size, self.data, self.copies = size, data, 0

    def __len__(self) -> int:
        return self.size

    def to_bytes(self) -> bytes:
        self.copies += 1
        return self.data


class _Sample:
    def __init__(self, payload: _Payload) -> None:
        self.payload = payload


@pytest.mark.parametrize(("kind", "limit"), [("points", MAX_CLOUD_BYTES), ("ros", MAX_POINTCLOUD2_BYTES)])
def test_a_too_large_cloud_is_refused_before_it_is_copied(kind, limit):
    sink, mailbox = Sink(), LatestMailbox()
    ad = adapter(sink, ros_topic="points")
    on_sample = cloud_callback(ad, mailbox, kind, RateLimitedLog(logging.getLogger(__name__)))
    huge = _Payload(limit + 1)
    on_sample(_Sample(huge))
    assert huge.copies == 0 and mailbox.take(0.0) is None
    assert [r for _, r in sink.drops] == ["too_large"] and MAX_BYTES[kind] == limit
    fine = _Payload(3, b"abc")
    on_sample(_Sample(fine))
    assert fine.copies == 1 and mailbox.take(0.0) == (b"abc", kind)


def test_pointcloud2_checks_its_size_before_copying():
    class Huge:
        def __len__(self) -> int:
            return MAX_POINTCLOUD2_BYTES + 1

        def __bytes__(self) -> bytes:
            raise AssertionError("copied before the size check")

    with pytest.raises(CloudRejected) as err:
        decode_pointcloud2(Huge())  # type: ignore[arg-type]
    assert err.value.reason == "too_large"


# -- every frame gives a result ----------------------------------------------------------------


def test_an_object_moved_beyond_the_detection_range_is_an_explicit_miss():
    sink = Sink()
    ad = adapter(sink, extrinsic=SensorExtrinsic(x=10.0))
    far = SensorDetections(stamp=1.0, objects=(Detection3D(x=495.0, y=0.0, z=2.0),))
    det = ad.on_objects(far)  # 505 m in Sigma_T: Detection cannot carry it
    assert not det.detected and det.stamp == 1.0
    near = SensorDetections(stamp=1.1, objects=(Detection3D(x=480.0, y=0.0, z=2.0),))
    det = ad.on_objects(near)
    assert det.detected and det.x == pytest.approx(490.0)


def test_objects_are_taken_at_their_range_unless_a_detection_cannot_carry_them():
    cfg = DetectorConfig()
    # 140 m (the chaos harness's mark) is far beyond the cloud's max_range_m, and still taken.
    objs = [Detection3D(x=123.456, y=-65.4321, z=2.0), Detection3D(x=3.0, y=0.0, z=2.0, score=0.5)]
    assert len(object_candidates(objs, cfg)) == 2
    shifted = SensorExtrinsic(y=-10.0)
    objs = [Detection3D(x=0.0, y=-495.0, z=2.0), Detection3D(x=3.0, y=0.0, z=2.0, score=0.5)]
    assert np.allclose(object_candidates(objs, cfg, shifted), [[3.0, -10.0, 2.0]])


def test_the_detector_range_is_bounded_by_what_a_detection_carries():
    DetectorConfig(max_range_m=MAX_RANGE_M)
    with pytest.raises(ValidationError):
        DetectorConfig(max_range_m=MAX_RANGE_M + 1.0)


def test_an_unpublishable_position_from_the_core_becomes_a_counted_miss():
    """The adapter's last defence, whatever the core returns (non-finite, beyond +-500 m)."""
    sink = Sink()
    ad = adapter(sink)
    for k, pos in enumerate(([600.0, 0.0], [np.nan, 1.0])):
        result = TargetResult(float(k), np.array(pos), 2.0, "sole_object", False, 0, 1, None)
        ad.bridge.from_objects = lambda *a, r=result, **kw: BridgeOutput(r, None)
        det = ad.on_objects(SensorDetections(stamp=float(k), objects=()))
        assert not det.detected and det.stamp == float(k)
    assert sink.drops == [("perception/detection", "out_of_range")] * 2
    assert ad.outcomes["out_of_range"] == 2


# -- the node as a process -------------------------------------------------------------------


def test_the_node_reports_cloud_drops_and_a_future_stamp_does_not_block_later_clouds(tmp_path):
    from runtime.bus.router import open_router
    from runtime.bus.session import open_session
    from runtime.chaos.bench import read_counters
    from runtime.demo import DEPLOY, Ports, free_port, write_deployment
    from runtime.messages import decode, key_for
    from tests.node_process import node_process, wait_alive

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    deployment = write_deployment(tmp_path, Ports.pick())
    got: list[float] = []
    lock = threading.Lock()

    def on_det(sample) -> None:
        with lock:
            got.append(decode("perception/detection", sample.payload.to_bytes()).stamp)

    with (
        open_router(endpoint),
        node_process("perception", deployment, endpoint),
        open_session(DEPLOY / "zenoh" / "node.json5", connect=[endpoint]) as session,
    ):
        assert wait_alive(session, "ugv1", "perception"), "the perception node did not come up"
        session.declare_subscriber(key_for("ugv1", "perception/detection"), on_det)
        points = session.declare_publisher(key_for("ugv1", "sensor/points"))
        deadline = time.monotonic() + 10
        while not points.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.01)

        def dropped() -> dict[str, int]:
            drops = read_counters(session, "ugv1").get("perception", {}).get("dropped", {})
            return drops.get("sensor/points", {})

        # One at a time: the node's one-slot mailbox would skip a cloud put before it took the last.
        points.put(encode_cloud(9.9e9, drone(), seq=1))
        assert wait_for(lambda: dropped().get("future") == 1, timeout=10), dropped()
        points.put(b"garbage")
        assert wait_for(lambda: dropped().get("truncated") == 1, timeout=10), dropped()
        stamp = time.time()
        points.put(encode_cloud(stamp, drone(), seq=2))
        assert wait_for(lambda: bool(got), timeout=10), dropped()
        assert got == [pytest.approx(stamp)] and dropped() == {"future": 1, "truncated": 1}
