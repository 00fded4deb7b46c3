"""The lockstep chain from point clouds: simulated cloud -> perception bridge -> the estimators.

A `FrameSource` for `run_estimation`: frame i is simulated as a cloud from the vehicle's true pose,
the bridge (the same core as the distributed perception node) finds the target, gated against the
gating estimator's last estimate seen from the vehicle's measured pose, and the estimators get the
resulting LidarFrame with the sensor's own stamp. Every frame's outcome is kept for the bench.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from runtime.estimator.base import Estimate, LidarFrame, Odometry
from runtime.geometry import Pose2D, global_to_turntable
from runtime.perception.bridge import PerceptionBridge, prediction_from_estimate
from runtime.perception.detector import DetectorConfig
from runtime.scenario.model import Scenario
from runtime.sim.lidar import LidarSchedule, mount_of
from runtime.sim.pointcloud import PointCloudSim
from runtime.sim.world import World


@dataclass
class ChainRecord:
    """Per frame: what was there, and what the bridge said."""

    present: list[bool] = field(default_factory=list)  # the drone returned points in this frame
    truth: list[np.ndarray] = field(default_factory=list)  # (2,) true drone position in Sigma_T
    detected: list[np.ndarray | None] = field(default_factory=list)  # (2,) the bridge's output
    reasons: list[str] = field(default_factory=list)
    lost: list[bool] = field(default_factory=list)
    detector_s: list[float] = field(default_factory=list)  # time of the bridge per cloud
    n_points: list[int] = field(default_factory=list)


class CloudChain:
    def __init__(
        self, scenario: Scenario, seed: int, world: World, schedule: LidarSchedule, cfg: DetectorConfig
    ) -> None:
        self.sim = PointCloudSim(scenario, seed, world, schedule)
        self.mount = mount_of(scenario.lidar)
        self.bridge = PerceptionBridge(cfg, mount=self.mount)
        self.record = ChainRecord()

    def frame(
        self, i: int, truth_xy: np.ndarray, true_pose: Pose2D, odom: Odometry, previous: Estimate | None
    ) -> LidarFrame:
        cloud = self.sim.frame(i, true_pose, self.mount)
        prediction = prediction_from_estimate(previous, cloud.stamp, odom.pose, self.mount)
        t0 = time.perf_counter()
        # The drone's own position for a cued re-acquisition (reacquire_cue = "truth"), as the
        # node takes it from target/truth: here the truth itself (the selector ignores it otherwise).
        out = self.bridge.from_cloud(cloud, prediction, odom.pose, np.asarray(truth_xy, dtype=float))
        dt = time.perf_counter() - t0
        r = self.record
        r.present.append(self.sim.last_target_returns > 0)
        r.truth.append(global_to_turntable(truth_xy, true_pose, self.mount))
        r.detected.append(out.result.position)
        r.reasons.append(out.result.reason)
        r.lost.append(out.result.lost)
        r.detector_s.append(dt)
        r.n_points.append(len(cloud))
        return LidarFrame(cloud.stamp, out.result.position)
