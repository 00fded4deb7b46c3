"""The drone's MAVLink emulator for the virtual bench: the world's truth, sent as telemetry.

It waits for the world's epoch (sim/epoch), so its GLOBAL_POSITION_INT describes the same drone the
lidar sees, and sends to the MAVLink bridge's udpin port over loopback.
"""

from __future__ import annotations

import threading
import time

from runtime.drivers.mavlink.decode import GeodeticOrigin
from runtime.messages import SimEpoch
from runtime.nodes.settings import NodeContext
from runtime.scenario.model import load_scenario
from runtime.sim.drone_emulator import DroneEmulator
from runtime.sim.world import make_world


def run(ctx: NodeContext) -> int:
    from runtime.bus.node import Node

    dep = ctx.deployment
    scenario = load_scenario(dep.resolve(dep.sim.scenario))
    world = make_world(scenario, dep.sim.seed)
    altitude = scenario.lidar.points.drone_altitude_m  # above the ground, as the lidar sees it
    got = threading.Event()
    epoch = [0.0]
    with ctx.open_session() as session, Node("drone", ctx.vehicle_id, session) as node:

        def on_epoch(msg: SimEpoch) -> None:
            epoch[0] = msg.epoch
            got.set()

        node.subscribe("sim/epoch", on_epoch)
        deadline = time.monotonic() + dep.sim.epoch_wait_s
        while not got.wait(0.1):
            if ctx.stop.is_set():
                return 0
            if time.monotonic() > deadline:
                print("no sim/epoch from the world: is it running?", flush=True)
                return 1

        def position(t: float) -> tuple[float, float, float]:
            x, y = world.drone_position(started + t - epoch[0])
            return float(x), float(y), altitude

        target = dep.mavlink.connection.replace("udpin:", "udpout:", 1)
        emu = DroneEmulator(
            target, dep.mavlink.system_id, GeodeticOrigin(*dep.mavlink.origin), position, dep.mavlink.rate_hz
        )
        # The emulator's t = 0 is the start of run(), so the world time of its t is taken here,
        # after the emulator is built: taken before it (as it was), the MAVLink truth described
        # the drone ~0.3 s late on this machine, and that lag showed as estimation error.
        started = time.time()
        emu.run(ctx.stop)
    return 0
