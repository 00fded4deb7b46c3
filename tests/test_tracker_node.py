"""The tracker node as a process: a detection no pose can place is a counted drop (no_pose), and
one ahead of its clock by a step it has not made yet too (ahead_of_clock); a re-anchoring is
counted in diag/tracker/stats.

Hermetic: an in-process router on a free loopback port, the node as a child process in its own
process group (tests/node_process.py ends it by its pid whatever happens), multicast scouting off
(deploy/zenoh/node.json5).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from runtime.bus.router import open_router
from runtime.bus.session import open_session
from runtime.chaos.bench import read_counters
from runtime.demo import DEPLOY, Ports, free_port, write_deployment
from runtime.messages import Detection, VehiclePose, diag_key, encode, key_for
from tests.node_process import node_process, wait_alive
from tests.waiting import wait_for

NODE_CONFIG = DEPLOY / "zenoh" / "node.json5"


@contextmanager
def tracker_bench(tmp_path: Path, on_estimate: Callable[[bytes], None]) -> Iterator[tuple[Any, Any, Any]]:
    """A router, the tracker node and a session that feeds it: (session, detection publisher,
    pose publisher), the detections' matched; every target/estimate payload to `on_estimate`."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    deployment = write_deployment(tmp_path, Ports.pick())
    with (
        open_router(endpoint),
        node_process("tracker", deployment, endpoint),
        open_session(NODE_CONFIG, connect=[endpoint]) as session,
    ):
        assert wait_alive(session, "ugv1", "tracker"), "the tracker did not come up"
        session.declare_subscriber(
            key_for("ugv1", "target/estimate"), lambda s: on_estimate(s.payload.to_bytes())
        )
        det = session.declare_publisher(key_for("ugv1", "perception/detection"))
        pose = session.declare_publisher(key_for("ugv1", "vehicle/pose"))
        deadline = time.monotonic() + 10
        while not det.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.01)
        yield session, det, pose


def test_a_detection_without_a_pose_is_counted_not_placed(tmp_path):
    estimates: list[bytes] = []
    with tracker_bench(tmp_path, estimates.append) as (session, det, pose):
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


def test_a_detection_ahead_of_the_clock_by_its_jump_is_counted_once_and_the_next_is_placed(tmp_path):
    """A sender whose clock stepped 0.2 s forward before the tracker's (within the stamp guard's
    0.25 s): its first frame is from the tracker's future by its jump, dropped and counted as
    ahead_of_clock (fused, the track would take the step in and again when the tracker's clock
    steps, runtime/nodes/stamp_step.py); the frames after it, no jump, are estimated."""
    estimates: list[float] = []

    def on_estimate(payload: bytes) -> None:
        estimates.append(decode_stamp(payload))

    with tracker_bench(tmp_path, on_estimate) as (session, det, pose):

        def dropped(reason: str) -> int:
            drops = read_counters(session, "ugv1").get("tracker", {}).get("dropped", {})
            return drops.get("perception/detection", {}).get(reason, 0)

        def frame(seq: int, ahead_s: float) -> float:
            now = time.time()
            pose.put(encode(VehiclePose(stamp=now, seq=seq, x=0.0, y=0.0, heading=0.0, speed=0.0,
                                        steering=0.0)))  # fmt: skip
            time.sleep(0.05)  # the pose's delivery before the detection's
            stamp = time.time() + ahead_s
            det.put(encode(Detection(stamp=stamp, seq=seq, detected=True, x=2.0, y=0.0)))
            return stamp

        first = frame(1, 0.0)
        assert wait_for(lambda: first in estimates, timeout=10, poll_s=0.05), "the first frame not estimated"
        time.sleep(0.05)
        early = frame(2, 0.2)
        assert wait_for(lambda: dropped("ahead_of_clock") >= 1, timeout=10, poll_s=0.05), "not counted"
        later = [frame(3 + k, 0.2) for k in range(3)]
        assert wait_for(lambda: all(t in estimates for t in later), timeout=10, poll_s=0.05), estimates
        assert dropped("ahead_of_clock") == 1 and early not in estimates
        assert dropped("behind_track") == 0 and dropped("no_pose") == 0


def decode_stamp(payload: bytes) -> float:
    from runtime.messages import decode

    return decode("target/estimate", payload).stamp


def test_a_reanchoring_is_counted_in_the_tracker_stats(tmp_path):
    """Session 22: the estimator's re-anchorings were counted (reanchored_total) but reached no
    one. A target standing still 2 m ahead, then 0.5 m aside (within reanchor_m, 0.75 m): three
    rejections, the third re-anchors, the track kept (no "init"); diag/tracker/stats says so, with
    the rejections and the forecasts withheld while the predictor warmed up."""
    statuses: dict[float, str] = {}

    def on_estimate(payload: bytes) -> None:
        from runtime.messages import decode

        est = decode("target/estimate", payload)
        statuses[est.stamp] = est.status

    with tracker_bench(tmp_path, on_estimate) as (session, det, pose):
        docs: list[dict] = []
        session.declare_subscriber(
            diag_key("ugv1", "tracker", "stats"), lambda s: docs.append(json.loads(s.payload.to_bytes()))
        )
        order = []
        for seq in range(1, 34):
            now = time.time()
            pose.put(encode(VehiclePose(stamp=now, seq=seq, x=0.0, y=0.0, heading=0.0, speed=0.0,
                                        steering=0.0)))  # fmt: skip
            time.sleep(0.05)  # the pose's delivery before the detection's
            stamp, x = time.time(), 2.0 if seq <= 30 else 2.5
            det.put(encode(Detection(stamp=stamp, seq=seq, detected=True, x=x, y=0.0)))
            estimated = wait_for(lambda s=stamp: s in statuses, timeout=10, poll_s=0.01)
            assert estimated, f"detection {seq} not estimated"
            order.append(statuses[stamp])
        assert order[30:] == ["rejected", "rejected", "updated"] and "init" not in order[1:], order
        assert wait_for(lambda: docs and docs[-1]["reanchored"] >= 1, timeout=10, poll_s=0.05), docs[-1:]
        last = docs[-1]
        assert last["reanchored"] == 1 and last["rejected"] == 3 and last["withheld"] >= 1, last


def test_a_lidar_at_twice_the_tuned_rate_is_counted_in_the_tracker_stats(tmp_path):
    """Session 24: the predictors' windows count frames, tuned at 10 Hz; a 20 Hz lidar halves
    every span they cover, silently until now. The node measures the rate and counts the departure
    (runtime/predictor/frame_rate.py)."""
    with tracker_bench(tmp_path, lambda payload: None) as (session, det, pose):
        docs: list[dict] = []
        session.declare_subscriber(
            diag_key("ugv1", "tracker", "stats"), lambda s: docs.append(json.loads(s.payload.to_bytes()))
        )
        for seq in range(1, 81):
            now = time.time()
            pose.put(encode(VehiclePose(stamp=now, seq=seq, x=0.0, y=0.0, heading=0.0, speed=0.0,
                                        steering=0.0)))  # fmt: skip
            det.put(encode(Detection(stamp=now, seq=seq, detected=True, x=2.0, y=0.0)))
            time.sleep(0.05)
        counted = wait_for(
            lambda: docs and docs[-1].get("frame_rate_departures") == 1, timeout=10, poll_s=0.05
        )
        assert counted, docs[-1:]
