"""Perception bridge: 3-D detections or point clouds of the lidar in, the planar target in Sigma_T out.

For every lidar frame it publishes exactly one perception/detection with the sensor's own stamp:
the target's (x, y) in the turntable frame, or an explicit miss. Inputs (docs/perception.md):
- sensor/detections: an external 3-D detector's objects (JSON);
- sensor/points: binary clouds of the bus layout (runtime.perception.cloud);
- optionally `perception.ros_topic`: ROS 2 PointCloud2 in CDR from zenoh-bridge-ros2dds.
Candidates are gated against the tracker's target/estimate (carried to the frame's stamp and seen
from the latest vehicle/pose); a malformed cloud is counted per reason and dropped (no frame is
published: not even its stamp can be trusted); losing the target is logged when it happens.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from collections.abc import Callable
from typing import Any

import numpy as np

from runtime.estimator.base import Estimate
from runtime.geometry import Pose2D
from runtime.messages import (
    Detection,
    PayloadRejected,
    SensorDetections,
    StampGuard,
    TargetEstimate,
    VehiclePose,
)
from runtime.nodes.settings import NodeContext, PerceptionSection, mount_of
from runtime.perception.bridge import BridgeOutput, PerceptionBridge, prediction_from_estimate
from runtime.perception.cloud import KEY as POINTS_KEY
from runtime.perception.cloud import PointCloud, decode_cloud
from runtime.perception.pointcloud2 import decode_pointcloud2
from runtime.perception.target import Prediction

log = logging.getLogger(__name__)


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
    """The node's state around the core: the latest estimate and pose, drop counts, loss events.

    Thread-safe: zenoh calls each subscription from its own thread; one lock serialises frames.
    """

    def __init__(self, section: PerceptionSection, clock: Callable[[], float] = time.time) -> None:
        self.section = section
        self.bridge = PerceptionBridge(section.detector, section.extrinsic, section.min_score)
        self.mount = mount_of(section)
        self.clock = clock
        self.lock = threading.Lock()
        self.estimate: TargetEstimate | None = None
        self.pose: VehiclePose | None = None
        self.drops: Counter[str] = Counter()
        self.outcomes: Counter[str] = Counter()
        self.losses = 0
        self._was_lost = False
        self._guards = {k: StampGuard(key=k) for k in ("points", "ros")}

    def on_estimate(self, msg: TargetEstimate) -> None:
        with self.lock:
            self.estimate = msg

    def on_pose(self, msg: VehiclePose) -> None:
        with self.lock:
            self.pose = msg

    def _prediction(self, stamp: float) -> Prediction | None:
        est, pose = self.estimate, self.pose
        if est is None or pose is None or stamp - est.stamp > self.section.estimate_max_age_s:
            return None
        vel = np.array([est.vx, est.vy]) if est.vx is not None and est.vy is not None else None
        e = Estimate(est.stamp, np.array([est.x, est.y]), np.array(est.covariance), vel)
        return prediction_from_estimate(e, stamp, Pose2D(pose.x, pose.y, pose.heading), self.mount)

    def _finish(self, out: BridgeOutput) -> Detection:
        self.outcomes[out.result.reason] += 1
        if out.result.lost and not self._was_lost:
            self.losses += 1
            log.warning("target lost: %d frames without it (%s)", out.result.misses, out.result.reason)
        elif self._was_lost and not out.result.lost:
            log.info("target re-acquired")
        self._was_lost = out.result.lost
        return as_detection(out)

    def on_objects(self, frame: SensorDetections) -> Detection:
        with self.lock:
            return self._finish(
                self.bridge.from_objects(frame.stamp, frame.objects, self._prediction(frame.stamp))
            )

    def on_cloud_bytes(self, data: bytes, kind: str) -> Detection | None:
        """A raw cloud ('points': the bus layout, 'ros': PointCloud2) -> detection; None if dropped."""
        try:
            cloud: PointCloud = decode_cloud(data) if kind == "points" else decode_pointcloud2(data)
            with self.lock:
                self._guards[kind].check(cloud.stamp, cloud.seq if kind == "points" else None)
                return self._finish(self.bridge.from_cloud(cloud, self._prediction(cloud.stamp)))
        except PayloadRejected as exc:
            with self.lock:
                self.drops[f"{kind}:{exc.reason}"] += 1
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


def run(ctx: NodeContext) -> int:
    import zenoh

    from runtime.bus.node import Node, RateLimitedLog
    from runtime.launch.cpu_latency import held_request
    from runtime.messages import key_for

    section = ctx.deployment.perception
    adapter = BridgeAdapter(section)
    rate_log = RateLimitedLog(log)
    with (
        ctx.open_session() as session,
        Node("perception", ctx.vehicle_id, session) as node,
        # Idle CPUs kept out of deep idle states while the hot path runs: a frame's code would
        # otherwise run cold on every CPU it wakes (runtime/launch/cpu_latency.py).
        held_request(ctx.deployment.cpu_latency),
    ):
        pub = node.publisher("perception/detection")

        def publish(det: Detection | None) -> None:
            if det is not None:
                pub.put(det, sent=time.time())

        mailbox = LatestMailbox()

        def raw(kind: str) -> Callable[[Any], None]:
            def on_sample(sample: zenoh.Sample) -> None:
                try:  # zenoh's callback thread: nothing may escape, and nothing slow runs here
                    if mailbox.put((sample.payload.to_bytes(), kind)):
                        rate_log.warning(
                            "overrun", f"perception: fell behind, skipped clouds: {mailbox.overruns}"
                        )
                except Exception as exc:
                    adapter.drops[f"{kind}:invalid"] += 1
                    rate_log.warning(kind, f"perception: cloud failed: {exc!r}", exc_info=True)

            return on_sample

        def detect_loop() -> None:
            while not ctx.stop.is_set():
                item = mailbox.take(0.2)
                if item is None:
                    continue
                data, kind = item
                try:
                    before = sum(adapter.drops.values())
                    publish(adapter.on_cloud_bytes(data, kind))
                    if sum(adapter.drops.values()) > before:
                        rate_log.warning(kind, f"perception: dropped a cloud; drops {dict(adapter.drops)}")
                except Exception as exc:
                    adapter.drops[f"{kind}:invalid"] += 1
                    rate_log.warning(kind, f"perception: cloud failed: {exc!r}", exc_info=True)

        worker = threading.Thread(target=detect_loop, name="detector", daemon=True)
        worker.start()
        node.subscribe("sensor/detections", lambda f: publish(adapter.on_objects(f)))
        node.subscribe("target/estimate", adapter.on_estimate)
        node.subscribe("vehicle/pose", adapter.on_pose)
        subs = [session.declare_subscriber(key_for(ctx.vehicle_id, POINTS_KEY), raw("points"))]
        if section.ros_topic:
            subs.append(session.declare_subscriber(section.ros_topic, raw("ros")))
        ctx.stop.wait()
        for s in subs:
            s.undeclare()
        worker.join(timeout=2.0)
        log.info(
            "perception: outcomes %s, losses %d, drops %s, overruns %d",
            dict(adapter.outcomes),
            adapter.losses,
            dict(adapter.drops),
            mailbox.overruns,
        )
    return 0
