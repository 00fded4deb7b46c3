"""Vehicle models of the paper and a deterministic fixed-step simulator.

Kinematic model, Eq. 2 (reference point P_B at the middle of the wheelbase; the rear axle steers
-delta, so the instantaneous centre lies on the lateral line through P_B and P_B has no sideslip):

    x' = v cos(theta),  y' = v sin(theta),  theta' = 2 v tan(delta) / L

Dynamic bicycle model, Eq. 8 (body velocities u = x'_B, v = y'_B at the CG, yaw rate r, rear
steer -delta, linear tyres, stiffnesses per tyre):

    alpha_f = delta - atan2(v + l_f r, u)          front slip angle
    alpha_r = -delta - atan2(v - l_r r, u)         rear slip angle
    F_yf = 2 C_cf alpha_f,  F_yr = 2 C_cr alpha_r  axle lateral forces (in the wheels' frames)
    F_x  = 2 (C_lf + C_lr) s,  s = (u_w - u) / max(u_w, u)   slip of the driven wheels
    v' = -u r + (F_yf + F_yr) cos(delta) / m
    r' = (l_f F_yf - l_r F_yr) cos(delta) / I_z
    u' = v r + (F_x - F_yf sin(delta) + F_yr sin(delta)) / m

Three decisions on reading Eq. 8 (docs/control.md, "Vehicle models"):
- The rear slip angle is written in the paper as -delta - (l_r r - v) / u. With that sign the rear
  tyre force grows with the lateral velocity, which feeds v back positively (no physical tyre does
  that); the book the paper cites ([25]) and every textbook has -delta - (v - l_r r) / u, used here.
- Eq. 8 is the small-angle form: slip angles (v + l_f r) / u and the tyre forces taken as body-y
  forces. Its steady turn at low lateral acceleration is r = 2 u delta / L, not Eq. 2's
  2 u tan(delta) / L (8.5 % less yaw rate at the 0.5 rad lock), so the simulator's yaw rate jumped
  when it switched to the kinematic model, and the kinematic MPC, Pure Pursuit and the curvature
  bound all assumed a vehicle other than the simulated one. Here the slip angles are the wheels'
  velocity directions (atan2) and each lateral force is resolved in the body frame by the angle of
  its wheel: body-y component F_y cos(delta) on both axles (the rear wheel is at -delta).
- In u' the paper adds C_cf alpha_f delta and subtracts C_cr alpha_r delta; the body-x component of
  the same wheel forces is -F_yf sin(delta) + F_yr sin(delta) (cornering drag), used here. With
  counter-phase steering and a symmetric vehicle both terms cancel in a steady turn anyway. The
  drive force F_x stays along the body's x axis, as in Eq. 8: its slip is taken on the body speed
  (the ECU's speed loop), and in a steady turn F_x ~ 0, so its sin(delta) part would be noise.

Actuators: the steering servo follows its command with a first-order lag `tau`, its rate clipped to
`max_rate`; the command is clipped to `max_angle`. The drive's ECU makes the wheel speed u_w follow
the speed command with a first-order response `speed_tau` and clipped acceleration; in the dynamic
model the body speed follows u_w through the tyres' slip stiffness, in the kinematic model u = u_w.

Eq. 8 divides by u, and its lateral modes get stiff at low speed (eigenvalues ~ 4 C / (m u)), so the
simulator integrates the kinematic model below `kinematic_below` m/s (with a hysteresis band) and
the dynamic model above it, with a fixed-step RK4 whose step `max_step` keeps |lambda h| well
inside RK4's stability region down to the switch speed.
"""

from __future__ import annotations

import math

from runtime.controller.base import Command, VehicleState
from runtime.vehicle.params import VehicleParams

# State vector of the simulator (floats, in this order).
X, Y, THETA, U, V, R, DELTA, UW = range(8)


def kinematic_rates(
    heading: float, speed: float, steer: float, wheelbase: float
) -> tuple[float, float, float]:
    """Eq. 2: (x', y', theta') of the mid-wheelbase point for counter-phase steering."""
    return (
        speed * math.cos(heading),
        speed * math.sin(heading),
        2.0 * speed * math.tan(steer) / wheelbase,
    )


def tyre_forces(u: float, v: float, r: float, steer: float, p: VehicleParams) -> tuple[float, float]:
    """Axle lateral forces (F_yf, F_yr) of Eq. 8 at body velocities (u, v, r), each across its own
    wheel (steered by +delta in front, -delta at the rear); u must be > 0."""
    g, t = p.geometry, p.tyres
    # The wheels' velocity directions, not their small-angle form: the steady turn is then Eq. 2's.
    alpha_f = steer - math.atan2(v + g.l_f * r, u)
    alpha_r = -steer - math.atan2(v - g.l_r * r, u)
    return 2.0 * t.c_cf * alpha_f, 2.0 * t.c_cr * alpha_r


def dynamic_rates(
    u: float, v: float, r: float, steer: float, wheel_speed: float, p: VehicleParams
) -> tuple[float, float, float]:
    """Eq. 8: (u', v', r') at the CG; u must be above the kinematic switch speed."""
    m, iz = p.inertia.mass, p.inertia.i_z
    f_yf, f_yr = tyre_forces(u, v, r, steer, p)
    slip = (wheel_speed - u) / max(abs(wheel_speed), abs(u))
    f_x = 2.0 * (p.tyres.c_lf + p.tyres.c_lr) * slip
    # Each force is across its wheel: body components (-sin, cos) in front, (sin, cos) at the rear.
    sin_d, cos_d = math.sin(steer), math.cos(steer)
    du = v * r + (f_x - f_yf * sin_d + f_yr * sin_d) / m
    dv = -u * r + (f_yf + f_yr) * cos_d / m
    dr = (p.geometry.l_f * f_yf - p.geometry.l_r * f_yr) * cos_d / iz
    return du, dv, dr


def steering_rate(steer: float, command: float, p: VehicleParams, min_tau: float) -> float:
    """Servo: first-order lag towards the (clipped) command, rate-limited."""
    s = p.steering
    target = min(max(command, -s.max_angle), s.max_angle)
    rate = (target - steer) / max(s.tau, min_tau)
    return min(max(rate, -s.max_rate), s.max_rate)


def wheel_speed_rate(wheel_speed: float, command: float, p: VehicleParams) -> float:
    """Drive ECU: first-order speed response, acceleration clipped. Acceleration and braking are
    of the speed's magnitude: in reverse, speeding up backwards is limited by max_accel and
    braking towards standstill by max_decel."""
    d = p.drive
    target = min(max(command, -d.max_speed), d.max_speed)
    rate = (target - wheel_speed) / d.speed_tau
    if wheel_speed < 0.0 or (wheel_speed == 0.0 and rate < 0.0):
        return min(max(rate, -d.max_accel), d.max_decel)
    return min(max(rate, -d.max_decel), d.max_accel)


class _Constants:
    """Parameters as plain floats: pydantic attribute chains cost more than the arithmetic."""

    def __init__(self, p: VehicleParams) -> None:
        g, t = p.geometry, p.tyres
        self.wheelbase, self.l_f, self.l_r = g.wheelbase, g.l_f, g.l_r
        self.k_f, self.k_r = 2.0 * t.c_cf, 2.0 * t.c_cr
        self.k_x = 2.0 * (t.c_lf + t.c_lr)
        self.inv_m, self.inv_iz = 1.0 / p.inertia.mass, 1.0 / p.inertia.i_z
        self.steer_max, self.steer_rate, self.steer_tau = (
            p.steering.max_angle,
            p.steering.max_rate,
            p.steering.tau,
        )
        self.speed_max, self.speed_tau = p.drive.max_speed, p.drive.speed_tau
        self.accel, self.decel = p.drive.max_accel, p.drive.max_decel
        self.brake_decel, self.hold_speed = p.drive.brake_decel, p.drive.hold_speed


class VehicleSim:
    """The simulated UGV: `step(command, dt)` advances it by dt seconds and returns the new state.

    Pure Python floats (a 8-element state is far cheaper in scalar math than in numpy arrays),
    deterministic, no randomness: noise belongs to the scenario. Internally dt is cut into equal
    RK4 sub-steps no longer than `max_step`. The command is held over the whole dt (zero-order hold,
    as the CAN frame is between two control ticks).
    """

    def __init__(
        self,
        params: VehicleParams,
        initial: VehicleState,
        *,
        max_step: float = 0.002,
        kinematic_below: float = 0.3,
        hysteresis: float = 0.1,
        model: str = "dynamic",
    ) -> None:
        if model not in ("dynamic", "kinematic"):
            raise ValueError(f"model must be 'dynamic' or 'kinematic', got {model!r}")
        if not max_step > 0:
            raise ValueError(f"max_step must be > 0, got {max_step}")
        self.params = params
        self.max_step = float(max_step)
        self.model = model
        self._enter_dynamic = kinematic_below + 0.5 * hysteresis
        self._leave_dynamic = kinematic_below - 0.5 * hysteresis
        if self._leave_dynamic <= 0:
            raise ValueError("kinematic_below must exceed hysteresis / 2: Eq. 8 divides by the speed")
        self._d = params.geometry.cg_ahead_of_mid
        self._c = _Constants(params)
        self.reset(initial)

    def reset(self, initial: VehicleState) -> None:
        d = self._d
        # The state stores the mid-wheelbase position and the CG's lateral speed (Eq. 8's v).
        v_cg = initial.lateral_speed + initial.yaw_rate * d
        self._t = float(initial.t)
        self._x = [
            float(initial.x),
            float(initial.y),
            float(initial.heading),
            float(initial.speed),
            float(v_cg),
            float(initial.yaw_rate),
            float(initial.steer),
            float(initial.speed),
        ]
        self._dynamic = self.model == "dynamic" and initial.speed > self._enter_dynamic
        if not self._dynamic:
            self._make_kinematic()

    @property
    def wheel_speed(self) -> float:
        """u_w, m/s: what the drive (speed loop or safety brake) makes the wheels do; the body's
        speed follows it through the tyres' longitudinal slip."""
        return self._x[UW]

    @property
    def dynamic_active(self) -> bool:
        """True while the dynamic model (Eq. 8) is integrated, False in the low-speed fallback."""
        return self._dynamic

    @property
    def state(self) -> VehicleState:
        s = self._x
        return VehicleState(
            t=self._t,
            x=s[X],
            y=s[Y],
            heading=math.atan2(math.sin(s[THETA]), math.cos(s[THETA])),
            speed=s[U],
            steer=s[DELTA],
            yaw_rate=s[R],
            lateral_speed=s[V] - s[R] * self._d,
        )

    def step(self, command: Command, dt: float, *, brake: bool = False) -> VehicleState:
        """Advance by dt. `brake`: a safety stop (the ECU says so): the speed command is ignored,
        the wheels decelerate at `drive.brake_decel` and are held at rest below `drive.hold_speed`
        (the speed loop's first-order tail would otherwise take ~5 tau to settle). The simulated
        ECU's stop ramp is this one (runtime/sim/ecu.py, `EcuParams.from_vehicle`)."""
        if not dt > 0:
            raise ValueError(f"dt must be > 0, got {dt}")
        steer_cmd, speed_cmd = float(command.steer), float(command.speed)
        if not (math.isfinite(steer_cmd) and math.isfinite(speed_cmd)):
            # An ECU ignores a corrupt frame; the sim holds straight and brakes rather than integrate NaN.
            steer_cmd, speed_cmd = self._x[DELTA], 0.0
        n = max(1, math.ceil(dt / self.max_step - 1e-9))
        h = dt / n
        for _ in range(n):
            self._update_mode()
            if brake:
                self._brake(h)
                self._x = self._rk4(self._x, steer_cmd, self._x[UW], h)  # wheel speed held by the brake
            else:
                self._x = self._rk4(self._x, steer_cmd, speed_cmd, h)
            if not self._dynamic:
                self._make_kinematic()
        self._t += dt
        return self.state

    def _brake(self, h: float) -> None:
        """One sub-step of a safety stop on the wheel speed: constant deceleration, then hold. The
        hold clamps as soon as the ramp reaches `hold_speed`, the rule of the ECU's stop ramp."""
        s, c_ = self._x, self._c
        uw = s[UW]
        magnitude = abs(uw) - c_.brake_decel * h
        if magnitude <= c_.hold_speed:
            s[UW] = 0.0
            if not self._dynamic:
                s[U] = 0.0
            return
        s[UW] = math.copysign(magnitude, uw)

    # -- internals ---------------------------------------------------------------------------

    def _update_mode(self) -> None:
        if self.model != "dynamic":
            return
        u = self._x[U]
        if not self._dynamic and u > self._enter_dynamic:
            self._dynamic = True  # the kinematic state is a consistent initial condition (no slip)
        elif self._dynamic and u < self._leave_dynamic:
            self._dynamic = False
            self._make_kinematic()

    def _make_kinematic(self) -> None:
        """Overwrite the dynamic states with the kinematic model's: no slip, yaw rate of Eq. 2."""
        s = self._x
        s[U] = s[UW]
        s[R] = 2.0 * s[U] * math.tan(s[DELTA]) / self.params.geometry.wheelbase
        s[V] = s[R] * self._d  # the mid-point has no sideslip; the CG is d ahead of it

    def _rates(self, s: list[float], steer_cmd: float, speed_cmd: float, h: float) -> list[float]:
        # Hot path (4 calls per sub-step): the formulas of dynamic_rates / steering_rate /
        # wheel_speed_rate inlined on cached floats; tests check they agree with those functions.
        c_ = self._c
        delta, uw, theta = s[DELTA], s[UW], s[THETA]
        target = min(max(steer_cmd, -c_.steer_max), c_.steer_max)
        ddelta = min(max((target - delta) / max(c_.steer_tau, h), -c_.steer_rate), c_.steer_rate)
        target = min(max(speed_cmd, -c_.speed_max), c_.speed_max)
        duw = (target - uw) / c_.speed_tau
        if uw < 0.0 or (uw == 0.0 and duw < 0.0):  # in reverse (wheel_speed_rate)
            duw = min(max(duw, -c_.accel), c_.decel)
        else:
            duw = min(max(duw, -c_.decel), c_.accel)
        c, sn = math.cos(theta), math.sin(theta)
        if self._dynamic:
            u, v, r = s[U], s[V], s[R]
            f_yf = c_.k_f * (delta - math.atan2(v + c_.l_f * r, u))
            f_yr = c_.k_r * (-delta - math.atan2(v - c_.l_r * r, u))
            f_x = c_.k_x * (uw - u) / max(abs(uw), abs(u))
            sin_d, cos_d = math.sin(delta), math.cos(delta)
            du = v * r + (f_x - f_yf * sin_d + f_yr * sin_d) * c_.inv_m
            dv = -u * r + (f_yf + f_yr) * cos_d * c_.inv_m
            dr = (c_.l_f * f_yf - c_.l_r * f_yr) * cos_d * c_.inv_iz
            v_mid = v - r * self._d
            return [u * c - v_mid * sn, u * sn + v_mid * c, r, du, dv, dr, ddelta, duw]
        dtheta = 2.0 * uw * math.tan(delta) / c_.wheelbase
        return [uw * c, uw * sn, dtheta, duw, 0.0, 0.0, ddelta, duw]

    def _rk4(self, s: list[float], steer_cmd: float, speed_cmd: float, h: float) -> list[float]:
        k1 = self._rates(s, steer_cmd, speed_cmd, h)
        s2 = [a + 0.5 * h * b for a, b in zip(s, k1, strict=True)]
        k2 = self._rates(s2, steer_cmd, speed_cmd, h)
        s3 = [a + 0.5 * h * b for a, b in zip(s, k2, strict=True)]
        k3 = self._rates(s3, steer_cmd, speed_cmd, h)
        s4 = [a + h * b for a, b in zip(s, k3, strict=True)]
        k4 = self._rates(s4, steer_cmd, speed_cmd, h)
        return [
            a + h / 6.0 * (b1 + 2.0 * b2 + 2.0 * b3 + b4)
            for a, b1, b2, b3, b4 in zip(s, k1, k2, k3, k4, strict=True)
        ]
