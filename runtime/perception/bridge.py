"""The bridge's core: one frame (a cloud or a detector's objects) -> the planar target or a miss.

`PerceptionBridge` chains the pieces (extrinsic -> detector -> selection) and keeps the
selector's memory; the node and the lockstep chain both call it, so the two modes agree.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import partial

import numpy as np

from runtime.estimator.base import Estimate
from runtime.geometry import Pose2D, TurntableMount, turntable_to_global
from runtime.messages import Detection3D
from runtime.perception.cloud import PointCloud
from runtime.perception.detections import object_candidates
from runtime.perception.detector import Candidates, DetectorConfig, find_candidates, warm_detector
from runtime.perception.target import Prediction, TargetResult, TargetSelector
from runtime.perception.transform import SensorExtrinsic, predicted_in_turntable


@dataclass(frozen=True)
class BridgeOutput:
    result: TargetResult
    candidates: Candidates | None  # cloud frames only


def prediction_from_estimate(
    estimate: Estimate | None, t_frame: float, pose: Pose2D, mount: TurntableMount
) -> Prediction | None:
    """The tracker's last estimate as the gate's centre for a frame at t_frame seen from pose."""
    if estimate is None or not estimate.valid:
        return None
    p = predicted_in_turntable(estimate.position, estimate.velocity, estimate.t, t_frame, pose, mount)
    cov = np.asarray(estimate.covariance, dtype=float)
    std = float(np.sqrt(max(np.linalg.eigvalsh(cov).max(), 0.0))) if np.isfinite(cov).all() else 0.0
    return Prediction(p, std)


class PerceptionBridge:
    def __init__(
        self,
        cfg: DetectorConfig,
        extrinsic: SensorExtrinsic | None = None,
        min_score: float = 0.0,
        mount: TurntableMount | None = None,
    ) -> None:
        """`mount`: where the turntable sits on the vehicle, to follow candidates in Sigma_G."""
        self.cfg = cfg
        self.min_score = min_score
        self.extrinsic = extrinsic or SensorExtrinsic()
        self.mount = mount or TurntableMount()
        self.selector = TargetSelector(cfg)
        warm_detector()

    def reset(self) -> None:
        self.selector.reset()

    def from_cloud(
        self,
        cloud: PointCloud,
        prediction: Prediction | None = None,
        pose: Pose2D | None = None,
        cue: np.ndarray | None = None,
    ) -> BridgeOutput:
        """`pose`: where the vehicle was (the re-acquisition follows candidates in Sigma_G; without
        one in Sigma_T, right for a vehicle at rest). `cue`: the drone's own position in Sigma_G,
        fresh (TargetSelector.select); used only with a pose, which puts the candidates there."""
        pts = self.extrinsic.to_turntable(cloud.points)
        cands = find_candidates(pts, self.cfg)
        to_fixed = None if pose is None else partial(turntable_to_global, pose=pose, mount=self.mount)
        cue = cue if pose is not None else None
        return BridgeOutput(
            self.selector.select(cloud.stamp, cands.centers, prediction, to_fixed=to_fixed, cue=cue), cands
        )

    def from_objects(
        self, stamp: float, objects: Sequence[Detection3D], prediction: Prediction | None = None
    ) -> BridgeOutput:
        centers = object_candidates(objects, self.cfg, self.extrinsic, self.min_score)
        return BridgeOutput(self.selector.select(stamp, centers, prediction, classified=True), None)
