"""The simulated vehicle ECU on the simulated CAN bus.

Decodes UGV_Command frames (the ECU core checks counters, checksums and the command timeout),
applies the setpoint to the vehicle dynamics (`VehicleSim`, the same model as the lockstep bench)
in real time, sends UGV_Status frames, and publishes the true vehicle state on sim/vehicle_truth for
the world. When valid commands stop for longer than the timeout, the ECU core stops the vehicle.
"""

from __future__ import annotations

import math
import time

from runtime.controller.base import Command, VehicleState
from runtime.drivers.can.bus import open_bus
from runtime.drivers.can.codec import CanCodec
from runtime.drivers.can.driver import EcuCanDriver
from runtime.messages import VehiclePose
from runtime.nodes import diag
from runtime.nodes.settings import NodeContext
from runtime.scenario.model import load_scenario
from runtime.sim.ecu import Ecu, EcuParams
from runtime.tracker_config import load_tracker, vehicle_path
from runtime.vehicle.models import VehicleSim
from runtime.vehicle.params import load_vehicle


def run(ctx: NodeContext) -> int:
    from runtime.bus.node import Node

    dep = ctx.deployment
    vp = load_vehicle(vehicle_path(load_tracker(dep.resolve(dep.tracker))))
    ecu = Ecu(EcuParams.from_vehicle(vp, command_timeout_s=dep.can.command_timeout_s))
    start = load_scenario(dep.resolve(dep.sim.scenario)).vehicle.start
    sim = VehicleSim(vp, VehicleState(0.0, start.x, start.y, math.radians(start.heading_deg), 0.0, 0.0))
    bus = open_bus(dep.can.bus)
    driver = EcuCanDriver(bus, CanCodec(str(dep.resolve(dep.can.dbc))))
    dt = 1.0 / dep.sim.state_rate_hz
    status_period = 1.0 / dep.can.status_rate_hz
    try:
        with ctx.open_session() as session, Node("ecu", ctx.vehicle_id, session) as node:
            pub = node.publisher("sim/vehicle_truth")
            # The ECU's timeouts and the simulation run on the monotonic clock: a wall clock
            # stepped back (NTP) would hold a command fresh for the length of the step, the
            # vehicle driving on at its last setpoint. Wall time only stamps what goes on the bus.
            last, next_status, next_diag = time.monotonic(), 0.0, 0.0
            next_tick = time.monotonic()
            while not ctx.stop.is_set():
                # Drain every frame that arrived; each carries its own arrival stamp (wall time).
                frames = []
                while (got := driver.poll_command(timeout=0.0)) is not None:
                    frames.append(got)
                mono, now = time.monotonic(), time.time()
                for got in frames:
                    if hasattr(got, "frame"):
                        # Its age on the wall clock, bounded: a step between its arrival and now
                        # must not make it look a second old, or from the future.
                        age = min(max(now - got.stamp, 0.0), 1.0)
                        ecu.command(got.frame, mono - age)
                    else:
                        ecu.reject(got.reason, mono)
                sp = ecu.setpoint(mono)
                # A safety stop brakes (firm decel, then hold: the ECU's stop ramp, whose figures
                # EcuParams.from_vehicle took from the vehicle) instead of following the speed loop.
                st = sim.step(Command(sp.speed, sp.steer_front), max(1e-4, mono - last), brake=sp.stopping)
                last = mono
                ecu.measure(st.speed, st.steer)
                pub.put(
                    VehiclePose(
                        stamp=now,
                        x=st.x,
                        y=st.y,
                        heading=math.remainder(st.heading, math.tau),
                        speed=st.speed,
                        steering=st.steer,
                        yaw_rate=st.yaw_rate,
                    )
                )
                if mono >= next_diag:  # counters for the ground station and `ugv chaos`
                    next_diag = mono + 1.0
                    diag.put(session, ctx.vehicle_id, "ecu", "stats", driver.stats())
                if mono >= next_status:
                    # On a schedule, not `now + period`: that would add a part of a tick to every
                    # period (45 Hz instead of 50 on a loaded machine, measured by `ugv monitor`).
                    next_status = max(next_status + status_period, mono - status_period)
                    s = ecu.status(mono)
                    driver.send_status(s.speed, s.steer, s.mode, s.faults)
                # Absolute deadlines, so the work and the wake-up delay do not stretch the period;
                # after a pause (behind by more than a tick) it skips ahead rather than bursting.
                next_tick += dt
                delay = next_tick - time.monotonic()
                if delay < -dt:
                    next_tick = time.monotonic()
                elif delay > 0:
                    ctx.stop.wait(delay)
    finally:
        bus.shutdown()
    return 0
