"""The tracker file: what the algorithms assume and how each is tuned.

Separate from the scenario (what the world does) so one tuned tracker runs on many scenarios and a
vehicle ships the same file it was benchmarked with. Sections per family hold each method's
parameters by name; they are validated against the method's own pydantic model when the method is
built, and `check()` validates them all at load so a typo fails early with file and field named.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, Field, ValidationInfo, field_validator

from runtime.config import Frozen, load, naming_overrides
from runtime.errors import ConfigError
from runtime.estimator.observation import SensorNoise
from runtime.messages import MAX_PREDICTION_POINTS


class SensorModel(Frozen):
    """The sensor's and the localisation's noise as the datasheet (or a calibration) gives it."""

    detection_std_m: float = Field(0.05, gt=0, description="lidar detection noise std per axis, m")
    pose_std_m: float = Field(0.0, ge=0, description="vehicle localisation std per axis, m")
    heading_std_deg: float = Field(0.0, ge=0, description="vehicle heading std, deg")
    speed_std_mps: float = Field(0.0, ge=0, description="odometry speed std, m/s")
    yaw_rate_std_dps: float = Field(0.0, ge=0, description="odometry yaw-rate std, deg/s")

    def noise(self) -> SensorNoise:
        return SensorNoise(
            self.detection_std_m,
            self.pose_std_m,
            math.radians(self.heading_std_deg),
            self.speed_std_mps,
            math.radians(self.yaw_rate_std_dps),
        )


class PredictionSettings(Frozen):
    """How predictions are made and scored (Table II)."""

    source_estimator: str = Field("ekf", description="whose estimates the predictors are fed")
    horizon_s: float = Field(1.0, gt=0, description="the horizon of the prediction table, s")
    report_horizons_s: list[float] = Field([0.5, 1.0, 2.0], description="extra horizons in results.md, s")
    history_len: int = Field(150, ge=2, description="most recent estimates handed to a predictor")
    warmup_s: float = Field(1.0, ge=0, description="no predictions are scored before this time, s")
    frame_rate_hz: float = Field(
        10.0,
        gt=0,
        description="the lidar frame rate history_len and the predictors' windows (counted in frames) were "
        "tuned at, Hz; the tracker and the benches warn when the lidar's rate departs from it",
    )
    frame_rate_tolerance: float = Field(
        0.2, gt=0, lt=1, description="how far (a fraction) the lidar's rate may depart before the warning"
    )


class Pipeline(Frozen):
    """One closed-loop configuration of the tracking table: which estimator, predictor, controller."""

    controller: str = Field(description="the steering law: a [controller.<name>] (mpc, pp)")
    estimator: str = Field("ekf", description="the estimator: a [estimator.<name>]")
    predictor: str = Field("atp", description="the predictor: a [predictor.<name>]")
    estimator_params: dict[str, Any] = Field(
        default_factory=dict,
        description="overrides of [estimator.<estimator>] for this pipeline only (e.g. a closed-loop "
        "choice that differs from the open-loop table's)",
    )
    predictor_params: dict[str, Any] = Field(
        default_factory=dict,
        description="overrides of [predictor.<predictor>] for this pipeline only: the closed loop's "
        "forecast where it differs from the prediction table's (tuned on Table II's objective)",
    )
    controller_params: dict[str, Any] = Field(
        default_factory=dict,
        description="overrides of [controller.<controller>] for this pipeline only: its steering law "
        "tuned on this pipeline's upstream (`ugv bench tune --pipeline`); lateral parameters only, "
        "the cascade is shared",
    )

    @field_validator("controller_params")
    @classmethod
    def _shared_cascade(cls, v: dict[str, Any]) -> dict[str, Any]:
        # One longitudinal loop for every steering law, so that it cannot tilt the comparison.
        if any(k == "cascade" or k.startswith("cascade.") for k in v):
            raise ValueError("the cascade is shared: set it in [controller.<controller>.cascade]")
        return v


class TrackingSettings(Frozen):
    """The closed loop (the paper's tracking result)."""

    vehicle_file: str = Field("vehicle/ugv.toml", description="vehicle parameters, relative to this file")
    pipelines: dict[str, Pipeline] = Field(
        default_factory=lambda: {
            "mpc": Pipeline(controller="mpc"),
            "pp": Pipeline(controller="pp"),
        },
        description="table rows: name -> (controller, estimator, predictor)",
    )
    reference_pipeline: str = Field(
        "mpc",
        description="whose closed-loop runs carry every estimator as a shadow on the same frames "
        "('' for none)",
    )
    tables_from: Literal["open_loop", "closed_loop"] = Field(
        "open_loop",
        description="estimation and prediction tables from open-loop runs (the scripted vehicle) or "
        "from the reference pipeline's closed loop; the other is reported beside them",
    )
    true_forecast_pipelines: list[str] = Field(
        default_factory=lambda: ["mpc", "pp"],
        description="pipelines run once more with the true future as their forecast (the controller's "
        "floor, `tracking_true_forecast` in results.json); [] for none",
    )
    warmup_s: float = Field(2.0, ge=0, description="acquisition: tracking errors are counted after this, s")
    forecast_horizon_s: float = Field(2.0, gt=0, description="how far the controller's forecast reaches, s")
    forecast_step_s: float = Field(0.1, gt=0, description="spacing of the forecast's points, s")
    forecast_max_lost_s: float = Field(
        4.0,
        gt=0,
        description="the tracker withholds a forecast whose newest detection taken is older than this"
        " (counted: target/prediction, lost); above the controller's own stop, s",
    )

    @field_validator("forecast_step_s")
    @classmethod
    def _forecast_fits_a_message(cls, step: float, info: ValidationInfo) -> float:
        # The tracker publishes the forecast as one target/prediction message: a finer grid than
        # the message holds loaded, and then every prediction was withheld as invalid.
        horizon = info.data.get("forecast_horizon_s")
        if horizon is None:  # itself invalid: reported on its own
            return step
        points = math.floor((horizon + 1e-9) / step) + 1
        if points > MAX_PREDICTION_POINTS:
            raise ValueError(
                f"{points} forecast points over forecast_horizon_s {horizon:g} s; a target/prediction"
                f" message carries at most {MAX_PREDICTION_POINTS}"
            )
        return step


class TrackerConfig(Frozen):
    sensor: SensorModel = Field(default_factory=SensorModel)
    prediction: PredictionSettings = Field(default_factory=PredictionSettings)
    tracking: TrackingSettings = Field(default_factory=TrackingSettings)
    estimator: dict[str, dict[str, Any]] = Field(default_factory=dict, description="name -> params")
    predictor: dict[str, dict[str, Any]] = Field(default_factory=dict, description="name -> params")
    controller: dict[str, dict[str, Any]] = Field(default_factory=dict, description="name -> params")
    source: str = Field("<defaults>", description="set by the loader: the file it came from")

    def pipeline(self, name: str, asked_by: str = "control.pipeline") -> Pipeline:
        """The pipeline `name`, which a deployment's `asked_by` names; a ConfigError naming this
        file if it has none of that name (a typo in the deployment, found at the node's start)."""
        try:
            return self.tracking.pipelines[name]
        except KeyError:
            known = ", ".join(sorted(self.tracking.pipelines))
            raise ConfigError(
                f"{self.source}: tracking.pipelines has no {name!r} (the deployment's {asked_by});"
                f" known: {known}"
            ) from None

    def pipeline_estimator_params(self, pipeline: str) -> dict[str, Any]:
        """The estimator parameters a pipeline runs with: its method's section, then its overrides."""
        pipe = self.tracking.pipelines[pipeline]
        return {**self.estimator.get(pipe.estimator, {}), **pipe.estimator_params}

    def pipeline_predictor_params(self, pipeline: str) -> dict[str, Any]:
        """The predictor parameters a pipeline runs with: its method's section, then its overrides."""
        pipe = self.tracking.pipelines[pipeline]
        return {**self.predictor.get(pipe.predictor, {}), **pipe.predictor_params}

    def pipeline_controller_params(self, pipeline: str) -> dict[str, Any]:
        """The controller parameters a pipeline runs with: its method's section, then its overrides."""
        pipe = self.tracking.pipelines[pipeline]
        return {**self.controller.get(pipe.controller, {}), **pipe.controller_params}


DEFAULT_TRACKER = Path(__file__).resolve().parents[1] / "deploy" / "tracker.toml"


def load_tracker(path: str | Path | None = None, overrides: Mapping[str, Any] | None = None) -> TrackerConfig:
    """The tracker file (default deploy/tracker.toml); `overrides`: dotted keys set before
    validation (the benches' `--set`, e.g. {"predictor.atp.omega_max": 0.25})."""
    path = Path(path) if path else DEFAULT_TRACKER
    with naming_overrides(path, overrides, "source"):
        cfg = load(TrackerConfig, path, {**(overrides or {}), "source": str(path)})
        check(cfg)
    return cfg


def check(cfg: TrackerConfig) -> None:
    """Validate every method name and named section against its method's parameter model
    (ConfigError naming the file and the field if bad): a typo fails at load, not in a node."""
    from runtime.config import validate
    from runtime.controller import params_model as controller_params
    from runtime.estimator import params_model as estimator_params
    from runtime.predictor import params_model as predictor_params

    def model(lookup: Callable[[str], type[BaseModel]], name: str, field: str) -> type[BaseModel]:
        try:
            return lookup(name)
        except ConfigError as exc:
            raise ConfigError(f"{cfg.source}: {field}: {exc}") from None

    for name, params in cfg.estimator.items():
        validate(
            model(estimator_params, name, f"estimator.{name}"), params, f"{cfg.source}: estimator.{name}"
        )
    for name, params in cfg.predictor.items():
        validate(
            model(predictor_params, name, f"predictor.{name}"), params, f"{cfg.source}: predictor.{name}"
        )
    for name, params in cfg.controller.items():
        validate(
            model(controller_params, name, f"controller.{name}"), params, f"{cfg.source}: controller.{name}"
        )
    for name, pipe in cfg.tracking.pipelines.items():
        where = f"tracking.pipelines.{name}"
        validate(
            model(estimator_params, pipe.estimator, f"{where}.estimator"),
            cfg.pipeline_estimator_params(name),
            f"{cfg.source}: {where}.estimator_params",
        )
        validate(
            model(predictor_params, pipe.predictor, f"{where}.predictor"),
            cfg.pipeline_predictor_params(name),
            f"{cfg.source}: {where}.predictor_params",
        )
        controller = model(controller_params, pipe.controller, f"{where}.controller")
        if pipe.controller_params:
            validate(
                controller, cfg.pipeline_controller_params(name), f"{cfg.source}: {where}.controller_params"
            )


def vehicle_path(cfg: TrackerConfig) -> Path:
    base = Path(cfg.source).parent if cfg.source != "<defaults>" else DEFAULT_TRACKER.parent
    p = Path(cfg.tracking.vehicle_file)
    return p if p.is_absolute() else base / p
