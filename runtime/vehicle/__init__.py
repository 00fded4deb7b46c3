"""The UGV: its parameters and models (kinematic Eq. 2, dynamic Eq. 8, actuators) and a simulator."""

from __future__ import annotations

from runtime.vehicle.models import VehicleSim
from runtime.vehicle.params import (
    DEFAULT_VEHICLE,
    Drive,
    Geometry,
    Inertia,
    Steering,
    Tyres,
    VehicleParams,
    load_vehicle,
)

__all__ = [
    "DEFAULT_VEHICLE",
    "Drive",
    "Geometry",
    "Inertia",
    "Steering",
    "Tyres",
    "VehicleParams",
    "VehicleSim",
    "load_vehicle",
]
