"""Controllers through the registry: contract, closed-loop tracking, cascade, Pure Pursuit, reference.

The closed loops here use a synthetic target moving along a line or a circle and a perfect
forecast built from it, with the VehicleSim (dynamic model) as the plant.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
import pytest

from runtime.controller import CONTROLLERS, TUNING_GRID, make_controller, params_model
from runtime.controller.base import Controller, ControlOutput, VehicleState
from runtime.controller.cascade import CascadeParams, SpeedCascade
from runtime.controller.pure_pursuit import PurePursuit, PurePursuitParams
from runtime.controller.reference import build_path, project, target_at
from runtime.errors import ConfigError
from runtime.predictor.base import Forecast
from runtime.vehicle import VehicleParams, VehicleSim, load_vehicle


@pytest.fixture(scope="module")
def vp() -> VehicleParams:
    return load_vehicle()


# -- synthetic targets and a closed loop (shared with test_mpc) ------------------------------------


@dataclass(frozen=True)
class Target:
    """A target moving on a known curve; calling it gives the perfect forecast from time t."""

    position: Callable[[np.ndarray], np.ndarray]  # (K,) times -> (K, 2)
    speed: float
    horizon: float = 2.0
    spacing: float = 0.1

    def __call__(self, t: float) -> Forecast:
        q = t + np.arange(0.0, self.horizon + 1e-9, self.spacing)
        return Forecast(q, self.position(q))


def line(v: float, heading: float = 0.0) -> Target:
    c, s = math.cos(heading), math.sin(heading)
    return Target(lambda t: np.stack([c * v * t, s * v * t], -1), v)


def circle(radius: float, v: float) -> Target:
    """Counter-clockwise circle through the origin, heading +x there, centre (0, radius)."""

    def pos(t: np.ndarray) -> np.ndarray:
        phi = v * np.asarray(t) / radius
        return np.stack([radius * np.sin(phi), radius * (1.0 - np.cos(phi))], -1)

    return Target(pos, v)


@dataclass
class Run:
    t: np.ndarray
    errors: np.ndarray  # Euclidean distance reference point -> target after each step
    outputs: list[ControlOutput]
    states: list[VehicleState]


def closed_loop(
    ctrl: Controller,
    target: Target,
    vp: VehicleParams,
    seconds: float,
    start: tuple[float, float, float] = (0.0, 0.0, 0.0),
    speed: float | None = None,
) -> Run:
    dt = ctrl.params.dt  # type: ignore[attr-defined]
    v0 = target.speed if speed is None else speed
    sim = VehicleSim(vp, VehicleState(0.0, *start, v0, 0.0))
    state = sim.state
    outputs, states, errors, times = [], [], [], []
    for _ in range(round(seconds / dt)):
        out = ctrl.step(state, target(state.t))
        state = sim.step(out.command, dt)
        goal = target.position(np.array([state.t]))[0]
        outputs.append(out)
        states.append(state)
        errors.append(math.hypot(goal[0] - state.x, goal[1] - state.y))
        times.append(state.t)
    return Run(np.array(times), np.array(errors), outputs, states)


# -- registry and contract -------------------------------------------------------------------------


def test_registry_names_and_unknown_name(vp: VehicleParams) -> None:
    assert set(CONTROLLERS) == {"mpc", "pp"}
    with pytest.raises(ConfigError, match=r"unknown controller 'lqr'.*mpc, pp"):
        make_controller("lqr", {}, vp)


def test_bad_parameters_are_config_errors(vp: VehicleParams) -> None:
    with pytest.raises(ConfigError, match=r"controller\.mpc"):
        make_controller("mpc", {"horizon": 5, "control_horizon": 8}, vp)
    with pytest.raises(ConfigError, match="lookahed"):
        make_controller("pp", {"lookahed_distance": 1.0}, vp)


def test_every_tuning_grid_point_is_a_valid_parameter_set(vp: VehicleParams) -> None:
    for name, grid in TUNING_GRID.items():
        assert name in CONTROLLERS
        for combo in itertools.product(*grid.values()):
            make_controller(name, dict(zip(grid, combo, strict=True)), vp)


@pytest.mark.parametrize("name", sorted(CONTROLLERS))
def test_contract_every_controller(name: str, vp: VehicleParams) -> None:
    ctrl = make_controller(name, None, vp)
    assert isinstance(ctrl.params, params_model(name))  # type: ignore[attr-defined]
    target = line(1.0)
    state = VehicleState(0.0, -0.2, 0.1, 0.05, 1.0, 0.0)
    out = ctrl.step(state, target(0.0))
    assert out.status == "ok"
    assert math.isfinite(out.command.speed) and math.isfinite(out.command.steer)
    assert abs(out.command.steer) <= vp.steering.max_angle
    assert 0.0 <= out.command.speed <= vp.drive.max_speed
    assert all(isinstance(v, float) for v in out.diagnostics.values())
    # An unusable forecast: stop, never raise.
    for bad in (
        Forecast(np.array([0.0]), np.zeros((1, 2))),
        Forecast(np.array([0.0, 0.1]), np.zeros((2, 2)), ok=False, reason="no estimate"),
        Forecast(np.array([0.1, 0.0]), np.zeros((2, 2))),
    ):
        assert ctrl.step(state, bad).status == "stop"
    # A hovering target (all points equal) ahead: drive at it; on top of it: stop.
    hover = Forecast(np.linspace(0, 2, 21), np.tile([2.0, 0.5], (21, 1)))
    out = ctrl.step(state, hover)
    assert out.status == "ok" and out.command.steer > 0
    ctrl.reset()
    on_top = Forecast(np.linspace(0, 2, 21), np.tile([-0.2, 0.1], (21, 1)))
    out = ctrl.step(VehicleState(0.0, -0.2, 0.1, 0.0, 0.0, 0.0), on_top)
    assert out.status == "ok" and out.command.speed == pytest.approx(0.0, abs=0.06)


# -- closed-loop tracking --------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["mpc", "pp"])
def test_straight_line_tracking_converges(name: str, vp: VehicleParams) -> None:
    ctrl = make_controller(name, None, vp)
    run = closed_loop(ctrl, line(1.0), vp, seconds=15.0, start=(-0.4, 0.4, 0.2))
    assert run.errors[-1] < 0.005
    assert run.errors[-40:].max() < 0.01
    assert run.errors[-1] < 0.02 * run.errors[0]


@pytest.mark.parametrize(
    ("name", "speed", "bound"), [("mpc", 1.0, 0.01), ("mpc", 2.0, 0.02), ("pp", 1.0, 0.03)]
)
def test_curve_tracking(name: str, speed: float, bound: float, vp: VehicleParams) -> None:
    ctrl = make_controller(name, None, vp)
    run = closed_loop(ctrl, circle(5.0, speed), vp, seconds=16.0, start=(-0.3, -0.2, 0.0))
    steady = run.errors[run.t > 8.0]
    assert steady.max() < bound, f"{name} at {speed} m/s: max {steady.max():.4f} m"
    assert all(o.status == "ok" for o in run.outputs)


def test_mpc_beats_a_short_lookahead_pure_pursuit_on_a_tight_curve_at_2_mps(vp: VehicleParams) -> None:
    # Where the preview matters (the curvature changes at the start of the circle).
    errs = {}
    for name in ("mpc", "pp"):
        run = closed_loop(make_controller(name, None, vp), circle(4.0, 2.0), vp, seconds=8.0)
        errs[name] = float(np.sqrt(np.mean(run.errors**2)))
    assert errs["mpc"] < errs["pp"]


# -- the longitudinal cascade ----------------------------------------------------------------------


def test_cascade_limits_and_feed_forward(vp: VehicleParams) -> None:
    dt = 0.05
    casc = SpeedCascade(CascadeParams(), vp, dt)
    target = line(1.0)
    # Far behind: the command ramps at the acceleration limit up to the speed limit.
    prev = 0.0
    for k in range(100):
        out = casc.step(VehicleState(k * dt, -5.0, 0.0, 0.0, prev, 0.0), target(k * dt))
        assert out.speed - prev <= vp.drive.max_accel * dt + 1e-12
        assert out.speed <= vp.drive.max_speed
        prev = out.speed
    assert prev == pytest.approx(vp.drive.max_speed)
    # On the target at its speed: the command is the target's speed (feed-forward, no error).
    casc.reset()
    out = casc.step(VehicleState(2.0, 2.0, 0.0, 0.0, 1.0, 0.0), target(2.0))
    assert out.along_error == pytest.approx(0.0, abs=1e-12)
    assert out.speed == pytest.approx(1.0)
    # Ahead of the target: slow down, never reverse.
    casc.reset()
    out = casc.step(VehicleState(2.0, 4.0, 0.0, 0.0, 0.0, 0.0), target(2.0))
    assert out.speed == 0.0 and out.along_error < 0


def test_cascade_keeps_a_turn_within_the_lateral_acceleration_limit(vp: VehicleParams) -> None:
    """At the steering lock the command comes down, at the deceleration limit, to the speed whose
    v^2 * 2 tan(delta) / L is the vehicle's max_lateral_accel; straight on it reaches the speed
    limit. Without the bound, turning round towards a target found behind asked for 2.5 m/s at the
    lock (4-5.5 m/s^2)."""
    dt, lock = 0.05, vp.steering.max_angle
    cap = math.sqrt(vp.drive.max_lateral_accel * vp.geometry.wheelbase / (2.0 * math.tan(lock)))
    assert cap < vp.drive.max_speed - 0.5  # the case is one the bound decides
    target = line(1.0)
    casc = SpeedCascade(CascadeParams(), vp, dt)
    prev = vp.drive.max_speed
    casc.reset(prev)
    for k in range(60):  # far behind the target, at the lock: the gap asks for the speed limit
        out = casc.step(VehicleState(k * dt, -20.0, 0.0, 0.0, prev, lock), target(k * dt))
        assert prev - out.speed <= vp.drive.max_decel * dt + 1e-12
        assert out.speed <= max(cap, prev - vp.drive.max_decel * dt) + 1e-12  # above it only ramping down
        prev = out.speed
    assert prev == pytest.approx(cap)
    assert casc.turn_speed_limit(-lock) == pytest.approx(cap)
    # The bound reads the angle the law gives (its last command, still on its way) when larger.
    casc.reset(cap)
    out = casc.step(VehicleState(0.0, -20.0, 0.0, 0.0, cap, 0.0), target(0.0), steer=lock)
    assert out.speed == pytest.approx(cap)
    casc.reset(cap)
    out = casc.step(VehicleState(0.0, -20.0, 0.0, 0.0, cap, 0.0), target(0.0))
    assert out.speed == pytest.approx(cap + vp.drive.max_accel * dt)  # straight: free to speed up
    assert casc.turn_speed_limit(0.0) == vp.drive.max_speed
    assert casc.turn_speed_limit(float("nan")) == 0.0
    # A vehicle file may raise it: 10 m/s^2 leaves the lock free up to the speed limit here.
    lax = vp.model_copy(update={"drive": vp.drive.model_copy(update={"max_lateral_accel": 10.0})})
    assert SpeedCascade(CascadeParams(), lax, dt).turn_speed_limit(lock) == lax.drive.max_speed


def _vehicle_with(vp: VehicleParams, **drive: float) -> VehicleParams:
    return vp.model_copy(update={"drive": vp.drive.model_copy(update=drive)})


@pytest.mark.parametrize("max_accel", [1.0, 0.3])
def test_the_vehicle_files_limits_bind_the_cascade(max_accel: float, vp: VehicleParams) -> None:
    """A cascade field may lower the vehicle file's speed, acceleration and deceleration limits,
    never raise them (as the MPC's steering bounds): the tracker file's max_accel = 5 ramped the
    commands at 5 m/s^2 towards a drive that ramps at 1, and a vehicle file's gentler 0.3 bound
    nothing; max_decel = 50 stepped them down at 50 (the audit's hops.py). A vehicle that does
    what it is told, far behind the target, then far ahead of it."""
    dt, vehicle = 0.05, _vehicle_with(vp, max_accel=max_accel)
    asked = SpeedCascade(CascadeParams(max_speed=10.0, max_accel=50.0, max_decel=50.0), vehicle, dt)
    assert (asked.max_speed, asked.max_accel, asked.max_decel) == (2.5, max_accel, vehicle.drive.max_decel)
    lower = SpeedCascade(CascadeParams(max_speed=1.0, max_accel=0.2, max_decel=1.0), vehicle, dt)
    assert (lower.max_speed, lower.max_accel, lower.max_decel) == (1.0, 0.2, 1.0)  # lowering stands
    target, speed, rises, falls = line(1.0), 0.0, [], []
    for k in range(200):
        x = -20.0 if k < 150 else 40.0
        out = asked.step(VehicleState(k * dt, x, 0.0, 0.0, speed, 0.0), target(k * dt))
        (rises if out.speed > speed else falls).append(abs(out.speed - speed) / dt)
        speed = out.speed
    assert max(rises) == pytest.approx(max_accel) and max(falls) == pytest.approx(vehicle.drive.max_decel)


def test_the_vehicle_files_steering_rate_binds_the_mpc(vp: VehicleParams) -> None:
    """max_steer_rate = 100 rad/s planned increments of 5 rad a tick (the wheels lock to lock in
    one) for a servo of 1.2 rad/s; it is capped as max_steer is. 4 m beside the path at 1 m/s, the
    law turns as fast as its bound lets it."""
    mpc = make_controller("mpc", {"max_steer_rate": 100.0, "max_steer": 0.9}, vp)
    bound = vp.steering.max_rate * mpc.params.dt
    assert mpc.max_steer == vp.steering.max_angle and mpc.max_increment == pytest.approx(bound)
    slow = make_controller("mpc", {"max_steer_rate": 0.5}, vp)
    assert slow.max_increment == pytest.approx(0.5 * slow.params.dt)  # lowering stands
    target, steer, steps = line(1.0), 0.0, []
    for k in range(10):
        t = k * mpc.params.dt
        out = mpc.step(VehicleState(t, t, -4.0, 0.0, 1.0, steer), target(t))
        steps.append(abs(out.command.steer - steer))
        steer = out.command.steer
    assert max(steps) == pytest.approx(bound)


@pytest.mark.parametrize("name", ["mpc", "pp"])
def test_a_vehicle_held_at_rest_is_never_asked_to_set_off_faster_than_it_can(
    name: str, vp: VehicleParams, tracker
) -> None:
    """The ECU holds the vehicle without the controller's knowledge (an E-stop, frames lost while
    the CAN driver restarts) while the target runs away: the measured speed is 0 for 3 s. The
    commands wound up to 2.5 m/s, and the first frame the ECU took again asked 2.5 m/s from
    standstill. They stay within a (speed_tau + dt) = 0.4 m/s of the measured speed (the envelope,
    runtime/controller/cascade.py), and once the vehicle moves they rise at the acceleration limit."""
    ctl = make_controller(name, tracker.pipeline_controller_params(name), vp)
    dt, accel = ctl.params.dt, vp.drive.max_accel
    envelope = accel * (vp.drive.speed_tau + dt)
    target = Target(lambda t: np.stack([1.5 + 2.0 * t, 0.0 * t], -1), 2.0)
    x, speed, last, held = 0.0, 0.0, 0.0, []
    for k in range(140):
        t = k * dt
        moving = k < 40 or k >= 100  # held from 2 s to 5 s
        out = ctl.step(VehicleState(t, x, 0.0, 0.0, speed if moving else 0.0, 0.0), target(t))
        if not moving or k == 100:  # held, and the first command the ECU takes again
            held.append(out.command.speed)
        elif k > 100:
            assert out.command.speed - last <= accel * dt + 1e-9, (k, out.command.speed, last)
        if moving:
            x, speed = x + speed * dt, out.command.speed  # a vehicle that does what it is told
        else:
            speed = 0.0
        last = out.command.speed
    assert max(held) <= envelope + 1e-9, max(held)
    assert held[-1] == pytest.approx(envelope)  # the acceleration limit's set-off, not a crawl
    assert last > 2.0  # and it chases the target again


@pytest.mark.parametrize("name", ["mpc", "pp"])
@pytest.mark.parametrize(
    "start", [(-5.0, 0.0, math.pi), (0.0, -6.0, -0.5 * math.pi), (0.0, 5.0, 0.5 * math.pi)]
)
def test_turning_round_stays_within_the_lateral_acceleration_limit(
    name: str, start: tuple[float, float, float], vp: VehicleParams
) -> None:
    """Facing away from a target behind or beside, at rest: the vehicle turns round and rejoins,
    its body's lateral acceleration (speed x yaw rate) within the limit: the speed for the
    steering, and the steering for the speed (with the speed's bound alone the ECU's lag let it
    reach 2.1-3.2 m/s^2); with the bound lifted the same runs reach 2.7-5.4 m/s^2."""

    def turn(params: VehicleParams) -> tuple[float, Run]:
        ctrl = make_controller(name, None, params)
        run = closed_loop(ctrl, line(1.0), params, 25.0, start=start, speed=0.0)
        v = np.array([s.speed for s in run.states])
        r = np.gradient(np.unwrap([s.heading for s in run.states]), run.t)
        return float(np.abs(v * r).max()), run

    limit = vp.drive.max_lateral_accel
    bounded, run = turn(vp)
    lax = vp.model_copy(update={"drive": vp.drive.model_copy(update={"max_lateral_accel": 100.0})})
    free, _ = turn(lax)
    assert free > 1.3 * limit, f"{name}: {free:.2f} m/s^2 unbounded: the case does not test the bound"
    assert bounded < 1.03 * limit, f"{name}: {bounded:.2f} m/s^2 against a limit of {limit:g}"
    assert run.errors[-20:].max() < 0.5, f"{name}: not rejoined ({run.errors[-1]:.2f} m off at the end)"


@pytest.mark.parametrize("name", ["mpc", "pp"])
def test_the_steering_grows_only_within_what_the_speed_allows(name: str, vp: VehicleParams) -> None:
    """At 2.5 m/s beside a target's path 4 m to the left, the law asks for a sharp turn; the
    lateral limit allows 0.19 rad there. Every command's steering beyond the last one's stays
    within the bound of the speed (commanded or measured), and the speed comes down so that the
    turn can tighten: both sides of the limit, fed back as a vehicle that does what it is told."""
    ctl = make_controller(name, None, vp)
    target = line(1.0, 0.0)
    x, y, heading, speed, steer = 0.0, -4.0, 0.0, vp.drive.max_speed, 0.0
    casc = SpeedCascade(CascadeParams(), vp, 0.05)  # its bound, for the check
    wheelbase = vp.geometry.wheelbase
    grew, slowest, tightest = 0, speed, 0.0
    for k in range(40):
        t = k * 0.05
        out = ctl.step(VehicleState(t, x, y, heading, speed, steer), target(t))
        v, d = out.command.speed, out.command.steer
        if abs(d) > abs(steer) + 1e-12:
            grew += 1
            assert abs(d) <= casc.turn_steer_limit(max(v, speed)) + 1e-9, (k, v, d)
        x, y = x + speed * 0.05 * math.cos(heading), y + speed * 0.05 * math.sin(heading)
        heading += speed * 2.0 * math.tan(steer) / wheelbase * 0.05
        speed, steer = v, d
        slowest, tightest = min(slowest, v), max(tightest, abs(d))
    assert grew > 3, "the steering never grew: the case does not test the bound"
    assert slowest < 1.0 and tightest > 1.2 * casc.turn_steer_limit(vp.drive.max_speed)


def test_cascade_feeds_forward_the_speed_in_a_turn(vp: VehicleParams) -> None:
    casc = SpeedCascade(CascadeParams(), vp, 0.05)
    target = circle(2.0, 1.5)
    x, y = target.position(np.array([1.0]))[0]
    out = casc.step(VehicleState(1.0, x, y, 0.75, 1.5, 0.0), target(1.0))
    assert out.target_speed == pytest.approx(1.5, rel=1e-3)


def test_cascade_does_not_drive_off_towards_a_hovering_target_beside_it(vp: VehicleParams) -> None:
    """A hovering drone 0.15 m to the left whose forecast drifts left at 0.1 m/s (its jitter): the
    along-track axis is mostly the UGV's heading, so the UGV stays (the target's axis alone gave
    e_s = 0.15 m and drove it off; it cannot close a sideways gap at rest without overshooting)."""
    casc = SpeedCascade(CascadeParams(), vp, 0.05)
    q = np.arange(0.0, 2.0 + 1e-9, 0.1)
    hover = Forecast(q, np.stack([np.zeros_like(q), 0.15 + 0.1 * q], -1))
    out = casc.step(VehicleState(0.0, 0.0, 0.0, 0.0, 0.0, 0.0), hover)
    # Axis: 2/3 of the heading (+x) and 1/3 of the target's direction (+y), normalised.
    assert out.along_error == pytest.approx(0.15 / math.sqrt(5.0))
    assert out.speed < 0.2
    # The same target moving at 1 m/s: its own direction sets the axis in full.
    fast = Forecast(q, np.stack([np.zeros_like(q), 0.15 + 1.0 * q], -1))
    assert casc.step(VehicleState(0.0, 0.0, 0.0, 0.0, 0.0, 0.0), fast).along_error == pytest.approx(0.15)
    # direction_speed = 0: the target's direction whatever its speed (the axis without the blend).
    plain = SpeedCascade(CascadeParams(direction_speed=0.0), vp, 0.05)
    assert plain.step(VehicleState(0.0, 0.0, 0.0, 0.0, 0.0, 0.0), hover).along_error == pytest.approx(0.15)


def test_a_stop_asked_is_not_driven_forward_by_the_measured_speeds_noise(vp: VehicleParams) -> None:
    """The target hovering 6 m behind a vehicle at rest: the position loop asks it to stand, and
    the speed loop drove the command up on the negative half of the localisation's noise on the
    measured speed (2 cm/s here: commands up to 0.03 m/s in 100 steps)."""
    q = np.arange(0.0, 2.0 + 1e-9, 0.1)
    behind = Forecast(q, np.tile([-6.0, 0.0], (q.size, 1)))
    rng = np.random.default_rng(0)

    def commands(casc: SpeedCascade) -> np.ndarray:
        return np.array(
            [
                casc.step(VehicleState(0.05 * i, 0.0, 0.0, 0.0, rng.normal(0.0, 0.02), 0.0), behind).speed
                for i in range(100)
            ]
        )

    assert commands(SpeedCascade(CascadeParams(), vp, 0.05)).max() == 0.0
    # A cascade allowed to reverse still does: the loop may brake harder, only not drive forward.
    reversing = commands(SpeedCascade(CascadeParams(min_speed=-1.0), vp, 0.05))
    assert reversing[-1] < -0.5


@pytest.mark.parametrize("name", ["mpc", "pp"])
def test_a_standing_vehicle_holds_its_steering(name: str, vp: VehicleParams) -> None:
    """Waiting ahead of a hovering drone (6 m behind), the forecast's direction is its noise: Pure
    Pursuit's goal side flipped with it and the command went lock to lock at rest (48 times in 100
    steps, seed 1, with the cascade standing), the MPC's plan after it (5.3 rad of travel); a
    standing car's heading does not follow its wheels. Once the target is ahead and the vehicle is
    told to move, each law steers again."""
    law = make_controller(name, None, vp)
    rng = np.random.default_rng(1)
    q0 = np.arange(0.0, 2.0 + 1e-9, 0.1)
    steer = 0.0
    commands = []
    for i in range(100):
        # A hover's forecast: the estimate's noise on where it is and on its drift.
        xy = np.array([-6.0, 0.0]) + rng.normal(0.0, 0.05, 2) + np.outer(q0, rng.normal(0.0, 0.02, 2))
        state = VehicleState(0.05 * i, 0.0, 0.0, 0.0, rng.normal(0.0, 0.02), steer)
        out = law.step(state, Forecast(0.05 * i + q0, xy))
        steer = out.command.steer  # an ideal servo
        commands.append((out.command.speed, steer))
    speed, steering = np.array(commands).T
    assert speed.max() == 0.0
    assert np.abs(steering).max() == 0.0
    ahead_left = Forecast(5.0 + q0, np.stack([3.0 + q0, 1.0 + 0.0 * q0], -1))
    out = law.step(VehicleState(5.0, 0.0, 0.0, 0.0, 0.0, 0.0), ahead_left)
    assert out.command.speed > 0.0 and out.command.steer > 0.05


# -- Pure Pursuit ----------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["mpc", "pp"])
@pytest.mark.parametrize(
    "start", [(0.0, -6.0, -0.5 * math.pi), (0.0, 5.0, 0.5 * math.pi), (-5.0, 0.0, math.pi)]
)
def test_a_target_found_behind_is_rejoined(name: str, start, vp: VehicleParams) -> None:
    """A vehicle that lost its target and finds it again far behind it (facing away, at rest):
    it turns back and rejoins. Pure Pursuit's arc through a goal behind is flat (2 sin(alpha) / l
    -> 0 at 180 deg): facing away it drove straight on, 64 m off after 36 s in the lockstep loop."""
    ctrl = make_controller(name, None, vp)
    run = closed_loop(ctrl, line(1.0), vp, seconds=25.0, start=start, speed=0.0)
    joined = run.t[np.nonzero(run.errors >= 0.5)[0][-1]]
    assert joined < 15.0, (
        f"{name} from {start}: still {run.errors[-1]:.2f} m off, last above 0.5 m at {joined:.1f} s"
    )
    assert run.errors.max() < 12.0, f"{name} from {start}: drove {run.errors.max():.1f} m off"


def test_pure_pursuit_lookahead_is_clipped(vp: VehicleParams) -> None:
    pp = PurePursuit(PurePursuitParams(lookahead_distance=0.2, lookahead_time=1.0, lookahead_max=1.5), vp)
    assert pp.lookahead(0.0) == pytest.approx(0.3)  # lookahead_min
    assert pp.lookahead(1.0) == pytest.approx(1.2)
    assert pp.lookahead(3.0) == pytest.approx(1.5)


def test_pure_pursuit_steers_the_counter_phase_arc_through_the_goal(vp: VehicleParams) -> None:
    pp = PurePursuit(PurePursuitParams(lookahead_distance=1.0, lookahead_time=0.0), vp)
    target = line(1.0)
    out = pp.step(VehicleState(0.0, 0.0, -0.5, 0.0, 1.0, 0.0), target(0.0))
    # Goal 1 m along the path from the foot point (0, 0): (1, 0), seen from (0, -0.5).
    alpha, dist = math.atan2(0.5, 1.0), math.hypot(1.0, 0.5)
    expected = math.atan(0.5 * (2 * math.sin(alpha) / dist) * vp.geometry.wheelbase)
    assert out.command.steer == pytest.approx(expected)


@pytest.mark.parametrize(("side", "sign"), [(0.3, -1.0), (-0.3, 1.0)])
def test_pure_pursuit_turns_as_tightly_as_it_can_towards_a_goal_behind(side, sign, vp) -> None:
    pp = PurePursuit(PurePursuitParams(lookahead_distance=1.0, lookahead_time=0.0), vp)
    # Facing -x at (3, -side) on a path along +x: the goal (4, 0) is behind, on the vehicle's
    # right for a positive side (north of a vehicle facing west): a right turn, negative steering.
    # Moving (at rest, told to stand, it would hold its steering: a standing vehicle's test).
    out = pp.step(VehicleState(0.0, 3.0, -side, math.pi, 1.0, 0.0), line(1.0)(0.0))
    assert out.command.steer == pytest.approx(sign * vp.steering.max_angle)


def test_pure_pursuit_keeps_turning_its_way_for_a_goal_just_past_dead_behind(vp: VehicleParams) -> None:
    """Near dead behind, the goal's side flips with the forecast's noise and as the turn sweeps the
    vehicle's tail past it: each flip sent the command from lock to lock in the middle of a turn.
    While moving, a goal up to 45 deg past dead behind keeps the side the vehicle turns to."""
    params = PurePursuitParams(lookahead_distance=1.0, lookahead_time=0.0)
    limit = vp.steering.max_angle

    def behind(pp: PurePursuit, y: float, speed: float) -> float:
        # Facing -x at (3, y) on a path along +x: the goal (4, 0) is behind, on the vehicle's left
        # for y > 0 (alpha = 180 deg - atan(y)), on its right for y < 0. At rest the target is
        # ahead along its path (5 m on): the vehicle is told to move (told to stand, it holds).
        q = np.arange(0.0, 2.0 + 1e-9, 0.1)
        forecast = line(1.0)(0.0) if speed else Forecast(q, np.stack([5.0 + q, 0.0 * q], -1))
        return pp.step(VehicleState(0.0, 3.0, y, math.pi, speed, 0.0), forecast).command.steer

    pp = PurePursuit(params, vp)
    assert behind(pp, -0.1, 1.0) == pytest.approx(-limit)  # right behind, turning right
    assert behind(pp, 0.1, 1.0) == pytest.approx(-limit)  # 5.7 deg past dead behind: keep turning right
    assert behind(pp, 0.9, 1.0) == pytest.approx(-limit)  # 42 deg past
    assert behind(pp, 2.0, 1.0) == pytest.approx(limit)  # 63 deg past: the goal's side
    # At rest no turn is under way: the goal's side, whatever the wheels were set to.
    pp = PurePursuit(params, vp)
    assert behind(pp, -0.1, 0.0) == pytest.approx(-limit)
    assert behind(pp, 0.1, 0.0) == pytest.approx(limit)


def test_pure_pursuit_setting_off_near_dead_behind_turns_towards_the_targets_course(vp) -> None:
    """At rest, facing away beside a target that moves on (the rejoin bench's beside_facing_away),
    with the goal near dead behind: the goal's side is a tie the forecast's noise decides (on one
    seed the vehicle turned away from the drone's way and came back 3 s later). It turns the way
    that brings its heading onto the target's course; for a target too slow to have one, the
    goal's side."""
    params = PurePursuitParams(lookahead_distance=1.0, lookahead_time=0.0)
    limit = vp.steering.max_angle
    q = np.arange(0.0, 2.0 + 1e-9, 0.1)

    def set_off(target_speed: float) -> float:
        # At (0, -6) heading -115 deg; the target at (1, 0) moving +x: the goal (2, 0) bears
        # 71.6 deg, 6.6 deg past dead behind on the vehicle's right; the course (0 deg) is 115 deg
        # to its left.
        forecast = Forecast(q, np.stack([1.0 + target_speed * q, 0.0 * q], -1))
        pp = PurePursuit(params, vp)
        return pp.step(VehicleState(0.0, 0.0, -6.0, math.radians(-115.0), 0.0, 0.0), forecast).command.steer

    assert set_off(1.0) == pytest.approx(limit)  # left: towards the target's course
    assert set_off(0.25) == pytest.approx(-limit)  # below direction_speed: the goal's side, right


@pytest.mark.parametrize("start", [(0.0, -6.0, -0.5 * math.pi), (0.0, 5.0, 0.5 * math.pi)])
def test_turning_round_on_a_jittered_forecast_never_slams_the_steering_across(start, vp) -> None:
    """A forecast with 2 cm of jitter on each point, the target far behind a vehicle facing away:
    the command went lock to lock 2 and 9 times while the vehicle was turning round (seed 0)."""
    rng = np.random.default_rng(0)
    exact = line(1.0)

    class Jittered(Target):
        def __call__(self, t: float) -> Forecast:
            f = exact(t)
            return Forecast(f.t, f.xy + rng.normal(0.0, 0.02, f.xy.shape))

    run = closed_loop(make_controller("pp", None, vp), Jittered(exact.position, 1.0), vp, 20.0, start, 0.0)
    steer = np.array([o.command.steer for o in run.outputs])
    moving = np.array([s.speed for s in run.states])[:-1] > 0.1
    slams = np.abs(np.diff(steer)) >= 0.9
    assert not (slams & moving).any(), f"lock to lock at {run.t[1:][slams & moving]} s"
    assert run.errors[-1] < 0.5


def test_pure_pursuit_waiting_past_the_forecasts_end_aims_along_its_line(vp: VehicleParams) -> None:
    """A vehicle ahead of the whole forecast (waiting for the target to come by) has its foot
    point on the last segment's straight extension; the goal was on the end arc, s - length + L_d
    along it: 4 m past the end of a forecast curving at 0.5 /m that put it 4.6 m off, 129 deg round
    behind the vehicle, and the steering at its lock. (At 0.5 m/s, slowing down to wait: once at
    rest and told to stand it holds its steering.)"""
    params = PurePursuitParams(lookahead_distance=1.0, lookahead_time=0.0)
    forecast = circle(2.0, 1.0)(0.0)  # 2 m of a circle of radius 2 m
    path = build_path(forecast, vp.max_curvature)
    assert path is not None
    chord = path.d[-1] / path.seg[-1]
    x, y = path.xy[-1] + 4.0 * chord
    heading = math.atan2(chord[1], chord[0])
    out = PurePursuit(params, vp).step(VehicleState(0.0, x, y, heading, 0.5, 0.0), forecast)
    assert out.status == "ok"
    assert out.command.steer == pytest.approx(0.0, abs=1e-9)  # the goal 1 m straight ahead
    # Where the foot point is still on the forecast, the goal past its end is on the end arc.
    x, y = path.xy[-1]
    out = PurePursuit(params, vp).step(VehicleState(0.0, x, y, heading, 0.5, 0.0), forecast)
    gx, gy = path.point(path.length + 1.0)
    alpha = math.atan2(gy - y, gx - x) - heading
    expected = math.atan(0.5 * (2 * math.sin(alpha) / math.hypot(gx - x, gy - y)) * vp.geometry.wheelbase)
    assert out.command.steer == pytest.approx(min(expected, vp.steering.max_angle))
    assert out.command.steer > 0.1


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_pure_pursuit_keeps_the_angle_held_on_its_own_side_only(sign: float, vp: VehicleParams) -> None:
    """Taking over at 2 m/s with the wheels at the lock on one side (the angle held) and the goal
    close ahead on the other: the turn the other way is a new one, within the speed's bound
    (0.29 rad at 2 m/s). The held angle's magnitude bounded both sides, and the command went to
    0.40 rad the other way (2.85 m/s^2 at the speed). On the held side the angle is kept."""
    q = np.arange(0.0, 2.0 + 1e-9, 0.1)
    other_side = Forecast(q, np.stack([0.5 + q, np.full_like(q, -1.5 * sign)], -1))
    lock, speed = sign * vp.steering.max_angle, 2.0
    pp = PurePursuit(PurePursuitParams(), vp)
    out = pp.step(VehicleState(0.0, 0.0, 0.0, 0.0, speed, lock), other_side)
    limit = pp.cascade.turn_steer_limit(max(out.command.speed, speed))
    assert limit < 0.3
    assert out.command.steer * sign < 0.0  # it does turn the other way
    assert abs(out.command.steer) <= limit + 1e-12, (out.command.steer, limit)
    # A goal behind on the held side asks for the lock: the angle is kept, not unwound to the
    # speed's bound.
    pp.reset()
    same_side = Forecast(q, np.stack([0.5 - q, np.full_like(q, 1.5 * sign)], -1))
    out = pp.step(VehicleState(0.0, 0.0, 0.0, 0.0, speed, lock), same_side)
    assert out.command.steer == pytest.approx(lock)


def test_pure_pursuit_refuses_to_reverse(vp: VehicleParams) -> None:
    """Its law is a forward-driving vehicle's: with a negative cascade min_speed it reversed on
    it and drove off (a line target at 0.3 m/s, the vehicle 3 m ahead of it: 7.7 m off after 15 s).
    A config error names it, as for the MPC."""
    with pytest.raises(
        ConfigError, match=r"cascade\.min_speed = -0\.5: Pure Pursuit does not drive in reverse"
    ):
        make_controller("pp", {"cascade": {"min_speed": -0.5}}, vp)
    make_controller("pp", {"cascade": {"min_speed": 0.0}}, vp)


# -- the reference path ----------------------------------------------------------------------------


def test_path_geometry_on_a_circle() -> None:
    fc = circle(4.0, 1.0)(0.0)
    path = build_path(fc, max_curvature=10.0)
    assert path is not None
    np.testing.assert_allclose(path.curvature, 0.25, rtol=1e-3)
    assert path.heading_at(0.0) == pytest.approx(0.0, abs=1e-6)
    assert path.heading_at(1.0) == pytest.approx(0.25, abs=1e-3)
    # Left of the path is positive; behind the first point the first segment extends.
    inside = project(path, 0.0, 0.1)
    assert inside.lateral == pytest.approx(0.1, abs=1e-3)
    behind = project(path, -0.5, -0.05)
    assert behind.s == pytest.approx(-0.5, abs=0.01) and behind.lateral < 0


def test_curvature_window_keeps_circles_and_calms_short_noisy_forecasts() -> None:
    fc = circle(4.0, 1.0)(0.0)
    for w in (0.3, 1.0):
        path = build_path(fc, max_curvature=10.0, curvature_window=w)
        assert path is not None
        np.testing.assert_allclose(path.curvature, 0.25, rtol=2e-3)  # a circle stays a circle
    # A 9 cm forecast of a slowly starting target with 3 mm of jitter: neighbours see tight
    # turns (clipped at 0.91 /m); chords of 0.25 m do not exist, so the turn of the two halves of
    # the path (a few degrees) is divided by 0.25 m.
    rng = np.random.default_rng(0)
    t = np.linspace(0.0, 2.0, 21)
    xy = np.stack([0.045 * t, np.zeros_like(t)], -1) + rng.normal(0.0, 0.003, (21, 2))
    noisy = Forecast(t, xy)
    raw = build_path(noisy, max_curvature=0.91)
    calm = build_path(noisy, max_curvature=0.91, curvature_window=0.5)
    assert raw is not None and calm is not None
    assert np.abs(raw.curvature).max() > 0.9
    assert np.abs(calm.curvature).max() < 0.3
    assert np.ptp(calm.curvature) == 0.0  # one figure for the whole short path
    # Window 0 is the neighbour-to-neighbour curvature.
    np.testing.assert_array_equal(build_path(noisy, 0.91, 0.0).curvature, raw.curvature)  # type: ignore[union-attr]


def test_degenerate_forecasts() -> None:
    still = Forecast(np.linspace(0, 1, 5), np.zeros((5, 2)))
    assert build_path(still, 1.0) is None
    x, y, vx, vy = target_at(line(1.0)(0.0), 5.0)  # beyond the forecast: extrapolated
    assert (x, y, vx, vy) == pytest.approx((5.0, 0.0, 1.0, 0.0))


def test_path_extension_beyond_the_forecast_continues_the_arc() -> None:
    target = circle(4.0, 1.0)
    path = build_path(target(0.0), max_curvature=10.0)
    assert path is not None
    s = np.array([-0.5, 1.0, path.length + 1.5])
    pts = path.points(s)
    chord = path.d[0] / path.seg[0]
    np.testing.assert_allclose(pts[0], -0.5 * chord, atol=1e-12)  # along the first chord before the start
    expected = target.position(np.array([1.0, (path.length + 1.5) / 1.0]))
    np.testing.assert_allclose(pts[1:], expected, atol=2e-3)  # on the circle, also past the end


def test_mpc_with_a_short_trust_horizon_still_tracks_a_curve(vp: VehicleParams) -> None:
    mpc = make_controller("mpc", {"trust_horizon": 0.3}, vp)
    run = closed_loop(mpc, circle(5.0, 1.0), vp, seconds=12.0)
    assert run.errors[run.t > 6.0].max() < 0.03


@pytest.mark.parametrize("name", sorted(CONTROLLERS))
def test_a_non_finite_state_never_makes_a_non_finite_command(name: str, vp: VehicleParams) -> None:
    ctrl = make_controller(name, None, vp)
    target = line(1.0)
    ctrl.step(VehicleState(0.0, 0.0, 0.0, 0.0, 1.0, 0.0), target(0.0))
    for bad in (float("nan"), float("inf")):
        out = ctrl.step(VehicleState(0.05, bad, 0.0, 0.0, 1.0, 0.0), target(0.05))
        assert out.status == "fallback"
        assert math.isfinite(out.command.speed) and math.isfinite(out.command.steer)


@pytest.mark.parametrize("name", sorted(CONTROLLERS))
@pytest.mark.parametrize("field", ["steer", "speed"])
def test_a_non_finite_state_on_the_first_step_makes_a_finite_command(
    name: str, field: str, vp: VehicleParams
) -> None:
    """Without memory (the first step, after a reset) the measured steering and speed are where
    the rate limits start: a NaN there must not pass through min/max into the command."""
    target = line(1.0)
    for forecast in (target(0.0), Forecast(np.array([0.0]), np.array([[np.nan, 0.0]]))):  # good, unusable
        ctrl = make_controller(name, None, vp)
        state = VehicleState(0.0, -1.0, 0.0, 0.0, 1.0, 0.0)
        out = ctrl.step(replace(state, **{field: float("nan")}), forecast)
        assert math.isfinite(out.command.speed) and math.isfinite(out.command.steer), out


@pytest.mark.parametrize(("measured", "lo", "hi"), [(-1.0, 0.0, 2.5), (2.4, 0.0, 1.0), (5.0, 0.0, 2.5)])
def test_the_first_speed_command_keeps_the_speed_range(measured: float, lo: float, hi: float, vp) -> None:
    """The rate limit starts from the measured speed when there is no previous command; the
    command must stay in [min_speed, max_speed] even when the vehicle is outside it."""
    casc = SpeedCascade(CascadeParams(max_speed=hi if hi < vp.drive.max_speed else None), vp, 0.05)
    for x in (-3.0, 0.0, 3.0):  # behind, on, ahead of the target
        casc.reset()
        out = casc.step(VehicleState(1.0, x, 0.0, 0.0, measured, 0.0), line(1.0)(1.0))
        assert lo <= out.speed <= min(hi, vp.drive.max_speed)
        casc.reset()
        held = casc.hold(VehicleState(1.0, x, 0.0, 0.0, measured, 0.0))
        assert lo <= held <= min(hi, vp.drive.max_speed)
