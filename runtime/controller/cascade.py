"""Longitudinal "position-speed" cascade (paper Sec. III-C, after [27]); shared by MPC and Pure Pursuit.

    e_s   = (p_target(t) - p_vehicle) . t_hat               along-track distance error, m
    v_sp  = k_ff v_target(t + t_lead) + k_p e_s + k_i int(e_s)   position loop -> speed setpoint
    u_vel = v_sp + k_pv (v_sp - v) + k_iv int(v_sp - v)     speed loop (PI) around the ECU's own
    u_vel clipped to [min_speed, max_speed], rate-limited to the acceleration limits

t_hat is the target's direction of motion from the forecast, blended towards the UGV's heading as
the target's speed falls below `direction_speed`: a hovering drone's velocity is its jitter, and
projecting on that direction made the UGV drive off towards a target beside it (a car cannot close
a sideways gap at rest without an overshoot; the demo's start swung 0.5 m ahead of the drone).
The feed-forward looks `feedforward_lead` seconds ahead so that the ECU's first-order speed lag
does not make the vehicle fall behind a target that changes speed. The integrators are frozen
while the command saturates (anti-windup) and clamped.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from pydantic import Field

from runtime.config import Frozen
from runtime.controller.base import VehicleState
from runtime.controller.reference import target_at
from runtime.predictor.base import Forecast
from runtime.vehicle.params import VehicleParams


class CascadeParams(Frozen):
    position_gain: float = Field(1.2, ge=0, description="k_p: speed per metre of along-track error, 1/s")
    position_integral_gain: float = Field(
        0.0, ge=0, description="k_i: 1/s^2 (0: the feed-forward carries the speed)"
    )
    position_integral_limit: float = Field(0.3, ge=0, description="clamp of k_i int(e_s), m/s")
    feedforward_gain: float = Field(
        1.0, ge=0, le=2, description="k_ff: share of the target's speed fed forward"
    )
    feedforward_lead: float | None = Field(
        None, ge=0, description="look-ahead of the feed-forward, s (None: the vehicle's speed_tau)"
    )
    speed_p_gain: float = Field(0.3, ge=0, description="k_pv: proportional gain of the speed loop")
    speed_i_gain: float = Field(0.5, ge=0, description="k_iv: integral gain of the speed loop, 1/s")
    speed_integral_limit: float = Field(0.3, ge=0, description="clamp of k_iv int(v_sp - v), m/s")
    integral_band: float = Field(
        0.3, gt=0, description="integrate only while |e_s| (m) and |v_sp - v| (m/s) are below this"
    )
    min_speed: float = Field(0.0, description="lowest speed command, m/s (0: never reverse)")
    max_speed: float | None = Field(None, gt=0, description="highest speed command (None: the vehicle's)")
    max_accel: float | None = Field(None, gt=0, description="command rate limit up, m/s^2 (None: vehicle's)")
    max_decel: float | None = Field(
        None, gt=0, description="command rate limit down, m/s^2 (None: vehicle's)"
    )
    direction_speed: float = Field(
        0.3,
        ge=0,
        description="target speed from which its direction of motion sets the along-track axis in"
        " full, m/s; below, the axis blends linearly towards the UGV's heading (0: always the target's)",
    )
    standoff: float = Field(
        0.0, ge=0, description="desired along-track gap behind the target, m (0: coincide)"
    )


@dataclass(frozen=True)
class CascadeOutput:
    speed: float  # command to the ECU, m/s
    setpoint: float  # position loop's output v_sp, m/s
    along_error: float  # e_s, m (positive: target ahead)
    target_speed: float  # target's along-track speed fed forward, m/s
    saturated: bool


class SpeedCascade:
    """The cascade's memory: two integrators and the previous command (for the rate limit)."""

    def __init__(self, params: CascadeParams, vehicle: VehicleParams, dt: float) -> None:
        self.params = params
        self.dt = float(dt)
        d = vehicle.drive
        self.max_speed = min(params.max_speed or d.max_speed, d.max_speed)
        self.max_accel = params.max_accel or d.max_accel
        self.max_decel = params.max_decel or d.max_decel
        self.lead = d.speed_tau if params.feedforward_lead is None else params.feedforward_lead
        if params.min_speed > self.max_speed:
            raise ValueError(f"min_speed {params.min_speed} above max_speed {self.max_speed}")
        self.reset()

    def reset(self, speed: float | None = None) -> None:
        self._i_pos = 0.0
        self._i_speed = 0.0
        self._prev: float | None = speed

    def hold(self, state: VehicleState) -> float:
        """Ramp the command to a stop at the deceleration limit (no reference to follow)."""
        prev = state.speed if self._prev is None else self._prev
        step = self.max_decel * self.dt
        cmd = max(prev - step, 0.0) if prev > 0 else min(prev + step, 0.0)
        self._prev = cmd
        self._i_pos = self._i_speed = 0.0
        return cmd

    def step(self, state: VehicleState, forecast: Forecast) -> CascadeOutput:
        # Scalar math throughout: a handful of floats, called every control step.
        p, dt = self.params, self.dt
        x, y, vx, vy = target_at(forecast, state.t)
        _, _, vx_ahead, vy_ahead = target_at(forecast, state.t + self.lead)
        speed = math.hypot(vx, vy)
        hx, hy = math.cos(state.heading), math.sin(state.heading)
        w = 1.0 if speed >= p.direction_speed else speed / p.direction_speed
        tx, ty = hx * (1.0 - w), hy * (1.0 - w)
        if speed > 0.0:
            tx, ty = tx + w * vx / speed, ty + w * vy / speed
        norm = math.hypot(tx, ty)
        if norm < 1e-6:  # the target moves straight against the heading at the blend's midpoint
            tx, ty = hx, hy
        else:
            tx, ty = tx / norm, ty / norm
        e_s = (x - state.x) * tx + (y - state.y) * ty - p.standoff
        # The speed along its own path (not projected on today's tangent: in a turn that would
        # feed forward v cos(omega t_lead) and leave a steady along-track lag).
        v_target = p.feedforward_gain * math.hypot(vx_ahead, vy_ahead)
        if vx_ahead * tx + vy_ahead * ty < 0.0:
            v_target = -v_target  # the target turned back: do not feed forward a chase

        i_pos = self._i_pos
        if abs(e_s) < p.integral_band:
            i_pos = _clamp(i_pos + p.position_integral_gain * e_s * dt, p.position_integral_limit)
        v_sp = v_target + p.position_gain * e_s + i_pos
        v_sp_clipped = min(max(v_sp, p.min_speed), self.max_speed)

        err_v = v_sp_clipped - state.speed
        i_speed = self._i_speed
        if abs(err_v) < p.integral_band:
            # Conditional integration: during a catch-up the error is large and transient, and
            # integrating it would only overshoot afterwards.
            i_speed = _clamp(i_speed + p.speed_i_gain * err_v * dt, p.speed_integral_limit)
        raw = v_sp_clipped + p.speed_p_gain * err_v + i_speed
        cmd = min(max(raw, p.min_speed), self.max_speed)
        prev = state.speed if self._prev is None else self._prev
        cmd = min(max(cmd, prev - self.max_decel * dt), prev + self.max_accel * dt)
        saturated = abs(cmd - raw) > 1e-9 or abs(v_sp_clipped - v_sp) > 1e-9
        if not saturated:
            # Integrate only while nothing clips: a clipped loop would wind the integrators up.
            self._i_pos, self._i_speed = i_pos, i_speed
        self._prev = cmd
        return CascadeOutput(
            speed=cmd, setpoint=v_sp_clipped, along_error=e_s, target_speed=v_target, saturated=saturated
        )

    @property
    def previous_command(self) -> float | None:
        return self._prev


def _clamp(value: float, limit: float) -> float:
    return min(max(value, -limit), limit)
