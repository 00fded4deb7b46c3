"""The closed loop in lockstep: scenario -> lidar -> estimator -> predictor -> controller -> vehicle.

Each runs at its own rate on simulated time: the lidar at its (irregular) frame stamps, the
estimator and predictor on every frame, the controller every control period, the vehicle dynamics
in fixed sub-steps inside `VehicleSim.step`. Events are merged in time order; the vehicle is
integrated exactly up to each event, so a lidar frame sees the vehicle where it really is at the
frame's stamp. The controller acts on the newest forecast (absolute-time points, so it needs no
resampling when it runs between frames) and on the vehicle as its localisation sees it (the
scenario's pose, speed and yaw-rate noise, as the distributed controller's poses carry it); the
errors are measured from the true vehicle.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import numpy as np

from runtime.controller import make_controller
from runtime.controller.base import Command, VehicleState
from runtime.estimator.base import Estimate, Estimator, Odometry
from runtime.geometry import Pose2D, lateral_component
from runtime.predictor import TrajectoryPredictor
from runtime.predictor.base import Forecast
from runtime.predictor.history import ForecastHistory
from runtime.scenario.model import Scenario
from runtime.sim.lidar import LidarSchedule, make_schedule, measured_odometry, mount_of
from runtime.sim.lockstep import DirectDetections, EstimationRun, FrameSource
from runtime.sim.world import World, make_world
from runtime.vehicle.models import VehicleSim
from runtime.vehicle.params import VehicleParams


@dataclass
class TrackingRun:
    seed: int
    t: np.ndarray  # (M,) control ticks
    vehicle: np.ndarray  # (M, 5) x, y, heading, speed, steer at the tick
    truth: np.ndarray  # (M, 2) drone ground position at the tick
    stage: np.ndarray  # (M,)
    error: np.ndarray  # (M,) Euclidean distance vehicle reference point -> drone
    lateral: np.ndarray  # (M,) signed component across the drone's path (left +)
    command: np.ndarray  # (M, 2) speed, steer commanded
    status: list[str] = field(default_factory=list)
    step_ms: list[float] = field(default_factory=list)
    qp_ms: list[float] = field(default_factory=list)
    step_cpu_ms: list[float] = field(default_factory=list)  # the MPC step's thread CPU time
    predict_ms: list[float] = field(default_factory=list)
    qp_failures: int = 0
    fallbacks: int = 0
    standing: int = 0  # ticks the law held its steering at rest, told to stand (no plan solved)
    frame_status: list[str] = field(default_factory=list)  # per lidar frame, the driving estimator's
    forecast_ok: list[bool] = field(default_factory=list)  # per forecast handed to the controller
    reanchored: int = 0  # the driving estimator's re-anchorings (re-initialisations that kept the track)
    # Per lidar frame: truth, detections and the driving and shadow estimators' outputs, in the
    # same form as an open-loop run, so the estimation and prediction tables come from the very
    # data the closed loop produced (the vehicle drives as the tracker makes it drive).
    estimation: EstimationRun | None = None


def _localisation_noise(scenario: Scenario, seed: int, n_ticks: int) -> np.ndarray:
    """Per tick (dx, dy, dheading, dspeed, dyaw_rate): the localisation errors the controller's
    state carries, the scenario's noise like the distributed world node's poses; drawn up front
    from the seed (its own stream), so every controller sees the same errors."""
    veh = scenario.vehicle
    std = np.array(
        [
            veh.pose_noise_m,
            veh.pose_noise_m,
            np.radians(veh.heading_noise_deg),
            veh.speed_noise_mps,
            np.radians(veh.yaw_rate_noise_dps),
        ]
    )
    return std * np.random.default_rng([seed, 0xC7A1]).standard_normal((n_ticks, 5))


def _measured_state(true: VehicleState, noise: np.ndarray) -> VehicleState:
    """What the controller knows of the vehicle: its localisation, as the distributed controller
    gets it from a pose (noisy position, heading, speed and yaw rate; the wheels' steering angle
    as measured; no lateral speed: a pose does not carry one)."""
    dx, dy, dh, dv, dw = (float(v) for v in noise)
    return VehicleState(
        true.t,
        true.x + dx,
        true.y + dy,
        true.heading + dh,
        true.speed + dv,
        true.steer,
        true.yaw_rate + dw,
    )


def run_tracking(
    scenario: Scenario,
    seed: int,
    estimator: Estimator,
    predictor: TrajectoryPredictor,
    controller_name: str,
    controller_params: dict,
    vehicle_params: VehicleParams,
    *,
    forecast_horizon_s: float = 2.0,
    forecast_step_s: float = 0.1,
    history_len: int = 150,
    forecast_max_lost_s: float = math.inf,
    shadows: Mapping[str, Estimator] | None = None,
    tick_times: np.ndarray | None = None,
    source: Callable[[World, LidarSchedule], FrameSource] | None = None,
) -> TrackingRun:
    """One seed's closed loop. `shadows` are estimators fed the same frames and odometry as the
    driving one, without acting: every estimator is judged on identical data. `tick_times`: the
    controller's ticks (s, increasing) instead of every control period, e.g. the distributed
    controller's phase-locked ticks (runtime/nodes/tick_schedule.py); the controller still
    assumes its own period between ticks, which is what such a run measures.
    `forecast_max_lost_s`: the tracker node's bound (`tracking.forecast_max_lost_s`): a forecast
    whose newest detection taken is older is handed over not ok (the controller brakes).
    `source` (built from the run's world and schedule) replaces the direct detections
    (`DirectDetections`), e.g. by the point-cloud chain (runtime/sim/cloud_chain.py), gated against
    the driving estimator's last estimate as the distributed bridge gates against target/estimate."""
    world = make_world(scenario, seed)
    schedule = make_schedule(scenario, seed)
    frames = (source or DirectDetections)(world, schedule)
    previous: Estimate | None = None
    mount = mount_of(scenario.lidar)
    controller = make_controller(controller_name, controller_params, vehicle_params)
    period = float(getattr(controller.params, "dt", 0.05))
    start = scenario.vehicle.start
    sim = VehicleSim(
        vehicle_params,
        VehicleState(0.0, start.x, start.y, np.radians(start.heading_deg), 0.0, 0.0),
    )
    estimator.reset()
    offsets = np.arange(0.0, forecast_horizon_s + 1e-9, forecast_step_s)
    # The tracker node's forecast history (runtime/predictor/history.py)
    history = ForecastHistory(history_len)
    forecast: Forecast | None = None
    command = Command(0.0, 0.0)
    if tick_times is None:
        ticks = np.arange(int(scenario.duration_s / period) + 1) * period
    else:
        ticks = np.asarray(tick_times, dtype=float)
        if ticks.ndim != 1 or np.any(np.diff(ticks) <= 0) or not np.all(np.isfinite(ticks)):
            raise ValueError("tick_times must be finite and strictly increasing")
    n_ticks = int(ticks.size)
    localisation = _localisation_noise(scenario, seed, n_ticks)
    rec_vehicle = np.zeros((n_ticks, 5))
    rec_command = np.zeros((n_ticks, 2))
    run_status: list[str] = []
    step_ms: list[float] = []
    qp_ms: list[float] = []
    step_cpu_ms: list[float] = []
    predict_ms: list[float] = []
    frame_status: list[str] = []
    forecast_ok: list[bool] = []
    qp_failures = fallbacks = standing = 0
    frame_i, now = 0, 0.0
    n_frames = len(schedule)
    shadows = dict(shadows or {})
    est_rec = EstimationRun.start(scenario, seed, world, schedule, shadows)
    for k, t_tick in enumerate(ticks):
        # Lidar frames up to this tick, each with the vehicle where it is at the frame's stamp.
        while frame_i < n_frames and schedule.t[frame_i] <= t_tick:
            t_frame = float(schedule.t[frame_i])
            if t_frame > now:
                sim.step(command, t_frame - now)
                now = t_frame
            st = sim.state
            true = Odometry(Pose2D(st.x, st.y, st.heading), st.speed, st.yaw_rate)
            odom = measured_odometry(schedule, frame_i, true)
            frame = frames.frame(frame_i, est_rec.truth[frame_i], true.pose, odom, previous)
            est = estimator.step(frame, odom)
            previous = est if est.valid else None
            frame_status.append(est.status)
            est_rec.record_frame(frame_i, frame, odom, true.pose, mount, shadows)
            if est.valid:
                # Cleared on a new track, rewritten after a re-anchoring, then appended
                history.add(est.t, est.position, est.status, getattr(estimator, "reanchoring", None))
                query = t_frame + offsets
                lost = history.lost_s(est.t)
                if not lost <= forecast_max_lost_s:
                    # The node withholds it, unpredicted (runtime/nodes/tracker.py), and its
                    # controller stops on the silence; here the controller brakes on a forecast
                    # that is not ok (holding the estimate, as a predictor's not-ok forecast does).
                    hold = np.tile(est.position, (query.size, 1))
                    forecast = Forecast(query, hold, ok=False, reason=f"no detection taken for {lost:.1f} s")
                else:
                    t0 = time.perf_counter()
                    # The node's forecast: from the second rejection on, fitted to the history
                    # before the last detection taken (runtime/predictor/history.py)
                    forecast = history.forecast(predictor, query)
                    predict_ms.append((time.perf_counter() - t0) * 1e3)
                forecast_ok.append(bool(forecast.ok))
            frame_i += 1
        if t_tick > now:
            sim.step(command, t_tick - now)
            now = t_tick
        st = sim.state
        if forecast is None:
            command, status = Command(0.0, st.steer), "waiting"
        else:
            c0 = time.thread_time()
            out = controller.step(_measured_state(st, localisation[k]), forecast)
            cpu_ms = (time.thread_time() - c0) * 1e3
            command, status = out.command, out.status
            d = out.diagnostics
            # A standing tick solves nothing (the MPC holds its angle): the step's figure is the
            # linearisation, build and solve of the ticks that plan.
            standing += bool(d.get("standing"))
            if "mpc_step_ms" in d and not d.get("standing"):
                step_ms.append(d["mpc_step_ms"])
                # Beside the wall time: the benches run one closed loop per core, and a wall
                # time's tail is partly the other processes' (CPU time is what the step costs).
                step_cpu_ms.append(cpu_ms)
            if "qp_solve_ms" in d:
                qp_ms.append(d["qp_solve_ms"])
            qp_failures = int(d.get("qp_failures", qp_failures))
            fallbacks += status == "fallback"
        rec_vehicle[k] = (st.x, st.y, st.heading, st.speed, st.steer)
        rec_command[k] = (command.speed, command.steer)
        run_status.append(status)
    truth = world.drone_position(ticks)
    err_vec = rec_vehicle[:, :2] - truth
    return TrackingRun(
        seed=seed,
        t=ticks,
        vehicle=rec_vehicle,
        truth=truth,
        stage=np.array([scenario.stage_kind(float(t)) for t in ticks]),
        error=np.hypot(*err_vec.T),
        lateral=lateral_component(err_vec, world.drone_heading(ticks)),
        command=rec_command,
        status=run_status,
        step_ms=step_ms,
        qp_ms=qp_ms,
        step_cpu_ms=step_cpu_ms,
        predict_ms=predict_ms,
        qp_failures=qp_failures,
        fallbacks=fallbacks,
        standing=standing,
        frame_status=frame_status,
        forecast_ok=forecast_ok,
        reanchored=int(getattr(estimator, "reanchored_total", 0)),
        estimation=est_rec,
    )
