"""The virtual bench's world: the drone's truth, the lidar's 3-D detections, the vehicle's pose.

Real time: t = 0 is the epoch it publishes on sim/epoch (the drone emulator uses it, so the MAVLink
truth and the lidar see the same drone). Lidar frames follow the seeded schedule of the lockstep
simulator (`make_schedule`): same times, dropouts and noise for the same seed, due on the
monotonic clock and stamped with the wall clock at their instant (epoch + t while the wall clock
is not stepped). Each frame is seen from the vehicle's true pose at the frame's stamp, from the
states the simulated ECU publishes on sim/vehicle_truth (`TrueTrack`: interpolated between the two
around the stamp, dead-reckoned past the newest), however late the frame loop renders it. With
`sim.sensor = "points"` the frames are point clouds (runtime.sim.pointcloud, the same schedule)
on sensor/points instead of 3-D detections. vehicle/pose is the vehicle's localisation: the true
pose plus the scenario's localisation and odometry noise, at `control.pose_rate_hz`. At its start
it refuses a deployment whose `[perception]` (the mount the tracker places detections with, the
extrinsic, the ground, min_score) is not the lidar it simulates, unless
`sim.allow_calibration_mismatch` opts into the experiment (runtime/nodes/sim_calibration.py).
"""

from __future__ import annotations

import logging
import math
import threading
import time

import numpy as np
import zenoh
from pydantic import ValidationError

from runtime.controller.base import VehicleState
from runtime.geometry import Pose2D, global_to_turntable
from runtime.messages import Detection3D, SensorDetections, SimEpoch, VehiclePose, health_key, health_keys
from runtime.nodes.pose_history import FramePlacer, state_at
from runtime.nodes.settings import NodeContext
from runtime.nodes.sim_calibration import SIM_DETECTION_SCORE, check_sim_calibration
from runtime.nodes.stamp_step import Arrival, read_clocks
from runtime.scenario.model import load_scenario
from runtime.sim.lidar import make_schedule, mount_of
from runtime.sim.world import make_world

log = logging.getLogger(__name__)
START_DELAY_S = 1.0  # time for the other processes to connect before t = 0
# The simulated ECU publishes the vehicle's state at 100 Hz: older than this, the physics has
# stopped (the ECU node died or hangs), and a localisation without a vehicle to measure gives no
# pose. Dead-reckoned on, the world published fresh poses of a vehicle driving on at its last
# speed, which kept the controller's stale-pose stop from ever firing.
TRUTH_STALE_S = 0.25
# The lidar's stamps follow the wall clock once it parts from the monotonic clock by more than
# this (two clock reads are ~1-2 us apart, far below it).
STAMP_OFFSET_SLACK_S = 1e-3


def wait_until_up(
    session: zenoh.Session, vehicle_id: str, nodes: tuple[str, ...], timeout_s: float, stop: threading.Event
) -> bool:
    """Wait until every node in `nodes` has its liveliness token up; False (and a warning) on timeout."""
    wanted = {health_key(vehicle_id, n): n for n in nodes}
    deadline = time.monotonic() + timeout_s
    missing = set(wanted)
    while missing and not stop.is_set():
        up = {
            str(r.ok.key_expr) for r in session.liveliness().get(health_keys(vehicle_id), timeout=1.0) if r.ok
        }
        missing = set(wanted) - up
        if not missing:
            break
        if time.monotonic() > deadline:
            log.warning(
                "starting without %s: not up after %.1f s", sorted(wanted[k] for k in missing), timeout_s
            )
            return False
        stop.wait(0.05)
    return not missing


class TrueTrack:
    """The vehicle's true states from the simulated ECU (sim/vehicle_truth, 100 Hz), held on this
    machine's wall clock, and the vehicle's state at an instant from them: interpolated between the
    two around it, dead-reckoned past the newest (runtime/nodes/pose_history.py, as the tracker and
    the perception bridge place their frames). The newest 64 are held (FramePlacer's history: 0.64 s),
    moved with the wall clock when it steps. Before the first state: the vehicle at rest at its start.

    Why: each lidar frame is rendered from the pose at its stamp. Holding only the last state and
    dead-reckoning it to the stamp, a frame loop woken late (rendering a cloud takes tens of ms; a
    loaded machine wakes it later) held a state from after the frame and took it as it was (no dead
    reckoning backwards): in a `ugv demo --sensor points` a stall of the machine held the ECU's
    states back 107 ms and woke the frame loop late, and that cloud was rendered from the pose
    0.10 s after its stamp, 93 mm off at 1 m/s (tests/test_world_frames.py).

    Thread-safe: the states arrive on zenoh's thread, the frames and the poses are read on two others.
    """

    def __init__(self, start: Pose2D) -> None:
        self._start = start
        self._placer = FramePlacer(TRUTH_STALE_S)
        self._lock = threading.Lock()

    def add(self, truth: VehiclePose, arrived: Arrival) -> None:
        with self._lock:
            self._placer.add(truth, arrived)

    def state_at(self, t: float, now: Arrival) -> VehicleState | None:
        """The state at t, on now's wall clock; None when no state held lies within TRUTH_STALE_S
        of it (the physics stopped: the ECU node died or hangs; or t is older than the states held)."""
        with self._lock:
            return self._state_at(t, now)

    def pose_at(self, t: float, now: Arrival) -> Pose2D:
        """The pose a frame at t is rendered from: `state_at`'s, else the states' own track at t
        held within their span (across a longer gap interpolated; past the newest, or before the
        oldest, that one as it was: dead-reckoned on, a vehicle whose physics stopped would drive
        on through the scene at its last speed)."""
        with self._lock:
            s = self._state_at(t, now)
            if s is None:
                s = self._held_at(t)
        return Pose2D(s.x, s.y, s.heading)

    def _state_at(self, t: float, now: Arrival) -> VehicleState | None:
        self._placer.follow_clock(now)
        if not len(self._placer.poses):
            return self._at_start(t)
        placed = self._placer.place_at(t, 0.0)  # t is on now's clock: no lag
        return None if placed is None else placed[1]

    def _held_at(self, t: float) -> VehicleState:
        poses = self._placer.poses
        span = poses.span()
        used = None
        if span is not None:
            t = min(max(t, span[0]), span[1])
            used = poses.at(t, math.inf)
        return self._at_start(t) if used is None else state_at(used, t)

    def _at_start(self, t: float) -> VehicleState:
        return VehicleState(t, self._start.x, self._start.y, self._start.heading, 0.0, 0.0)


def run(ctx: NodeContext) -> int:
    from runtime.bus.node import Node, RateLimitedLog

    dep = ctx.deployment
    scenario_path = dep.resolve(dep.sim.scenario)
    scenario = load_scenario(scenario_path)
    # The tracker places what this lidar sees with the deployment's [perception]: a difference is
    # refused here (a ConfigError), or, opted into, said at every start (the experiment's log).
    deployment = f"the deployment in {dep.source_dir}"
    for line in check_sim_calibration(dep, scenario, deployment, str(scenario_path)):
        log.warning("calibration-error experiment (sim.allow_calibration_mismatch): %s", line)
    seed = dep.sim.seed
    world = make_world(scenario, seed)
    # The drone's height in Sigma_T, as the point clouds place it (runtime/sim/pointcloud.py): the
    # scenario's altitude above the turntable; the bridge projects onto the ground plane.
    drone_z = scenario.lidar.points.drone_altitude_m - scenario.lidar.points.sensor_height_m
    schedule = make_schedule(scenario, seed)
    mount = mount_of(scenario.lidar)
    start = scenario.vehicle.start
    track = TrueTrack(Pose2D(start.x, start.y, math.radians(start.heading_deg)))
    rng = np.random.default_rng([seed, 0x90E5])
    veh = scenario.vehicle
    stale = RateLimitedLog(log)  # what the world could not publish, once per 5 s per key
    with ctx.open_session() as session, Node("world", ctx.vehicle_id, session) as node:
        pub_det = node.publisher("sensor/detections")
        clouds = None
        if dep.sim.sensor == "points":
            from runtime.messages import key_for
            from runtime.perception.cloud import KEY, encode_cloud
            from runtime.sim.pointcloud import PointCloudSim

            clouds = PointCloudSim(scenario, seed, world, schedule)
            pub_points = session.declare_publisher(key_for(ctx.vehicle_id, KEY))
        pub_pose = node.publisher("vehicle/pose")
        pub_epoch = node.publisher("sim/epoch")
        # t = 0 once the vehicle's side is up: a detection published before the tracker listens
        # is lost, and the scenario's first seconds (the acquisition) would run without it.
        wait_until_up(session, ctx.vehicle_id, dep.sim.start_when_up, dep.sim.start_timeout_s, ctx.stop)
        epoch = time.time() + START_DELAY_S
        # The lidar's frames are due on the monotonic clock (mono_epoch + t) and stamped with the
        # wall clock at that instant, as a lidar driver on the vehicle's computer stamps them: a
        # wall clock stepped under the bench steps the stamps, not the sensor's rate. Scheduled on
        # the wall clock, a step back was a lidar blackout as long as the step and a step forward
        # a burst of every frame owed (tests/test_clock_step.py). The drone's time stays the
        # world's (the emulator's clock is monotonic from an offset taken at its start).
        mono_epoch = time.monotonic() + START_DELAY_S
        # Wall minus monotonic, as the stamps use it: kept while the clocks agree with it to
        # STAMP_OFFSET_SLACK_S (a stamp is then exactly epoch + t, the lockstep schedule's), re-measured
        # once they part by more (a step, or a slew that has added up).
        offset = [epoch - mono_epoch]

        def wall_at(mono: float, now: Arrival) -> float:
            """The wall clock's reading at monotonic time `mono`, by its offset at `now`."""
            now_offset = now.wall - now.mono
            if abs(now_offset - offset[0]) > STAMP_OFFSET_SLACK_S:
                offset[0] = now_offset
            return mono + offset[0]

        def clocks() -> Arrival:
            return read_clocks(time.monotonic, time.time)

        node.subscribe("sim/vehicle_truth", lambda p: track.add(p, clocks()))

        def pose_loop() -> None:
            period = 1.0 / dep.control.pose_rate_hz
            next_tick = time.monotonic()
            while not ctx.stop.is_set():
                # Absolute deadlines: `wait(period)` after the work ran at ~47 Hz instead of 50 on a
                # loaded machine; after a pause it skips ahead rather than bursting.
                next_tick += period
                delay = next_tick - time.monotonic()
                if delay < -period:
                    next_tick = time.monotonic()
                elif delay > 0 and ctx.stop.wait(delay):
                    break
                now = clocks()
                # A localisation stamps its pose when it holds: the truth carried to `now` (the
                # ECU's last state is up to 10 ms old, plus its hop).
                p = track.state_at(now.wall, now)
                if p is None:
                    stale.warning("vehicle/pose", f"no vehicle state for {TRUTH_STALE_S} s: no pose")
                    continue
                dx, dy = veh.pose_noise_m * rng.standard_normal(2)
                x, y = p.x + dx, p.y + dy
                heading = math.remainder(
                    p.heading + math.radians(veh.heading_noise_deg) * rng.standard_normal(), math.tau
                )
                try:
                    pose = VehiclePose(
                        stamp=now.wall,
                        x=float(x),
                        y=float(y),
                        heading=heading,
                        speed=p.speed + veh.speed_noise_mps * float(rng.standard_normal()),
                        steering=p.steer,
                        yaw_rate=p.yaw_rate
                        + math.radians(veh.yaw_rate_noise_dps) * float(rng.standard_normal()),
                    )
                except ValidationError as exc:  # a state the bus cannot carry: counted, the loop lives
                    stale.warning("vehicle/pose", f"not a valid pose: {exc.errors()[0]['msg']}")
                    continue
                pub_pose.put(pose)

        def epoch_loop() -> None:
            while not ctx.stop.is_set():
                pub_epoch.put(SimEpoch(stamp=time.time(), epoch=epoch))
                ctx.stop.wait(0.5)

        loops = [
            threading.Thread(target=pose_loop, name="pose", daemon=True),
            threading.Thread(target=epoch_loop, name="epoch", daemon=True),
        ]
        for loop in loops:
            loop.start()
        for k in range(len(schedule)):
            due = mono_epoch + float(schedule.t[k])
            if ctx.stop.wait(max(0.0, due - time.monotonic())):
                break
            # Late (a render, a loaded machine), the frame keeps its instant: its stamp and the pose
            # there, between the states held since.
            now = clocks()
            t_frame = wall_at(due, now)
            if clouds is not None:
                cloud = clouds.frame(k, track.pose_at(t_frame, now), mount)
                # The sensor's stamp: the wall clock at the frame's instant, as for detections.
                pub_points.put(encode_cloud(t_frame, cloud.points, cloud.intensity, seq=k))
                continue
            objects: tuple[Detection3D, ...] = ()
            state = track.state_at(t_frame, now) if schedule.detected[k] else None
            if state is not None:
                pose = Pose2D(state.x, state.y, state.heading)
                p_t = global_to_turntable(world.drone_position(float(schedule.t[k])), pose, mount)
                p_t = p_t + schedule.noise[k]
                try:
                    objects = (
                        Detection3D(x=float(p_t[0]), y=float(p_t[1]), z=drone_z, score=SIM_DETECTION_SCORE),
                    )
                except ValidationError as exc:  # beyond the sensor's range: a frame without the target
                    stale.warning("sensor/detections", f"not a valid detection: {exc.errors()[0]['msg']}")
            pub_det.put(SensorDetections(stamp=t_frame, objects=objects))
        ctx.stop.wait()
        # Before the node undeclares its publishers: a loop between its stop check and its put
        # raised "Undeclared publisher" into its thread at SIGTERM (a traceback in world.log).
        for loop in loops:
            loop.join(timeout=2.0)
    return 0
