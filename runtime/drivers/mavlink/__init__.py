"""MAVLink driver: the drone's own telemetry as ground truth (DESIGN.md, "MAVLink"; docs/mavlink.md).

`decode` is pure (messages -> Sigma_G, validation, counters); `link` owns the pymavlink
connection. pymavlink itself is imported only when a connection is opened.
"""

from runtime.drivers.mavlink.decode import (
    SIM_ORIGIN,
    FixSource,
    GeodeticOrigin,
    HeartbeatState,
    Rejection,
    RejectReason,
    TruthCounters,
    TruthDecoder,
    TruthFix,
    decode_global_position_int,
    decode_local_position_ned,
)
from runtime.drivers.mavlink.link import LinkCounters, MavlinkParams, MavlinkReceiver, open_connection

__all__ = [
    "SIM_ORIGIN",
    "FixSource",
    "GeodeticOrigin",
    "HeartbeatState",
    "LinkCounters",
    "MavlinkParams",
    "MavlinkReceiver",
    "RejectReason",
    "Rejection",
    "TruthCounters",
    "TruthDecoder",
    "TruthFix",
    "decode_global_position_int",
    "decode_local_position_ned",
    "open_connection",
]
