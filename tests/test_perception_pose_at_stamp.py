"""The perception node places each frame with the vehicle's pose at the frame's own stamp.

A vehicle on a circle (1 m/s, 0.5 rad/s), its poses at 50 Hz; a target static in Sigma_G, 15 m
off. Placed with the newest pose held instead, a cloud 25 ms older than it put the target 0.18 m
wrong in Sigma_G (the re-acquisition's tracks, the cue) and the gate's centre as far off in
Sigma_T; 100 ms of late poses put the gate's centre 0.71 m off and the drone was gated out.
Pure: fake clocks, the bridge's own core behind a spy that records what it is handed.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from runtime.geometry import Pose2D, global_to_turntable, turntable_to_global
from runtime.messages import Detection3D, SensorDetections, TargetEstimate, VehiclePose
from runtime.nodes.perception import BridgeAdapter
from runtime.nodes.settings import PerceptionSection, mount_of
from runtime.perception.cloud import encode_cloud

T0, SPEED, YAW_RATE = 1000.0, 1.0, 0.5  # s, m/s, rad/s: a circle of radius 2 m
POSE_DT = 0.02  # 50 Hz
MOUNT = mount_of(PerceptionSection())
TARGET_T = np.array([12.0, 9.0])  # 15 m ahead-left of the turntable at the frame's stamp


def true_pose(t: float) -> Pose2D:
    a = YAW_RATE * (t - T0)
    r = SPEED / YAW_RATE
    return Pose2D(r * math.sin(a), r * (1 - math.cos(a)), math.remainder(a, math.tau))


def pose_msg(t: float, seq: int, stamp: float | None = None) -> VehiclePose:
    """The pose at true time t, stamped `stamp` (default t: a clock that did not step)."""
    p = true_pose(t)
    return VehiclePose(
        stamp=t if stamp is None else stamp,
        seq=seq,
        x=p.x,
        y=p.y,
        heading=p.heading,
        speed=SPEED,
        steering=0.1,
        yaw_rate=YAW_RATE,
    )


class Bench:
    """An adapter on fake clocks (wall = mono + offset), and what its bridge was handed."""

    def __init__(self) -> None:
        self.mono = 0.0
        self.offset = T0  # the wall clock minus the monotonic one; a step changes it
        self.ad = BridgeAdapter(
            PerceptionSection(), clock=lambda: self.mono + self.offset, mono=lambda: self.mono
        )
        self.seen: list[tuple[object, Pose2D | None]] = []
        bridge = self.ad.bridge
        cloud_core, objects_core = bridge.from_cloud, bridge.from_objects

        def from_cloud(cloud, prediction=None, pose=None, cue=None):
            self.seen.append((prediction, pose))
            return cloud_core(cloud, prediction, pose, cue)

        def from_objects(stamp, objects, prediction=None):
            self.seen.append((prediction, None))
            return objects_core(stamp, objects, prediction)

        bridge.from_cloud, bridge.from_objects = from_cloud, from_objects

    def at(self, wall: float) -> None:
        """Advance both clocks to this wall time (no step)."""
        self.mono = wall - self.offset

    def poses(self, start: float, stop: float, seq0: int = 0) -> float:
        """Poses at 50 Hz over [start, stop], each received 1 ms after its stamp; the newest stamp."""
        t = start
        for k in range(round((stop - start) / POSE_DT) + 1):
            t = start + k * POSE_DT
            self.at(t + 0.001)
            self.ad.on_pose(pose_msg(t, seq0 + k))
        return t

    def estimate_at(self, stamp: float, target_g: np.ndarray) -> None:
        """The tracker's estimate: the target where it is, at the frame's stamp."""
        x, y = float(target_g[0]), float(target_g[1])
        cov = ((0.01, 0.0), (0.0, 0.01))
        self.ad.on_estimate(
            TargetEstimate(stamp=stamp, x=x, y=y, vx=0.0, vy=0.0, covariance=cov, status="updated")
        )

    def cloud(self, stamp: float, target_t: np.ndarray, seq: int = 1):
        rng = np.random.default_rng(seq)
        pts = np.array([*target_t, 2.2]) + 0.1 * rng.uniform(-1, 1, (30, 3))
        return self.ad.on_cloud_bytes(encode_cloud(stamp, pts.astype(np.float32), seq=seq), "points")


def target_at(stamp: float) -> tuple[np.ndarray, np.ndarray]:
    """The target in Sigma_G, and in Sigma_T from the vehicle's true pose at `stamp`."""
    g = turntable_to_global(TARGET_T, true_pose(stamp), MOUNT)
    return g, global_to_turntable(g, true_pose(stamp), MOUNT)


def errors(pose: Pose2D, prediction, target_g: np.ndarray, target_t: np.ndarray) -> tuple[float, float]:
    """The Sigma_T target placed in Sigma_G with the pose handed over, and the gate's centre, off by (m)."""
    world = float(np.linalg.norm(turntable_to_global(target_t, pose, MOUNT) - target_g))
    gate = float(np.linalg.norm(np.asarray(prediction.position) - target_t))
    return world, gate


def placed_cloud(b: Bench, stamp: float, target_g: np.ndarray, target_t: np.ndarray):
    """A cloud of the target at `stamp` through the adapter: its detection, and how far off (m) the
    pose handed to the bridge put the target in Sigma_G and the gate's centre (`errors`)."""
    det = b.cloud(stamp, target_t)
    prediction, pose = b.seen[-1]
    assert pose is not None and prediction is not None
    return (det, *errors(pose, prediction, target_g, target_t))


@pytest.mark.parametrize("age_s", [0.001, 0.010, 0.025])
def test_a_cloud_between_poses_is_placed_with_the_pose_at_its_stamp(age_s: float) -> None:
    """The old adapter: 0.007 / 0.071 / 0.177 m in Sigma_G and at the gate (the newest pose)."""
    b = Bench()
    newest = b.poses(T0, T0 + 0.2)
    stamp = newest - age_s
    g, t = target_at(stamp)
    b.estimate_at(stamp, g)
    b.at(newest + 0.005)
    det, world, gate = placed_cloud(b, stamp, g, t)
    assert world < 1e-4 and gate < 1e-4  # the chord of 20 ms on the circle: ~25 um
    assert det is not None and det.detected and det.stamp == stamp
    assert not b.ad.unplaced


def test_external_detections_are_gated_from_the_pose_at_their_stamp() -> None:
    """Two objects (the gates choose among several): the gate's centre from the pose at the frame's
    stamp, 25 ms before the newest pose (the old adapter: 0.177 m off)."""
    b = Bench()
    newest = b.poses(T0, T0 + 0.2)
    stamp = newest - 0.025
    g, t = target_at(stamp)
    b.estimate_at(stamp, g)
    b.at(newest + 0.005)
    objects = tuple(
        Detection3D(x=float(x), y=float(y), z=2.2, score=0.9) for x, y in (t, t + np.array([3.0, -2.0]))
    )
    det = b.ad.on_objects(SensorDetections(stamp=stamp, objects=objects))
    prediction, _ = b.seen[-1]
    assert prediction is not None
    assert float(np.linalg.norm(np.asarray(prediction.position) - t)) < 1e-4
    assert det.detected and math.hypot(det.x - t[0], det.y - t[1]) < 1e-3


def test_a_cloud_past_the_newest_pose_is_dead_reckoned_within_the_bound() -> None:
    """Poses 100 ms late (a loaded hop): dead-reckoned at the last speed and yaw rate. The old
    adapter saw the estimate from the newest pose, 0.71 m off, and gated the drone out."""
    b = Bench()
    newest = b.poses(T0, T0 + 0.2)
    stamp = newest + 0.1
    g, t = target_at(stamp)
    b.estimate_at(stamp, g)
    b.at(stamp + 0.005)
    det, world, gate = placed_cloud(b, stamp, g, t)
    assert world < 1e-3 and gate < 1e-3  # constant speed and yaw rate: the midpoint rule's error
    assert det is not None and det.detected and det.stamp == stamp


def _unplaced(b: Bench, stamp: float, near: bool = True):
    """A cloud at `stamp` no pose places: the target near the sensor (acquired without a gate)."""
    b.estimate_at(stamp, np.zeros(2))
    return b.cloud(stamp, np.array([0.4, 0.2]) if near else TARGET_T)


def test_a_frame_before_any_pose_is_detected_in_sigma_t_and_counted() -> None:
    b = Bench()
    b.at(T0 + 0.005)
    det = _unplaced(b, T0)
    assert b.seen[-1] == (None, None)  # no gate on the estimate, no Sigma_G
    assert det is not None and det.detected  # acquired in Sigma_T, as before the first pose
    assert b.ad.unplaced == {"no_pose": 1}


def test_a_frame_past_the_bound_is_not_placed_with_a_stale_pose() -> None:
    """The poses stopped 0.4 s ago (beyond control.pose_timeout_s, 0.3 s): the old adapter placed
    the frame with the last one, 0.4 s of a turn away."""
    b = Bench()
    newest = b.poses(T0, T0 + 0.2)
    b.at(newest + 0.405)
    det = _unplaced(b, newest + 0.4)
    assert b.seen[-1] == (None, None)
    assert det is not None and det.detected and det.stamp == newest + 0.4
    assert b.ad.unplaced == {"past_newest_pose": 1}


def test_a_frame_older_than_every_pose_held_is_not_placed() -> None:
    """A cloud 1.5 s old (a stall; within sensor_max_age_s, 2 s) before the 64 poses held (1.26 s)."""
    b = Bench()
    newest = b.poses(T0, T0 + 2.0)
    b.at(newest + 0.005)
    det = _unplaced(b, newest - 1.5)
    assert b.seen[-1] == (None, None)
    assert det is not None and det.detected
    assert b.ad.unplaced == {"older_than_poses": 1}


def test_a_frame_in_a_gap_of_the_poses_is_not_placed() -> None:
    """Poses at T0..T0+0.2 and from T0+1.0: a cloud at T0+0.6 is 0.4 s from both."""
    b = Bench()
    b.poses(T0, T0 + 0.2)
    newest = b.poses(T0 + 1.0, T0 + 1.1, seq0=100)
    b.at(newest + 0.005)
    det = _unplaced(b, T0 + 0.6)
    assert b.seen[-1] == (None, None)
    assert det is not None and det.detected
    assert b.ad.unplaced == {"pose_gap": 1}


def test_the_poses_held_move_with_a_step_of_the_wall_clock() -> None:
    """The machine's wall clock steps back 0.15 s (NTP) while poses come: the poses held move onto
    the new clock (WallClockWatch, PoseHistory.shift). Kept on the old one, the new clock's poses
    fell among them and the frame was placed between a pose of each (0.15 s of the turn apart);
    the old adapter used the newest pose (0.106 m off at 15 ms)."""
    b = Bench()
    b.poses(T0, T0 + 0.3)
    b.offset -= 0.15  # the step: the wall clock reads 0.15 s less for the same monotonic time
    seq, newest = 100, 0.0
    for k in range(1, 6):  # true time T0 + 0.32 .. T0 + 0.40, stamped on the new clock
        t = T0 + 0.3 + k * POSE_DT
        newest = t - 0.15
        b.at(newest + 0.001)
        b.ad.on_pose(pose_msg(t, seq + k, stamp=newest))
    stamp = newest - 0.015  # on the new clock; true time stamp + 0.15
    g = turntable_to_global(TARGET_T, true_pose(stamp + 0.15), MOUNT)
    t_t = global_to_turntable(g, true_pose(stamp + 0.15), MOUNT)
    b.estimate_at(stamp, g)
    b.at(newest + 0.005)
    det, world, gate = placed_cloud(b, stamp, g, t_t)
    assert world < 1e-4 and gate < 1e-4
    assert det is not None and det.detected


@pytest.mark.parametrize("step", [0.5, 1.5])
def test_a_cloud_in_flight_across_a_large_step_forward_is_placed_on_its_own_clock(step: float) -> None:
    """A cloud stamped just before the machine's clock stepped forward by 0.5 or 1.5 s, processed
    after it: the poses held moved with the step, and placed at its stamp the cloud fell among the
    poses of 0.5 s before (3.5 m wrong in Sigma_G, 15 m off in the turn), or at 1.5 s before every
    pose held (not placed at all). The perception node has no StampStep: the stamp's bounds place it
    (`WallClockWatch.lag_of`) whatever the step's size."""
    b = Bench()
    newest = b.poses(T0 - 1.2, T0 + 0.2)  # a full history, 1.26 s
    stamp = newest - 0.005  # the cloud's instant, before the step
    g, t = target_at(stamp)
    b.estimate_at(stamp, g)
    b.offset += step  # the wall clock steps forward at true time newest + 0.002
    b.at(newest + step + 0.02 + 0.001)
    b.ad.on_pose(pose_msg(newest + 0.02, 500, stamp=newest + step + 0.02))  # on the new clock
    b.at(newest + step + 0.025)
    det, world, gate = placed_cloud(b, stamp, g, t)
    assert world < 1e-3 and gate < 1e-3
    assert det is not None and det.detected
    assert not b.ad.unplaced
