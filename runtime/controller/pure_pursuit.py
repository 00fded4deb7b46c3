"""Pure Pursuit (`pp`), the paper's baseline, with the same longitudinal cascade as the MPC.

Lookahead distance, time-scaled and clipped (both forms in one: lookahead_time = 0 gives a fixed
distance, lookahead_distance = 0 a pure time lookahead):

    L_d = clip(lookahead_distance + lookahead_time * v, lookahead_min, lookahead_max)

The goal point lies L_d ahead of the vehicle's foot point along the forecast path (the path is
extended past its end along its end arc, see runtime.controller.reference; a foot point already
past the end lies on the last segment's straight extension, and the goal then on that line). With
alpha the goal's bearing in the body frame and l its distance, the arc through it has curvature
kappa = 2 sin(alpha) / l; the counter-phase vehicle drives curvature 2 tan(delta) / L (Eq. 2), so
delta = atan(kappa L / 2), clipped to the steering limit; a goal behind (|alpha| > 90 deg) takes
the steering limit towards its side, and while the vehicle moves it keeps the side it turns to
until the goal is more than BEHIND_HYSTERESIS past dead behind; setting off within that band, it
turns towards the target's course where the course says a side. No increment bound: the servo's own
rate limit applies. The lateral acceleration limit bounds the steering by the speed and the speed
by the steering (runtime/controller/cascade.py).
"""

from __future__ import annotations

import math
import time
from dataclasses import replace

from pydantic import Field, field_validator, model_validator

from runtime.config import Frozen
from runtime.controller.base import Command, ControlOutput, VehicleState, steering_memory
from runtime.controller.cascade import CascadeParams, SpeedCascade, forward_only, stands
from runtime.controller.reference import (
    ReferencePath,
    build_path,
    forecast_is_usable,
    project,
    state_is_usable,
    target_at,
)
from runtime.predictor.base import Forecast
from runtime.vehicle.params import VehicleParams

MIN_PATH_M = 0.05
ARRIVED_M = 0.15
# The goal-behind rule's hysteresis: while the vehicle moves (above TURNING_MPS), a goal up to
# this far past dead behind on the other side keeps the side it already turns to.
BEHIND_HYSTERESIS = math.radians(45.0)
TURNING_MPS = 0.1


class PurePursuitParams(Frozen):
    dt: float = Field(0.05, gt=0, le=0.5, description="control period, s (call at 1/dt)")
    lookahead_distance: float = Field(0.6, ge=0, description="constant part of L_d, m")
    lookahead_time: float = Field(0.4, ge=0, description="speed-proportional part of L_d, s")
    lookahead_min: float = Field(0.3, gt=0, description="lower clip of L_d, m")
    lookahead_max: float = Field(3.0, gt=0, description="upper clip of L_d, m")
    curvature_window: float = Field(
        0.0,
        ge=0,
        description="arc length over which the path's curvature is measured, m (0: neighbours);"
        " it shapes the path's extension past the forecast's end",
    )
    cascade: CascadeParams = Field(default_factory=CascadeParams)

    @field_validator("cascade")
    @classmethod
    def _forward_only(cls, cascade: CascadeParams) -> CascadeParams:
        # The law is written for forward motion: its goal is ahead of the foot point, the arc's
        # sense and the goal-behind rule are a forward-driving vehicle's, and the lookahead takes
        # the speed as positive. Reversing on it turned the vehicle round and drove it away from
        # the target (a line target at 0.3 m/s, the vehicle 3 m ahead: 7.7 m off after 15 s).
        return forward_only(cascade, "Pure Pursuit", "its steering law is for forward motion")

    @model_validator(mode="after")
    def _clip_order(self) -> PurePursuitParams:
        if self.lookahead_min > self.lookahead_max:
            raise ValueError("lookahead_min exceeds lookahead_max")
        return self


class PurePursuit:
    Params = PurePursuitParams

    def __init__(self, params: PurePursuitParams, vehicle: VehicleParams) -> None:
        self.params = params
        self.vehicle = vehicle
        self.max_steer = vehicle.steering.max_angle
        self.cascade = SpeedCascade(params.cascade, vehicle, params.dt)
        self.reset()

    def reset(self) -> None:
        self._steer: float | None = None
        self.cascade.reset()

    def lookahead(self, speed: float) -> float:
        p = self.params
        return min(
            max(p.lookahead_distance + p.lookahead_time * max(speed, 0.0), p.lookahead_min), p.lookahead_max
        )

    @staticmethod
    def _goal(path: ReferencePath, s_foot: float, l_d: float) -> tuple[float, float]:
        """The goal l_d along the path from the foot point at arc length s_foot.

        Past the forecast's end the path's points continue on its end arc, but a foot point past
        the end lies on the last segment's straight extension (`project`). For a vehicle already
        there (one waiting ahead of the target) the arc put the goal s_foot - length + l_d along
        it, not l_d: metres from the vehicle, and on a noisy end curvature curled round behind
        it (the steering went lock to lock while it waited). The goal stays on the foot point's
        line instead."""
        if s_foot <= path.length:
            x, y = path.point(s_foot + l_d).tolist()
            return x, y
        k = len(path.seg) - 1
        u = (s_foot + l_d - path.length) / float(path.seg[k])  # in last-segment lengths past the end
        end = path.xy[k + 1]
        return float(end[0] + u * path.d[k, 0]), float(end[1] + u * path.d[k, 1])

    def _side_near_dead_behind(
        self, state: VehicleState, reference: Forecast, held: float, side: float
    ) -> float:
        """The side to turn to for a goal within BEHIND_HYSTERESIS of dead behind, where the goal's
        own side flips with the forecast's noise and as the turn sweeps the tail past it.

        Turning (moving, the wheels off centre): the side it already turns to. Each flip sent the
        command from lock to lock (the servo needs 0.8 s for it) in the middle of a turn.
        No turn under way (setting off, or the wheels centred): the side that turns the heading
        towards the target's course, where that course says one (a moving target, its course not
        near the vehicle's heading or its reverse). Facing away beside the drone, the goal's side
        was a tie the forecast's noise decided: on 4 of 6 tuning seeds the vehicle went the long
        way round, 4-5 s later (docs/control.md "Rejoining")."""
        if state.speed > TURNING_MPS and held != 0.0:
            return math.copysign(1.0, held)
        _, _, vx, vy = target_at(reference, state.t)
        if math.hypot(vx, vy) >= self.params.cascade.direction_speed:
            turn = math.remainder(math.atan2(vy, vx) - state.heading, math.tau)
            if BEHIND_HYSTERESIS < abs(turn) < math.pi - BEHIND_HYSTERESIS:
                return math.copysign(1.0, turn)
        return side

    def step(self, state: VehicleState, reference: Forecast) -> ControlOutput:
        t0 = time.perf_counter()
        held = self._steer if self._steer is not None else steering_memory(state.steer)
        if forecast_is_usable(reference):
            speed = self.cascade.hold(state)
            self._steer = held
            return ControlOutput(Command(speed, held), "stop", {"speed_command": speed, "reference_ok": 0.0})
        if state_is_usable(state):
            # A localisation glitch: hold the steering, ramp the speed down from the last command.
            prev = self.cascade.previous_command
            speed = self.cascade.hold(replace(state, speed=prev if prev is not None else 0.0))
            return ControlOutput(Command(speed, held), "fallback", {"speed_command": speed, "bad_state": 1.0})
        path = build_path(reference, self.vehicle.max_curvature, self.params.curvature_window)
        l_d = self.lookahead(state.speed)
        if path is None or path.length < MIN_PATH_M:
            gx, gy, _, _ = target_at(reference, state.t)  # a hovering target: aim at it
            lateral, degenerate = 0.0, True
        else:
            proj = project(path, state.x, state.y)
            gx, gy = self._goal(path, proj.s, l_d)
            lateral, degenerate = proj.lateral, False
        rx, ry = gx - state.x, gy - state.y
        dist = math.hypot(rx, ry)
        if dist < ARRIVED_M:
            steer = held
        else:
            alpha = math.remainder(math.atan2(ry, rx) - state.heading, math.tau)
            if abs(alpha) > 0.5 * math.pi:
                # The goal behind (a vehicle that lost its target and finds it behind or far
                # beside it): the arc through it bends back, and the flatter the farther behind
                # (2 sin(alpha) / l -> 0 at 180 deg): facing away, the vehicle drove straight on
                # and never came back (64 m off in 36 s). Turn towards it as tightly as it can.
                side = math.copysign(1.0, alpha)
                if math.pi - abs(alpha) < BEHIND_HYSTERESIS:
                    side = self._side_near_dead_behind(state, reference, held, side)
                steer = side * self.max_steer
            else:
                kappa = 2.0 * math.sin(alpha) / dist
                steer = math.atan(0.5 * kappa * self.vehicle.geometry.wheelbase)
        steer = min(max(steer, -self.max_steer), self.max_steer)
        # The lateral acceleration limit (runtime/controller/cascade.py) from both sides: the speed
        # for the steering the law wants (it comes down at the deceleration limit), and the
        # steering for the speed, commanded or measured: a turn grows only as the speed comes
        # down, not beyond (turning round at the lock from 2.5 m/s: 2.6 m/s^2 with the speed's
        # bound alone). The steering held is never unwound for it: the speed comes down instead.
        # On its own side only: a turn the other way is a new one, and the held angle's magnitude
        # let it start beyond the bound (0.40 rad at 2 m/s against 0.29, with no increment bound).
        casc = self.cascade.step(state, reference, steer=max(abs(state.steer), abs(steer)))
        if stands(casc.speed, state.speed):
            steer = held
        limit = min(self.max_steer, self.cascade.turn_steer_limit(max(casc.speed, state.speed)))
        bound = max(limit, abs(held))
        steer = min(max(steer, min(-limit, held)), max(limit, held))
        self._steer = steer
        diag = {
            "along_track_error": casc.along_error,
            "speed_setpoint": casc.setpoint,
            "speed_command": casc.speed,
            "target_speed": casc.target_speed,
            "lateral_error": lateral,
            "lookahead": l_d,
            "steer_bound": bound,
            "pp_step_ms": (time.perf_counter() - t0) * 1e3,
        }
        if degenerate:
            diag["reference_degenerate"] = 1.0
        return ControlOutput(Command(casc.speed, steer), "ok", diag)
