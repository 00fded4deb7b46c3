"""MAVLink bridge: the drone's own telemetry (pymavlink) in, target/truth out.

One target/truth per accepted GLOBAL_POSITION_INT (its local-frame position around the configured
origin), stamped with the autopilot's sample instant mapped onto our clock (the receive time goes
along as `received`). Every message dropped on the way (wrong system, absurd fixes, bad CRC, ...)
is counted twice: by reason in the node's drops document (diag/mavlink/drops, under the key
"mavlink"), and in the receiver's link counters, which go out on diag/mavlink/stats every
STATS_PERIOD_S whether fixes arrive or not: a link on which everything is refused (the likeliest
misconfiguration: the wrong system id) must be as visible as a working one. The channel is
optional: the tracker never needs it.
"""

from __future__ import annotations

import logging
from typing import Any

from pydantic import ValidationError

from runtime.drivers.mavlink.decode import TruthFix
from runtime.drivers.mavlink.link import LinkCounters, MavlinkParams, MavlinkReceiver
from runtime.messages import TargetTruth
from runtime.nodes import diag
from runtime.nodes.settings import NodeContext

log = logging.getLogger(__name__)

#: diag/mavlink/stats goes out this often (and once more on the way out).
STATS_PERIOD_S = 1.0
#: The drops document's key for what came in on the link and did not become a target/truth.
DROPS_KEY = "mavlink"
#: The bridge's own drop reason, beside the receiver's DROP_REASONS: an accepted fix that
#: TargetTruth refused. The decoder checks the payload's bounds first, so this is a bug of ours,
#: hence runtime.messages' reason for one.
REASON_INVALID = "invalid"


def truth_payload(fix: TruthFix) -> TargetTruth | None:
    """The target/truth of `fix`, or None when the payload refuses it (see REASON_INVALID)."""
    try:
        # stamp: the sample instant on our clock (the ground station matches truth to estimates by
        # it); received: when it arrived, so that the link's lag stays measurable downstream.
        return TargetTruth(stamp=fix.stamp, received=fix.received, x=fix.x, y=fix.y, z=fix.z)
    except ValidationError:
        return None


def stats_doc(counters: LinkCounters, published: int) -> dict[str, Any]:
    """The diag/mavlink/stats document: the link counters and the number of truths published."""
    return {**counters.as_dict(), "published": published}


def run(ctx: NodeContext) -> int:
    from runtime.bus.node import Node

    m = ctx.deployment.mavlink
    params = MavlinkParams(
        connection=m.connection, system_id=m.system_id, origin=m.origin, sources=["global_position_int"]
    )
    with (
        # The port first: one that cannot be opened fails before the node shows up on the bus.
        MavlinkReceiver.from_params(params) as rx,
        ctx.open_session() as session,
        Node("mavlink", ctx.vehicle_id, session) as node,
    ):
        # Drops counted in the node's report, not logged there: the receiver logs them per reason.
        # Attached before the loop, the first read: the receiver drops nothing before it reads.
        rx.on_drop = lambda reason, detail: node.count_drop(DROPS_KEY, reason, detail, log=False)
        pub = node.publisher("target/truth")
        published = 0
        stats = diag.PeriodicDoc(
            session,
            ctx.vehicle_id,
            "mavlink",
            "stats",
            lambda: stats_doc(rx.counters, published),
            period_s=STATS_PERIOD_S,
        )
        while not ctx.stop.is_set():
            for fix in rx.poll(timeout=0.2):
                msg = truth_payload(fix)
                if msg is None:
                    node.count_drop(
                        DROPS_KEY,
                        REASON_INVALID,
                        f"fix ({fix.x:.0f}, {fix.y:.0f}, {fix.z:.0f}) m: not a truth",
                    )
                    continue
                pub.put(msg)
                published += 1
            stats.tick()
        stats.put()
    return 0
