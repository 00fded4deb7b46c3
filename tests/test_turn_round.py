"""The MPC's choice of which way round to turn (runtime/controller/mpc/turn_round.py), as a pure
core: the turn's geometry against the arc integrated, the two lower bounds of the approach, and
the cases of the choice."""

from __future__ import annotations

import math

import numpy as np
import pytest

from runtime.controller import make_controller
from runtime.controller.mpc.turn_round import CCW, CW, DEAD_BEHIND, TurnRound
from runtime.vehicle import VehicleParams, load_vehicle


@pytest.fixture(scope="module")
def vp() -> VehicleParams:
    return load_vehicle()


@pytest.fixture(scope="module")
def turn(vp: VehicleParams) -> TurnRound:
    """The shipped MPC's."""
    from runtime.tracker_config import load_tracker

    mpc = make_controller("mpc", load_tracker().controller["mpc"], vp)
    assert mpc.turn_round is not None
    return mpc.turn_round


def test_the_turn_is_the_vehicles_at_the_lock_within_its_lateral_limit(
    vp: VehicleParams, turn: TurnRound
) -> None:
    """The radius at the steering lock, at the speed the cascade's turn bound allows there."""
    mpc = make_controller("mpc", {}, vp)
    lock = vp.steering.max_angle
    assert turn.radius == pytest.approx(0.5 * vp.geometry.wheelbase / math.tan(lock))
    assert turn.turn_speed == pytest.approx(mpc.cascade.turn_speed_limit(lock))
    assert turn.max_speed == mpc.cascade.max_speed and turn.steer_rate == vp.steering.max_rate


@pytest.mark.parametrize("sense", [CCW, CW])
@pytest.mark.parametrize("heading", [2.0, math.pi - 0.3, -2.5, 0.7])
def test_the_turn_ends_where_the_arc_does(turn: TurnRound, sense: float, heading: float) -> None:
    """(along, across) of the turn's end: the arc at the radius from `heading` to the path's
    direction, integrated; the duration is the swing from the steering held plus the arc."""
    duration, along, across = turn.turn(sense, heading, steer=0.0)
    angle = (-sense * heading) % math.tau
    h = heading + sense * np.linspace(0.0, angle, 20001)
    ds = turn.radius * angle / (len(h) - 1)
    cos, sin = np.cos(h), np.sin(h)
    assert along == pytest.approx(float(np.sum(0.5 * (cos[1:] + cos[:-1])) * ds), abs=1e-6)
    assert across == pytest.approx(float(np.sum(0.5 * (sin[1:] + sin[:-1])) * ds), abs=1e-6)
    swing = turn.max_steer / turn.steer_rate
    assert duration == pytest.approx(swing + turn.radius * angle / turn.turn_speed)


def test_facing_back_the_two_ways_round_end_four_radii_apart(turn: TurnRound) -> None:
    e = math.pi - 0.3
    _, _, across_smaller = turn.turn(CW, e, 0.0)
    _, _, across_larger = turn.turn(CCW, e, 0.0)
    assert across_smaller == pytest.approx(turn.radius * (1.0 - math.cos(e)))  # away from the path
    assert across_larger == pytest.approx(-across_smaller)
    assert across_smaller - across_larger > 3.9 * turn.radius


@pytest.mark.parametrize(("along", "lateral", "v_t"), [(3.0, 2.0, 1.0), (0.0, 4.0, 1.0), (5.0, 0.0, 0.0)])
def test_the_intercept_meets_the_target(turn: TurnRound, along: float, lateral: float, v_t: float) -> None:
    t = turn.intercept(along, lateral, v_t)
    assert math.hypot(along + v_t * t, lateral) == pytest.approx(turn.max_speed * t)


def test_a_target_behind_is_waited_for_and_one_that_never_comes_is_never_met(turn: TurnRound) -> None:
    assert turn.intercept(-3.0, 0.0, 1.0) == pytest.approx(3.0)  # level with it after 3 s
    assert turn.intercept(-3.0, 0.0, 0.0) == math.inf
    assert turn.intercept(1.0, 0.0, turn.max_speed) == math.inf  # as fast as the vehicle


def test_the_lateral_closing_is_an_s_curve_then_a_straight_run(turn: TurnRound) -> None:
    """Continuous where the S-curve alone no longer reaches, growing with the gap, and beyond at
    the approach's lateral speed."""
    v = turn.max_speed
    rho = max(turn.radius, v * v / turn.max_lateral_accel)
    reach = 2.0 * rho * (1.0 - math.cos(turn.approach_heading))
    assert turn.closing(reach - 1e-9) == pytest.approx(turn.closing(reach + 1e-9))
    gaps = np.linspace(0.0, 3.0 * reach, 50)
    assert np.all(np.diff([turn.closing(g) for g in gaps]) > 0.0)
    slope = (turn.closing(reach + 2.0) - turn.closing(reach + 1.0)) / 1.0
    assert slope == pytest.approx(1.0 / (v * math.sin(turn.approach_heading)))
    assert turn.closing(-2.0) == turn.closing(2.0)


def test_the_larger_angle_is_planned_past_half_a_turn(turn: TurnRound) -> None:
    """Level with the target, 3 m left of its path, facing back and 0.3 rad away from it."""
    e = math.pi - 0.3
    assert turn.heading_error_to_plan(e, 3.0, 0.0, 1.0, 0.0) == pytest.approx(e - math.tau)
    assert turn.heading_error_to_plan(-e, -3.0, 0.0, 1.0, 0.0) == pytest.approx(math.tau - e)
    # The cascade's sign of the target's speed (its along-track axis) does not matter.
    assert turn.heading_error_to_plan(e, 3.0, 0.0, -1.0, 0.0) == pytest.approx(e - math.tau)


@pytest.mark.parametrize(
    ("why", "heading", "lateral", "along", "target_speed", "steer"),
    [
        ("not facing away", 1.2, 3.0, 0.0, 1.0, 0.0),
        ("a hovering target: its direction is noise", math.pi - 0.3, 3.0, 0.0, 0.1, 0.0),
        ("heading towards the path: the larger angle is a U-turn", -(math.pi - 0.3), 3.0, -2.0, 0.3, 0.0),
        ("far behind the target: the gap closes while catching up", math.pi - 0.3, 3.0, 8.0, 1.0, 0.0),
        ("near the path, the wheels already turning the smaller way", math.pi - 0.3, 0.5, 0.0, 1.0, -0.3),
        ("near the path, not near dead behind", math.pi - DEAD_BEHIND - 0.1, 0.5, 0.0, 1.0, 0.3),
    ],
)
def test_the_smaller_angle_is_kept(
    turn: TurnRound, why: str, heading: float, lateral: float, along: float, target_speed: float, steer: float
) -> None:
    assert turn.heading_error_to_plan(heading, lateral, along, target_speed, steer) == heading, why


def test_near_dead_behind_the_turn_keeps_the_way_the_wheels_point(turn: TurnRound) -> None:
    e = math.pi - 0.2  # the smaller angle: CW; the wheels point CCW
    assert turn.heading_error_to_plan(e, 0.5, 0.0, 1.0, 0.3) == pytest.approx(e - math.tau)
    assert turn.heading_error_to_plan(-e, -0.5, 0.0, 1.0, -0.3) == pytest.approx(math.tau - e)


def test_a_nan_decides_nothing(turn: TurnRound) -> None:
    """A NaN heading error passes through, a NaN lateral error leaves it as it is: the plan's NaN
    is the solver seam's to reject."""
    assert math.isnan(turn.heading_error_to_plan(math.nan, 3.0, 0.0, 1.0, 0.0))
    assert turn.heading_error_to_plan(3.0, math.nan, 0.0, 1.0, 0.0) == 3.0
