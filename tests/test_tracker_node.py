"""The tracker node as a process: a detection no pose can place is a counted drop (no_pose).

Hermetic: an in-process router on a free loopback port, the node as a child process in its own
process group (tests/node_process.py ends it by its pid whatever happens), multicast scouting off
(deploy/zenoh/node.json5).
"""

from __future__ import annotations

import time

from runtime.bus.router import open_router
from runtime.bus.session import open_session
from runtime.chaos.bench import read_counters
from runtime.demo import DEPLOY, Ports, free_port, write_deployment
from runtime.messages import Detection, VehiclePose, encode, key_for
from tests.node_process import node_process, wait_alive

NODE_CONFIG = DEPLOY / "zenoh" / "node.json5"


def test_a_detection_without_a_pose_is_counted_not_placed(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    deployment = write_deployment(tmp_path, Ports.pick())
    with (
        open_router(endpoint),
        node_process("tracker", deployment, endpoint),
        open_session(NODE_CONFIG, connect=[endpoint]) as session,
    ):
        assert wait_alive(session, "ugv1", "tracker"), "the tracker did not come up"
        estimates: list[bytes] = []
        session.declare_subscriber(
            key_for("ugv1", "target/estimate"), lambda s: estimates.append(s.payload.to_bytes())
        )
        det = session.declare_publisher(key_for("ugv1", "perception/detection"))
        pose = session.declare_publisher(key_for("ugv1", "vehicle/pose"))
        deadline = time.monotonic() + 10
        while not det.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.01)
        now = time.time()
        det.put(encode(Detection(stamp=now, seq=1, detected=True, x=2.0, y=0.0)))  # no pose yet

        def no_pose() -> int:
            drops = read_counters(session, "ugv1").get("tracker", {}).get("dropped", {})
            return drops.get("perception/detection", {}).get("no_pose", 0)

        deadline = time.monotonic() + 10
        while no_pose() < 1 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert no_pose() == 1 and not estimates
        # With a pose the next detection is placed and estimated.
        pose.put(encode(VehiclePose(stamp=now + 0.1, seq=1, x=0.0, y=0.0, heading=0.0, speed=0.0,
                                    steering=0.0)))  # fmt: skip
        time.sleep(0.2)  # the pose's delivery before the detection's
        det.put(encode(Detection(stamp=now + 0.11, seq=2, detected=True, x=2.0, y=0.0)))
        deadline = time.monotonic() + 10
        while not estimates and time.monotonic() < deadline:
            time.sleep(0.05)
        assert estimates and no_pose() == 1
