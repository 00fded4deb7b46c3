"""The virtual bench's world: the drone's truth, the lidar's 3-D detections, the vehicle's pose.

Real time: t = 0 is the epoch it publishes on sim/epoch (the drone emulator uses it, so the MAVLink
truth and the lidar see the same drone). Lidar frames follow the seeded schedule of the lockstep
simulator (`make_schedule`): same times, dropouts and noise for the same seed, due on the
monotonic clock and stamped with the wall clock at their instant (epoch + t while the wall clock
is not stepped). Each frame is seen from the vehicle's true pose, which the simulated ECU
publishes on sim/vehicle_truth; the world extrapolates it to the frame's stamp. With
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

from runtime.geometry import Pose2D, global_to_turntable
from runtime.messages import Detection3D, SensorDetections, SimEpoch, VehiclePose, health_key, health_keys
from runtime.nodes.pose_history import extrapolate
from runtime.nodes.settings import NodeContext
from runtime.nodes.sim_calibration import SIM_DETECTION_SCORE, check_sim_calibration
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


def fresh_truth(state: VehiclePose, now: float) -> VehiclePose | None:
    """The vehicle's true state if the physics is running (at most TRUTH_STALE_S old), else None."""
    return state if now - state.stamp <= TRUTH_STALE_S else None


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
    lock = threading.Lock()
    truth: list[VehiclePose] = []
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

        def wall_at(mono: float) -> float:
            """The wall clock's reading at monotonic time `mono`."""
            now_offset = time.time() - time.monotonic()
            if abs(now_offset - offset[0]) > STAMP_OFFSET_SLACK_S:
                offset[0] = now_offset
            return mono + offset[0]

        def on_truth(p: VehiclePose) -> None:
            with lock:
                truth[:] = [p]

        node.subscribe("sim/vehicle_truth", on_truth)

        def true_state(now: float) -> VehiclePose:
            with lock:
                if truth:
                    return truth[0]
            heading = math.radians(start.heading_deg)
            return VehiclePose(stamp=now, x=start.x, y=start.y, heading=heading, speed=0.0, steering=0.0)

        def fresh_state(now: float) -> VehiclePose | None:
            return fresh_truth(true_state(now), now)

        def true_pose_at(t: float) -> Pose2D:
            """The true pose at t: the ECU's last state (100 Hz, over a hop) dead-reckoned to t."""
            p = extrapolate(true_state(t), t)
            return Pose2D(p.x, p.y, p.heading)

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
                now = time.time()
                state = fresh_state(now)
                if state is None:
                    stale.warning("vehicle/pose", f"no vehicle state for {TRUTH_STALE_S} s: no pose")
                    continue
                # A localisation stamps its pose when it holds: the truth carried to `now` (the
                # ECU's last state is up to 10 ms old, plus its hop).
                p = extrapolate(state, now)
                dx, dy = veh.pose_noise_m * rng.standard_normal(2)
                x, y = p.x + dx, p.y + dy
                heading = math.remainder(
                    p.heading + math.radians(veh.heading_noise_deg) * rng.standard_normal(), math.tau
                )
                try:
                    pose = VehiclePose(
                        stamp=now,
                        x=float(x),
                        y=float(y),
                        heading=heading,
                        speed=p.speed + veh.speed_noise_mps * float(rng.standard_normal()),
                        steering=p.steering,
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
            t_frame = wall_at(due)
            if clouds is not None:
                cloud = clouds.frame(k, true_pose_at(t_frame), mount)
                # The sensor's stamp: the wall clock at the frame's instant, as for detections.
                pub_points.put(encode_cloud(t_frame, cloud.points, cloud.intensity, seq=k))
                continue
            objects: tuple[Detection3D, ...] = ()
            if schedule.detected[k] and fresh_state(t_frame) is not None:
                pose = true_pose_at(t_frame)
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
