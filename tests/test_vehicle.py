"""Vehicle parameters, the kinematic (Eq. 2) and dynamic (Eq. 8) models, actuators and the simulator."""

from __future__ import annotations

import math

import numpy as np
import pytest

from runtime.controller.base import Command, VehicleState
from runtime.errors import ConfigError
from runtime.vehicle import VehicleParams, VehicleSim, load_vehicle
from runtime.vehicle.models import (
    dynamic_rates,
    kinematic_rates,
    steering_rate,
    wheel_speed_rate,
)


@pytest.fixture(scope="module")
def vp() -> VehicleParams:
    return load_vehicle()


def at_rest(speed: float = 0.0, steer: float = 0.0) -> VehicleState:
    return VehicleState(t=0.0, x=0.0, y=0.0, heading=0.0, speed=speed, steer=steer)


def drive(sim: VehicleSim, command: Command, seconds: float, dt: float = 0.02) -> list[VehicleState]:
    return [sim.step(command, dt) for _ in range(round(seconds / dt))]


# -- parameters ------------------------------------------------------------------------------------


def test_the_shipped_vehicle_file_loads_and_is_plausible(vp: VehicleParams) -> None:
    g = vp.geometry
    assert 1.0 <= g.wheelbase <= 1.5
    assert 100.0 <= vp.inertia.mass <= 300.0
    assert g.l_f + g.l_r == pytest.approx(g.wheelbase)
    assert vp.max_curvature == pytest.approx(2 * math.tan(vp.steering.max_angle) / g.wheelbase)


def test_axle_distances_must_add_up_to_the_wheelbase() -> None:
    with pytest.raises(ConfigError, match="wheelbase"):
        load_vehicle(overrides={"geometry.l_f": 0.9})


def test_a_typo_in_the_vehicle_file_is_an_error() -> None:
    with pytest.raises(ConfigError, match="steer_max"):
        load_vehicle(overrides={"steering.steer_max": 0.4})


# -- model functions -------------------------------------------------------------------------------


def test_kinematic_yaw_rate_is_eq2_counter_phase() -> None:
    _, _, yaw_rate = kinematic_rates(0.3, 1.5, 0.2, 1.2)
    assert yaw_rate == pytest.approx(2 * 1.5 * math.tan(0.2) / 1.2)


@pytest.mark.parametrize("steer", [0.1, 0.3, 0.5])
def test_dynamic_model_steady_turn_matches_kinematic_at_low_lateral_acceleration(
    vp: VehicleParams, steer: float
) -> None:
    # A neutral-steer vehicle (symmetric axles and tyres) turns at Eq. 2's rate 2 v tan(delta) / L,
    # up to the steering lock: the slip angles are the wheels' velocity directions. (The
    # small-angle form turned at 2 v delta / L: 3 % / 8.5 % slower at 0.3 / 0.5 rad.)
    sim = VehicleSim(vp, at_rest(speed=1.0, steer=steer))
    states = drive(sim, Command(1.0, steer), 8.0)
    assert sim.dynamic_active
    r = states[-1].yaw_rate
    assert r == pytest.approx(2 * 1.0 * math.tan(steer) / vp.geometry.wheelbase, rel=1e-3)
    # Tyres slip: the body has a small sideslip (lateral speed) that the kinematic model lacks.
    assert 0 < abs(states[-1].lateral_speed) < 0.02


def test_dynamic_rates_are_zero_in_steady_straight_driving(vp: VehicleParams) -> None:
    du, dv, dr = dynamic_rates(1.2, 0.0, 0.0, 0.0, 1.2, vp)
    assert (du, dv, dr) == (0.0, 0.0, 0.0)


def test_the_simulator_hot_path_agrees_with_the_model_functions(vp: VehicleParams) -> None:
    sim = VehicleSim(vp, at_rest(speed=1.0))
    state = [0.1, -0.2, 0.3, 1.1, 0.02, 0.15, 0.12, 1.15]
    got = sim._rates(state, 0.3, 1.4, 0.002)
    du, dv, dr = dynamic_rates(1.1, 0.02, 0.15, 0.12, 1.15, vp)
    assert got[3:6] == pytest.approx([du, dv, dr], rel=1e-12)
    assert got[6] == pytest.approx(steering_rate(0.12, 0.3, vp, 0.002))
    assert got[7] == pytest.approx(wheel_speed_rate(1.15, 1.4, vp))


@pytest.mark.parametrize(
    ("wheel", "command", "limit"),
    [
        (1.0, 2.5, "max_accel"),  # forward, speeding up
        (1.0, -2.5, "max_decel"),  # forward, braking (and beyond: towards reverse)
        (-1.0, -2.5, "max_accel"),  # reverse, speeding up backwards
        (-1.0, 2.5, "max_decel"),  # reverse, braking towards standstill
        (0.0, -2.5, "max_accel"),  # setting off backwards
        (0.0, 2.5, "max_accel"),  # setting off forwards
    ],
)
def test_the_speed_response_limits_acceleration_and_braking_of_the_magnitude(
    wheel: float, command: float, limit: str, vp: VehicleParams
) -> None:
    rate = wheel_speed_rate(wheel, command, vp)
    assert abs(rate) == pytest.approx(getattr(vp.drive, limit))
    sim = VehicleSim(vp, at_rest(speed=wheel))
    state = [0.0, 0.0, 0.0, wheel, 0.0, 0.0, 0.0, wheel]
    assert sim._rates(state, 0.0, command, 0.002)[7] == pytest.approx(rate)


# -- actuators -------------------------------------------------------------------------------------


def test_steering_respects_angle_and_rate_limits(vp: VehicleParams) -> None:
    sim = VehicleSim(vp, at_rest(speed=1.0))
    dt = 0.02
    prev = 0.0
    for cmd in [1.0] * 50 + [-1.0] * 80:
        s = sim.step(Command(1.0, cmd), dt).steer
        assert abs(s) <= vp.steering.max_angle + 1e-9
        assert abs(s - prev) <= vp.steering.max_rate * dt + 1e-9
        prev = s
    assert prev == pytest.approx(-vp.steering.max_angle, abs=1e-3)


def test_small_steering_steps_follow_the_first_order_lag(vp: VehicleParams) -> None:
    sim = VehicleSim(vp, at_rest(speed=1.0))
    step = 0.05  # rate 0.5 rad/s < max_rate: the lag, not the rate limit, shapes the response
    states = drive(sim, Command(1.0, step), vp.steering.tau, dt=0.002)
    assert states[-1].steer == pytest.approx(step * (1 - math.exp(-1)), rel=0.01)


def test_speed_response_is_first_order_with_acceleration_limit(vp: VehicleParams) -> None:
    sim = VehicleSim(vp, at_rest())
    dt = 0.02
    prev = 0.0
    for s in drive(sim, Command(2.0, 0.0), 6.0, dt):
        assert (s.speed - prev) / dt <= vp.drive.max_accel * 1.05  # tyre slip adds a hair in dynamics
        prev = s.speed
    assert prev == pytest.approx(2.0, abs=0.01)
    # A small step stays inside the acceleration limit: 63 % after one time constant.
    sim = VehicleSim(vp, at_rest(speed=1.0))
    s = drive(sim, Command(1.2, 0.0), vp.drive.speed_tau, 0.002)[-1]
    assert s.speed - 1.0 == pytest.approx(0.2 * (1 - math.exp(-1)), rel=0.05)


def test_commands_beyond_the_limits_are_clipped(vp: VehicleParams) -> None:
    sim = VehicleSim(vp, at_rest())
    s = drive(sim, Command(50.0, 3.0), 8.0)[-1]
    assert s.speed == pytest.approx(vp.drive.max_speed, abs=0.02)
    assert s.steer == pytest.approx(vp.steering.max_angle)


# -- integrator, fallback, determinism -------------------------------------------------------------


def test_low_speed_uses_the_kinematic_model_and_stays_finite(vp: VehicleParams) -> None:
    sim = VehicleSim(vp, at_rest(speed=0.05, steer=0.3))
    states = drive(sim, Command(0.05, 0.3), 3.0)
    assert not sim.dynamic_active
    s = states[-1]
    assert s.yaw_rate == pytest.approx(2 * s.speed * math.tan(s.steer) / vp.geometry.wheelbase)
    assert s.lateral_speed == 0.0  # the mid-wheelbase point has no sideslip in Eq. 2


def test_switching_between_models_is_continuous(vp: VehicleParams) -> None:
    # At the steering lock, in 1 ms steps: accelerating (1 m/s^2) and braking (2 m/s^2) change the
    # yaw rate by <= 0.002 rad/s per step. At the switch down, the kinematic model takes the wheel
    # speed for the body's: the driven wheels' slip while braking, ~0.005 m/s at 0.25 m/s, moves
    # the yaw rate by 0.005 rad/s. The small-angle tyres' steady turn (2 v delta / L) differed
    # from Eq. 2's by 8.5 % here: a 0.007 rad/s step up, 0.015 down.
    sim = VehicleSim(vp, at_rest(steer=0.5))
    modes, states = [], []
    for cmd in [1.0] * 2000 + [0.0] * 3000:  # accelerate through the switch speed, then stop
        states.append(sim.step(Command(cmd, 0.5), 0.001))
        modes.append(sim.dynamic_active)
    assert not modes[0] and any(modes) and not modes[-1]
    yaw = np.array([s.yaw_rate for s in states])
    assert np.all(np.isfinite(yaw))
    switches = np.flatnonzero(np.diff(modes))
    assert len(switches) == 2
    assert np.abs(np.diff(yaw)).max() < 0.007  # no jump at either switch
    assert np.abs(np.diff(yaw)[switches[0]]) < 1e-3  # up: the kinematic state is a steady turn
    assert states[-1].speed == pytest.approx(0.0, abs=1e-3)


def test_a_corrupt_command_does_not_poison_the_state(vp: VehicleParams) -> None:
    sim = VehicleSim(vp, at_rest(speed=1.0))
    s = sim.step(Command(float("nan"), float("inf")), 0.05)
    assert all(math.isfinite(v) for v in (s.x, s.y, s.heading, s.speed, s.steer))


def test_the_simulator_is_deterministic_and_substep_invariant(vp: VehicleParams) -> None:
    a = VehicleSim(vp, at_rest(speed=0.8))
    b = VehicleSim(vp, at_rest(speed=0.8))
    for k in range(100):
        cmd = Command(1.0 + 0.3 * math.sin(k / 7), 0.3 * math.sin(k / 5))
        sa = a.step(cmd, 0.05)
        for _ in range(25):
            sb = b.step(cmd, 0.002)
    assert (sa.x, sa.y, sa.heading, sa.speed) == pytest.approx((sb.x, sb.y, sb.heading, sb.speed), abs=1e-9)


def test_straight_driving_covers_the_expected_distance(vp: VehicleParams) -> None:
    sim = VehicleSim(vp, at_rest(speed=1.0))
    s = drive(sim, Command(1.0, 0.0), 5.0)[-1]
    assert s.x == pytest.approx(5.0, abs=1e-6)
    assert s.y == pytest.approx(0.0, abs=1e-12)
