"""The world renders each lidar frame from the vehicle's true pose at the frame's stamp, however late
its frame loop runs and across a gap in the ECU's states (runtime/nodes/world.py `TrueTrack`).

The node test runs the world's `run` in a thread of the test, against an in-process zenoh router on
a free loopback port (multicast scouting off: deploy/zenoh/node.json5), with the test as the ECU.
"""

from __future__ import annotations

import math
import threading
import time
import uuid

import numpy as np

from runtime.bus.router import open_router
from runtime.bus.session import open_session
from runtime.demo import DEPLOY, free_port
from runtime.geometry import Pose2D, global_to_turntable
from runtime.messages import SensorDetections, SimEpoch, VehiclePose, key_for
from runtime.nodes.pose_history import interpolate
from runtime.nodes.settings import NodeContext, load_deployment
from runtime.nodes.stamp_step import Arrival
from runtime.scenario.model import load_scenario
from runtime.sim.lidar import make_schedule, mount_of
from runtime.sim.world import make_world
from tests.node_process import wait_alive

NODE_CONFIG = DEPLOY / "zenoh" / "node.json5"
SPEED = 1.0  # m/s, the test's vehicle: straight on from the scenario's start
LATE_S = 0.08  # every odd frame's loop wakes this late, as a loaded machine wakes it
GAP_S = 0.1  # the ECU's states stop this long around one late frame


class LateFrameLoop(threading.Event):
    """The world's stop event: its waits in the thread running `run` (the frame loop's) return
    LATE_S after their time for every odd frame."""

    def __init__(self) -> None:
        super().__init__()
        self.frame_thread: threading.Thread | None = None
        self.frames = 0

    def wait(self, timeout: float | None = None) -> bool:
        stopped = super().wait(timeout)
        if stopped or timeout is None or threading.current_thread() is not self.frame_thread:
            return stopped
        k, self.frames = self.frames, self.frames + 1
        return super().wait(LATE_S) if k % 2 else False


def test_a_late_frame_and_one_in_a_truth_gap_are_rendered_from_the_pose_at_their_stamp():
    """Every odd frame's loop wakes 80 ms late, and the ECU's states stop for 0.1 s around one of
    them. Holding only the last state, the world took a state from after a late frame's stamp as
    it was (no dead reckoning backwards): those frames were rendered 70-79 mm off at 1 m/s, the one
    in the gap too. Each is now within 0.1 mm of the pose at its stamp, as the frames on time."""
    from runtime.nodes import world as world_node

    dep = load_deployment(DEPLOY / "config" / "sim.toml")
    dep = dep.model_copy(update={"sim": dep.sim.model_copy(update={"start_when_up": ()})})
    scenario = load_scenario(dep.resolve(dep.sim.scenario))
    world, schedule = make_world(scenario, dep.sim.seed), make_schedule(scenario, dep.sim.seed)
    mount = mount_of(scenario.lidar)
    start = scenario.vehicle.start
    heading = math.radians(start.heading_deg)
    gap_k = next(k for k in range(9, 20, 2) if schedule.detected[k])  # a late frame with the drone
    last_k = gap_k + 6
    vehicle = f"t{uuid.uuid4().hex[:8]}"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    stop = LateFrameLoop()
    ctx = NodeContext("world", dep, vehicle, [endpoint], stop)
    t0 = time.time()

    def pose_at(t: float) -> Pose2D:
        d = SPEED * (t - t0)
        return Pose2D(start.x + d * math.cos(heading), start.y + d * math.sin(heading), heading)

    epoch: list[float] = []
    frames: list[SensorDetections] = []
    done = threading.Event()

    def on_frame(sample) -> None:
        frames.append(SensorDetections.model_validate_json(sample.payload.to_bytes()))
        if epoch and frames[-1].stamp >= epoch[0] + schedule.t[last_k] - 1e-3:
            done.set()

    def on_epoch(sample) -> None:
        if not epoch:
            epoch.append(SimEpoch.model_validate_json(sample.payload.to_bytes()).epoch)

    def ecu() -> None:  # the vehicle's true state at 100 Hz, none around the gap's frame
        while not done.is_set() and not stop.is_set():
            t = time.time()
            in_gap = bool(epoch) and abs(t - (epoch[0] + schedule.t[gap_k])) < GAP_S / 2
            if not in_gap:
                p = pose_at(t)
                truth = VehiclePose(stamp=t, x=p.x, y=p.y, heading=p.heading, speed=SPEED, steering=0.0)
                session.put(key_for(vehicle, "sim/vehicle_truth"), truth.model_dump_json())
            time.sleep(0.01)

    result: list[int] = []
    with open_router(endpoint), open_session(NODE_CONFIG, connect=[endpoint]) as session:
        session.declare_subscriber(key_for(vehicle, "sensor/detections"), on_frame)
        session.declare_subscriber(key_for(vehicle, "sim/epoch"), on_epoch)
        ecu_thread = threading.Thread(target=ecu, name="test-ecu", daemon=True)
        ecu_thread.start()
        stop.frame_thread = threading.Thread(target=lambda: result.append(world_node.run(ctx)), daemon=True)
        stop.frame_thread.start()
        try:
            assert wait_alive(session, vehicle, "world", timeout_s=30), "the world node did not come up"
            assert done.wait(30), f"{len(frames)} frames"
        finally:
            stop.set()
            stop.frame_thread.join(10)
            ecu_thread.join(5)
    assert result == [0]

    errors = {}
    for f in frames:
        k = int(np.argmin(np.abs(schedule.t - (f.stamp - epoch[0]))))
        if f.objects and k <= last_k:
            drone = world.drone_position(float(schedule.t[k]))
            expected = global_to_turntable(drone, pose_at(f.stamp), mount) + schedule.noise[k]
            errors[k] = float(np.hypot(f.objects[0].x - expected[0], f.objects[0].y - expected[1]))
    late = {k: e for k, e in errors.items() if k % 2}
    assert gap_k in late and len(late) >= 5, sorted(errors)
    assert max(late.values()) < 1e-4, {k: round(e, 4) for k, e in late.items()}
    assert max(errors.values()) < 1e-4, {k: round(e, 4) for k, e in errors.items()}  # on time too


WALL_AHEAD_S = 1000.0  # the wall clock against the monotonic one in the tests below


def arrived(t: float, step: float = 0.0) -> Arrival:
    """An arrival at wall time t, the wall clock stepped by `step` against the monotonic one."""
    return Arrival(t - WALL_AHEAD_S - step, t)


def truth(t: float, x: float, speed: float = 1.0) -> VehiclePose:
    return VehiclePose(stamp=t, x=x, y=0.0, heading=0.0, speed=speed, steering=0.0)


def test_a_late_frame_gets_the_state_at_its_stamp_between_the_states_held_since():
    from runtime.nodes.world import TrueTrack

    track = TrueTrack(Pose2D(0.0, 0.0, 0.0))
    for i in range(11):  # 1 m/s along x, 100 Hz, up to 100.10
        track.add(truth(100.0 + 0.01 * i, 0.01 * i), arrived(100.0 + 0.01 * i))
    now = arrived(100.105)  # the frame loop, 50 ms late for its frame at 100.055
    s = track.state_at(100.055, now)
    assert s is not None and abs(s.x - 0.055) < 1e-12 and s.speed == 1.0
    assert abs(track.pose_at(100.055, now).x - 0.055) < 1e-12  # a cloud the same (was 0.10: 45 mm off)


def test_a_frame_in_a_gap_of_the_states_is_interpolated_between_the_two_around_it():
    """Braking through a 0.15 s gap: dead-reckoned from the state before it (2 m/s) the frame was
    33 mm ahead, taken from the one after it 133 mm."""
    from runtime.nodes.world import TrueTrack

    track = TrueTrack(Pose2D(0.0, 0.0, 0.0))
    before, after = truth(100.0, 0.0, speed=2.0), truth(100.15, 0.2, speed=0.67)
    track.add(before, arrived(100.0))
    track.add(after, arrived(100.15))
    s = track.state_at(100.05, arrived(100.16))
    expected = interpolate(before, after, 100.05)
    assert s is not None and (s.x, s.speed) == (expected.x, expected.speed)
    assert abs(s.x - 0.2 / 3) < 1e-12


def test_past_the_states_the_frame_has_no_state_and_a_cloud_the_nearest_as_it_was():
    """Within TRUTH_STALE_S past the newest: dead-reckoned. Beyond it (the ECU stopped), or before
    the oldest held (a frame loop later than the history), no state: no detection; a cloud is
    rendered from the newest (or oldest) state as it was, not dead-reckoned on (the old world
    drove a stopped vehicle on at its last speed, 3 m in 3 s)."""
    from runtime.nodes.world import TRUTH_STALE_S, TrueTrack

    track = TrueTrack(Pose2D(5.0, 1.0, 0.3))
    s = track.state_at(100.0, arrived(100.0))
    assert s is not None and (s.x, s.y, s.heading, s.speed) == (5.0, 1.0, 0.3, 0.0)  # the start, at rest
    track.add(truth(100.0, 0.0), arrived(100.0))
    track.add(truth(100.01, 0.01), arrived(100.01))
    s = track.state_at(100.01 + 0.2, arrived(100.21))
    assert s is not None and abs(s.x - 0.21) < 1e-12
    late = 100.01 + TRUTH_STALE_S + 0.05
    assert track.state_at(late, arrived(late)) is None
    assert track.pose_at(late, arrived(late)).x == 0.01
    assert track.pose_at(late + 3.0, arrived(late + 3.0)).x == 0.01
    assert track.state_at(99.5, arrived(late)) is None
    assert track.pose_at(99.5, arrived(late)).x == 0.0


def test_the_states_held_follow_the_wall_clock_stepped_back():
    """The machine's wall clock steps back 0.4 s (under the pose history's CLOCK_STEP_S, 1 s, which
    starts it anew): the states held move with it. Kept on the old clock, the new clock's states
    would sort below them, and a frame just past the newest of the new clock be interpolated towards
    the old clock's 100.0 (x 0.181 instead of 0.20: a plain PoseHistory). The old world, holding only
    the last state, had no history to mix: this guards the history."""
    from runtime.nodes.world import TrueTrack

    track = TrueTrack(Pose2D(0.0, 0.0, 0.0))
    for i in range(11):  # 1 m/s along x, up to 100.10 on the old clock
        track.add(truth(100.0 + 0.01 * i, 0.01 * i), arrived(100.0 + 0.01 * i))
    for i in range(11, 20):  # from 100.11 (real), 99.71 on the stepped clock, to 99.79
        t = 100.0 + 0.01 * i - 0.4
        track.add(truth(t, 0.01 * i), arrived(t, step=-0.4))
    s = track.state_at(99.80, arrived(99.80, step=-0.4))
    assert s is not None and abs(s.x - 0.20) < 1e-9
