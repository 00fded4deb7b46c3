"""Longitudinal "position-speed" cascade (paper Sec. III-C, after [27]); shared by MPC and Pure Pursuit.

    e_s   = (p_target(t) - p_vehicle) . t_hat               along-track distance error, m
    v_sp  = k_ff v_target(t + t_lead) + k_p e_s + k_i int(e_s)   position loop -> speed setpoint
    u_vel = v_sp + k_pv (v_sp - v) + k_iv int(v_sp - v)     speed loop (PI) around the ECU's own
    u_vel clipped to [min_speed, max_speed], rate-limited to the acceleration limits
    max_speed at most sqrt(a_lat / |kappa|), kappa = 2 tan(delta) / L of the steering measured
    u_vel at most a (speed_tau + dt) beyond the measured speed v (the envelope)

The limits are the vehicle file's (`drive.max_speed`, `max_accel`, `max_decel`): a cascade field
may lower them, never raise them, as with the MPC's steering bounds. A tracker file's max_accel = 5
ramped the lockstep bench's commands at 5 m/s^2 towards a drive that ramps at 1, while on the
vehicle the speed governor's `resume_accel` (1 m/s^2) capped the same commands' rise.

The second bound is the vehicle's lateral acceleration limit (`drive.max_lateral_accel`): turning
round at the lock towards a target found behind, the gap asked for the speed limit (2.1 m/s on the
1.1 m radius of the lock, 4 m/s^2; up to 5.6 m/s^2 over `ugv bench rejoin`'s starts), where the
paper's runs stay below 1.6 m/s^2. `step(steer=...)` reads the steering the law wants (Pure
Pursuit: this step's; the MPC, which needs the speed before it plans: its last command, one
increment more while its plan presses on the bound), and the laws bound the steering by the speed
commanded or measured in turn (`turn_steer_limit`): a turn tightens only as the speed comes down,
at the deceleration limit. With the speed's side alone the ECU's lag let the vehicle pass the
limit (3.2 m/s^2 turning round); with both, 2.0.

The envelope: the drive follows the command with its first-order lag speed_tau, so a command
a speed_tau above the vehicle's speed asks the full acceleration a, and one period more covers a
speed measured up to a period ago. A command beyond it is one the vehicle does not follow: while
the ECU held the vehicle without the controller's knowledge (a CAN driver's cold restart, an
E-stop) the last command, which the rate limit starts from, wound up to 2.5 m/s over a vehicle at
rest, and the first frame the ECU took again asked 2.5 m/s from standstill. The rate limit starts
at most a speed_tau beyond the measured speed instead (`_previous`), so any stop ends in a set-off
at the acceleration limit: 0.4 m/s above standstill for the shipped vehicle, then 0.05 m/s a tick.
Following the vehicle the command ramps at a and the drive trails it by a speed_tau at most: on
`ugv bench paper`'s runs the envelope bound 1-7 of 3590 steps per pipeline (the speed measured
through its noise).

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

import numpy as np
from pydantic import Field

from runtime.config import Frozen
from runtime.controller import reference_kernel
from runtime.controller.base import VehicleState
from runtime.controller.cascade_kernel import cascade_law
from runtime.predictor.base import Forecast
from runtime.vehicle.params import VehicleParams, within_vehicle

# A vehicle told to stand (speed command 0) that moves slower than this stands: the laws hold
# its steering (`stands`).
STANDING_MPS = 0.1

# Where max_speed sits among `cascade_law`'s constants (SpeedCascade._gains): the turn's bound
# replaces it for a step.
_MAX_SPEED = 12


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
    max_accel: float | None = Field(
        None, gt=0, description="command rate limit up, m/s^2 (None, or above the vehicle's: the vehicle's)"
    )
    max_decel: float | None = Field(
        None, gt=0, description="command rate limit down, m/s^2 (None, or above the vehicle's: the vehicle's)"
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


def forward_only(cascade: CascadeParams, law: str, why: str) -> CascadeParams:
    """`cascade` for a steering law that does not reverse (`law`, `why`: for the message): a
    ValueError (a ConfigError naming cascade.min_speed through pydantic) for a negative min_speed."""
    if cascade.min_speed < 0:
        raise ValueError(
            f"cascade.min_speed = {cascade.min_speed}: {law} does not drive in reverse ({why}); set it >= 0"
        )
    return cascade


def stands(speed_command: float, measured_speed: float) -> bool:
    """Whether the vehicle stands and is to stay standing: its steering then only scrubs the tyres.

    Waiting ahead of a hovering drone, the forecast's direction is its noise, and both laws
    steered after it at rest (Pure Pursuit's command jumped by more than 0.3 rad 17 times in 8 s,
    the wheels turning 4.9 rad in all; the MPC's 3.3 rad): wear on the servo and the tyres, and no
    use, since a standing car's heading does not follow its wheels. The laws hold the angle
    instead; the first step with a speed command steers again (the servo's 0.4 s lock to lock then
    costs a few cm)."""
    return speed_command <= 0.0 and abs(measured_speed) < STANDING_MPS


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
        # The vehicle file's limits bind (module doc): a field may lower them, never raise them.
        self.max_speed = within_vehicle(d.max_speed, params.max_speed)
        self.max_accel = within_vehicle(d.max_accel, params.max_accel)
        self.max_decel = within_vehicle(d.max_decel, params.max_decel)
        # How far the command may lie beyond the measured speed (module doc), m/s.
        self.envelope = self.max_accel * (d.speed_tau + self.dt)
        self.lead = d.speed_tau if params.feedforward_lead is None else params.feedforward_lead
        self.max_lateral_accel = d.max_lateral_accel
        self.wheelbase = vehicle.geometry.wheelbase
        if params.min_speed > self.max_speed:
            raise ValueError(f"min_speed {params.min_speed} above max_speed {self.max_speed}")
        # The law's constants in `cascade_law`'s order, as floats (an int would compile another
        # specialization of the kernel on the first step).
        gains = (
            self.dt,
            params.direction_speed,
            params.standoff,
            params.feedforward_gain,
            params.integral_band,
            params.position_gain,
            params.position_integral_gain,
            params.position_integral_limit,
            params.speed_p_gain,
            params.speed_i_gain,
            params.speed_integral_limit,
            params.min_speed,
            self.max_speed,  # at _MAX_SPEED
            self.max_accel,
            self.max_decel,
        )
        self._gains = tuple(float(g) for g in gains)
        self.reset()
        _load_kernels()

    def reset(self, speed: float | None = None) -> None:
        self._i_pos = 0.0
        self._i_speed = 0.0
        self._prev: float | None = speed

    def _previous(self, measured: float) -> float:
        """The command the rate limits start from: the last one, or without one the measured
        speed, kept finite and in [min_speed, max_speed] (the limits hold from the first step; a
        command within them never leaves them by its rate limit). The last one no farther from
        standstill than the envelope less this step's rise beyond the measured speed (module doc),
        so that the step's command stays within the envelope. Forward only (both laws refuse to
        reverse); braking is never bound, a min_speed above the envelope stands, and a measured
        speed that is not a number bounds nothing."""
        if not math.isfinite(measured):
            return 0.0 if self._prev is None else self._prev
        if self._prev is None:
            return min(max(measured, self.params.min_speed), self.max_speed)
        room = self.envelope - self.max_accel * self.dt
        return min(self._prev, max(max(measured, 0.0) + room, self.params.min_speed))

    def withdraw(self, previous: float | None) -> None:
        """Take back this step's command: the next rate limit starts from `previous` (the
        `previous_command` before the step; None: the measured speed) again."""
        self._prev = previous

    def hold(self, state: VehicleState) -> float:
        """Ramp the command to a stop at the deceleration limit (no reference to follow)."""
        prev = self._previous(state.speed)
        step = self.max_decel * self.dt
        cmd = max(prev - step, 0.0) if prev > 0 else min(prev + step, 0.0)
        self._prev = cmd
        self._i_pos = self._i_speed = 0.0
        return cmd

    def turn_speed_limit(self, steer: float) -> float:
        """The highest speed command the steering angle allows (module doc), at most max_speed."""
        kappa = 2.0 * abs(math.tan(steer)) / self.wheelbase
        if not math.isfinite(kappa):
            return 0.0  # an angle not known allows no speed (the controllers refuse such a state first)
        if kappa * self.max_speed**2 <= self.max_lateral_accel:
            return self.max_speed
        return math.sqrt(self.max_lateral_accel / kappa)

    def turn_steer_limit(self, speed: float) -> float:
        """The largest steering angle whose curvature the lateral limit allows at `speed`,
        atan(a_lat L / (2 v^2)) (pi / 2 at rest): the other side of `turn_speed_limit`."""
        v2 = speed * speed
        if not v2 > 0.0:
            return 0.5 * math.pi if v2 == 0.0 else 0.0  # `not >`: NaN allows no angle
        return math.atan(0.5 * self.max_lateral_accel * self.wheelbase / v2)

    def step(self, state: VehicleState, forecast: Forecast, steer: float | None = None) -> CascadeOutput:
        """`steer`: the angle the turn's bound reads (the laws give the larger of the measured and
        their last command, which the servo is still turning to); None: the measured."""
        prev = self._previous(state.speed)
        gains = self._gains
        cap = self.turn_speed_limit(state.steer if steer is None else steer)
        if cap < self.max_speed:
            gains = (*gains[:_MAX_SPEED], cap, *gains[_MAX_SPEED + 1 :])
        cmd, setpoint, e_s, v_target, saturated, self._i_pos, self._i_speed = cascade_law(
            np.ascontiguousarray(forecast.t, dtype=float),
            np.ascontiguousarray(forecast.xy, dtype=float),
            float(state.t),
            float(self.lead),
            float(state.x),
            float(state.y),
            float(state.heading),
            float(state.speed),
            float(prev),
            self._i_pos,
            self._i_speed,
            *gains,
        )
        self._prev = cmd
        return CascadeOutput(
            speed=cmd, setpoint=setpoint, along_error=e_s, target_speed=v_target, saturated=saturated
        )

    @property
    def previous_command(self) -> float | None:
        return self._prev


_loaded = False


def _load_kernels() -> None:
    """Compile or load the cascade's kernel once per process, when the first cascade is built (not
    on the first step). The controllers that own a cascade (MPC, Pure Pursuit) also use the
    reference's kernels: those are loaded here too."""
    global _loaded
    if _loaded:
        return
    reference_kernel.load_kernels()
    t, xy = np.array([0.0, 1.0]), np.array([[0.0, 0.0], [1.0, 0.0]])
    cascade_law(t, xy, *([0.5] * 24))  # 9 floats of the step, then the gains
    _loaded = True
