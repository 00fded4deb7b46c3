"""Vehicle parameters: geometry, inertia, tyres (Eq. 8) and actuators, in SI units.

One TOML file per vehicle under deploy/vehicle/ (deploy/vehicle/ugv.toml documents where every
figure comes from). The symbols follow the paper: L, l_f, l_r, m, I_z, C_cf, C_cr, C_lf, C_lr.
Stiffnesses are per tyre, as in Eq. 8 (whose axle forces carry a factor 2).
"""

from __future__ import annotations

import math
from pathlib import Path

from pydantic import Field, model_validator

from runtime.config import Frozen, load
from runtime.messages import MAX_SPEED_MPS, MAX_STEER_RAD


class Geometry(Frozen):
    wheelbase: float = Field(1.2, gt=0, description="L: front to rear axle, m")
    l_f: float = Field(0.6, gt=0, description="l_f: centre of gravity to front axle, m")
    l_r: float = Field(0.6, gt=0, description="l_r: centre of gravity to rear axle, m")

    @model_validator(mode="after")
    def _axles_add_up(self) -> Geometry:
        if abs(self.l_f + self.l_r - self.wheelbase) > 1e-6:
            raise ValueError(f"l_f + l_r = {self.l_f + self.l_r} must equal the wheelbase {self.wheelbase}")
        return self

    @property
    def cg_ahead_of_mid(self) -> float:
        """Signed distance from the reference point (mid-wheelbase) forward to the CG, m."""
        return self.l_r - 0.5 * self.wheelbase


class Inertia(Frozen):
    mass: float = Field(200.0, gt=0, description="m: total mass with payload, kg")
    i_z: float = Field(55.0, gt=0, description="I_z: yaw moment of inertia about the CG, kg m^2")


class Tyres(Frozen):
    c_cf: float = Field(4000.0, gt=0, description="C_cf: cornering stiffness of one front tyre, N/rad")
    c_cr: float = Field(4000.0, gt=0, description="C_cr: cornering stiffness of one rear tyre, N/rad")
    c_lf: float = Field(5000.0, gt=0, description="C_lf: longitudinal slip stiffness of one front tyre, N")
    c_lr: float = Field(5000.0, gt=0, description="C_lr: longitudinal slip stiffness of one rear tyre, N")


class Steering(Frozen):
    # At most what a control/command message may carry (runtime.messages): a larger limit would
    # let the controller compute commands that its own bus refuses, every tick of a tight turn.
    max_angle: float = Field(
        0.5,
        gt=0,
        le=MAX_STEER_RAD,
        description=f"|delta| limit (front; rear = -front), rad; at most {MAX_STEER_RAD:g} (the bus's bound)",
    )
    max_rate: float = Field(1.2, gt=0, description="|d delta / dt| limit of the steering motor, rad/s")
    tau: float = Field(0.1, ge=0, description="first-order lag of the steering servo, s (0: rate limit only)")


class Drive(Frozen):
    speed_tau: float = Field(0.35, gt=0, description="first-order time constant of the speed response, s")
    max_speed: float = Field(
        2.5,
        gt=0,
        le=MAX_SPEED_MPS,
        description=f"forward speed limit, m/s; at most {MAX_SPEED_MPS:g} (the bus's bound)",
    )
    max_accel: float = Field(1.0, gt=0, description="acceleration limit, m/s^2")
    max_decel: float = Field(2.0, gt=0, description="deceleration limit (a positive number), m/s^2")
    max_lateral_accel: float = Field(
        2.0,
        gt=0,
        description="lateral acceleration limit in a turn, m/s^2: the controllers bound the speed by the"
        " steering they want and the steering by the speed, so that v^2 |curvature| stays within it"
        ' (docs/control.md "Longitudinal cascade")',
    )
    # A safety stop (the ECU's command timeout, Standby, E-stop) bypasses the comfort speed loop:
    # the brakes decelerate at `brake_decel` and hold the vehicle once it is below `hold_speed`.
    brake_decel: float = Field(
        5.0, gt=0, description="deceleration of a safety stop (brakes, not the speed loop), m/s^2"
    )
    hold_speed: float = Field(
        0.2, ge=0, description="a safety stop clamps the wheels (brake-to-hold) below this speed, m/s"
    )


class VehicleParams(Frozen):
    """A four-wheel-steered UGV whose rear axle steers in counter-phase (Eq. 2)."""

    name: str = Field("ugv", description="a label for reports")
    geometry: Geometry = Field(default_factory=Geometry)
    inertia: Inertia = Field(default_factory=Inertia)
    tyres: Tyres = Field(default_factory=Tyres)
    steering: Steering = Field(default_factory=Steering)
    drive: Drive = Field(default_factory=Drive)

    @property
    def max_curvature(self) -> float:
        """Tightest path curvature of the counter-phase vehicle, 2 tan(delta_max) / L, 1/m."""
        return 2.0 * math.tan(self.steering.max_angle) / self.geometry.wheelbase


DEFAULT_VEHICLE = Path(__file__).resolve().parents[2] / "deploy" / "vehicle" / "ugv.toml"


def within_vehicle(limit: float, asked: float | None) -> float:
    """A limit a config field may lower but never raise past the vehicle file's `limit` (None: the
    vehicle's). The controllers' and the speed governor's bounds all follow this rule, so that a
    tracker or deployment file cannot command beyond what the vehicle does (max_steer_rate = 100
    had planned steering steps of 5 rad for a servo of 1.2 rad/s)."""
    return limit if asked is None else min(asked, limit)


def load_vehicle(path: str | Path | None = None, overrides: dict[str, object] | None = None) -> VehicleParams:
    """Read a vehicle file (default: deploy/vehicle/ugv.toml); dotted `overrides` replace values."""
    return load(VehicleParams, Path(path) if path else DEFAULT_VEHICLE, overrides)
