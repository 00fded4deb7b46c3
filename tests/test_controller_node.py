"""The controller node without I/O: the state its core hands the controller at a tick, and what the node
holds (and its tick schedule) through wall clock steps."""

from __future__ import annotations

import math

import numpy as np
import pytest

from runtime.controller.base import Command, ControlOutput, VehicleState
from runtime.messages import ControlCommand, TargetEstimate, TargetPrediction, VehiclePose
from runtime.nodes.controller import RESTAMP_FROM_S, ControllerCore, HeldInputs, state_at
from runtime.nodes.stamp_step import Arrival
from runtime.nodes.tick_schedule import TickSchedule

T0 = 1_800_000_000.0


def pose(stamp: float, heading: float = 0.0, speed: float = 1.0, yaw_rate: float = 0.0) -> VehiclePose:
    return VehiclePose(
        stamp=stamp, x=2.0, y=-1.0, heading=heading, speed=speed, steering=0.1, yaw_rate=yaw_rate
    )


def test_state_at_dead_reckons_a_straight_line():
    st = state_at(pose(T0, heading=math.pi / 2, speed=1.5), T0 + 0.02)
    assert (st.t, st.x, st.y, st.heading) == pytest.approx((T0 + 0.02, 2.0, -1.0 + 0.03, math.pi / 2))
    assert (st.speed, st.steer) == (1.5, 0.1)


def test_state_at_follows_an_arc_to_second_order():
    v, w, dt = 1.0, 0.8, 0.025  # a tight turn for this vehicle, a long pose age
    st = state_at(pose(T0, speed=v, yaw_rate=w), T0 + dt)
    r = v / w  # the exact arc from heading 0: centre (2, -1 + r)
    exact = (2.0 + r * math.sin(w * dt), -1.0 + r * (1.0 - math.cos(w * dt)))
    assert math.dist((st.x, st.y), exact) < 1e-6
    assert st.heading == pytest.approx(w * dt, rel=1e-5)  # (T0 + dt) - T0: float64 at epoch seconds


def test_state_at_does_not_run_backwards():
    st = state_at(pose(T0 + 0.01), T0)
    assert (st.t, st.x, st.y) == (T0, 2.0, -1.0)


class _Capture:
    params = None

    def __init__(self) -> None:
        self.states: list[VehicleState] = []

    def step(self, state: VehicleState, forecast) -> ControlOutput:
        self.states.append(state)
        return ControlOutput(Command(0.5, 0.0), "ok", {})

    def reset(self) -> None:
        pass


def test_the_tick_acts_on_the_state_at_the_tick_not_at_the_pose():
    ctl = _Capture()
    core = ControllerCore(ctl, prediction_timeout_s=1.0, pose_timeout_s=0.3)
    pred = TargetPrediction(
        stamp=T0, t=(T0, T0 + 0.1), x=(3.0, 3.1), y=(-1.0, -1.0), method="atp", detection_seq=1
    )
    cmd = core.tick(T0 + 0.018, pose(T0), pred, T0)
    assert cmd.mode == "auto"
    assert ctl.states[-1].t == T0 + 0.018
    assert ctl.states[-1].x == pytest.approx(2.018)


def _shipped_core(pipeline: str = "mpc") -> tuple[ControllerCore, float]:
    from runtime.controller import make_controller
    from runtime.tracker_config import load_tracker, vehicle_path
    from runtime.vehicle.params import load_vehicle

    tracker = load_tracker()
    vehicle = load_vehicle(vehicle_path(tracker))
    ctl = make_controller(
        tracker.pipeline(pipeline).controller, tracker.pipeline_controller_params(pipeline), vehicle
    )
    return ControllerCore(ctl, prediction_timeout_s=0.5, pose_timeout_s=0.3), vehicle.drive.max_accel


def _moving_target(t: float, x0: float, speed: float = 2.0) -> TargetPrediction:
    return TargetPrediction(
        stamp=t,
        t=tuple(t + 0.1 * k for k in range(21)),
        x=tuple(x0 + speed * 0.1 * k for k in range(21)),
        y=(0.0,) * 21,
        method="atp",
    )


def _at(t: float, x: float, speed: float) -> VehiclePose:
    return VehiclePose(stamp=t, x=x, y=0.0, heading=0.0, speed=speed, steering=0.0)


@pytest.mark.parametrize("pipeline", ["mpc", "pp"])
def test_after_a_stale_stop_the_vehicle_sets_off_from_the_speed_it_has(pipeline: str) -> None:
    """The stop cleared the controller's memory and lowered the governor's cap: the first fresh
    command is one acceleration step above standstill, not the 2.5 m/s it had before."""
    from runtime.safety import SpeedGovernor
    from runtime.safety.hooks import govern_command

    core, max_accel = _shipped_core(pipeline)
    gov = SpeedGovernor()
    t, x = T0, 0.0
    for _ in range(60):  # chasing a target that runs away at 2 m/s: full speed
        cmd = govern_command(gov, core.tick(t, _at(t, x, 2.0), _moving_target(t, x + 1.5), t), t, 1e-3, 2.0)
        x, t = x + 0.1, t + 0.05
    assert cmd.mode == "auto" and cmd.speed > 2.0
    old = _moving_target(t, x + 1.5)
    for _ in range(60):  # 3 s without predictions: standby; the ECU brings the vehicle to rest
        cmd = govern_command(gov, core.tick(t, _at(t, x, 0.0), old, t), t, 1e-3, 0.0)
        t += 0.05
    assert (cmd.mode, cmd.qp_status, core.resets) == ("standby", "stale", 1)
    cmd = govern_command(gov, core.tick(t, _at(t, x, 0.0), _moving_target(t, x + 1.5), t), t, 1e-3, 0.0)
    assert cmd.mode == "auto"
    assert 0.0 < cmd.speed <= max_accel * 0.05 + 1e-9


@pytest.mark.parametrize("pipeline", ["mpc", "pp"])
def test_the_first_command_after_the_start_is_one_acceleration_step(pipeline: str) -> None:
    """The shipped tracker file's cascade max_accel = 5 made the first command from rest 0.25 m/s
    in one tick (5 m/s^2) against the vehicle file's 1 m/s^2: the vehicle file's limit binds now."""
    core, max_accel = _shipped_core(pipeline)
    cmd = core.tick(T0, _at(T0, 0.0, 0.0), _moving_target(T0, 3.0), T0)
    assert cmd.mode == "auto" and 0.0 < cmd.speed <= max_accel * 0.05 + 1e-9, cmd.speed


@pytest.mark.parametrize(
    ("shift", "mode"), [(0.0, "auto"), (-30.0, "standby"), (30.0, "standby"), (-2.5, "standby")]
)
def test_a_fresh_prediction_whose_times_miss_the_tick_is_stale(shift: float, mode: str) -> None:
    core, _ = _shipped_core()
    pred = _moving_target(T0, 1.0, speed=1.0)
    moved = pred.model_copy(update={"t": tuple(s + shift for s in pred.t)})  # the stamp stays fresh
    cmd = core.tick(T0 + 0.05, _at(T0 + 0.05, 0.0, 1.0), moved, T0)
    assert cmd.mode == mode
    assert cmd.qp_status == ("solved" if mode == "auto" else "stale")


@pytest.mark.parametrize(("pose_ahead", "pred_ahead"), [(5.0, 0.0), (0.0, 5.0)])
def test_inputs_stamped_ahead_of_the_clock_are_stale(pose_ahead: float, pred_ahead: float) -> None:
    """A wall clock stepped back leaves the last pose (or prediction) stamped in the future. Such
    a pose never aged past the timeout: with no pose after it, every tick for 5 s was auto, the
    vehicle dead-reckoned as standing still, and the cascade drove up to 2.5 m/s."""
    core, _ = _shipped_core()
    modes = []
    for k in range(90):  # until each is 0.55 s ahead, beyond the subscriptions' 0.05 and 0.25 s
        t = T0 + 0.05 * k
        pred = _moving_target(t, 1.5, speed=1.0)
        if pred_ahead:
            pred = pred.model_copy(update={"stamp": T0 + pred_ahead})
        modes.append(core.tick(t, _at(T0 + pose_ahead if pose_ahead else t, 0.0, 1.0), pred, t).mode)
    assert modes == ["standby"] * 90
    t = T0 + 0.05 * 100
    assert core.tick(t, _at(t, 0.0, 1.0), _moving_target(t, 1.5, speed=1.0), t).mode == "auto"
    near = core.tick(t, _at(t + 0.04, 0.0, 1.0), _moving_target(t + 0.2, 1.5, speed=1.0), t)
    assert near.mode == "auto"  # within what the subscriptions admit (0.05 s, 0.25 s ahead)


def test_a_stop_the_governor_makes_clears_the_controller_memory() -> None:
    """5 s with the target lost: the governor holds the vehicle in standby, the wheels at 0. The
    MPC's steering memory went on from the commands it computed (0.39 rad), and the first command
    after reacquisition jumped there against its 0.06 rad increment bound."""
    from runtime.safety import SpeedGovernor

    core, _ = _shipped_core("mpc")
    gov = SpeedGovernor()

    def beside(t: float) -> TargetPrediction:  # 2 m ahead, 1.5 m to the left, moving at 1 m/s
        return TargetPrediction(
            stamp=t, t=tuple(t + 0.1 * k for k in range(21)), x=tuple(2.0 + 0.1 * k for k in range(21)),
            y=(1.5,) * 21, method="atp",
        )  # fmt: skip

    for k in range(100):  # the last real detection at T0
        t = T0 + 0.05 * k
        cmd = core.governed(gov, core.tick(t, _at(t, 0.0, 0.0), beside(t), t), T0, 1e-3, 0.0)
    assert cmd.mode == "standby" and not core.engaged and core.resets == 1
    t += 0.05  # reacquired, the wheels still at 0
    cmd = core.governed(gov, core.tick(t, _at(t, 0.0, 0.0), beside(t), t), t, 1e-3, 0.0)
    assert cmd.mode == "auto" and 0.0 < cmd.steer <= core.controller.max_increment + 1e-9


def test_a_non_finite_command_is_a_stop_that_clears_the_memory() -> None:
    """A forecast the bus admits that overflows the cascade (1e5 m in 5e-324 s: an infinite target
    speed): the NaN command raised out of the tick, and the cascade kept NaN as its last command,
    so the next tick's rate limit let the speed jump from 0 to 2.5 m/s."""
    core, max_accel = _shipped_core("mpc")
    far = _moving_target(0.0, 10.0, speed=2.0)
    assert core.tick(0.0, _at(0.0, 0.0, 0.0), far, 0.0).mode == "auto"
    bad = TargetPrediction(
        stamp=0.0, t=(0.0, 5e-324, 0.3), x=(1.0, 1e5, 1.5), y=(0.0, -1e5, 0.0), method="atp"
    )
    cmd = core.tick(0.0, _at(0.0, 0.0, 0.0), bad, 0.0)
    assert (cmd.mode, cmd.qp_status, core.resets) == ("standby", "error", 1)
    nxt = core.tick(0.05, _at(0.05, 0.0, 0.0), _moving_target(0.05, 10.0, speed=2.0), 0.05)
    assert nxt.mode == "auto" and 0.0 < nxt.speed <= max_accel * 0.05 + 1e-9  # the cascade's own rate limit


def test_a_forecast_horizon_within_the_prediction_timeout_is_a_config_error() -> None:
    from runtime.errors import ConfigError
    from runtime.nodes.controller import check_forecast_covers_timeout
    from runtime.tracker_config import load_tracker

    check_forecast_covers_timeout(load_tracker(), 0.5)  # the shipped 2 s horizon
    short = load_tracker(overrides={"tracking.forecast_horizon_s": 0.3})
    with pytest.raises(ConfigError, match=r"tracking.forecast_horizon_s \(0.3 s\) must exceed"):
        check_forecast_covers_timeout(short, 0.5)


def test_a_vehicle_beyond_what_the_command_frame_carries_is_a_config_error() -> None:
    from runtime.drivers.can.codec import CanCodec
    from runtime.errors import ConfigError
    from runtime.nodes.controller import check_vehicle_fits_can
    from runtime.vehicle.params import load_vehicle

    codec = CanCodec()  # deploy/can/ugv.dbc: steering +-0.6 rad, speed +-3 m/s
    check_vehicle_fits_can(load_vehicle(), "ugv.toml", codec)  # the shipped 0.5 rad, 2.5 m/s
    wide = load_vehicle(overrides={"steering.max_angle": 0.8})
    with pytest.raises(
        ConfigError, match=r"ugv.toml: steering.max_angle \(0.8\) exceeds .* UGV_Command.SteerFront"
    ):
        check_vehicle_fits_can(wide, "ugv.toml", codec)
    fast = load_vehicle(overrides={"drive.max_speed": 4.0})
    with pytest.raises(ConfigError, match=r"drive.max_speed \(4\) exceeds .* UGV_Command.SpeedSetpoint"):
        check_vehicle_fits_can(fast, "ugv.toml", codec)


def test_a_vehicle_steering_beyond_the_bus_bound_is_refused_at_load() -> None:
    # A limit above control/command's bound (1 rad) made every tick of a tight turn raise in the
    # controller node (the command message refused the steer) and the vehicle went to standby.
    from runtime.errors import ConfigError
    from runtime.vehicle.params import load_vehicle

    with pytest.raises(
        ConfigError, match=r"ugv.toml: 1 invalid.*\n  steering.max_angle: Input should be less"
    ):
        load_vehicle(overrides={"steering.max_angle": 1.2})
    with pytest.raises(ConfigError, match=r"drive.max_speed: Input should be less"):
        load_vehicle(overrides={"drive.max_speed": 25.0})


@pytest.mark.parametrize("which", ["pose", "prediction"])
def test_inputs_held_beyond_their_timeout_are_stale_whatever_their_stamps_say(which: str) -> None:
    """A wall clock stepped back by 5 s: 5 s later it re-reaches the last stamps before the step,
    which then read as fresh though the node has held them for 5 s (the whole bench with its clock
    stepped: tests/test_clock_step.py). The monotonic holding time decides too."""
    core, _ = _shipped_core()
    t = T0 + 1.0
    fresh = core.tick(t, _at(t, 0.0, 1.0), _moving_target(t, 1.5, speed=1.0), t, held_s=(0.01, 0.01))
    assert fresh.mode == "auto"
    held = (5.0, 0.01) if which == "pose" else (0.01, 5.0)
    cmd = core.tick(t, _at(t, 0.0, 1.0), _moving_target(t, 1.5, speed=1.0), t, held_s=held)
    assert (cmd.mode, cmd.speed, cmd.qp_status) == ("standby", 0.0, "stale")
    # Within each timeout (shipped: pose 0.3 s, prediction 0.5 s): still auto.
    ok = core.tick(t, _at(t, 0.0, 1.0), _moving_target(t, 1.5, speed=1.0), t, held_s=(0.2, 0.2))
    assert ok.mode == "auto"


# -- wall clock steps: what the node holds and its schedule (HeldInputs) --------------------------

MONO = 100.0  # the monotonic clock when the wall clock reads T0 (before any step)


def _clocks(mono: float, step: float = 0.0) -> Arrival:
    """An instant on both clocks; `step`: how far the wall clock has stepped by then."""
    return Arrival(mono, T0 + (mono - MONO) + step)


def _pred(stamp: float) -> TargetPrediction:
    """A prediction made from the frame stamped `stamp`: 2 s of forecast, 0.1 s apart."""
    return TargetPrediction(
        stamp=stamp, t=tuple(stamp + 0.1 * k for k in range(21)), x=tuple(3.0 + 0.1 * k for k in range(21)),
        y=(-1.0,) * 21, method="atp", detection_seq=1,
    )  # fmt: skip


def _estimate(stamp: float) -> TargetEstimate:
    cov = ((0.001, 0.0), (0.0, 0.001))
    return TargetEstimate(stamp=stamp, x=3.0, y=-1.0, vx=1.0, vy=0.0, covariance=cov, status="updated")


def _core() -> ControllerCore:
    return ControllerCore(_Capture(), prediction_timeout_s=0.5, pose_timeout_s=0.3)


def _tick_on(core: ControllerCore, held: HeldInputs, now: Arrival) -> ControlCommand:
    """A tick at `now` on what the node holds (the schedule aside)."""
    pose_, pred, arrival, held_s, _, _ = held.inputs(now)
    return core.tick(now.wall, pose_, pred, arrival, now.wall, 0, held_s)


@pytest.mark.parametrize("step", [-0.065, -0.08])
def test_a_pose_held_across_a_small_step_back_is_restamped_not_read_from_the_future(step: float) -> None:
    """The machine's clock 65-80 ms back between a pose and the next prediction's arrival. The node
    restamped only from 0.1 s: the pose read 55-70 ms ahead of the new clock, beyond the 50 ms its
    subscription admits, which the tick takes for a pose that never aged: standby at the arrival
    tick, the ECU braking for it."""
    core, held = _core(), HeldInputs(TickSchedule(0.05))
    held.on_pose(pose(T0 + 0.020), _clocks(MONO + 0.021))
    now = _clocks(MONO + 0.030, step)  # the step at MONO + 0.025; the prediction of the frame at T0 arrives
    held.on_prediction(_pred(T0), now)
    assert held.inputs(now).pose.stamp == pytest.approx(T0 + 0.020 + step, abs=1e-9)
    cmd = _tick_on(core, held, now)
    assert (cmd.mode, cmd.qp_status) == ("auto", "none")  # not "stale"


@pytest.mark.parametrize("step", [0.5, 1.0, 3.0, 1e5])
def test_what_was_stamped_just_before_a_step_forward_is_as_fresh_after_it(step: float) -> None:
    """The machine's clock steps forward between a lidar frame's stamp and the arrival of the
    prediction made from it (~30 ms), and a pose published just before the step arrives just after
    it. Read on the new clock each was a step old: the arrival tick and its follow-up commanded
    standby (at 9 of 25 step instants within a frame, for any step from 0.5 s). Stamped on the clock
    before the step, they are restamped with what was held then."""
    core, held = _core(), HeldInputs(TickSchedule(0.05))
    held.on_pose(pose(T0 - 0.001), _clocks(MONO))  # the node's clock read before the step
    # Published at MONO + 0.009, the step at MONO + 0.0095, arrived at MONO + 0.010:
    held.on_pose(pose(T0 + 0.009), _clocks(MONO + 0.010, step))
    now = _clocks(MONO + 0.035, step)
    held.on_prediction(_pred(T0 + 0.005), now)  # the frame stamped between the read and the step
    got = held.inputs(now)
    assert got.pose.stamp == pytest.approx(T0 + 0.009 + step, abs=1e-6)
    assert got.pred.stamp == pytest.approx(T0 + 0.005 + step, abs=1e-6)
    assert got.pred.t[-1] == pytest.approx(T0 + 2.005 + step, abs=1e-6)
    assert got.arrival == now.wall
    assert _tick_on(core, held, now).mode == "auto"
    assert _tick_on(core, held, _clocks(MONO + 0.05, step)).mode == "auto"  # the follow-up
    # What is stamped on the new clock after the step is judged by its stamps as before.
    held.on_prediction(_pred(T0 + 0.1 + step), _clocks(MONO + 0.13, step))
    assert held.inputs(_clocks(MONO + 0.13, step)).pred.stamp == T0 + 0.1 + step


@pytest.mark.parametrize("step", [-1e5, -3.0, -0.4, 0.4, 3.0, 1e5])
def test_what_a_step_makes_stale_stays_stale_when_restamped(step: float) -> None:
    """Restamping keeps each input's age on the monotonic clock: a pose and a prediction held 2 s
    are 2 s old after the step, whichever way it went."""
    core, held = _core(), HeldInputs(TickSchedule(0.05))
    held.on_pose(pose(T0), _clocks(MONO))
    held.on_prediction(_pred(T0 - 0.03), _clocks(MONO))
    assert _tick_on(core, held, _clocks(MONO + 0.01)).mode == "auto"
    held.on_estimate(_estimate(T0 + 0.5), _clocks(MONO + 0.5))  # estimates come on, the rest does not
    now = _clocks(MONO + 2.0, step)  # the step at MONO + 1
    got = held.inputs(now)
    assert now.wall - got.pose.stamp == pytest.approx(2.0, abs=1e-5)
    assert now.wall - got.pred.stamp == pytest.approx(2.03, abs=1e-5)
    assert now.wall - got.update == pytest.approx(1.5, abs=1e-5)
    cmd = _tick_on(core, held, now)
    assert (cmd.mode, cmd.speed, cmd.qp_status) == ("standby", 0.0, "stale")


@pytest.mark.parametrize("step", [3.0, 0.6])
def test_a_step_of_this_computer_alone_still_stops_on_its_senders_stamps(step: float) -> None:
    """The computer's clock steps forward, its sensors' does not: what they stamp after the step
    reads `step` old, stale; what they stamped before the read that saw the step is on the clock
    before it, as fresh as it is."""
    core, held = _core(), HeldInputs(TickSchedule(0.05))
    held.on_pose(pose(T0), _clocks(MONO + 0.001))
    held.on_prediction(_pred(T0 - 0.03), _clocks(MONO + 0.001))
    # The step at MONO + 0.01; the sensors' stamps stay on the old clock (T0 at MONO).
    held.on_pose(pose(T0 + 0.02), _clocks(MONO + 0.021, step))  # the first read after the step
    assert _tick_on(core, held, _clocks(MONO + 0.022, step)).mode == "auto"
    held.on_pose(pose(T0 + 0.04), _clocks(MONO + 0.041, step))
    cmd = _tick_on(core, held, _clocks(MONO + 0.042, step))
    assert (cmd.mode, cmd.qp_status) == ("standby", "stale")
    held.on_prediction(_pred(T0 + 0.07), _clocks(MONO + 0.1, step))
    held.on_pose(pose(T0 + 0.1), _clocks(MONO + 0.101, step))
    assert _tick_on(core, held, _clocks(MONO + 0.102, step)).mode == "standby"


@pytest.mark.parametrize("pose_first", [False, True])
def test_a_step_back_after_a_step_forward_leaves_new_stamps_as_they_are(pose_first: bool) -> None:
    """1 s forward, then 3 s back 0.45 s later: a frame stamped on the clock stepped back to, read
    against the step forward, looked made before it and was restamped 2 s old."""
    core, held = _core(), HeldInputs(TickSchedule(0.05))
    held.on_pose(pose(T0), _clocks(MONO))
    held.on_pose(pose(T0 + 1.02), _clocks(MONO + 0.021, 1.0))  # the step forward at MONO + 0.01
    if pose_first:  # the step back seen first by a pose, else by the prediction
        held.on_pose(pose(T0 + 0.46 - 2.0), _clocks(MONO + 0.461, -2.0))
    now = _clocks(MONO + 0.53, -2.0)
    held.on_prediction(_pred(T0 + 0.5 - 2.0), now)  # the frame stamped at MONO + 0.5
    held.on_pose(pose(T0 + 0.529 - 2.0), now)
    assert held.inputs(now).pred.stamp == T0 + 0.5 - 2.0
    assert _tick_on(core, held, now).mode == "auto"


def test_steps_under_the_threshold_add_up_on_what_is_held() -> None:
    """Two steps back of 20 ms, each under RESTAMP_FROM_S, with a pose between them: one watch
    marked at every pose forgot each, while the prediction held across both read 40 ms ahead of
    the clock (its forecast taken 40 ms early). Each input's own clock counts both."""
    held = HeldInputs(TickSchedule(0.05))
    assert 0.006 < RESTAMP_FROM_S < 0.012
    held.on_prediction(_pred(T0 - 0.03), _clocks(MONO))
    held.on_pose(pose(T0 + 0.01 - 0.006), _clocks(MONO + 0.011, -0.006))  # the first step at MONO + 0.005
    held.on_pose(pose(T0 + 0.03 - 0.012), _clocks(MONO + 0.031, -0.012))  # the second at MONO + 0.02
    got = held.inputs(_clocks(MONO + 0.04, -0.012))
    assert got.pred.stamp == pytest.approx(T0 - 0.042, abs=1e-9)
    assert got.pose.stamp == T0 + 0.03 - 0.012  # stamped on the clock it is read on


def _node_ticks(held: HeldInputs, step_at: float, step: float, until: float) -> list[float]:
    """The monotonic times of the node's ticks, driven as run() drives HeldInputs: a pose every
    20 ms, 1 ms after its stamp; a prediction 30 ms after its frame at 10 Hz, with the arrival tick
    in its callback; the main loop waking when the schedule says (at most 0.1 s on) or after a
    prediction. The wall clock steps by `step` at `step_at` (monotonic), the stamps with it."""

    def wall(mono: float) -> float:
        return _clocks(mono, step if mono >= step_at else 0.0).wall

    ticks: list[float] = []
    wake_at, res = MONO, 0.0005
    for k in range(round((until - MONO) / res)):
        mono = MONO + k * res
        now, woken = Arrival(mono, wall(mono)), False
        if k % 40 == 2:
            held.on_pose(pose(wall(mono - 0.001)), now)
        if k % 200 == 60:
            held.on_prediction(_pred(wall(mono - 0.03)), now)
            if held.take(now) is not None:  # the arrival tick, in the callback
                ticks.append(mono)
            woken = True
        while woken or mono >= wake_at - 1e-12:
            woken = False
            due = held.next_tick(now)[0]
            if due > now.wall:
                wake_at = mono + min(due - now.wall, 0.1)
            elif held.take(now) is not None:
                ticks.append(mono)
    return ticks


def test_the_tick_schedule_keeps_its_time_through_a_small_step_back() -> None:
    """0.15 s back just after a follow-up tick. Too small for the schedule to tell from jitter,
    its next tick was due on the old clock, 0.15 s late, and the next prediction (stamped 0.05 s
    before the newest it had seen) was no news to it: 0.18 s between two commands, beside the
    ECU's 0.2 s timeout. Moved with the node's clock, it ticks within 2 periods throughout."""
    held = HeldInputs(TickSchedule(0.05, lead=0.003))
    ticks = _node_ticks(held, MONO + 0.86, -0.15, MONO + 1.6)  # follow-ups at 0.047 past each 0.1 s
    gaps = np.diff([t for t in ticks if t > MONO + 0.5])
    assert len(gaps) >= 20 and gaps.max() <= 2 * 0.05 + 1e-6
    assert held.schedule.ticks_per_frame() == 2  # the frame period kept: 20 Hz on


def test_a_holding_time_that_says_nothing_is_stale() -> None:
    core = _core()
    pred = _pred(T0)
    for held_s in ((math.nan, 0.0), (0.0, math.nan), (math.inf, 0.0)):
        cmd = core.tick(T0 + 0.01, pose(T0), pred, T0, held_s=held_s)
        assert (cmd.mode, cmd.qp_status) == ("standby", "stale")


@pytest.mark.parametrize("now", [math.nan, math.inf])
def test_a_tick_time_that_is_no_number_raises_before_the_controller_steps(now: float) -> None:
    """It stepped the controller with NaN time, then the command refused the stamp."""
    ctl = _Capture()
    core = ControllerCore(ctl, prediction_timeout_s=0.5, pose_timeout_s=0.3)
    with pytest.raises(ValueError, match="tick's time must be finite"):
        core.tick(now, pose(T0), _pred(T0), T0)
    assert ctl.states == []
