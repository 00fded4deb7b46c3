"""Perception bridge: 3-D detections or point clouds of the lidar in, the planar target in Sigma_T out.

For every lidar frame it publishes exactly one perception/detection with the sensor's own stamp:
the target's (x, y) in the turntable frame, or an explicit miss. Inputs (docs/perception.md):
- sensor/detections: an external 3-D detector's objects (JSON);
- sensor/points: binary clouds of the bus layout (runtime.perception.cloud);
- optionally `perception.ros_topic`: ROS 2 PointCloud2 in CDR from zenoh-bridge-ros2dds.
Each frame is placed with the vehicle's pose at the frame's own stamp, as the tracker places its
detections (runtime/nodes/pose_history.py): the tracker's target/estimate, carried to that stamp,
is the gate's centre seen from there, and the re-acquisition follows the candidates in Sigma_G
with it. A frame no pose within `control.pose_timeout_s` brackets or precedes is still detected,
in Sigma_T alone, as before the first pose (`BridgeAdapter.place`). A malformed cloud, or one
stamped in the future or out of order, is counted per reason in the node's drops report
(diag/perception/drops, under the key it came on) and dropped (no frame is published: not even its
stamp can be trusted); losing the target is logged when it happens. The frame counters (outcomes,
losses, the mailbox's overruns, frames no pose placed) go out on diag/perception/stats every
STATS_PERIOD_S and once more on the way out (`stats_doc`), for the ground station.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import Counter
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np
from pydantic import ValidationError

from runtime.estimator.base import Estimate
from runtime.geometry import Pose2D
from runtime.messages import (
    Detection,
    PayloadRejected,
    SensorDetections,
    StampGuard,
    TargetEstimate,
    TargetTruth,
    VehiclePose,
)
from runtime.nodes import diag
from runtime.nodes.pose_history import POSE_MAX_FUTURE_S, FramePlacer
from runtime.nodes.settings import ControlSection, NodeContext, PerceptionSection, mount_of
from runtime.nodes.stamp_step import MIN_WALL_STEP_S, Arrival, read_clocks
from runtime.perception.bridge import BridgeOutput, PerceptionBridge, prediction_from_estimate
from runtime.perception.cloud import KEY as POINTS_KEY
from runtime.perception.cloud import MAX_CLOUD_BYTES, PointCloud, decode_cloud
from runtime.perception.pointcloud2 import MAX_POINTCLOUD2_BYTES, decode_pointcloud2
from runtime.perception.target import Prediction

if TYPE_CHECKING:
    from runtime.bus.node import RateLimitedLog

log = logging.getLogger(__name__)

DETECTION_KEY = "perception/detection"
#: diag/perception/stats goes out this often (and once more on the way out).
STATS_PERIOD_S = 1.0
# The largest payload of each cloud kind: checked on zenoh's length before the payload is copied.
MAX_BYTES = {"points": MAX_CLOUD_BYTES, "ros": MAX_POINTCLOUD2_BYTES}
# Where a drop is counted: (key, reason, message), e.g. Node.count_drop.
DropSink = Callable[[str, str, str], None]
# How far from a frame's stamp the nearest pose may be (control.pose_timeout_s, which the node
# passes): the tracker's bound for placing the same frame, so the two agree on which frames have one.
POSE_MAX_AGE_S: float = ControlSection.model_fields["pose_timeout_s"].default


def to_detection(frame: SensorDetections, min_score: float) -> Detection:
    """The planar target of one frame without gating: the best-scoring object (kept for tools)."""
    best = max((o for o in frame.objects if o.score >= min_score), key=lambda o: o.score, default=None)
    if best is None:
        return Detection.miss(frame.stamp)
    return Detection.hit(frame.stamp, best.x, best.y)


def as_detection(out: BridgeOutput) -> Detection:
    r = out.result
    if r.position is None:
        return Detection.miss(r.stamp)
    return Detection.hit(r.stamp, float(r.position[0]), float(r.position[1]))


class BridgeAdapter:
    """The node's state around the core: the latest estimate, the poses, drop counts, loss events.

    Thread-safe: zenoh calls each subscription from its own thread; one lock serialises frames.
    `clock` is the stamps' timebase (the future check, as the bus's StampGuard on sensor/detections);
    `mono` the monotonic clock beside it, which tells a step of that clock (the poses held move with
    it; a fake `clock` fed poses needs its own); `pose_max_age_s` bounds a frame's placement
    (`place`). `on_drop` also counts each drop where the node reports them (Node.count_drop):
    clouds arrive on raw zenoh subscribers, which the node's own drop counting never sees. `drops`
    keeps "kind:reason" counts for the shutdown log and for tools without a node; `outcomes` the
    frames by result, `losses` the target's losses, `unplaced` the frames no pose placed, by reason
    (`place`): the node publishes these three (`counts`, `stats_doc`).
    """

    def __init__(
        self,
        section: PerceptionSection,
        clock: Callable[[], float] = time.time,
        on_drop: DropSink | None = None,
        *,
        mono: Callable[[], float] = time.monotonic,
        pose_max_age_s: float = POSE_MAX_AGE_S,
    ) -> None:
        self.section = section
        self.mount = mount_of(section)
        self.bridge = PerceptionBridge(section.detector, section.extrinsic, section.min_score, self.mount)
        self.clock = clock
        self.mono = mono
        self.pose_max_age_s = pose_max_age_s
        self.lock = threading.Lock()
        # Drops have their own lock: zenoh's callback thread counts an oversized cloud without
        # waiting for the frame the detector thread holds `lock` for. Order: lock, then this.
        self._drops_lock = threading.Lock()
        self.estimate: TargetEstimate | None = None
        # The poses held, following this machine's wall clock when it steps (as the tracker's).
        self.placer = FramePlacer(pose_max_age_s)
        self.clock_steps = 0  # steps of this machine's wall clock the poses held followed
        self.small_clock_steps = 0  # of which under MIN_WALL_STEP_S
        self.unplaced: Counter[str] = Counter()
        self.truth: TargetTruth | None = None  # the drone's own position (reacquire_cue = "truth")
        self.drops: Counter[str] = Counter()
        self.outcomes: Counter[str] = Counter()
        self.losses = 0
        self._was_lost = False
        self.on_drop = on_drop
        # The key each kind arrives on, which its drops are counted under in the drops report.
        self.keys = {"points": POINTS_KEY, "ros": section.ros_topic or "pointcloud2"}
        # The same future limit as sensor/detections (StampGuard's default, Node.subscribe's): a
        # far-future stamp accepted once would make every later genuine cloud look out of order.
        self._guards = {k: StampGuard(section.sensor_max_age_s, key=key) for k, key in self.keys.items()}

    def counts(self) -> dict[str, Any]:
        """The frame counters as they stand, cumulative: `lock` is held only to copy them (a frame
        holds it for its whole detection, and the counts must not hold a frame up)."""
        with self.lock:
            outcomes, unplaced, losses = dict(self.outcomes), dict(self.unplaced), self.losses
        frames = sum(outcomes.values())
        return {"frames": frames, "outcomes": outcomes, "losses": losses, "unplaced": unplaced}

    def on_estimate(self, msg: TargetEstimate) -> None:
        with self.lock:
            self.estimate = msg

    def on_pose(self, msg: VehiclePose) -> None:
        with self.lock:
            self.placer.add(msg, self._arrival())

    def _arrival(self) -> Arrival:
        """Both clocks now (`read_clocks`: a read preempted between the two is no step), the poses
        held followed onto them."""
        now = read_clocks(self.mono, self.clock)
        self._log_step(self.placer.follow_clock(now))
        return now

    def _log_step(self, step: float) -> None:
        """A step of this machine's wall clock the poses held followed: each from MIN_WALL_STEP_S,
        the smaller ones at the 1st, 10th, 100th and every 1000th, as the tracker logs its."""
        if not step:
            return
        self.clock_steps += 1
        small = abs(step) < MIN_WALL_STEP_S
        self.small_clock_steps += small
        if not small or diag.logged_at(self.small_clock_steps):
            log.info(
                "perception: the wall clock stepped by %+.3f s (%d so far, %d of them under %g s): "
                "the poses held moved with it",
                step, self.clock_steps, self.small_clock_steps, MIN_WALL_STEP_S,
            )  # fmt: skip

    def place(self, stamp: float) -> Pose2D | None:
        """The vehicle's pose at a frame's stamp (the caller holds `lock`): interpolated between
        the two poses around it, or dead-reckoned past the newest (runtime/nodes/pose_history.py),
        within `pose_max_age_s` of the nearest pose. Why: with the newest pose as it was, 1-25 ms
        after the frame, a target 15 m off was 0.18 m wrong in Sigma_G in a 0.5 rad/s turn (the
        gate's centre, the re-acquisition's tracks; tests/test_perception_pose_at_stamp.py), and
        with poses 0.1 s late the gate's centre was 0.7 m off and the drone gated out.

        None when no pose places it, counted in `unplaced` by reason: `no_pose` (none received
        yet), `older_than_poses` (before the oldest held: stalled longer than the history's 64
        poses), `past_newest_pose` (the poses stopped, or late by more than the bound),
        `pose_gap` (two poses around it, both farther than the bound). The frame is still
        detected, in Sigma_T alone, as before the first pose: no gate on the tracker's estimate
        (it cannot be seen from the vehicle), the selector's own gate instead, re-acquisition in
        Sigma_T, no cue. Its Sigma_T position needs no pose; a wrong one would only mislead the
        gate. The tracker places the detection by the same rule on the same poses (or drops it,
        no_pose), and poses missing beyond the bound stop the vehicle (the controller's pose
        watchdog): for a vehicle at rest Sigma_T is as good as Sigma_G."""
        placed = self.placer.place(stamp, self._arrival())
        if placed is not None:
            s = placed[1]
            return Pose2D(s.x, s.y, s.heading)
        reason = self._why_unplaced(stamp)
        self.unplaced[reason] += 1
        n = self.unplaced[reason]
        if diag.logged_at(n):
            log.warning(
                "perception: frame at %.3f placed without a pose (%s, none within %.3f s); %d so far",
                stamp, reason, self.pose_max_age_s, n,
            )  # fmt: skip
        return None

    def _why_unplaced(self, stamp: float) -> str:
        """Which side of the poses held the stamp is (`place`'s reasons), from their span: no
        second query of the poses (non-finite: older_than_poses, as PoseHistory.at answers)."""
        span = self.placer.poses.span()
        if span is None:
            return "no_pose"
        oldest, newest = span
        if not math.isfinite(stamp) or stamp < oldest:
            return "older_than_poses"
        return "past_newest_pose" if stamp >= newest else "pose_gap"

    def on_truth(self, msg: TargetTruth) -> None:
        with self.lock:
            self.truth = msg

    def _cue(self, stamp: float) -> np.ndarray | None:
        """The drone's own position for the re-acquisition, if the config asks for it and it is
        fresh at the frame's stamp (either side: the telemetry and the lidar run apart)."""
        truth, cfg = self.truth, self.section.detector
        if cfg.reacquire_cue != "truth" or truth is None:
            return None
        if not abs(stamp - truth.stamp) <= cfg.reacquire_cue_max_age_s:
            return None
        return np.array([truth.x, truth.y])

    def _prediction(self, stamp: float, pose: Pose2D | None) -> Prediction | None:
        """The tracker's estimate carried to the frame's stamp, seen from the vehicle's pose there."""
        est = self.estimate
        if est is None or pose is None or stamp - est.stamp > self.section.estimate_max_age_s:
            return None
        vel = np.array([est.vx, est.vy]) if est.vx is not None and est.vy is not None else None
        e = Estimate(est.stamp, np.array([est.x, est.y]), np.array(est.covariance), vel)
        return prediction_from_estimate(e, stamp, pose, self.mount)

    def _count(self, kind: str, key: str, reason: str, detail: str) -> None:
        with self._drops_lock:
            self.drops[f"{kind}:{reason}"] += 1
        if self.on_drop is not None:
            self.on_drop(key, reason, f"{key}: {reason}: {detail}")

    def drop(self, kind: str, reason: str, detail: str) -> None:
        """Count one dropped cloud of `kind` ('points', 'ros') under `reason` (a fixed set)."""
        self._count(kind, self.keys[kind], reason, detail)

    def admit_size(self, kind: str, size: int) -> bool:
        """False (and a too_large drop) for a cloud larger than its kind's limit: checked on the
        payload's length, before anything copies it."""
        limit = MAX_BYTES[kind]
        if size <= limit:
            return True
        self.drop(kind, "too_large", f"{size} bytes > {limit}")
        return False

    def _finish(self, out: BridgeOutput) -> Detection:
        r = out.result
        try:
            det = as_detection(out)
        except ValidationError as exc:
            # A position perception/detection cannot carry (not finite, beyond +-MAX_RANGE_M). The
            # core keeps candidates within max_range_m <= MAX_RANGE_M, so this is a last defence:
            # a frame always gives a result, here an explicit miss, and the hit is counted.
            self._count("detection", DETECTION_KEY, "out_of_range", f"{r.position}: {exc.errors()[0]['msg']}")
            self.outcomes["out_of_range"] += 1
            return Detection.miss(r.stamp)
        self.outcomes[out.result.reason] += 1
        if out.result.lost and not self._was_lost:
            self.losses += 1
            log.warning("target lost: %d frames without it (%s)", out.result.misses, out.result.reason)
        elif self._was_lost and not out.result.lost:
            log.info("target re-acquired (%s)", out.result.reason)
        self._was_lost = out.result.lost
        return det

    def on_objects(self, frame: SensorDetections) -> Detection:
        with self.lock:
            pose = self.place(frame.stamp)
            return self._finish(
                self.bridge.from_objects(frame.stamp, frame.objects, self._prediction(frame.stamp, pose))
            )

    def on_cloud_bytes(self, data: bytes, kind: str) -> Detection | None:
        """A raw cloud ('points': the bus layout, 'ros': PointCloud2) -> detection; None if dropped."""
        try:
            cloud: PointCloud = decode_cloud(data) if kind == "points" else decode_pointcloud2(data)
            with self.lock:
                seq = cloud.seq if kind == "points" else None
                self._guards[kind].check(cloud.stamp, seq, now=self.clock())
                pose = self.place(cloud.stamp)
                out = self.bridge.from_cloud(
                    cloud, self._prediction(cloud.stamp, pose), pose, self._cue(cloud.stamp)
                )
                return self._finish(out)
        except PayloadRejected as exc:
            self.drop(kind, exc.reason, exc.detail)
            return None


class LatestMailbox:
    """One slot between zenoh's callback and the detector thread: a newer cloud replaces a waiting one.

    When the detector falls behind (a loaded machine), queued clouds would reach the tracker later
    and later; instead the older frame is dropped (counted as an overrun) and the newest is served.
    """

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._item: Any = None
        self.overruns = 0  # clouds replaced before the detector took them

    def put(self, item: Any) -> bool:
        """Leave `item`; True if it replaced one that was never taken."""
        with self._cond:
            replaced = self._item is not None
            self.overruns += replaced
            self._item = item
            self._cond.notify()
            return replaced

    def take(self, timeout: float) -> Any:
        """The waiting item (None after `timeout` s without one)."""
        with self._cond:
            if self._item is None:
                self._cond.wait(timeout)
            item, self._item = self._item, None
            return item


def stats_doc(adapter: BridgeAdapter, mailbox: LatestMailbox) -> dict[str, Any]:
    """The diag/perception/stats document, cumulative since the node started: `frames` (each gave
    one perception/detection), `outcomes` (frames by the selector's reason, and `out_of_range`),
    `losses` (times the target was lost), `overruns` (clouds the detector never took: it fell
    behind) and `unplaced` (frames no pose placed, by reason: `BridgeAdapter.place`). Dropped
    payloads are not here: they are in the node's drops document (diag/perception/drops)."""
    return {**adapter.counts(), "overruns": mailbox.overruns}


def cloud_callback(
    adapter: BridgeAdapter, mailbox: LatestMailbox, kind: str, rate_log: RateLimitedLog
) -> Callable[[Any], None]:
    """The raw subscriber's callback of one cloud kind: size check, copy, into the mailbox."""

    def on_sample(sample: Any) -> None:
        try:  # zenoh's callback thread: nothing may escape, and nothing slow runs here
            # len() of a ZBytes copies nothing (zenoh-python 1.x): a huge cloud is refused
            # before to_bytes() copies it, as the bus's Subscription does for JSON payloads.
            if not adapter.admit_size(kind, len(sample.payload)):
                return
            if mailbox.put((sample.payload.to_bytes(), kind)):
                rate_log.warning("overrun", f"perception: fell behind, skipped clouds: {mailbox.overruns}")
        except Exception as exc:
            adapter.drop(kind, "invalid", repr(exc))
            rate_log.warning(f"{kind}:invalid", f"perception: cloud failed: {exc!r}", exc_info=True)

    return on_sample


def run(ctx: NodeContext) -> int:
    from runtime.bus.node import Node, RateLimitedLog
    from runtime.launch.cpu_latency import held_request
    from runtime.messages import key_for

    section = ctx.deployment.perception
    rate_log = RateLimitedLog(log)
    with (
        ctx.open_session() as session,
        Node("perception", ctx.vehicle_id, session) as node,
        # Idle CPUs kept out of deep idle states while the hot path runs: a frame's code would
        # otherwise run cold on every CPU it wakes (runtime/launch/cpu_latency.py).
        held_request(ctx.deployment.cpu_latency),
    ):
        # Cloud drops go to the node's drops report (it logs them, rate-limited per key).
        adapter = BridgeAdapter(
            section, on_drop=node.count_drop, pose_max_age_s=ctx.deployment.control.pose_timeout_s
        )
        pub = node.publisher(DETECTION_KEY)

        def publish(det: Detection | None) -> None:
            if det is not None:
                pub.put(det, sent=time.time())

        mailbox = LatestMailbox()

        def detect_loop() -> None:
            while not ctx.stop.is_set():
                item = mailbox.take(0.2)
                if item is None:
                    continue
                data, kind = item
                try:
                    publish(adapter.on_cloud_bytes(data, kind))
                except Exception as exc:  # a bug of ours: counted, and its traceback logged
                    adapter.drop(kind, "invalid", repr(exc))
                    rate_log.warning(f"{kind}:invalid", f"perception: cloud failed: {exc!r}", exc_info=True)

        worker = threading.Thread(target=detect_loop, name="detector", daemon=True)
        worker.start()
        node.subscribe(
            "sensor/detections", lambda f: publish(adapter.on_objects(f)), max_age_s=section.sensor_max_age_s
        )
        node.subscribe("target/estimate", adapter.on_estimate)
        # As the tracker's and the controller's: a pose glitched ahead would freeze the gating's.
        node.subscribe("vehicle/pose", adapter.on_pose, max_future_s=POSE_MAX_FUTURE_S)
        if section.detector.reacquire_cue == "truth":  # the drone's telemetry, for a re-acquisition
            node.subscribe("target/truth", adapter.on_truth)
        subs = [
            session.declare_subscriber(
                key_for(ctx.vehicle_id, POINTS_KEY), cloud_callback(adapter, mailbox, "points", rate_log)
            )
        ]
        if section.ros_topic:
            subs.append(
                session.declare_subscriber(
                    section.ros_topic, cloud_callback(adapter, mailbox, "ros", rate_log)
                )
            )
        stats = diag.PeriodicDoc(
            session,
            ctx.vehicle_id,
            "perception",
            "stats",
            lambda: stats_doc(adapter, mailbox),
            period_s=STATS_PERIOD_S,
        )
        stats.until(ctx.stop)
        for s in subs:
            s.undeclare()
        worker.join(timeout=2.0)
        final = stats.put()  # after the detector's last frame: the run's own counts
        log.info(
            "perception: outcomes %s, losses %d, drops %s, overruns %d, placed without a pose %s",
            final["outcomes"],
            final["losses"],
            dict(adapter.drops),
            final["overruns"],
            final["unplaced"],
        )
    return 0
