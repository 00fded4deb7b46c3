"""The vehicle's limits at the last hop: what the CAN driver lets into an Auto frame.

Pure (explicit float times, no I/O). The controller plans within the vehicle file's limits
(deploy/vehicle/*.toml), but control/command only bounds garbage (runtime/messages.py: 20 m/s,
1 rad) and the DBC only what the frame can carry (3 m/s, 0.6 rad), so a command beyond the vehicle
reached the ECU as it was: full reverse, steering steps of 1.2 rad between two frames. The driver
is the last line before the bus; :class:`CommandLimiter` clamps each Auto command into the
vehicle's range and its steering rate, and says which limit it applied (the node counts and logs
them). It clamps rather than refuses: a command a rounding beyond a limit is still the plan, and
a refused one would stop the vehicle at the watchdog's timeout instead.

- speed: into [0, drive.max_speed]. The vehicle file has no reverse range (drive.max_speed is the
  forward limit, and the controllers never reverse: cascade.min_speed >= 0), so a reverse command
  becomes 0 (the ECU's speed loop brings the vehicle to rest).
- steering angle: into +-steering.max_angle.
- steering rate: at most steering.max_rate on average, with a burst of ``burst_s`` worth of it
  (a token bucket). The controller bounds its steps by its own tick times, which the commands'
  arrival does not keep (a tick's solve and its hop vary by milliseconds, a tick may come a
  quarter period after the last: runtime/controller/mpc/ltv_mpc.py `_increment_bound`); the
  burst absorbs that, and a flood of commands moves the wheels no faster than the servo can.

Only Auto frames are limited: the ECU applies no other frame's setpoints (docs/can.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from runtime.vehicle.params import VehicleParams

# The steering rate's burst: two control periods (0.05 s) of the vehicle's rate.
RATE_BURST_S = 0.1

SPEED_ABOVE_MAX = "speed_above_max"
REVERSE = "reverse"
STEER_BEYOND_MAX = "steer_beyond_max"
STEER_RATE = "steer_rate"
LIMITS = (SPEED_ABOVE_MAX, REVERSE, STEER_BEYOND_MAX, STEER_RATE)  # every reason `limit` gives


@dataclass(frozen=True, slots=True)
class CommandLimits:
    """The vehicle's limits as the driver applies them."""

    max_speed: float  # m/s, forward (drive.max_speed)
    min_speed: float  # m/s: 0, no reverse (see the module docstring)
    max_steer: float  # rad, front axle (steering.max_angle); the rear is its negative
    max_steer_rate: float  # rad/s (steering.max_rate)
    burst_s: float = RATE_BURST_S  # s of max_steer_rate a step may take at once

    def __post_init__(self) -> None:
        numbers = (self.max_speed, self.min_speed, self.max_steer, self.max_steer_rate, self.burst_s)
        if not all(math.isfinite(v) for v in numbers):
            raise ValueError(f"command limits must be finite: {self}")
        if not (self.min_speed <= 0.0 < self.max_speed and self.max_steer > 0 and self.max_steer_rate > 0):
            raise ValueError(f"command limits out of order: {self}")
        if self.burst_s < 0:
            raise ValueError(f"burst_s must be >= 0, got {self.burst_s}")

    @classmethod
    def from_vehicle(cls, vehicle: VehicleParams) -> CommandLimits:
        return cls(
            max_speed=vehicle.drive.max_speed,
            min_speed=0.0,
            max_steer=vehicle.steering.max_angle,
            max_steer_rate=vehicle.steering.max_rate,
        )


@dataclass(frozen=True, slots=True)
class Limited:
    """A command within the limits, and the limits it met (reasons of LIMITS, in that order)."""

    speed: float
    steer: float
    exceeded: tuple[str, ...] = ()


class CommandLimiter:
    """Clamps Auto commands into :class:`CommandLimits` (see the module docstring).

    The steering's reference is the last steering it let through: what the ECU applies and holds
    through a stop (it applies no Standby or Estop setpoint). Before the first, it is the measured
    steering when the caller knows it (the ECU's status), else the first command itself (its angle
    clamped, no rate to limit it by).
    """

    def __init__(self, limits: CommandLimits) -> None:
        self.limits = limits
        self.reference: float | None = None  # the last steering let through, rad
        self._t: float | None = None  # when it was
        self._budget = limits.max_steer_rate * limits.burst_s  # rad a step may take now

    def limit(self, speed: float, steer: float, now: float, measured_steer: float | None = None) -> Limited:
        """The command to send at `now` (monotonic s) for the one asked. Non-finite values pass
        unchanged (the encoder refuses them: there is no safe clamped value of a NaN)."""
        if not (math.isfinite(speed) and math.isfinite(steer)):
            return Limited(speed, steer)
        lim = self.limits
        exceeded: list[str] = []
        if speed > lim.max_speed:
            speed = lim.max_speed
            exceeded.append(SPEED_ABOVE_MAX)
        elif speed < lim.min_speed:
            speed = lim.min_speed
            exceeded.append(REVERSE)
        if abs(steer) > lim.max_steer:
            steer = math.copysign(lim.max_steer, steer)
            exceeded.append(STEER_BEYOND_MAX)
        cap = lim.max_steer_rate * lim.burst_s
        if self.reference is None:
            start = measured_steer if measured_steer is not None and math.isfinite(measured_steer) else steer
            self.reference, self._budget = min(max(start, -lim.max_steer), lim.max_steer), cap
        elif self._t is not None:
            self._budget = min(cap, self._budget + lim.max_steer_rate * max(0.0, now - self._t))
        step = steer - self.reference
        if abs(step) > self._budget:
            steer = self.reference + math.copysign(self._budget, step)
            exceeded.append(STEER_RATE)
        self._budget = max(0.0, self._budget - abs(steer - self.reference))
        self.reference, self._t = steer, now
        return Limited(speed, steer, tuple(exceeded))
