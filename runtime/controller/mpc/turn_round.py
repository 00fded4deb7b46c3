"""Which way round the MPC turns a vehicle that faces away from its path (`MpcParams.turn_round`).

The heading error e_theta is an angle: a vehicle facing more than 90 deg off the path's direction
can turn round either way, and the error model, linearised at e_theta = 0, only sees the way its
wrapped value (-pi, pi] names: the smaller angle. Where the vehicle also heads away from the path
(e_theta of the lateral error's sign), that turn first carries it farther off: turning from
e_theta to the path's direction at radius R moves it R (1 - cos e_theta) across the path, away
for the smaller angle, towards the path for the larger one, which turns 2 (pi - |e_theta|) more.
Facing back the two ends differ by up to 4 R (4.4 m at the lock's 1.1 m) for a few degrees more
turning: `ugv bench rejoin`'s near_oblique and ahead_facing_back starts turned round the smaller
way and came out of the turn 4-6 m off the path, where Pure Pursuit, steering for a goal behind
towards the goal's side, came out on it (docs/control.md "Rejoining"). The larger angle is not
always the better one: a vehicle far behind the target closes a lateral gap on the way while it
catches up, and the larger angle's longer turn, facing away, adds to the along-track gap.

So each way round is given an estimate of the time until the vehicle is at the target, and the
plan turns the way of the smaller one: the servo's swing to that side's lock, the turn at the
lock at the lateral limit's speed while the target flies on (the turn's end is exact arc
geometry), then from there, aligned with the path, the longer of a straight intercept at the
highest speed and the S-curve that closes the lateral gap at `approach_heading` within the turn's
bound at that speed (both are lower bounds of the approach). Turning the other way than the
wheels point costs the swing (0.8 s lock to lock), so a choice made is not undone by a small
change of the estimate. The larger angle is planned as e_theta - 2 pi sign(e_theta), past 180
deg, which the error model reads as a turn towards the path to be unwound: the plan steers that
way. Not for a vehicle heading towards a path metres off (the larger angle would only turn back
to a target behind, a U-turn in front of it).

Near the path (within a turning radius) either way ends about as far off, but near dead behind
the wrapped error's sign flips with the heading's and the forecast's noise, and the plan's turn
flipped with it: behind_facing_away drove straight away from the drone for over a second at up to
2.5 m/s, the steering swinging about zero. There, within DEAD_BEHIND of it, the plan keeps turning
the way the wheels point (Pure Pursuit's goal-behind rule keeps its side in the same band).

Only behind a moving target: below the cascade's `direction_speed` (a hovering drone) the
forecast's direction is its noise, and so is either way round (decided then, the choices cost
`ugv bench rejoin` time on its tuning seeds). The paper's runs never come here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

CCW, CW = 1.0, -1.0  # senses of turning: the heading increasing, decreasing
# Near the path, within this of dead behind, the turn keeps the sense the wheels point to (Pure
# Pursuit's BEHIND_HYSTERESIS).
DEAD_BEHIND = math.radians(45.0)


@dataclass(frozen=True)
class TurnRound:
    """The vehicle's turn round: its radius and speed at the lock, the highest speed, the servo."""

    radius: float  # m: the path at the steering lock, L / (2 tan(max_steer))
    turn_speed: float  # m/s: the lateral limit's speed on that radius, sqrt(a_lat R)
    max_speed: float  # m/s: the cascade's highest speed command
    max_steer: float  # rad
    steer_rate: float  # rad/s
    max_lateral_accel: float  # m/s^2: the turn's bound (runtime/controller/cascade.py)
    approach_heading: float  # rad: the heading off the path at which a lateral gap is closed
    min_target_speed: float  # m/s: below, the target's direction of motion is its noise

    def turn(self, sense: float, heading_error: float, steer: float) -> tuple[float, float, float]:
        """(duration, along, across): turning round in `sense` (CCW, CW) from `heading_error` to the
        path's direction at the lock, after the servo's swing from `steer`; where the turn's arc
        ends relative to its start, along the path's direction and across it (left positive)."""
        angle = (-sense * heading_error) % math.tau  # the heading's change until it is the path's
        duration = (
            abs(sense * self.max_steer - steer) / self.steer_rate + self.radius * angle / self.turn_speed
        )
        along = -sense * self.radius * math.sin(heading_error)
        across = sense * self.radius * (math.cos(heading_error) - 1.0)
        return duration, along, across

    def time_to_join(
        self,
        sense: float,
        heading_error: float,
        lateral: float,
        along: float,
        target_speed: float,
        steer: float,
    ) -> float:
        """The estimated time until the vehicle is at the target, turning round in `sense`: the
        turn, then the longer of the intercept and the lateral closing. `heading_error`, `lateral`
        (left positive): about the path; `along`: the target's lead along the path (negative:
        behind the vehicle); `target_speed` >= 0."""
        duration, ahead, across = self.turn(sense, heading_error, steer)
        lateral += across
        lead = along + target_speed * duration - ahead
        return duration + max(self.intercept(lead, lateral, target_speed), self.closing(lateral))

    def intercept(self, along: float, lateral: float, target_speed: float) -> float:
        """The shortest time to meet the target from `along` behind it and `lateral` beside its
        path at up to max_speed, moving forward only: |(along + v_t T, lateral)| = v_max T, and
        for a target behind (along < 0) not before it has come level (inf if it never does)."""
        k = self.max_speed**2 - target_speed**2
        if not k > 0.0:
            return math.inf
        av = along * target_speed
        t = (av + math.sqrt(av * av + k * (along * along + lateral * lateral))) / k
        if along < 0.0:
            t = max(t, -along / target_speed) if target_speed > 0.0 else math.inf
        return t

    def closing(self, lateral: float) -> float:
        """The shortest time to close a lateral gap from aligned with the path at max_speed: turn
        towards it to approach_heading and back out on the radius the turn's bound allows at that
        speed (an S-curve), with a straight run at that heading between where the gap needs it."""
        v = self.max_speed
        rho = max(self.radius, v * v / self.max_lateral_accel)
        gap, theta = abs(lateral), self.approach_heading
        reach = 2.0 * rho * (1.0 - math.cos(theta))  # the S-curve's own lateral travel
        if gap < reach:
            return 2.0 * rho * math.acos(1.0 - gap / (2.0 * rho)) / v
        return 2.0 * rho * theta / v + (gap - reach) / (v * math.sin(theta))

    def heading_error_to_plan(
        self, heading_error: float, lateral: float, along: float, target_speed: float, steer: float
    ) -> float:
        """The heading error the plan is given: the wrapped one (-pi, pi], or facing away from the
        path's direction the other way round (module doc). `steer`: the steering held, rad."""
        # The target's speed along the path (the cascade signs it by its own along-track axis,
        # which for a slow target leans to the vehicle's heading: facing away, against the path).
        target_speed = abs(target_speed)
        if not (abs(heading_error) > 0.5 * math.pi and target_speed >= self.min_target_speed):
            return heading_error  # NaN too: the solver seam rejects it
        smaller = CW if heading_error > 0.0 else CCW
        if abs(lateral) <= self.radius:
            if abs(heading_error) > math.pi - DEAD_BEHIND and steer * smaller < 0.0:
                return heading_error + smaller * math.tau  # the way the wheels point
            return heading_error
        if heading_error * lateral < 0.0:
            return heading_error  # heading towards the path: the larger angle is a U-turn
        t_smaller = self.time_to_join(smaller, heading_error, lateral, along, target_speed, steer)
        t_larger = self.time_to_join(-smaller, heading_error, lateral, along, target_speed, steer)
        if t_larger < t_smaller < math.inf:  # an estimate without a meeting decides nothing
            return heading_error + smaller * math.tau
        return heading_error
