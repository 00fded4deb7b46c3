"""The compiled control law of the speed cascade (runtime.controller.cascade), run every step.

Two look-ups in the forecast and ~30 lines of scalar arithmetic: as Python they were ~5 % of a cold
control tick (the interpreter's own cold path, docs/latency.md), compiled they are one call.
The arithmetic is the Python code's, statement for statement (min/max as Python's: numba's
builtins compare in the same order); only math.hypot is libm's here (CPython has its own, which
can differ in the last bit).
"""

from __future__ import annotations

import math

import numpy as np

from runtime.controller.reference_kernel import target_state
from runtime.jit import kernel


@kernel
def _clamp(value: float, limit: float) -> float:
    return min(max(value, -limit), limit)


@kernel
def cascade_law(
    ft: np.ndarray,
    fxy: np.ndarray,
    t: float,
    lead: float,
    x: float,
    y: float,
    heading: float,
    speed: float,
    prev: float,
    i_pos: float,
    i_speed: float,
    dt: float,
    direction_speed: float,
    standoff: float,
    feedforward_gain: float,
    integral_band: float,
    position_gain: float,
    position_integral_gain: float,
    position_integral_limit: float,
    speed_p_gain: float,
    speed_i_gain: float,
    speed_integral_limit: float,
    min_speed: float,
    max_speed: float,
    max_accel: float,
    max_decel: float,
) -> tuple[float, float, float, float, bool, float, float]:
    """One step of the cascade (its module doc): (command, setpoint, e_s, target speed, saturated,
    i_pos, i_speed), the integrators as they are to be kept (unchanged while saturated).

    (x, y, heading, speed): the vehicle; `prev`: the previous command (the vehicle's speed at the
    first step); the forecast (ft, fxy) is read at t and at t + lead (the feed-forward)."""
    tx_, ty_, vx, vy = target_state(ft, fxy, t)
    _, _, vx_ahead, vy_ahead = target_state(ft, fxy, t + lead)
    v_tgt = math.hypot(vx, vy)
    hx, hy = math.cos(heading), math.sin(heading)
    w = 1.0 if v_tgt >= direction_speed else v_tgt / direction_speed
    tx, ty = hx * (1.0 - w), hy * (1.0 - w)
    if v_tgt > 0.0:
        tx, ty = tx + w * vx / v_tgt, ty + w * vy / v_tgt
    norm = math.hypot(tx, ty)
    if norm < 1e-6:  # the target moves straight against the heading at the blend's midpoint
        tx, ty = hx, hy
    else:
        tx, ty = tx / norm, ty / norm
    e_s = (tx_ - x) * tx + (ty_ - y) * ty - standoff
    # The speed along its own path (not projected on today's tangent: in a turn that would
    # feed forward v cos(omega t_lead) and leave a steady along-track lag).
    v_target = feedforward_gain * math.hypot(vx_ahead, vy_ahead)
    if vx_ahead * tx + vy_ahead * ty < 0.0:
        v_target = -v_target  # the target turned back: do not feed forward a chase

    i_pos_new = i_pos
    if abs(e_s) < integral_band:
        i_pos_new = _clamp(i_pos + position_integral_gain * e_s * dt, position_integral_limit)
    v_sp = v_target + position_gain * e_s + i_pos_new
    v_sp_clipped = min(max(v_sp, min_speed), max_speed)

    err_v = v_sp_clipped - speed
    i_speed_new = i_speed
    if abs(err_v) < integral_band:
        # Conditional integration: during a catch-up the error is large and transient, and
        # integrating it would only overshoot afterwards.
        i_speed_new = _clamp(i_speed + speed_i_gain * err_v * dt, speed_integral_limit)
    raw = v_sp_clipped + speed_p_gain * err_v + i_speed_new
    if v_sp_clipped <= 0.0:
        # A stop asked: the loop may brake harder, never drive forward. Around a vehicle at rest
        # the measured speed is its localisation's noise, and its negative half drove the command
        # up (0.02-0.1 m/s blips every few ticks while the vehicle waited ahead of the drone).
        raw = min(raw, 0.0)
    cmd = min(max(raw, min_speed), max_speed)
    cmd = min(max(cmd, prev - max_decel * dt), prev + max_accel * dt)
    saturated = abs(cmd - raw) > 1e-9 or abs(v_sp_clipped - v_sp) > 1e-9
    if saturated:  # integrate only while nothing clips: a clipped loop would wind the integrators up
        i_pos_new, i_speed_new = i_pos, i_speed
    return cmd, v_sp_clipped, e_s, v_target, saturated, i_pos_new, i_speed_new
