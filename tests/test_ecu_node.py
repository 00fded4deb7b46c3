"""The simulated ECU node: its command timeout holds through a wall clock stepped back.

The node's `run` runs in a thread of the test, against an in-process simulated bus (SimBusThread)
and an in-process zenoh router on a free loopback port (multicast scouting off:
deploy/zenoh/node.json5); the test sets the node's stop event whatever happens.
"""

from __future__ import annotations

import threading
import time
import uuid
from typing import Any

from runtime.bus.router import open_router
from runtime.bus.session import open_session
from runtime.demo import DEPLOY, free_port
from runtime.drivers.can import CanDriver, Mode, open_bus, sim_bus_config
from runtime.drivers.can.codec import StatusFrame
from runtime.drivers.can.simbus import SimBusThread
from runtime.nodes.ecu import run
from runtime.nodes.settings import CanSection, Deployment, NodeContext
from tests.node_process import wait_alive

NODE_CONFIG = DEPLOY / "zenoh" / "node.json5"


def _status_speeds(driver: CanDriver, seconds: float) -> list[float]:
    """The measured speeds of every UGV_Status frame for `seconds`."""
    out, deadline = [], time.monotonic() + seconds
    while time.monotonic() < deadline:
        got = driver.poll_status(timeout=0.05)
        if got is not None and isinstance(getattr(got, "frame", None), StatusFrame):
            out.append(got.frame.speed)
    return out


def test_the_ecu_stops_the_vehicle_through_a_wall_clock_stepped_back(monkeypatch):
    """NTP steps the node's wall clock back 5 s just as the commands stop. The ECU's command timeout
    and its status schedule run on the monotonic clock, so it still brakes the vehicle and reports
    it; on wall time (before 04bd4de) the last command stayed fresh for the step's length, and the
    status frames stopped for as long."""
    import runtime.nodes.ecu as node_module

    stepped = threading.Event()

    class SteppedClock:  # the node's view of the clock module: wall time 5 s behind once stepped
        def __getattr__(self, name: str) -> Any:
            return getattr(time, name)

        @staticmethod
        def time() -> float:
            return time.time() - (5.0 if stepped.is_set() else 0.0)

    monkeypatch.setattr(node_module, "time", SteppedClock())
    vehicle = f"t{uuid.uuid4().hex[:8]}"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with open_router(endpoint), SimBusThread() as hub, open_bus(sim_bus_config(hub.port)) as bus:
        dep = Deployment(source_dir=str(DEPLOY), can=CanSection(bus=sim_bus_config(hub.port)))
        ctx = NodeContext("ecu", dep, vehicle, [endpoint], threading.Event())
        result: list[int] = []
        thread = threading.Thread(target=lambda: result.append(run(ctx)), name="ecu-node", daemon=True)
        thread.start()
        try:
            with open_session(NODE_CONFIG, connect=[endpoint]) as session:
                assert wait_alive(session, vehicle, "ecu", timeout_s=15), "the ECU node did not come up"
            driver = CanDriver(bus)
            for _ in range(30):  # 1.5 s of Auto at 1 m/s, 20 Hz
                driver.send_command(1.0, 0.0, Mode.AUTO)
                _status_speeds(driver, 0.05)
            moving = _status_speeds(driver, 0.1)
            assert moving and max(moving) > 0.5, moving
            stepped.set()  # and the commands stop
            timeout = dep.can.command_timeout_s
            after = _status_speeds(driver, timeout + 1.0)
        finally:
            ctx.stop.set()
            thread.join(10)
    assert result == [0]
    # The status keeps its rate through the step (on wall time its schedule lay 5 s ahead: none).
    assert len(after) > 20, f"{len(after)} status frames in {timeout + 1.0} s"
    # The timeout, then the stop ramp (5 m/s^2 from ~1 m/s: 0.2 s): the last status frames show
    # the vehicle at rest.
    assert max(after[-10:]) < 0.05, after
