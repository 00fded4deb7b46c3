"""The world sets t = 0 only once the vehicle's nodes are up (sim.start_when_up), or warns and starts
after sim.start_timeout_s."""

from __future__ import annotations

import threading
import time

from runtime.bus.router import open_router
from runtime.bus.session import loopback_config, open_session
from runtime.demo import Ports
from runtime.messages import health_key
from runtime.nodes.world import wait_until_up


def test_the_world_waits_for_every_listed_node_and_gives_up_after_its_timeout(caplog):
    endpoint = f"tcp/127.0.0.1:{Ports.pick().router}"
    stop = threading.Event()
    client = loopback_config("client", connect=[endpoint])
    with open_router(endpoint), open_session(client) as world, open_session(client) as vehicle:
        tokens = [
            vehicle.liveliness().declare_token(health_key("ugv1", "tracker"))
        ]  # held: a dropped one is gone
        t0 = time.monotonic()
        # controller is missing: the wait ends at its timeout, with a warning naming it
        assert not wait_until_up(world, "ugv1", ("tracker", "controller"), 1.5, stop)
        assert 1.4 < time.monotonic() - t0 < 5.0
        assert "controller" in caplog.text and "tracker" not in caplog.text.split("without")[-1]

        late = threading.Timer(
            0.5, lambda: tokens.append(vehicle.liveliness().declare_token(health_key("ugv1", "controller")))
        )
        late.start()
        t0 = time.monotonic()
        assert wait_until_up(world, "ugv1", ("tracker", "controller"), 20.0, stop)
        assert 0.4 < time.monotonic() - t0 < 5.0  # it returned once the token came, not at 20 s
        late.join()
        assert wait_until_up(world, "ugv1", (), 1.0, stop)  # nothing to wait for


def test_the_world_gives_no_pose_once_the_vehicle_state_is_stale():
    """The ECU's state comes at 100 Hz. When it stopped, the world dead-reckoned the last state on
    and published fresh poses of a vehicle driving at its last speed (x = 6.96 m 3 s later), so
    the controller's stale-pose stop never fired."""
    from runtime.geometry import Pose2D
    from runtime.messages import VehiclePose
    from runtime.nodes.stamp_step import Arrival
    from runtime.nodes.world import TRUTH_STALE_S, TrueTrack

    def at(t: float) -> Arrival:
        return Arrival(t - 1000.0, t)

    track = TrueTrack(Pose2D(0.0, 0.0, 0.0))
    track.add(VehiclePose(stamp=100.0, x=1.0, y=0.0, heading=0.0, speed=2.0, steering=0.0), at(100.0))
    fresh = track.state_at(100.0 + 0.01, at(100.01))
    assert fresh is not None and abs(fresh.x - 1.02) < 1e-12
    assert track.state_at(100.0 + TRUTH_STALE_S + 0.01, at(100.0 + TRUTH_STALE_S + 0.01)) is None
    # 2 h old: its extrapolation killed the pose thread
    assert track.state_at(100.0 + 7200.0, at(100.0 + 7200.0)) is None
