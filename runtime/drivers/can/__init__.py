"""CAN: the UGV frames (DBC + cantools), the driver over any python-can bus, the simulated bus.

- ``codec``: pure encode/decode of deploy/can/ugv.dbc with rolling counter and CRC-8 checksum;
  typed, counted rejections.
- ``bus``: ``BusConfig`` and ``open_bus`` (socketcan on a vehicle, socketcand on the bench).
- ``driver``: ``CanDriver`` (controller end) and ``EcuCanDriver`` (vehicle end).
- ``limits``: the vehicle's limits at the last hop (pure): ``CommandLimits``, ``CommandLimiter``.
- ``estop``: the CAN driver's copy of the ECU's e-stop latch and the operator key's rules (pure).
- ``simbus``: the simulated bus, a socketcand-protocol server (``python -m runtime.drivers.can.simbus``).

See docs/can.md.
"""

from runtime.drivers.can.bus import BusConfig, CanFilter, open_bus, sim_bus_config
from runtime.drivers.can.codec import (
    DEFAULT_DBC,
    CanCodec,
    CommandFrame,
    Fault,
    Frame,
    FrameReceiver,
    FrameRejectedError,
    Mode,
    Received,
    Rejected,
    RejectReason,
    StatusFrame,
)
from runtime.drivers.can.driver import CanDriver, EcuCanDriver, frame_from_message, message_from_frame

__all__ = [
    "DEFAULT_DBC",
    "BusConfig",
    "CanCodec",
    "CanDriver",
    "CanFilter",
    "CommandFrame",
    "EcuCanDriver",
    "Fault",
    "Frame",
    "FrameReceiver",
    "FrameRejectedError",
    "Mode",
    "Received",
    "RejectReason",
    "Rejected",
    "StatusFrame",
    "frame_from_message",
    "message_from_frame",
    "open_bus",
    "sim_bus_config",
]
