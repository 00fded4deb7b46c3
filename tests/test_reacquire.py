"""Re-acquisition from clouds after a long loss: the one target-like candidate that moves like a
drone (runtime/perception/reacquire.py, TargetSelector)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from runtime.geometry import Pose2D, TurntableMount, global_to_turntable, turntable_to_global
from runtime.perception.bridge import PerceptionBridge
from runtime.perception.detector import DetectorConfig
from runtime.perception.reacquire import TRACK_GAP_S, MotionReacquirer
from runtime.perception.target import MAX_SPEED_MPS, Prediction, TargetSelector

DT = 0.1


def _reacquirer() -> MotionReacquirer:
    return MotionReacquirer(frames=10, motion_m=0.3, max_speed_mps=MAX_SPEED_MPS, max_gap_s=TRACK_GAP_S)


def _feed(r: MotionReacquirer, frames: list[np.ndarray]) -> list[int | None]:
    return [r.observe(k * DT, f) for k, f in enumerate(frames)]


def test_the_one_candidate_that_flies_on_is_taken_once_seen_through_the_window() -> None:
    static = np.array([3.0, 4.0])
    frames = [np.array([static, [8.0 + 1.0 * k * DT, 2.0]]) for k in range(15)]
    taken = _feed(_reacquirer(), frames)
    assert taken[:9] == [None] * 9  # not yet seen through 10 frames
    assert set(taken[9:]) == {1}  # the mover, never the static one


def test_static_jittering_or_flickering_candidates_are_never_taken() -> None:
    rng = np.random.default_rng(3)
    jitter = [np.array([[5.0, 5.0]]) + rng.normal(0.0, 0.25, (1, 2)) for _ in range(40)]
    assert _feed(_reacquirer(), jitter) == [None] * 40  # a canopy fragment's centroid jumps about
    still = [np.array([[5.0, 5.0]]) + rng.normal(0.0, 0.01, (1, 2)) for _ in range(40)]
    assert _feed(_reacquirer(), still) == [None] * 40
    # Flying on, but seen in 6 of every 10 frames: a flicker, not the drone.
    flicker = [np.array([[1.0 * k * DT, 0.0]]) if k % 5 in (0, 1, 2) else np.zeros((0, 2)) for k in range(40)]
    assert _feed(_reacquirer(), flicker) == [None] * 40


def test_two_movers_are_ambiguous_and_neither_is_taken() -> None:
    frames = [np.array([[1.0 * k * DT, 0.0], [0.0, 5.0 + 0.8 * k * DT]]) for k in range(30)]
    assert _feed(_reacquirer(), frames) == [None] * 30


def test_a_drone_missed_now_and_then_is_followed_through_its_dropouts_and_taken() -> None:
    """Missed in one frame of every five (seen in 8 of 10, MIN_FILL): its track lives through the
    gap (TRACK_GAP_S). Ended at its first miss, this drone was never taken."""
    static = np.array([3.0, 4.0])
    frames = [
        np.array([static]) if k % 5 == 4 else np.array([static, [8.0 + 1.0 * k * DT, 2.0]]) for k in range(40)
    ]
    taken = _feed(_reacquirer(), frames)
    assert taken[:10] == [None] * 10  # k = 9 is a miss: only from k = 10 seen in 8 of the last 10
    # From then on the drone whenever it is in the frame; a frame without it gives nothing.
    assert taken[10:] == [None if k % 5 == 4 else 1 for k in range(10, 40)]


def test_two_movers_stay_ambiguous_through_a_frame_that_misses_one() -> None:
    """The second mover missed in single frames: it is still a mover within the track gap, so the
    first is not "the one" then. Before, the first was taken from the second's first miss on."""
    frames = [
        np.array([[1.0 * k * DT, 0.0]] + ([] if k in (20, 26) else [[0.0, 5.0 + 0.8 * k * DT]]))
        for k in range(40)
    ]
    assert _feed(_reacquirer(), frames) == [None] * 40


@pytest.mark.parametrize("missed", [2, 3])
def test_a_burst_of_misses_within_the_track_gap_is_bridged_a_longer_one_ends_the_track(missed: int) -> None:
    """Seen from k = 0, missed in `missed` frames from k = 12: 2 (0.3 s between sightings, within
    TRACK_GAP_S) keep the track and it is taken at once; 3 (0.4 s) end it, and the new track must
    be followed through a whole window first."""
    frames = [
        np.zeros((0, 2)) if 12 <= k < 12 + missed else np.array([[1.0 * k * DT, 0.0]]) for k in range(40)
    ]
    taken = _feed(_reacquirer(), frames)
    back = 12 + missed
    assert taken[:12] == [None] * 9 + [0] * 3
    assert taken[back:] == ([0] * (40 - back) if missed == 2 else [None] * 9 + [0] * (40 - back - 9))


def _cfg(**kw) -> DetectorConfig:
    return DetectorConfig(**{"reacquire_after_frames": 30, **kw})


def _lost_then(sel: TargetSelector, frames: int, where, to_fixed=None) -> list[str]:
    """`frames` frames with one candidate at where(k) (Sigma_T, z 2 m), nothing acquired before."""
    out = []
    for k in range(frames):
        xy = where(k)
        out.append(sel.select(k * DT, np.array([[xy[0], xy[1], 2.0]]), None, to_fixed=to_fixed).reason)
    return out


def test_the_selector_reacquires_a_drone_far_off_only_after_the_wait() -> None:
    sel = TargetSelector(_cfg())
    reasons = _lost_then(sel, 40, lambda k: (6.0 + 1.0 * k * DT, 3.0))  # 6.7 m off: beyond acquisition
    assert reasons[:30] == ["not_acquired"] * 30
    assert reasons[30] == "reacquired"  # the 31st miss: seen through the window long before
    assert reasons[31:] == ["tracked"] * 9  # then the gate follows it
    assert not sel.lost


def test_after_a_reacquisition_the_target_is_followed_until_the_trackers_prediction_comes_to_it() -> None:
    """The tracker coasts on the old track for a few frames after the re-acquisition (its
    chi-square gate rejects the first detections): gated on that prediction, the drone was a miss
    again the next frame and taken once per wait (3.1 s)."""
    sel = TargetSelector(_cfg())
    stale = Prediction(np.array([-4.0, -4.0]), std_m=5.0)  # a gate of 2 m far from the drone
    drone = lambda k: np.array([6.0 + 1.0 * k * DT, 3.0])  # noqa: E731
    results = []
    for k in range(80):
        prediction = stale if k < 34 else Prediction(drone(k), 0.1)  # the tracker takes it at k = 34
        results.append(sel.select(k * DT, np.array([[*drone(k), 2.0]]), prediction))
    assert [r.reason for r in results[:31]] == ["gated_out"] * 30 + ["reacquired"]
    assert [r.reason for r in results[31:]] == ["tracked"] * 49
    # Gated on the selector's own memory (0.5 m + 0.1 s at 5 m/s) until then, on the prediction after.
    assert [r.gate_m for r in results[31:34]] == pytest.approx([1.0] * 3)
    assert [r.gate_m for r in results[34:]] == pytest.approx([0.5] * 46)


def test_after_a_reacquisition_the_deployed_estimator_is_fed_the_drone_at_once() -> None:
    """The selector in the loop with the deployment's own estimator (as the lockstep cloud chain
    and the distributed nodes chain them): the drone tracked, hidden 4 s while it turns off the
    path the estimate coasts on, then seen again 5 m and more from that. Before, 11 of the 80
    frames after it came back gave it to the estimator (one re-acquisition per 3.1 s wait until
    the estimator's rejections re-initialised it), now every frame from the re-acquisition on."""
    from runtime.estimator import make_estimator
    from runtime.estimator.base import LidarFrame, Odometry
    from runtime.perception.bridge import prediction_from_estimate
    from runtime.tracker_config import load_tracker

    tracker, mount, pose = load_tracker(), TurntableMount(0.3, 0.0, 0.0), Pose2D(0.0, 0.0, 0.0)
    params = tracker.pipeline_estimator_params("mpc")
    est = make_estimator(tracker.pipeline("mpc").estimator, params, mount, tracker.sensor.noise())
    sel, rng, previous, reasons = TargetSelector(_cfg()), np.random.default_rng(1), None, []
    for k in range(150):
        t = k * DT
        xy = np.array([0.5 + t, 0.0]) if t < 3.0 else np.array([3.5, t - 3.0])  # Sigma_G
        seen = global_to_turntable(xy, pose, mount) + rng.normal(0.0, 0.01, 2)
        centers = np.zeros((0, 3)) if 3.0 <= t < 7.0 else np.array([[*seen, 2.0]])
        r = sel.select(t, centers, prediction_from_estimate(previous, t, pose, mount))
        reasons.append(r.reason)
        previous = est.step(LidarFrame(t, r.position), Odometry(pose, 0.0, 0.0))
    back = reasons.index("reacquired")
    assert 70 < back < 90  # the drone back at k = 70; the wait was over long before
    assert reasons[back + 1 :] == ["tracked"] * (149 - back)


def test_no_reacquisition_when_off_or_from_a_detectors_objects() -> None:
    sel = TargetSelector(_cfg(reacquire_after_frames=0))
    assert "reacquired" not in _lost_then(sel, 60, lambda k: (6.0 + 1.0 * k * DT, 3.0))
    sel = TargetSelector(_cfg())
    centers = lambda k: np.array([[6.0 + k * DT, 3.0, 2.0], [0.0, 9.0 + k * DT, 2.0]])  # noqa: E731
    reasons = [sel.select(k * DT, centers(k), None, classified=True).reason for k in range(60)]
    assert "reacquired" not in reasons  # two classified objects: the gates choose, as before


def test_a_static_object_seen_from_a_moving_vehicle_stays_static_in_sigma_g() -> None:
    """The vehicle drives by a sign at 1 m/s: in Sigma_T the sign moves, in Sigma_G it does not."""
    mount, sign = TurntableMount(x=0.3), np.array([10.0, 4.0])
    poses = [Pose2D(1.0 * k * DT, 0.0, 0.0) for k in range(60)]
    seen = lambda k: global_to_turntable(sign, poses[k], mount)  # noqa: E731
    fixed = [lambda xy, p=p: turntable_to_global(xy, p, mount) for p in poses]
    sel = TargetSelector(_cfg())
    reasons = [
        sel.select(k * DT, np.array([[*seen(k), 2.0]]), None, to_fixed=fixed[k]).reason for k in range(60)
    ]
    assert "reacquired" not in reasons
    # Without the vehicle's pose the sign would have been taken for the drone.
    assert "reacquired" in _lost_then(TargetSelector(_cfg()), 60, seen)


@pytest.mark.parametrize("seed", [1, 3])
def test_simulated_clouds_a_drone_8_m_off_is_reacquired_and_followed(seed: int) -> None:
    """The paper scenario's clouds (ground, poles, trees, airborne noise; its decoy left out) seen
    from a vehicle parked 8 m beside the drone's start: nothing within the acquisition range, the
    drone flies off after its 2 s hover and is taken back, and only it."""
    from runtime.nodes.settings import load_deployment
    from runtime.scenario.model import load_scenario
    from runtime.sim.lidar import make_schedule, mount_of
    from runtime.sim.pointcloud import PointCloudSim
    from runtime.sim.world import make_world

    deploy = Path(__file__).resolve().parents[1] / "deploy"
    sc = load_scenario(deploy / "scenarios" / "paper.toml")
    points = sc.lidar.points.model_copy(update={"decoy": None})
    sc = sc.model_copy(update={"lidar": sc.lidar.model_copy(update={"points": points})})
    world, schedule = make_world(sc, seed), make_schedule(sc, seed)
    sim, mount = PointCloudSim(sc, seed, world, schedule), mount_of(sc.lidar)
    detector = load_deployment(deploy / "config" / "sim.toml").perception.detector
    bridge = PerceptionBridge(detector, mount=mount)
    pose, first, errors = Pose2D(2.0, -8.0, 0.0), None, []
    for k in range(100):  # 10 s
        cloud = sim.frame(k, pose, mount)
        r = bridge.from_cloud(cloud, None, pose).result
        if r.position is None:
            continue
        first = first or (r.reason, cloud.stamp - schedule.t[0])
        truth = global_to_turntable(np.asarray(world.drone_position(cloud.stamp))[:2], pose, mount)
        errors.append(float(np.hypot(*(r.position - truth))))
    assert first is not None and first[0] == "reacquired" and first[1] < 7.0, first
    assert max(errors) < 0.3, f"a detection {max(errors):.2f} m off the drone"
    assert len(errors) > 30  # followed from then on


# -- the drone's own position as a cue (reacquire_cue = "truth") -----------------------------------


def _hover_and_decoy(sel: TargetSelector, frames: int, cue=lambda k: None) -> list[str]:
    """A drone hovering 7 m off (Sigma_T = Sigma_G here) and a decoy flying by 4 m from it."""
    out = []
    for k in range(frames):
        centers = np.array([[7.0, 3.0, 2.0], [2.0 + 1.0 * k * DT, 6.0, 2.0]])
        out.append(sel.select(k * DT, centers, None, cue=cue(k)).reason)
    return out


def test_with_the_drones_position_a_hovering_drone_is_taken_not_the_decoy() -> None:
    """The motion rule takes the decoy flying by while the drone hovers (the documented limit);
    with the drone's own position (its telemetry, 0.4 m off) the drone is taken, once the wait is
    over, and the gate follows it."""
    assert _hover_and_decoy(TargetSelector(_cfg()), 40)[30] == "reacquired"  # the decoy: index 1
    sel = TargetSelector(_cfg(reacquire_cue="truth"))
    reasons = _hover_and_decoy(sel, 40, cue=lambda k: np.array([7.3, 3.3]))
    assert reasons[:30] == ["not_acquired"] * 30 and reasons[30] == "cued"
    assert reasons[31:] == ["tracked"] * 9
    assert sel._last is not None and np.allclose(sel._last, [7.0, 3.0])  # the drone, not the decoy


def test_a_cue_far_from_every_candidate_takes_none_of_them() -> None:
    """The drone says it is elsewhere (out of the lidar's sight): the decoy moving is not it."""
    sel = TargetSelector(_cfg(reacquire_cue="truth"))
    reasons = _hover_and_decoy(sel, 60, cue=lambda k: np.array([-5.0, -5.0]))
    assert set(reasons) == {"not_acquired"}


def test_without_a_fresh_cue_the_motion_rule_stands_and_a_cue_is_ignored_unless_asked_for() -> None:
    sel = TargetSelector(_cfg(reacquire_cue="truth"))
    assert _hover_and_decoy(sel, 40)[30] == "reacquired"  # no telemetry: the motion rule
    sel = TargetSelector(_cfg())  # reacquire_cue = "none"
    assert _hover_and_decoy(sel, 40, cue=lambda k: np.array([7.0, 3.0]))[30] == "reacquired"


@pytest.mark.parametrize("distance", [14.0, 20.0, 35.0])
def test_the_cue_takes_the_drone_wherever_the_lidar_sees_it(distance: float) -> None:
    """reacquire_range_m (15 m) keeps the motion rule off the far canopy's flickering fragments;
    the cue has its own radius for that. A drone hovering 20 m off, within the lidar's 40 m and
    0.22 m from its own reported position, was never taken: the cue looked only within 15 m."""
    cfg = _cfg(reacquire_cue="truth")
    assert cfg.reacquire_range_m < 20.0 and cfg.max_range_m > 35.0
    sel = TargetSelector(cfg)
    reasons = [
        sel.select(k * DT, np.array([[distance, 0.0, 2.0]]), None, cue=np.array([distance + 0.2, 0.1])).reason
        for k in range(40)
    ]
    assert reasons[:30] == ["not_acquired"] * 30 and reasons[30] == "cued"
    assert reasons[31:] == ["tracked"] * 9
    # Two candidates within the radius: the one nearest the cue, whichever is nearer the sensor.
    sel = TargetSelector(cfg)
    two = np.array([[distance - 0.6, 0.0, 2.0], [distance + 0.5, 0.3, 2.0]])
    for k in range(31):
        r = sel.select(k * DT, two, None, cue=np.array([distance + 0.2, 0.1]))
    assert r.reason == "cued" and r.position is not None and np.allclose(r.position, two[1, :2])


def test_the_node_gives_the_cue_only_when_asked_for_and_fresh() -> None:
    from runtime.messages import TargetTruth
    from runtime.nodes.perception import BridgeAdapter
    from runtime.nodes.settings import PerceptionSection

    truth = TargetTruth(stamp=100.0, x=7.0, y=3.0)
    off = BridgeAdapter(PerceptionSection())
    off.on_truth(truth)
    assert off._cue(100.0) is None  # reacquire_cue = "none" by default
    on = BridgeAdapter(PerceptionSection(detector=DetectorConfig(reacquire_cue="truth")))
    assert on._cue(100.0) is None  # nothing received yet
    on.on_truth(truth)
    assert np.allclose(on._cue(100.3), [7.0, 3.0]) and np.allclose(on._cue(99.6), [7.0, 3.0])
    assert on._cue(100.6) is None and on._cue(99.4) is None  # beyond reacquire_cue_max_age_s (0.5)


@pytest.mark.parametrize("seed", [1, 2, 4])
def test_simulated_clouds_with_the_decoy_the_cue_takes_the_drone(seed: int) -> None:
    """The paper scenario's clouds with its decoy, from a vehicle parked 8 m beside the drone's
    start: the motion rule takes the decoy back (1.4-1.6 m off the drone, docs/perception.md Known
    limits); with the drone's own position (here its true one) the drone. (Afterwards, without a
    tracker's prediction here, the selector's own gate may still pass to the decoy where it flies
    within it: the gate's limit, not the re-acquisition's.)"""
    from runtime.nodes.settings import load_deployment
    from runtime.scenario.model import load_scenario
    from runtime.sim.lidar import make_schedule, mount_of
    from runtime.sim.pointcloud import PointCloudSim
    from runtime.sim.world import make_world

    deploy = Path(__file__).resolve().parents[1] / "deploy"
    sc = load_scenario(deploy / "scenarios" / "paper.toml")
    assert sc.lidar.points.decoy is not None
    world, schedule = make_world(sc, seed), make_schedule(sc, seed)
    detector = load_deployment(deploy / "config" / "sim.toml").perception.detector
    pose = Pose2D(2.0, -8.0, 0.0)
    first = {}
    for cue in ("none", "truth"):
        sim, mount = PointCloudSim(sc, seed, world, schedule), mount_of(sc.lidar)
        bridge = PerceptionBridge(detector.model_copy(update={"reacquire_cue": cue}), mount=mount)
        for k in range(100):  # 10 s
            cloud = sim.frame(k, pose, mount)
            drone = np.asarray(world.drone_position(cloud.stamp))[:2]
            r = bridge.from_cloud(cloud, None, pose, drone).result
            if r.reason in ("reacquired", "cued"):
                assert r.position is not None
                error = float(np.hypot(*(r.position - global_to_turntable(drone, pose, mount))))
                first[cue] = (r.reason, error, cloud.stamp - schedule.t[0])
                break
    assert first["none"][0] == "reacquired" and first["none"][1] > 1.0, first  # the decoy
    assert first["truth"][0] == "cued" and first["truth"][1] < 0.3 and first["truth"][2] < 4.0, first
