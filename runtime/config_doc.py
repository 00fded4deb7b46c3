"""The configuration reference (docs/config.md), generated from the pydantic models themselves.

`ugv config doc > docs/config.md` regenerates it; a test fails when the file and the models differ,
so the reference cannot drift from the code.
"""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel
from pydantic.fields import FieldInfo
from pydantic_core import PydanticUndefined


def _default(field: FieldInfo) -> str:
    if field.default is not PydanticUndefined:
        return f"`{field.default!r}`"
    if field.default_factory is not None:
        return "(table)"
    return "**required**"


def _type(field: FieldInfo) -> str:
    ann: Any = field.annotation
    text = getattr(ann, "__name__", None) or str(ann)
    return text.replace("typing.", "").replace("|", "\\|")


def model_table(title: str, model: type[BaseModel], skip: tuple[str, ...] = ()) -> list[str]:
    lines = [f"### {title}", "", "| key | type | default | meaning |", "|---|---|---|---|"]
    for name, field in model.model_fields.items():
        if name in skip:
            continue
        desc = (field.description or "").replace("|", "\\|")
        lines.append(f"| `{name}` | {_type(field)} | {_default(field)} | {desc} |")
    return [*lines, ""]


def render() -> str:
    from runtime.drivers.can.bus import BusConfig
    from runtime.estimator import ESTIMATORS, params_model
    from runtime.safety import DivergenceParams, GovernorParams
    from runtime.scenario import model as sm
    from runtime.tracker_config import SensorModel, TrackerConfig
    from runtime.vehicle import params as vparams

    out = [
        "# Configuration reference",
        "",
        "Generated from the pydantic models by `ugv config doc` (a test keeps it in step).",
        "Unknown keys are errors; every error names the file and the field. Values are typed strictly, as",
        'TOML writes them: `true` is not 1.0, `"yes"` is not a boolean, 1.0 is not an integer (an integer',
        "is a float, an array a tuple); NaN and infinity are refused everywhere.",
        "",
        "## Scenario file (`deploy/scenarios/*.toml`)",
        "",
    ]
    out += model_table("top level", sm.Scenario, skip=("source_dir",))
    out += model_table("[track]", sm.TrackSpec)
    out += model_table("[[stages]]", sm.Stage)
    out += model_table("[lidar]", sm.LidarSpec)
    out += model_table("[lidar.mount]", sm.Mount)
    out += model_table("[lidar.points]", sm.PointCloudSpec)
    out += model_table("[lidar.points.target] (and decoy.body)", sm.TargetBody)
    out += model_table("[lidar.points.decoy]", sm.DecoySpec)
    out += model_table("[lidar.points.clutter]", sm.ClutterSpec)
    out += model_table("[vehicle]", sm.VehicleSpec)
    out += ["## Tracker file (`deploy/tracker.toml`)", ""]
    out += model_table("top level", TrackerConfig, skip=("source",))
    out += model_table("[sensor]", SensorModel)
    for name in ESTIMATORS:
        out += model_table(f"[estimator.{name}]", params_model(name))
    try:
        from runtime.predictor import PREDICTORS
        from runtime.predictor import params_model as predictor_params
    except ImportError:
        PREDICTORS = {}
    for name in PREDICTORS:
        out += model_table(f"[predictor.{name}]", predictor_params(name))
    from runtime.controller import CONTROLLERS
    from runtime.controller import params_model as controller_params
    from runtime.tracker_config import Pipeline, PredictionSettings, TrackingSettings

    out += model_table("[prediction]", PredictionSettings)
    out += model_table("[tracking]", TrackingSettings)
    out += model_table("[tracking.pipelines.<name>] (a table row)", Pipeline)
    for name in CONTROLLERS:
        out += model_table(f"[controller.{name}]", controller_params(name))
    from runtime.controller.cascade import CascadeParams

    # Every controller's `cascade` table: the one longitudinal loop, equal in every section
    out += model_table("[controller.<name>.cascade] (the same in every controller's section)", CascadeParams)
    from runtime.launch.spec import LaunchSpec, ProcessSpec, RouterSpec
    from runtime.nodes import settings as ns

    out += ["## Deployment file (`deploy/config/*.toml`, read by every node)", ""]
    out += model_table("top level", ns.Deployment, skip=("source_dir",))
    for title, model in (
        ("[zenoh]", ns.ZenohSection),
        ("[sim]", ns.SimSection),
        ("[can]", ns.CanSection),
        ("[can.bus]", BusConfig),
        ("[mavlink]", ns.MavlinkSection),
        ("[perception]", ns.PerceptionSection),
        ("[perception.detector]", ns.DetectorConfig),
        ("[perception.extrinsic]", ns.SensorExtrinsic),
        ("[control]", ns.ControlSection),
        ("[safety.governor]", GovernorParams),
        ("[safety.divergence]", DivergenceParams),
        ("[cpu_latency]", ns.CpuLatencyConfig),
    ):
        out += model_table(title, model)
    out += ["## Vehicle file (`deploy/vehicle/*.toml`)", ""]
    for title, model in (
        ("[geometry]", vparams.Geometry),
        ("[inertia]", vparams.Inertia),
        ("[tyres]", vparams.Tyres),
        ("[steering]", vparams.Steering),
        ("[drive]", vparams.Drive),
    ):
        out += model_table(title, model)
    out += ["## Launch file (`deploy/launch/*.toml`)", ""]
    out += model_table("top level", LaunchSpec, skip=("source_dir",))
    out += model_table("[router]", RouterSpec)
    out += model_table("[[process]]", ProcessSpec)
    return "\n".join(out).rstrip() + "\n"
