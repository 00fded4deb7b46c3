"""`ugv estop [--release]`: an operator's e-stop request, repeated until the vehicle confirms it.

The request is an `EstopRequest` on the vehicle's `operator/estop` key, which only the CAN driver
reads (runtime/nodes/can_driver.py; its rules: runtime/drivers/can/estop.py, docs/can.md "The
e-stop"). It is published every `REPEAT_S` until the vehicle's status confirms it, or until the
timeout: a put made before the session's routes are up is lost, and a release the ECU refuses
(the vehicle still braking) takes at the next request once the vehicle is at rest. Confirmed
means what the ECU says (vehicle/status: its UGV_Status frames as the CAN driver publishes them):
engaged once its `estop` fault is set, released once it is clear.

Who may publish: the router's access control decides (deploy/zenoh/vehicle-router.json5). On a
vehicle's router user `operator` may (from the ground station, with `ugv secrets`'
operator.credentials: a put on operator/estop and a subscription to vehicle/status, nothing
else), and so may the nodes' `vehicle`; the ground station's `groundstation` may not (read-only:
docs/deploy.md "Ground station access").
"""

from __future__ import annotations

import getpass
import re
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import zenoh

from runtime.bus.node import TypedPublisher
from runtime.messages import IDENT_PATTERN, EstopRequest, PayloadRejected, VehicleStatus, decode, key_for

__all__ = ["REPEAT_S", "EstopOutcome", "confirms", "default_operator", "request_estop"]

REPEAT_S = 0.2  # 5 requests a second: one lost put costs 0.2 s
Action = Literal["engage", "release"]


def confirms(action: Action, status: VehicleStatus) -> bool:
    """Whether the ECU's status shows the request done: latched for an engage, clear for a release."""
    latched = "estop" in status.faults
    return latched if action == "engage" else not latched


def default_operator() -> str:
    """The login name as an EstopRequest's `operator` (a registry-style identifier), else 'operator'."""
    try:
        name = getpass.getuser().lower()
    except (KeyError, OSError):  # no passwd entry, no LOGNAME
        return "operator"
    name = re.sub(r"[^a-z0-9_]", "_", name)[:32]
    return name if re.fullmatch(IDENT_PATTERN, name) else "operator"


@dataclass(frozen=True)
class EstopOutcome:
    """How a request went: confirmed by the ECU's status, or not within the timeout."""

    confirmed: bool
    requests: int  # EstopRequests published
    status: VehicleStatus | None  # the newest status seen (None: none came)
    waited_s: float


def request_estop(
    session: zenoh.Session,
    vehicle: str,
    action: Action,
    operator: str,
    *,
    timeout_s: float,
    stop: threading.Event,
    repeat_s: float = REPEAT_S,
    clock: Callable[[], float] = time.monotonic,
) -> EstopOutcome:
    """Publish the request every `repeat_s` (at least once) until the status confirms it, the
    timeout passes or `stop` is set."""
    done = threading.Event()
    newest: list[VehicleStatus] = []

    def on_status(sample: zenoh.Sample) -> None:
        try:
            status = decode("vehicle/status", sample.payload.to_bytes())
        except PayloadRejected:
            return
        assert isinstance(status, VehicleStatus)
        newest[:] = [status]
        if confirms(action, status):
            done.set()

    pub = TypedPublisher(session, key_for(vehicle, "operator/estop"), "operator/estop", EstopRequest)
    sub = session.declare_subscriber(key_for(vehicle, "vehicle/status"), on_status)
    start, requests = clock(), 0
    try:
        while True:
            pub.put(EstopRequest(stamp=time.time(), action=action, operator=operator))
            requests += 1
            left = timeout_s - (clock() - start)
            if done.wait(max(0.0, min(repeat_s, left))) or stop.is_set() or clock() - start >= timeout_s:
                break
    finally:
        sub.undeclare()
        pub.close()
    return EstopOutcome(done.is_set(), requests, newest[0] if newest else None, clock() - start)
