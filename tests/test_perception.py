"""The lidar detection bridge: transforms, cloud decoding, detector, gating, loss, malformed input."""

from __future__ import annotations

import json
import math
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from runtime.geometry import Pose2D, TurntableMount, global_to_turntable
from runtime.messages import Detection3D, PayloadRejected, SensorDetections, decode
from runtime.nodes.settings import PerceptionSection
from runtime.perception.bridge import PerceptionBridge
from runtime.perception.cloud import HEADER, CloudRejected, decode_cloud, encode_cloud
from runtime.perception.detections import object_candidates
from runtime.perception.detector import DetectorConfig, find_candidates, voxel_clusters
from runtime.perception.pointcloud2 import decode_pointcloud2, encode_pointcloud2
from runtime.perception.target import Prediction, TargetSelector
from runtime.perception.transform import SensorExtrinsic, predicted_in_turntable
from runtime.scenario.model import load_scenario
from runtime.sim.lidar import make_schedule, mount_of
from runtime.sim.pointcloud import PointCloudSim
from runtime.sim.vehicle_script import ScriptedVehicle
from runtime.sim.world import make_world

CFG = DetectorConfig()
GROUND = CFG.ground_z_m


def blob(rng, centre, n=30, spread=0.1):
    return np.asarray(centre, dtype=np.float32) + spread * rng.uniform(-1, 1, (n, 3)).astype(np.float32)


def scene(rng, drone=(0.2, 0.1, 2.2), decoy=(1.5, 0.5, 2.7), n_ground=5000):
    ground = np.column_stack(
        [rng.uniform(-20, 20, (n_ground, 2)), GROUND + 0.03 * rng.standard_normal(n_ground)]
    ).astype(np.float32)
    pole = np.column_stack([np.full(300, 4.0), np.full(300, -3.0), np.linspace(GROUND, GROUND + 4, 300)])
    canopy = blob(rng, (-5.0, 4.0, 3.0), 800, 1.5)
    parts = [ground, pole.astype(np.float32), canopy, blob(rng, decoy)]
    if drone is not None:
        parts.append(blob(rng, drone))
    return np.vstack(parts).astype(np.float32)


# -- transforms ------------------------------------------------------------------------------


def test_extrinsic_rotates_then_translates():
    ext = SensorExtrinsic(x=0.1, z=0.2, yaw_deg=90.0)
    out = ext.to_turntable(np.array([[1.0, 0.0, 0.0]], dtype=np.float32))
    assert np.allclose(out, [[0.1, 1.0, 0.2]], atol=1e-6)
    pitched = SensorExtrinsic(pitch_deg=90.0).to_turntable(np.array([[1.0, 0.0, 0.0]], dtype=np.float32))
    assert np.allclose(pitched, [[0.0, 0.0, -1.0]], atol=1e-6)  # x forward pitched down by +90 deg about y
    pts = np.ones((4, 3), dtype=np.float32)
    assert SensorExtrinsic().to_turntable(pts) is pts  # identity: no copy of 40 000 rows


def test_prediction_is_carried_to_the_frame_and_seen_from_the_vehicle():
    pose, mount = Pose2D(1.0, 2.0, math.pi / 2), TurntableMount(0.3, 0.0, 0.0)
    p = predicted_in_turntable(np.array([1.0, 5.0]), np.array([0.0, 1.0]), 10.0, 10.5, pose, mount)
    # Target at (1, 5.5) in Sigma_G, vehicle at (1, 2) facing +y: 3.5 m ahead, minus the 0.3 m mount.
    assert np.allclose(p, [3.2, 0.0], atol=1e-9)
    assert np.allclose(global_to_turntable(np.array([1.0, 5.5]), pose, mount), p)


def test_objects_pass_score_size_and_band_then_the_extrinsic():
    objs = [
        Detection3D(x=1.0, y=0.0, z=2.0, score=0.9, size=0.4),
        Detection3D(x=2.0, y=0.0, z=2.0, score=0.1),  # low score
        Detection3D(x=3.0, y=0.0, z=2.0, score=0.9, size=3.0),  # a car-sized object
        Detection3D(x=4.0, y=0.0, z=-0.7, score=0.95),  # on the ground
    ]
    c = object_candidates(objs, CFG, SensorExtrinsic(yaw_deg=90.0), min_score=0.3)
    assert c.shape == (1, 3) and np.allclose(c[0], [0.0, 1.0, 2.0], atol=1e-6)


# -- the bus layout --------------------------------------------------------------------------


@pytest.mark.parametrize("with_intensity", [False, True])
def test_bus_layout_round_trip(with_intensity):
    rng = np.random.default_rng(0)
    pts = rng.standard_normal((100, 3)).astype(np.float32)
    inten = rng.uniform(0, 255, 100).astype(np.float32) if with_intensity else None
    data = encode_cloud(12.5, pts, inten, seq=7)
    assert len(data) == HEADER.size + 4 * (4 if with_intensity else 3) * 100
    cloud = decode_cloud(data)
    assert cloud.stamp == 12.5 and cloud.seq == 7 and np.array_equal(cloud.points, pts)
    assert (cloud.intensity is None) == (not with_intensity)


def _header(**kw):
    f = {"magic": b"UGVP", "version": 1, "cols": 3, "stamp": 1.0, "seq": 0, "n": 0} | kw
    return HEADER.pack(f["magic"], f["version"], f["cols"], 0, f["stamp"], f["seq"], f["n"], 0)


@pytest.mark.parametrize(
    ("data", "reason"),
    [
        (b"", "truncated"),
        (b"UGVP\x01", "truncated"),
        (_header(magic=b"XXXX"), "magic"),
        (_header(version=2), "version"),
        (_header(cols=5), "layout"),
        (_header(n=10) + b"\x00" * 100, "size"),  # 10 x 3 float32 is 120 bytes
        (_header(stamp=float("nan")), "stamp"),
        (_header(stamp=-1.0), "stamp"),
        (_header(n=10**7), "too_large"),
    ],
)
def test_malformed_bus_clouds_are_rejected_with_a_reason(data, reason):
    with pytest.raises(CloudRejected) as exc:
        decode_cloud(data)
    assert exc.value.reason == reason


def test_json_decode_refuses_the_binary_key():
    with pytest.raises(PayloadRejected) as exc:
        decode("sensor/points", encode_cloud(1.0, np.zeros((1, 3))))
    assert exc.value.reason == "not_json"


# -- ROS 2 PointCloud2 -----------------------------------------------------------------------


@pytest.mark.parametrize(
    "kw",
    [
        {},
        {"little_endian": False},  # big-endian CDR encapsulation
        {"data_big_endian": True},  # is_bigendian point data
        {"xyz_type": "f8"},  # float64 coordinates
        {"point_step": 32},  # padded points (x y z intensity + 16 bytes)
        {"row_padding": 12, "height": 4},  # organised cloud with padded rows
    ],
)
def test_pointcloud2_layouts(kw):
    rng = np.random.default_rng(1)
    pts = rng.standard_normal((40, 3)).astype(np.float32)
    inten = rng.uniform(0, 100, 40).astype(np.float32)
    cloud = decode_pointcloud2(encode_pointcloud2(1700000000.25, pts, inten, frame_id="rslidar", **kw))
    assert cloud.frame_id == "rslidar" and cloud.stamp == pytest.approx(1700000000.25)
    assert np.allclose(cloud.points, pts) and np.allclose(cloud.intensity, inten)


def test_pointcloud2_not_dense_keeps_nan_rows_for_the_detector():
    pts = np.array([[1.0, 2.0, 3.0], [np.nan, np.nan, np.nan], [0.5, 0.5, 2.0]], dtype=np.float32)
    cloud = decode_pointcloud2(encode_pointcloud2(5.0, pts, is_dense=False))
    assert np.isnan(cloud.points[1]).all() and np.allclose(cloud.points[[0, 2]], pts[[0, 2]])
    assert find_candidates(cloud.points, CFG).n_nonfinite == 1


def test_pointcloud2_matches_an_independent_serializer():
    """Messages serialized by rosbags (a ROS-free implementation of ROS 2 CDR) decode the same."""
    rosbags = pytest.importorskip("rosbags.typesys")
    ts = rosbags.get_typestore(rosbags.Stores.ROS2_HUMBLE)
    T = ts.types
    # An Ouster-like layout: intensity before x, padding, a uint16 ring field we do not read.
    fields = [
        T["sensor_msgs/msg/PointField"](name="intensity", offset=0, datatype=7, count=1),
        T["sensor_msgs/msg/PointField"](name="x", offset=4, datatype=7, count=1),
        T["sensor_msgs/msg/PointField"](name="y", offset=8, datatype=7, count=1),
        T["sensor_msgs/msg/PointField"](name="z", offset=12, datatype=7, count=1),
        T["sensor_msgs/msg/PointField"](name="ring", offset=16, datatype=4, count=1),
    ]
    rng = np.random.default_rng(2)
    pts = rng.standard_normal((25, 3)).astype(np.float32)
    rows = np.zeros(25, dtype=np.dtype({"names": ["i", "x", "y", "z", "ring"],
                                        "formats": ["<f4", "<f4", "<f4", "<f4", "<u2"],
                                        "offsets": [0, 4, 8, 12, 16], "itemsize": 24}))  # fmt: skip
    rows["x"], rows["y"], rows["z"], rows["i"], rows["ring"] = *pts.T, 7.0, 3
    header = T["std_msgs/msg/Header"](
        stamp=T["builtin_interfaces/msg/Time"](sec=42, nanosec=500_000_000), frame_id="os"
    )
    for little in (True, False):
        msg = T["sensor_msgs/msg/PointCloud2"](
            header=header, height=1, width=25, fields=fields, is_bigendian=False, point_step=24,
            row_step=600, data=rows.view(np.uint8).copy(), is_dense=True,
        )  # fmt: skip
        raw = bytes(ts.serialize_cdr(msg, "sensor_msgs/msg/PointCloud2", little_endian=little))
        cloud = decode_pointcloud2(raw)
        assert cloud.stamp == 42.5 and cloud.frame_id == "os"
        assert np.array_equal(cloud.points, pts) and np.all(cloud.intensity == 7.0)
    # And the other way: our encoder's bytes read back by the independent deserializer.
    ours = ts.deserialize_cdr(encode_pointcloud2(3.0, pts), "sensor_msgs/msg/PointCloud2")
    assert ours.width == 25 and ours.point_step == 12 and [f.name for f in ours.fields] == ["x", "y", "z"]


def test_malformed_pointcloud2_is_rejected():
    good = encode_pointcloud2(1.0, np.zeros((10, 3)))
    for data, reason in [
        (b"\x07\x07\x00\x00", "cdr"),
        (good[:40], "cdr"),
        (good[:-20] + good[-1:], "cdr"),  # data sequence shorter than it says
    ]:
        with pytest.raises(CloudRejected) as exc:
            decode_pointcloud2(data)
        assert exc.value.reason == reason
    no_z = bytearray(encode_pointcloud2(1.0, np.zeros((2, 3))))
    at = no_z.index(b"z\x00")
    no_z[at] = ord("q")  # rename field z
    with pytest.raises(CloudRejected) as exc:
        decode_pointcloud2(bytes(no_z))
    assert exc.value.reason == "layout"


def test_a_pointcloud2_point_step_beyond_any_layout_is_rejected():
    # From 2^31 bytes a point numpy's dtype raised its own ValueError ("integer won't fit into a
    # C int"), which escaped the bridge uncounted; an empty cloud reached it with any point_step.
    wide = encode_pointcloud2(1.0, np.zeros((2, 3)), point_step=5000)
    empty = encode_pointcloud2(1.0, np.zeros((0, 3)), point_step=5000)
    step = (5000).to_bytes(4, "little")
    assert empty.count(step) == 1  # the point_step field (row_step is 0)
    huge = empty.replace(step, (2**31).to_bytes(4, "little"))
    for data in (wide, empty, huge):
        with pytest.raises(CloudRejected) as exc:
            decode_pointcloud2(data)
        assert exc.value.reason == "layout" and "point_step" in exc.value.detail
    assert len(decode_pointcloud2(encode_pointcloud2(1.0, np.zeros((2, 3)), point_step=4096))) == 2


# -- clustering, selection, loss -------------------------------------------------------------


def test_voxel_clusters_split_separated_blobs_and_join_chains():
    rng = np.random.default_rng(3)
    a, b = blob(rng, (0, 0, 2)), blob(rng, (2, 0, 2))
    labels = voxel_clusters(np.vstack([a, b]), 0.3)
    assert len(set(labels[:30])) == 1 and len(set(labels[30:])) == 1 and labels[0] != labels[30]
    chain = np.column_stack([np.arange(0, 5, 0.2), np.zeros(25), np.full(25, 2.0)]).astype(np.float32)
    assert len(set(voxel_clusters(chain, 0.3))) == 1  # points 0.2 m apart: one cluster


def _cloud_strategy():
    # Few distinct cells on a small grid: touching, diagonal and separate cells all occur, and
    # negative indices (the keys' bias) too.
    cell = st.tuples(*(st.integers(-4, 4),) * 3)
    return st.lists(cell, min_size=1, max_size=60)


@settings(max_examples=300, deadline=None)
@given(cells=_cloud_strategy(), eps=st.sampled_from([0.01, 0.3, 1.7]), seed=st.integers(0, 2**16))
def test_voxel_clusters_equal_the_pairwise_components(cells, eps, seed):
    """Every 26-neighbourhood, numbered like scipy's components of the all-pairs graph."""
    from tests.voxel_reference import pairwise_voxel_clusters

    rng = np.random.default_rng(seed)
    base = np.asarray(cells, dtype=np.float64)
    # Points strictly inside their cells (a point on a cell's edge is floor's to decide, in both).
    pts = ((base + rng.uniform(0.05, 0.95, base.shape)) * eps).astype(np.float32)
    pts = np.vstack([pts, pts[rng.integers(0, len(pts), 5)]])  # repeated cells
    got = voxel_clusters(pts, eps)
    np.testing.assert_array_equal(got, pairwise_voxel_clusters(pts, eps))


def test_voxel_clusters_equal_the_searchsorted_reference_on_large_clouds():
    from tests.voxel_reference import searchsorted_voxel_clusters

    rng = np.random.default_rng(11)
    band = np.column_stack([rng.uniform(-40, 40, (60_000, 2)), rng.uniform(0.2, 14, 60_000)])
    for pts in (band.astype(np.float32), scene(rng, n_ground=20_000)):
        np.testing.assert_array_equal(voxel_clusters(pts, 0.3), searchsorted_voxel_clusters(pts, 0.3))


def test_clutter_and_decoy_do_not_capture_the_track():
    rng = np.random.default_rng(4)
    cands = find_candidates(scene(rng), CFG)
    # Drone and decoy are target-like; the pole (cut by the band floor) and the canopy are not.
    assert len(cands) == 2
    sel = TargetSelector(CFG)
    first = sel.select(1.0, cands.centers)  # acquisition: the one near the sensor
    assert first.reason == "acquired" and np.allclose(first.position, [0.2, 0.1], atol=0.05)
    # The drone hides for a frame; the decoy is 1.4 m from the prediction: outside the gate.
    hidden = find_candidates(scene(rng, drone=None), CFG)
    r = sel.select(1.1, hidden.centers, Prediction(np.array([0.2, 0.1]), 0.02))
    assert r.position is None and r.reason == "gated_out" and not r.lost
    back = sel.select(1.2, find_candidates(scene(rng), CFG).centers, Prediction(np.array([0.25, 0.1]), 0.02))
    assert back.reason == "tracked" and np.allclose(back.position, [0.2, 0.1], atol=0.05)


def test_losing_the_target_is_reported_and_reacquisition_needs_it_close():
    cfg = DetectorConfig(lost_after_frames=3)
    sel = TargetSelector(cfg)
    assert sel.select(0.0, np.array([[0.1, 0.0, 2.0]])).reason == "acquired"
    decoy = np.array([[1.8, 0.0, 2.5]])
    results = [sel.select(0.1 * k, decoy, Prediction(np.array([0.1, 0.0]))) for k in range(1, 5)]
    assert [r.lost for r in results] == [False, False, True, True]
    assert all(r.position is None for r in results)
    # Lost and no prediction (tracker silent): acquisition, which never takes the decoy 1.8 m out
    # (acquire_range_m 1.5 m); the drone, back near the sensor, is re-acquired.
    assert sel.select(0.5, decoy).reason == "not_acquired"
    r = sel.select(0.6, np.vstack([decoy, [[0.2, 0.1, 2.1]]]))
    assert r.reason == "acquired" and np.allclose(r.position, [0.2, 0.1])


def test_empty_cloud_is_an_explicit_miss():
    bridge = PerceptionBridge(CFG)
    for cloud in (
        decode_cloud(encode_cloud(3.0, np.zeros((0, 3)))),
        decode_pointcloud2(encode_pointcloud2(3.0, np.zeros((0, 3)))),
    ):
        out = bridge.from_cloud(cloud)
        assert out.result.position is None and out.result.reason == "no_candidate" and out.result.stamp == 3.0


def test_nan_points_are_dropped_and_counted():
    rng = np.random.default_rng(5)
    pts = scene(rng)
    pts[::7] = np.nan
    pts[1::7, 2] = np.inf
    c = find_candidates(pts, CFG)
    assert c.n_nonfinite == len(pts[::7]) + len(pts[1::7])
    assert np.any(np.hypot(*(c.centers[:, :2] - [0.2, 0.1]).T) < 0.05)


def test_malformed_payloads_are_counted_and_dropped_by_the_node_adapter():
    from runtime.nodes.perception import BridgeAdapter

    ad = BridgeAdapter(PerceptionSection(), clock=lambda: 10.5)  # the frames' clock: none is stale
    rng = np.random.default_rng(6)
    assert ad.on_cloud_bytes(b"garbage", "points") is None
    assert ad.on_cloud_bytes(b"\x00\x01\x00\x00\xff", "ros") is None
    good = ad.on_cloud_bytes(encode_cloud(10.0, scene(rng), seq=1), "points")
    assert good is not None and good.detected and good.stamp == 10.0
    assert ad.on_cloud_bytes(encode_cloud(9.0, scene(rng), seq=2), "points") is None  # older stamp
    assert ad.drops == {"points:truncated": 1, "ros:cdr": 1, "points:out_of_order": 1}
    miss = ad.on_objects(SensorDetections(stamp=10.1, objects=()))
    assert not miss.detected and miss.stamp == 10.1


# -- the simulator and the lockstep chain ----------------------------------------------------


@pytest.fixture(scope="module")
def short_paper():
    return load_scenario(None, {"duration_s": 8.0})


def test_simulated_clouds_follow_the_schedule(short_paper):
    sc, seed = short_paper, 3
    world, schedule = make_world(sc, seed), make_schedule(sc, seed)
    sim = PointCloudSim(sc, seed, world, schedule)
    veh, mount = ScriptedVehicle(world.nominal, sc.vehicle.lag_s), mount_of(sc.lidar)
    for k in range(len(schedule)):
        cloud = sim.frame(k, veh.odometry(float(schedule.t[k])).pose, mount)
        assert cloud.stamp == schedule.t[k] and len(cloud) == sc.lidar.points.points_per_frame
        assert (sim.last_target_returns > 0) <= bool(schedule.detected[k])  # dropped: no drone returns
    again = sim.frame(5, veh.odometry(float(schedule.t[5])).pose, mount)
    assert np.array_equal(again.points, sim.frame(5, veh.odometry(float(schedule.t[5])).pose, mount).points)


def test_bench_writes_the_contract_keys(tmp_path, short_paper):
    from runtime.bench import perception

    scen = tmp_path / "short.toml"
    from runtime.scenario.model import DEFAULT_SCENARIO

    scen.write_text(DEFAULT_SCENARIO.read_text().replace("duration_s = 36.0", "duration_s = 8.0"))
    perception.run(str(scen), None, 1, tmp_path)
    r = json.loads((tmp_path / "perception.json").read_text())
    assert set(r) == {"frames", "recall", "false_rate", "estimation_error_ratio", "cloud_ms"}
    assert set(r["cloud_ms"]) == {"p50", "p99"}
    assert r["frames"] > 60 and r["recall"] >= 0.95 and r["false_rate"] <= 0.02
    assert 0.8 < r["estimation_error_ratio"] < 1.3


def test_detector_time_on_40k_points():
    """A sanity bound on a shared machine: the bench reports p99 against the 20 ms target; this only
    catches a regression of the algorithm's order (a pairwise step would take seconds here)."""
    import time

    rng = np.random.default_rng(7)
    pts = np.vstack([scene(rng, n_ground=34_000), rng.uniform(-20, 20, (5000, 3)).astype(np.float32)])
    assert pts.shape[0] >= 40_000
    bridge = PerceptionBridge(CFG)
    times = []
    for k in range(15):
        t0 = time.perf_counter()
        bridge.from_cloud(decode_cloud(encode_cloud(float(k), pts)))
        times.append(time.perf_counter() - t0)
    assert np.median(times) < 0.060


def test_cloud_header_struct_is_32_bytes():
    assert HEADER.size == 32 and struct.calcsize("<4sBBHdQII") == 32


# -- robustness: whatever arrives, a clean rejection or a valid cloud ----------------------------


_GOOD_ROS = encode_pointcloud2(2.0, np.ones((6, 3)), np.ones(6), height=2)
_GOOD_BUS = encode_cloud(2.0, np.ones((6, 3)), np.ones(6))


@settings(max_examples=150, deadline=None)
@given(st.data())
def test_mutated_payloads_never_crash_the_decoders(data):
    for good, dec in ((_GOOD_ROS, decode_pointcloud2), (_GOOD_BUS, decode_cloud)):
        raw = bytearray(good)
        for _ in range(data.draw(st.integers(0, 4))):
            i = data.draw(st.integers(0, len(raw) - 1))
            raw[i] = data.draw(st.integers(0, 255))
        raw = raw[: data.draw(st.integers(0, len(raw)))]
        try:
            cloud = dec(bytes(raw))
        except CloudRejected:
            continue
        assert cloud.points.ndim == 2 and cloud.points.shape[1] == 3 and np.isfinite(cloud.stamp)
        find_candidates(cloud.points, CFG)  # and the detector takes whatever decoded


def test_node_adapter_and_lockstep_bridge_agree():
    """The node's adapter and the core the lockstep chain calls give the same frames."""
    from runtime.nodes.perception import BridgeAdapter

    rng = np.random.default_rng(8)
    clouds = [scene(rng, drone=(0.2 + 0.05 * k, 0.1, 2.2) if k % 4 else None) for k in range(12)]
    now = [0.0]  # the frames' clock, each frame 10 ms old on arrival
    ad = BridgeAdapter(PerceptionSection(), clock=lambda: now[0])
    core = PerceptionBridge(DetectorConfig())
    for k, pts in enumerate(clouds):
        now[0] = k + 0.01
        det = ad.on_cloud_bytes(encode_cloud(float(k), pts, seq=k), "points")
        res = core.from_cloud(decode_cloud(encode_cloud(float(k), pts))).result
        assert det is not None and det.detected == res.detected
        if res.detected:
            assert np.allclose([det.x, det.y], res.position)


def test_lockstep_chain_keeps_the_sensor_stamps(short_paper):
    from runtime.bench.estimation import build_estimators
    from runtime.sim.cloud_chain import CloudChain
    from runtime.sim.lockstep import run_estimation
    from runtime.tracker_config import load_tracker

    tracker = load_tracker(None)
    direct = run_estimation(short_paper, 2, build_estimators(short_paper, tracker, ["imm"]))
    chain = []

    def source(world, schedule):
        chain.append(CloudChain(short_paper, 2, world, schedule, CFG))
        return chain[0]

    clouds = run_estimation(short_paper, 2, build_estimators(short_paper, tracker, ["imm"]), source, "imm")
    assert np.array_equal(clouds.t, direct.t)  # the same frames at the same sensor stamps
    dropped = ~make_schedule(short_paper, 2).detected
    assert dropped.any() and not np.isfinite(clouds.detection[dropped, 0]).any()  # dropped stay dropped
    assert np.nanmean(np.hypot(*(clouds.estimates["imm"] - clouds.truth).T)) < 0.05


def test_bench_refuses_a_detector_ground_that_contradicts_the_scenario(tmp_path):
    from runtime.bench import perception
    from runtime.errors import ConfigError

    with pytest.raises(ConfigError, match="ground_z_m"):
        perception.run(None, None, 1, tmp_path, DetectorConfig(ground_z_m=-1.5))


def test_mailbox_serves_the_newest_cloud_and_counts_overruns():
    from runtime.nodes.perception import LatestMailbox

    box = LatestMailbox()
    assert box.take(0.01) is None
    assert box.put("a") is False and box.put("b") is True  # "a" never reached the detector
    assert box.take(0.01) == "b" and box.take(0.01) is None and box.overruns == 1


def test_a_sole_classified_object_is_taken_whatever_the_gate_says():
    # An external detector's objects are already the target: with one, a wrong prediction must not
    # gate it out (the soak's lock-out); with several, the gate still chooses (no decoy capture).
    far = Prediction(position=np.array([6.0, 0.0]), std_m=0.05)
    sel = TargetSelector(DetectorConfig())
    r = sel.select(0.0, np.array([[2.0, 0.5, 1.0]]), far, classified=True)
    assert r.reason == "sole_object" and np.allclose(r.position, [2.0, 0.5])
    # The same lone candidate from a cloud's clusters is gated as before.
    lone = TargetSelector(DetectorConfig()).select(0.0, np.array([[2.0, 0.5, 1.0]]), far)
    assert lone.reason == "gated_out"
    two = np.array([[2.0, 0.5, 1.0], [6.1, 0.0, 1.0]])
    r2 = sel.select(0.1, two, far, classified=True)
    assert r2.reason == "tracked" and np.allclose(r2.position, [6.1, 0.0])


def test_a_voxel_too_fine_for_the_cell_keys_is_a_config_error():
    from pydantic import ValidationError

    DetectorConfig(cluster_eps_m=0.01, max_range_m=500.0)  # 5e4 cells per axis: the keys hold 1e6
    with pytest.raises(ValidationError, match="cluster_eps_m"):
        DetectorConfig(cluster_eps_m=1e-5)


# -- a cluster's position: strays left out -------------------------------------------------------


def quadrotor(rng, centre, n=80, span=0.35, height=0.10):
    """n returns on a quadrotor's cross of arms (as runtime.sim.pointcloud draws them), float32."""
    arm = rng.integers(0, 4, n)
    along = rng.uniform(0.0, 0.5 * span, n)
    angle = math.pi / 4 + arm * (math.pi / 2)
    p = np.column_stack([along * np.cos(angle), along * np.sin(angle), rng.uniform(-0.5, 0.5, n) * height])
    return (p + np.asarray(centre)).astype(np.float32)


def old_centre(points):
    """The position before strays were left out: the mean of the centroid and the box centre."""
    p = np.asarray(points, dtype=np.float64)
    return 0.5 * (0.5 * (p.min(axis=0) + p.max(axis=0)) + p.sum(axis=0) / len(p))


def test_a_stray_return_joined_to_the_drone_does_not_move_its_position():
    """A spurious return in a voxel touching the drone's (the paper scenario's dust: 300 a frame)
    joins its cluster; the box reached out to it and the detection moved 0.05-0.18 m (in 2 % of
    the lockstep chain's frames), enough for the tracker to re-initialise (tests/test_points_reinit.py)."""
    rng = np.random.default_rng(21)
    drone = quadrotor(rng, (0.2, 0.1, 2.2))
    alone = find_candidates(drone, CFG)
    for offset in ([0.4, 0.3, 0.1], [-0.45, 0.0, -0.05], [0.0, -0.5, 0.0]):
        stray = np.array([[0.2, 0.1, 2.2]]) + np.array([offset])
        joined = find_candidates(np.vstack([drone, stray.astype(np.float32)]), CFG)
        assert len(joined) == 1 and joined.counts[0] == len(drone) + 1  # one cluster, the stray in it
        assert float(np.hypot(*(old_centre(np.vstack([drone, stray]))[:2] - alone.centers[0, :2]))) > 0.05
        assert float(np.hypot(*(joined.centers[0, :2] - alone.centers[0, :2]))) < 0.005
        assert joined.extents[0] > 0.4  # the shape tests still see every return


def test_a_cluster_without_strays_keeps_its_position_exactly():
    rng = np.random.default_rng(22)
    dense, sparse = quadrotor(rng, (0.2, 0.1, 2.2)), quadrotor(rng, (6.0, -3.0, 2.2), n=5)
    sparse[0, :2] += 0.3  # a far return of 5: too few to tell a stray from the target's own spread
    cands = find_candidates(np.vstack([dense, sparse]), CFG)
    assert len(cands) == 2
    got = sorted(map(tuple, cands.centers))
    want = sorted(map(tuple, (old_centre(dense), old_centre(sparse))))
    np.testing.assert_array_equal(got, want)  # bit for bit: the frames without a stray do not move


def test_strays_are_told_at_the_rate_the_test_promises():
    """Returns spread evenly (a target filling its silhouette): each end of each axis is taken for a
    stray with probability gap_p, whatever the number of returns; gap_p = 0 takes none."""
    from runtime.perception.detector import STRAY_MIN_RETURNS, stray_returns

    def told(pts, n, gap_p):
        starts = np.arange(len(pts) // n) * n
        lo, hi = np.minimum.reduceat(pts, starts, axis=0), np.maximum.reduceat(pts, starts, axis=0)
        return stray_returns(pts, starts, lo, hi, gap_p)

    rng = np.random.default_rng(23)
    clusters, gap_p = 20_000, 0.01
    for n in (STRAY_MIN_RETURNS, 30, 200):
        pts = rng.uniform([0.0, 0.0, 0.0], [0.25, 0.25, 0.1], (clusters * n, 3))
        expected = 4 * clusters * gap_p  # two ends of two axes (one return may be told twice: rare)
        assert 0.85 * expected < int(told(pts, n, gap_p).sum()) < 1.15 * expected, n
        assert not told(pts, n, 0.0).any()
    few = rng.uniform(0.0, 0.25, (STRAY_MIN_RETURNS - 1, 3))
    few[0, 0] = 10.0  # far out, but among too few returns to be judged
    assert not told(few, len(few), gap_p).any()
    # Two returns at one extreme: neither is told a stray, and no cluster is emptied
    two_valued = np.repeat([[0.0, 0.0, 0.0], [1.0, 1.0, 0.0]], STRAY_MIN_RETURNS, axis=0)
    assert not told(two_valued, len(two_valued), gap_p).any()
