"""Target estimators, chosen by name (lazy registry, python-can style)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from runtime.config import validate
from runtime.estimator.base import Estimate, Estimator, LidarFrame, Odometry
from runtime.estimator.observation import SensorNoise
from runtime.geometry import TurntableMount
from runtime.registry import resolve

ESTIMATORS: dict[str, str] = {
    "mean_filter": "runtime.estimator.mean_filter:MeanFilter",
    "ekf": "runtime.estimator.ekf:PaperEkf",
    "cv_ekf": "runtime.estimator.kalman:CvEkf",
    "imm": "runtime.estimator.imm:Imm",
    "ekf_cv": "runtime.estimator.kalman:EkfCv",
    "singer_ekf": "runtime.estimator.kalman:SingerEkf",
}

# Grid searched by `ugv bench tune` for each method's own best on a scenario (docs/estimators.md).
TUNING_GRID: dict[str, dict[str, list[Any]]] = {
    "mean_filter": {"window": [1, 2, 3, 4, 5, 6, 8, 10]},
    "ekf": {
        "velocity_window": [3, 5, 8, 12, 16, 20, 25],
        "rel_velocity_std": [0.05, 0.1, 0.15, 0.2, 0.3, 0.5],
    },
    "cv_ekf": {"accel_psd": [0.002, 0.005, 0.01, 0.02, 0.035, 0.05, 0.1, 0.2, 0.5, 1.0]},
    "ekf_cv": {"accel_psd": [0.002, 0.005, 0.01, 0.02, 0.035, 0.05, 0.1, 0.2, 0.5]},
    "singer_ekf": {"accel_std": [0.05, 0.1, 0.2, 0.4, 0.8], "tau": [0.5, 1.0, 2.0, 4.0, 8.0]},
    "imm": {
        "frame": ["relative", "global", "global_turn"],
        "quiet_accel_psd": [0.0001, 0.0003, 0.001],
        "manoeuvre_accel_psd": [0.01, 0.03, 0.1],
        "sojourn_s": [3.0, 8.0, 20.0],
    },
}


def params_model(name: str) -> type:
    return resolve("estimator", ESTIMATORS, name).Params


def make_estimator(
    name: str,
    params: Mapping[str, Any] | None,
    mount: TurntableMount,
    noise: SensorNoise,
    source: str = "estimator",
) -> Estimator:
    cls = resolve("estimator", ESTIMATORS, name)
    return cls(validate(cls.Params, dict(params or {}), f"{source}.{name}"), mount, noise)


__all__ = [
    "ESTIMATORS",
    "TUNING_GRID",
    "Estimate",
    "Estimator",
    "LidarFrame",
    "Odometry",
    "SensorNoise",
    "make_estimator",
]
