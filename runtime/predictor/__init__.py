"""Trajectory predictors by name, imported lazily (python-can style).

    from runtime.predictor import make_predictor
    atp = make_predictor("atp", {"n_l": 20, "j_max": 14.0})
    forecast = atp.predict(history, t_now + offsets)

Every predictor is a pure core behind `runtime.predictor.base.TrajectoryPredictor`; its parameters
are a frozen pydantic model (`params_model(name)`), validated here so that a typo or an invalid
value is a ConfigError naming the predictor, the field and the reason.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from pydantic import BaseModel

from runtime.config import validate
from runtime.errors import ConfigError
from runtime.predictor.base import Forecast, History, TrajectoryPredictor
from runtime.registry import resolve

__all__ = [
    "PREDICTORS",
    "TUNING_GRID",
    "Forecast",
    "History",
    "TrajectoryPredictor",
    "make_predictor",
    "params_model",
    "predictor_class",
]

PREDICTORS: dict[str, str] = {
    "atp": "runtime.predictor.atp:ATP",
    "poly5": "runtime.predictor.baselines:Poly5",
    "kf": "runtime.predictor.baselines:KF",
    "cv": "runtime.predictor.baselines:CV",
    "clav": "runtime.predictor.baselines:CLAV",
    "stationary": "runtime.predictor.baselines:Stationary",
    "bt_blend": "runtime.predictor.ours:BacktestBlend",
}


def _cv(window: int) -> dict[str, Any]:
    return {"kind": "cv", "window": window, "order": 1}


def _ct(window: int, order: int) -> dict[str, Any]:
    return {"kind": "ct", "window": window, "order": order}


# The grid each method is searched over on the scenario (a fair comparison tunes every method for
# its own best). Values not listed stay at their defaults. Combinations that a params model
# rejects (e.g. ATP's J_max below the J floor of a short window) are invalid points of the grid,
# not errors: `make_predictor` raises ConfigError for them and the search skips them.
TUNING_GRID: dict[str, dict[str, list[Any]]] = {
    "atp": {
        "n_l": [10, 15, 20, 30, 45, 90],
        "order": [1, 2, 3],
        "j_max": [12.0, 18.0, 25.0, 40.0, 100.0, 1000.0],
        "omega_max": [0.05, 0.1, 0.15, 0.3, 1.5],
    },
    "poly5": {"window": [10, 15, 20, 30, 40, 60, 80, 100, 150]},
    "kf": {
        "window": [10, 15, 20, 40, 80, 150],
        "accel_psd": [0.001, 0.003, 0.01, 0.03, 0.1, 0.3, 1.0],
        "meas_std": [0.02, 0.05, 0.1],
    },
    "cv": {"window": [3, 5, 10, 20, 30, 40, 60, 80, 100, 150], "order": [1, 2]},
    "clav": {
        "window": [10, 15, 20, 30, 40, 60, 80, 100, 150],
        "order": [2, 3],
        "omega_max": [0.05, 0.1, 0.15, 0.3, 1.5],
    },
    "stationary": {"window": [1, 3, 5]},
    "bt_blend": {
        "models": [
            # the shipped bank (sessions 10-11: tuned in the closed loop and for the warm-up)
            [_cv(100), _ct(10, 3), _ct(20, 3), _ct(40, 3), _cv(3)],
            [_cv(100), _ct(20, 3), _ct(40, 3)],
            [_cv(100), _ct(20, 3)],
            [_cv(60), _ct(20, 3), _ct(40, 3)],
            [_cv(40), _ct(20, 3), _ct(40, 3)],
        ],
        "lags_s": [[0.2], [0.3], [0.5], [0.5, 1.0, 2.0]],
        "combine": ["min_variance", "inverse_mse"],
        "half_life_s": [0.5, 1.0, 3.0, 6.0],
        "omega_max": [0.1, 0.15],
    },
}


def predictor_class(name: str) -> type:
    """The class registered under `name` (imported on first use); ConfigError listing the names if unknown."""
    return resolve("predictor", PREDICTORS, name)


def params_model(name: str) -> type[BaseModel]:
    """The pydantic parameter model of the predictor `name`."""
    return predictor_class(name).Params


def make_predictor(name: str, params: Mapping[str, Any] | BaseModel | None = None) -> TrajectoryPredictor:
    """Build the predictor `name` with `params` (a mapping of its fields, or its params model).

    Unknown names and invalid parameters raise ConfigError.
    """
    cls = predictor_class(name)
    if isinstance(params, BaseModel):
        if not isinstance(params, cls.Params):
            raise ConfigError(f"predictor {name!r} takes {cls.Params.__name__}, got {type(params).__name__}")
        model = params
    else:
        model = validate(cls.Params, dict(params or {}), f"predictor {name!r}")
    return cls(model)
