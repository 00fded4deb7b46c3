"""The speed governor: the controller slows while the target is unseen, and stops when it is lost.

Inputs per control tick (all floats, one clock):
- `now`, and `last_update`: the stamp of the newest estimate that used a real detection (status
  "updated" or "init"; None before the first). `lost_s = now - last_update` is how long the
  estimator has been predicting through a dropout.
- `mono` (optional): the monotonic clock at the tick. Given, the time between ticks is its (a
  wall clock stepped back makes none), and a loss without a new detection grows by it, also
  through the ticks the controller itself stopped (`disengaged`).
- `cov_trace`: trace of the newest estimate's position covariance, m^2 (it grows while coasting).
- `speed`: the speed the controller wants; `measured`: the vehicle's speed.

The cap, a factor of the wanted speed then a ramp:

    factor = 1                                            lost_s <= coast_s
           = 1 - (1 - min_factor) (lost_s - coast_s) / (stop_after_s - coast_s)   in between
    factor = min(factor, cov_ok_m2 / cov_trace)            the belief's spread slows too
    lost_s > stop_after_s: a controlled stop: the cap ramps from the speed at the onset to 0 at
    `stop_decel` (comfort braking, below the ECU's safety brake); once at rest the mode is standby.

Reacquisition: the cap may rise at most at `resume_accel` per second, so a target that comes
back after a stop is rejoined smoothly, not with a step. The cap never exceeds |speed| and
keeps its sign.

The vehicle file binds the ramps: `resume_accel` at most `drive.max_accel`, `stop_decel` at most
`drive.max_decel` (as the controllers' limits, runtime/controller/cascade.py): resume_accel = 50
let the governed commands rise at the cascade's 5 m/s^2 over a drive that ramps at 1.

The bounds keep the lost-target stop from being configured away (accepted before: coast_s 3599,
stop_after_s 3600, min_factor 1, cov_ok_m2 1e6 drove 34 m blind over 34 s at 1 m/s):
- stop_after_s <= MAX_LOST_S = 2 s, the stale-input stops' bound (runtime/nodes/settings.py
  MAX_STOP_TIMEOUT_S, for the same reason): at the vehicle's 2.5 m/s, 5 m driven on a forecast
  with no detection behind it before the stop begins, and a larger figure is more likely a unit
  slip than a wish. coast_s < stop_after_s follows. min_factor keeps [0, 1]: with the loss
  bounded it only shapes the slow-down before the stop.
- stop_decel >= MIN_STOP_DECEL = 0.5 m/s^2: from 2.5 m/s the stop then takes at most 5 s and
  6.3 m (at the shipped 1 m/s^2: 2.5 s, 3.1 m); 0.001 m/s^2 would have driven on for 42 min.
- cov_ok_m2 <= MAX_COV_OK_M2 = 1 m^2: an estimate whose spread (the trace's root) is 1 m, about
  the vehicle's length (1.2 m wheelbase) and ten times the tracking error (~0.1 m RMS), is not
  followed at full speed (twice it: half speed). Above, the factor would act only near an
  estimate the divergence detector resets anyway (a trace above 100 m^2,
  runtime/safety/divergence.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from pydantic import Field, model_validator

from runtime.config import Frozen
from runtime.vehicle.params import VehicleParams, within_vehicle

# The bounds of GovernorParams (module doc).
MAX_LOST_S = 2.0
MIN_STOP_DECEL = 0.5
MAX_COV_OK_M2 = 1.0


class GovernorParams(Frozen):
    """How the controller degrades when the target is not seen."""

    coast_s: float = Field(0.3, ge=0, description="dropout up to this long: full speed, s")
    stop_after_s: float = Field(
        1.5,
        gt=0,
        le=MAX_LOST_S,
        description=f"no detection for longer: controlled stop (dropout bursts up to 1 s coast), s; at most"
        f" {MAX_LOST_S:g}",
    )
    min_factor: float = Field(0.4, ge=0, le=1, description="speed factor reached at stop_after_s")
    cov_ok_m2: float = Field(
        0.05,
        gt=0,
        le=MAX_COV_OK_M2,
        description="covariance trace up to which speed is not reduced (twice it: half), m^2; at most"
        f" {MAX_COV_OK_M2:g}",
    )
    stop_decel: float = Field(
        1.0,
        ge=MIN_STOP_DECEL,
        description=f"controlled-stop ramp, m/s^2; at least {MIN_STOP_DECEL:g}, at most the vehicle's"
        " max_decel",
    )
    resume_accel: float = Field(
        1.0, gt=0, description="how fast the cap may rise again, m/s^2; at most the vehicle's max_accel"
    )
    at_rest_mps: float = Field(0.05, gt=0, description="below this measured speed a stop is complete")

    @model_validator(mode="after")
    def _order(self) -> GovernorParams:
        if self.stop_after_s <= self.coast_s:
            raise ValueError(f"stop_after_s ({self.stop_after_s}) must exceed coast_s ({self.coast_s})")
        return self


@dataclass(frozen=True, slots=True)
class GovernorState:
    """One tick's decision."""

    speed: float  # m/s, the governed speed command
    standby: bool  # the controlled stop is complete: command standby (the ECU holds the vehicle)
    reason: str  # "ok" | "coasting" | "uncertain" | "stopping" | "lost"
    factor: float  # the cap as a fraction of the wanted speed (0 while stopping)
    lost_s: float  # time since the last real detection, s (inf before the first)


class SpeedGovernor:
    """See the module docstring. Keeps only the previous cap and the stop's onset. `vehicle`: the
    vehicle whose drive limits bind the ramps (None: the default vehicle's)."""

    def __init__(self, params: GovernorParams | None = None, vehicle: VehicleParams | None = None) -> None:
        self.params = params or GovernorParams()
        drive = (vehicle or VehicleParams()).drive
        self.resume_accel = within_vehicle(drive.max_accel, self.params.resume_accel)
        self.stop_decel = within_vehicle(drive.max_decel, self.params.stop_decel)
        self._cap: float | None = None  # last |speed| cap handed out
        self._t: float | None = None
        self._mono: float | None = None  # the previous tick's monotonic clock, when given
        self._stop: tuple[float, float] | None = None  # (onset on _elapsed, |speed| at onset)
        # Time as the governor has lived it: `now`'s forward steps summed, so that a wall clock
        # stepped back neither restarts the stop's ramp nor shortens a loss (below)
        self._elapsed = 0.0
        self._seen: float | None = None  # the last_update of the previous tick
        self._lost = math.inf  # lost_s of the previous tick
        self.stops = 0  # controlled stops begun (for diagnostics)
        self.last: GovernorState | None = None  # the latest decision (for diagnostics)

    def _advance(self, now: float, mono: float | None) -> float:
        """The time since the previous tick (>= 0): the monotonic clock's when given, else now's."""
        if mono is not None and math.isfinite(mono) and self._mono is not None:
            dt = max(0.0, mono - self._mono)
        else:
            dt = 0.0 if self._t is None else max(0.0, now - self._t)
        self._t = now
        if mono is not None and math.isfinite(mono):
            self._mono = mono
        self._elapsed += dt
        return dt

    def step(
        self,
        now: float,
        last_update: float | None,
        cov_trace: float,
        speed: float,
        measured: float,
        mono: float | None = None,
    ) -> GovernorState:
        p = self.params
        for name, value in (("now", now), ("speed", speed), ("measured", measured)):
            if not math.isfinite(value):
                raise ValueError(f"{name} must be finite, got {value!r}")
        dt = self._advance(now, mono)
        if last_update is None or not math.isfinite(last_update):
            lost_s = math.inf  # never seen, or a stamp that says nothing: lost (NaN read as "now")
        else:
            lost_s = max(0.0, now - last_update)
            if last_update == self._seen:
                # No new detection since the last tick: the loss only grows. A wall clock stepped
                # back took `now - last_update` to 0, and a stopped vehicle resumed at full speed.
                lost_s = max(lost_s, self._lost + dt)
        self._seen, self._lost = last_update, lost_s
        want = abs(speed)
        if lost_s > p.stop_after_s:
            if self._stop is None:
                v0 = abs(measured) if self._cap is None else min(self._cap, abs(measured))
                self._stop = (self._elapsed, v0)
                self.stops += 1
            onset, v0 = self._stop
            cap = max(0.0, v0 - self.stop_decel * (self._elapsed - onset))
            self._cap = min(cap, want)
            at_rest = cap == 0.0 and abs(measured) < p.at_rest_mps
            reason = "lost" if at_rest else "stopping"
            self.last = GovernorState(math.copysign(self._cap, speed), at_rest, reason, 0.0, lost_s)
            return self.last
        self._stop = None
        factor, reason = 1.0, "ok"
        if lost_s > p.coast_s:
            frac = (lost_s - p.coast_s) / (p.stop_after_s - p.coast_s)
            factor, reason = 1.0 - (1.0 - p.min_factor) * frac, "coasting"
        if math.isfinite(cov_trace) and cov_trace > 0:
            spread = min(1.0, p.cov_ok_m2 / cov_trace)
            if spread < factor:
                factor, reason = spread, ("uncertain" if reason == "ok" else reason)
        elif not math.isfinite(cov_trace):
            factor, reason = 0.0, "uncertain"
        target = factor * want
        if self._cap is not None:
            target = min(target, self._cap + self.resume_accel * dt)  # no step up on reacquisition
        self._cap = target
        self.last = GovernorState(math.copysign(target, speed), False, reason, factor, lost_s)
        return self.last

    def disengaged(self, now: float, measured: float, mono: float | None = None) -> None:
        """A tick that commanded no motion (stale inputs, the controller's own stop): the vehicle
        is braking, so the cap follows its measured speed down, and on the next governed tick it
        rises from there at `resume_accel` (not by `resume_accel` times the whole pause). The
        loss grows through it: without a new detection it is only longer at the next tick (the
        wall clock's `now - last_update` says so too, unless the clock stepped back meanwhile)."""
        if self._cap is None or not (math.isfinite(now) and math.isfinite(measured)):
            return  # never governed yet (the start): the controller's own limits apply
        self._cap = min(self._cap, abs(measured))
        if self._t is not None:
            self._lost += self._advance(now, mono)
        else:
            self._t = now

    def reset(self) -> None:
        self._cap = self._t = self._mono = self._stop = self._seen = None
        self._elapsed, self._lost = 0.0, math.inf
