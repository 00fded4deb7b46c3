"""An external 3-D detector's objects -> candidates for the same selection as clouds.

Objects are in the sensor frame; the extrinsic brings them into Sigma_T. An object is target-like
when its score reaches `min_score` (the deployment's perception.min_score), its size (when given)
does not exceed `max_extent_m`, and it lies in the height band above the ground, like a cluster
of the cloud detector. Not the cloud's `max_range_m`: an external detector's object is taken at
its own range. Only where perception/detection cannot carry it (beyond +-MAX_RANGE_M in Sigma_T,
e.g. an object near Detection3D's own +-500 m moved by the extrinsic) is it no candidate, so that
the frame still gives a result (a miss) instead of a hit nobody can publish.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from runtime.messages import MAX_RANGE_M, Detection3D
from runtime.perception.detector import DetectorConfig
from runtime.perception.transform import SensorExtrinsic


def object_candidates(
    objects: Sequence[Detection3D],
    cfg: DetectorConfig,
    extrinsic: SensorExtrinsic | None = None,
    min_score: float = 0.0,
) -> np.ndarray:
    """(C, 3) Sigma_T positions of the target-like objects, best score first."""
    good = [o for o in objects if o.score >= min_score and (o.size is None or o.size <= cfg.max_extent_m)]
    good.sort(key=lambda o: -o.score)
    if not good:
        return np.zeros((0, 3))
    pts = np.array([(o.x, o.y, o.z) for o in good], dtype=np.float32)
    if extrinsic is not None:
        pts = extrinsic.to_turntable(pts)
    pts = pts.astype(float)
    z = pts[:, 2]
    band = (z >= cfg.ground_z_m + cfg.min_height_m) & (z <= cfg.ground_z_m + cfg.max_height_m)
    publishable = (np.abs(pts[:, :2]) <= MAX_RANGE_M).all(axis=1)
    return pts[band & publishable]
