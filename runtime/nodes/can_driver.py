"""CAN driver node: control/command out as UGV_Command frames, UGV_Status frames in as vehicle/status.

Same code on socketcan (a vehicle's can0, or vcan0) and on the simulated bus: only the [can.bus]
section of the deployment differs. A command is sent the moment it arrives (no extra wait). If
commands stop for longer than `control.command_timeout_s`, the driver itself sends Standby frames
with speed 0 (a second watchdog in front of the ECU's own timeout).
"""

from __future__ import annotations

import logging
import threading
import time

from runtime.drivers.can.bus import open_bus
from runtime.drivers.can.codec import CanCodec, Fault, Mode, StatusFrame
from runtime.drivers.can.driver import CanDriver
from runtime.errors import DriverError
from runtime.messages import ControlCommand, VehicleStatus
from runtime.nodes import diag
from runtime.nodes.rehearsal import Rehearsal
from runtime.nodes.settings import NodeContext
from runtime.nodes.spans import Spans

log = logging.getLogger(__name__)
_MODES = {"standby": Mode.STANDBY, "auto": Mode.AUTO, "estop": Mode.ESTOP}
_FAULT_NAMES = {
    Fault.CMD_TIMEOUT: "cmd_timeout",
    Fault.ESTOP: "estop",
    Fault.CMD_INVALID: "cmd_invalid",
    Fault.LIMITED: "limited",
}


def status_payload(frame: StatusFrame, stamp: float) -> VehicleStatus:
    faults = tuple(name for bit, name in _FAULT_NAMES.items() if frame.faults & bit)
    return VehicleStatus(
        stamp=stamp,
        speed=frame.speed,
        steer=frame.steer,
        mode=frame.mode.name.lower(),
        faults=faults,
        counter=frame.counter,
    )


def run(ctx: NodeContext) -> int:
    from runtime.bus.node import Node

    dep = ctx.deployment
    codec = CanCodec(str(dep.resolve(dep.can.dbc)))
    bus = open_bus(dep.can.bus)
    driver = CanDriver(bus, codec)
    lock = threading.Lock()
    last_command = [0.0]
    timeout = dep.control.command_timeout_s
    try:
        with ctx.open_session() as session, Node("can_driver", ctx.vehicle_id, session) as node:
            pub_status = node.publisher("vehicle/status")

            def send(speed: float, steer: float, mode: Mode) -> int:
                with lock:  # one writer at a time: the counter must be in send order
                    return driver.send_command(speed, steer, mode)

            def on_command(cmd: ControlCommand) -> None:
                spans = Spans()
                rehearsal.served()
                try:
                    counter = send(cmd.speed, cmd.steer, _MODES[cmd.mode])
                except (ValueError, DriverError) as exc:  # NaN/bad mode, or the bus failed
                    log.warning("command not sent: %s", exc)
                    return
                spans.mark("send")
                t_send = spans.wall_now()
                last_command[0] = t_send
                diag.put(
                    session,
                    ctx.vehicle_id,
                    "can_driver",
                    "tx",
                    {
                        "t_send": t_send,
                        "counter": counter,
                        "detection_seq": cmd.detection_seq,
                        "detection_stamp": cmd.detection_stamp,
                        "wait_ms": cmd.wait_ms,
                        "command_stamp": cmd.stamp,
                        "command_seq": cmd.seq,
                        "t_in": spans.t_in,
                        "send_ms": spans.ms["send"],
                        **rehearsal.span_fields(spans.t_in),
                    },
                )

            def rehearse() -> bool:
                """The next command's decoding, encoding and frame, on the last command: nothing sent."""
                cmd = cmd_sub.rehearse()
                if cmd is None:
                    return False
                # Without the send lock: it reads the counter and sends nothing, and must never
                # make a real command wait.
                driver.rehearse_command(cmd.speed, cmd.steer, _MODES[cmd.mode])
                return True

            act = rehearse if "can_driver" in dep.control.rehearse else None
            rehearsal = Rehearsal("can_driver", act, priority=dep.control.rehearsal_priority)
            cmd_sub = node.subscribe("control/command", on_command, max_age_s=timeout)
            # The controller's input: its command follows in ~0.5 ms.
            rehearsal.cue_on(node, ("target/prediction",))

            def watchdog() -> None:
                while not ctx.stop.wait(0.05):
                    if time.time() - last_command[0] > timeout:
                        try:
                            send(0.0, 0.0, Mode.STANDBY)
                        except Exception:  # a bus error must not kill the watchdog
                            log.exception("watchdog stop frame failed")

            threading.Thread(target=watchdog, name="can-watchdog", daemon=True).start()
            next_diag = 0.0
            while not ctx.stop.is_set():
                got = driver.poll_status(timeout=0.05)
                if got is not None and hasattr(got, "frame"):
                    pub_status.put(status_payload(got.frame, time.time()))
                now = time.time()
                if now >= next_diag:
                    next_diag = now + 1.0
                    diag.put(session, ctx.vehicle_id, "can_driver", "stats", driver.stats())
            diag.put(session, ctx.vehicle_id, "can_driver", "stats", driver.stats())
            rehearsal.close()
    finally:
        bus.shutdown()
    return 0
