"""MAVLink bridge: the drone's own telemetry (pymavlink) in, target/truth out.

One target/truth per accepted GLOBAL_POSITION_INT (its local-frame position around the configured
origin); rejected messages (wrong system, absurd fixes, bad CRC) are counted by the receiver and
reported on diag/mavlink/stats. The channel is optional: the tracker never needs it.
"""

from __future__ import annotations

from runtime.drivers.mavlink.link import MavlinkParams, MavlinkReceiver
from runtime.messages import TargetTruth
from runtime.nodes import diag
from runtime.nodes.settings import NodeContext


def run(ctx: NodeContext) -> int:
    from runtime.bus.node import Node

    m = ctx.deployment.mavlink
    params = MavlinkParams(
        connection=m.connection, system_id=m.system_id, origin=m.origin, sources=["global_position_int"]
    )
    with (
        MavlinkReceiver.from_params(params) as rx,
        ctx.open_session() as session,
        Node("mavlink", ctx.vehicle_id, session) as node,
    ):
        pub = node.publisher("target/truth")
        n = 0
        while not ctx.stop.is_set():
            for fix in rx.poll(timeout=0.2):
                pub.put(TargetTruth(stamp=fix.stamp, x=fix.x, y=fix.y, z=fix.z))
                n += 1
                if n % 10 == 0:
                    diag.put(session, ctx.vehicle_id, "mavlink", "stats", rx.counters.as_dict())
    return 0
