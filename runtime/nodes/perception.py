"""Perception bridge: 3-D detections of the lidar's detector in, the planar target in Sigma_T out.

For every lidar frame it publishes exactly one perception/detection: the best-scoring object's
(x, y) in the turntable frame with the sensor's own stamp, or an explicit miss when the frame has
no object above `min_score`. Point clouds come with the perception issue.
"""

from __future__ import annotations

import time

from runtime.messages import Detection, SensorDetections
from runtime.nodes.settings import NodeContext


def to_detection(frame: SensorDetections, min_score: float) -> Detection:
    """The planar target of one frame: projection of the best object onto the turntable plane."""
    best = max((o for o in frame.objects if o.score >= min_score), key=lambda o: o.score, default=None)
    if best is None:
        return Detection.miss(frame.stamp)
    return Detection.hit(frame.stamp, best.x, best.y)


def run(ctx: NodeContext) -> int:
    from runtime.bus.node import Node

    min_score = ctx.deployment.perception.min_score
    with ctx.open_session() as session, Node("perception", ctx.vehicle_id, session) as node:
        pub = node.publisher("perception/detection")

        def on_frame(frame: SensorDetections) -> None:
            det = to_detection(frame, min_score)
            pub.put(det.model_copy(update={"sent": time.time()}))

        node.subscribe("sensor/detections", on_frame)
        ctx.stop.wait()
    return 0
