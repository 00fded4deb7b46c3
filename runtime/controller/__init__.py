"""Controllers by name, imported lazily (python-can style).

    from runtime.controller import make_controller
    mpc = make_controller("mpc", {"horizon": 25, "q_lateral": 20.0}, load_vehicle())
    out = mpc.step(vehicle_state, forecast)     # call every params.dt seconds

Every controller is a pure core behind `runtime.controller.base.Controller`; its parameters are a
frozen pydantic model (`params_model(name)`), validated here so that a typo or a bad value is a
ConfigError naming the controller, the field and the reason.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from pydantic import BaseModel

from runtime.config import validate
from runtime.controller.base import Command, Controller, ControlOutput, VehicleState
from runtime.registry import resolve
from runtime.vehicle.params import VehicleParams

__all__ = [
    "CASCADE_GRID",
    "CONTROLLERS",
    "TUNING_GRID",
    "Command",
    "ControlOutput",
    "Controller",
    "VehicleState",
    "make_controller",
    "params_model",
]

CONTROLLERS: dict[str, str] = {
    "mpc": "runtime.controller.mpc.ltv_mpc:LtvMpcController",
    "pp": "runtime.controller.pure_pursuit:PurePursuit",
}

# The grid each controller is searched over for its own best in the closed loop (docs/control.md,
# "Tuning"; `ugv bench tune --family controller`). Lateral parameters only: the longitudinal
# cascade is shared and tuned once for both (CASCADE_GRID). Values not listed keep what the
# tracker file sets. Pure Pursuit's grid is the finer one per parameter, so that the baseline is
# not held back by a coarse search.
TUNING_GRID: dict[str, dict[str, list[Any]]] = {
    "pp": {
        "lookahead_distance": [0.0, 0.2, 0.4, 0.6, 0.8, 1.0, 1.3, 1.6],
        "lookahead_time": [0.0, 0.3, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0],
        "lookahead_min": [0.3, 0.6, 0.8, 1.0],
    },
    # The weights and the trust horizon, with the integrated curvature bias off and on (its clip
    # and gate at session 3's pick), around the tracker file's point (session 22, at the vehicle's
    # 1 m/s^2). Held at the tracker file's values, from the earlier grids (docs/control.md
    # "Tuning"): horizon, control_horizon, q_heading, weight_decay, tail_curvature_tau, the nominal,
    # heading_window, curvature_bias_max.
    "mpc": {
        "q_lateral": [200.0, 400.0, 800.0],
        "r_increment": [30.0, 100.0, 300.0],
        "trust_horizon": [0.3, 0.6, 1.0],
        "q_terminal": [1.0, 3.0, 10.0],
        "curvature_gain": [0.0, 1.0],
        "curvature_error_clip": [0.01],
        "curvature_error_gate": [0.15],
    },
}

# The shared longitudinal cascade's grid (CascadeParams fields), searched once for all the
# controllers together, on every row they run in (`runtime.bench.tune_control.tune_cascade`):
# whatever it finds applies to every controller alike, so it cannot tilt the comparison. Its
# max_accel axis went in session 22: the vehicle file's 1 m/s^2 binds every value above it.
CASCADE_GRID: dict[str, list[Any]] = {
    "position_gain": [0.8, 1.0, 1.2, 1.6, 2.0],
    "speed_p_gain": [0.3, 0.6, 1.0, 2.0],
}


def params_model(name: str) -> type[BaseModel]:
    return resolve("controller", CONTROLLERS, name).Params


def make_controller(
    name: str,
    params: Mapping[str, Any] | BaseModel | None,
    vehicle_params: VehicleParams,
    source: str = "controller",
) -> Controller:
    """Build controller `name` from a params mapping (validated) or a ready params model."""
    cls = resolve("controller", CONTROLLERS, name)
    if isinstance(params, cls.Params):
        model = params
    elif isinstance(params, BaseModel):
        model = validate(cls.Params, params.model_dump(), f"{source}.{name}")
    else:
        model = validate(cls.Params, dict(params or {}), f"{source}.{name}")
    return cls(model, vehicle_params)
