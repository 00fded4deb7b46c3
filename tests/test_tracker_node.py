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
from tests.waiting import wait_for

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

        def dropped(key: str, reason: str) -> int:
            drops = read_counters(session, "ugv1").get("tracker", {}).get("dropped", {})
            return drops.get(key, {}).get(reason, 0)

        wait_for(lambda: dropped("perception/detection", "no_pose") >= 1, timeout=10, poll_s=0.05)
        assert dropped("perception/detection", "no_pose") == 1 and not estimates
        # A pose from the future (0.1 s: a glitch, not a clock sync's error) is refused, so it
        # cannot hold back the genuine ones; with a pose stamped as it is published, like a
        # localisation's, the next detection is placed and estimated.
        pose.put(encode(VehiclePose(stamp=time.time() + 0.1, seq=1, x=5.0, y=0.0, heading=0.0, speed=0.0,
                                    steering=0.0)))  # fmt: skip
        wait_for(lambda: dropped("vehicle/pose", "future") >= 1, timeout=10, poll_s=0.05)
        assert dropped("vehicle/pose", "future") == 1
        now = time.time()
        pose.put(encode(VehiclePose(stamp=now, seq=1, x=0.0, y=0.0, heading=0.0, speed=0.0,
                                    steering=0.0)))  # fmt: skip
        time.sleep(0.2)  # the pose's delivery before the detection's
        det.put(encode(Detection(stamp=now + 0.01, seq=2, detected=True, x=2.0, y=0.0)))
        wait_for(lambda: estimates, timeout=10, poll_s=0.05)
        assert estimates and dropped("perception/detection", "no_pose") == 1
