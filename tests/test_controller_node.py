"""The controller node's core without I/O: the state it hands the controller at a tick."""

from __future__ import annotations

import math

import pytest

from runtime.controller.base import Command, ControlOutput, VehicleState
from runtime.messages import TargetPrediction, VehiclePose
from runtime.nodes.controller import ControllerCore, state_at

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
    core, _ = _shipped_core("mpc")
    far = _moving_target(0.0, 10.0, speed=2.0)
    assert core.tick(0.0, _at(0.0, 0.0, 0.0), far, 0.0).mode == "auto"
    bad = TargetPrediction(
        stamp=0.0, t=(0.0, 5e-324, 0.3), x=(1.0, 1e5, 1.5), y=(0.0, -1e5, 0.0), method="atp"
    )
    cmd = core.tick(0.0, _at(0.0, 0.0, 0.0), bad, 0.0)
    assert (cmd.mode, cmd.qp_status, core.resets) == ("standby", "error", 1)
    nxt = core.tick(0.05, _at(0.05, 0.0, 0.0), _moving_target(0.05, 10.0, speed=2.0), 0.05)
    assert nxt.mode == "auto" and 0.0 < nxt.speed <= 5.0 * 0.05 + 1e-9  # the cascade's own 5 m/s^2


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
