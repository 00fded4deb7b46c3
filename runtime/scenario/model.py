"""The scenario file: what the world does (drone track, disturbances, lidar, vehicle start).

A scenario is a TOML file validated by these pydantic models (`load_scenario`). Algorithm
parameters (estimators, predictors, controllers) are not here: they live in the tracker file, so
one tuned tracker can be run on many scenarios.
"""

from __future__ import annotations

import itertools
import math
from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, model_validator

from runtime.config import Frozen, load, naming_overrides

PositiveFloat = Annotated[float, Field(gt=0, allow_inf_nan=False)]
NonNegFloat = Annotated[float, Field(ge=0, allow_inf_nan=False)]
FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
Probability = Annotated[float, Field(ge=0, le=1, allow_inf_nan=False)]


class Point(Frozen):
    x: FiniteFloat = 0.0
    y: FiniteFloat = 0.0


class TrackSpec(Frozen):
    """The drone's nominal ground track, before disturbances."""

    kind: Literal["straight", "arc", "sine", "figure_eight", "waypoints", "csv", "tlog"] = Field(
        description="built-in shape, or a recorded track replayed from a file"
    )
    speed_mps: PositiveFloat = Field(1.0, description="ground speed along built-in shapes, m/s")
    hold_s: NonNegFloat = Field(
        0.0, description="built-in shapes: the drone hovers at the start this long, s"
    )
    accel_mps2: float | None = Field(
        None, gt=0, description="built-in shapes: speed-up after the hold, m/s^2 (None: instant)"
    )
    start: Point = Field(default_factory=Point, description="where the track starts, m")
    heading_deg: FiniteFloat = Field(0.0, description="initial direction (recorded tracks: rotation)")
    # arc: a straight lead-in, then a circle
    lead_in_m: NonNegFloat = Field(0.0, description="arc: straight length before the turn, m")
    radius_m: float = Field(
        10.0, ge=0.1, allow_inf_nan=False, description="arc / figure_eight: radius, m (at least 0.1)"
    )
    turn: Literal["left", "right"] = Field("left", description="arc: direction of the turn")
    # sine
    amplitude_m: NonNegFloat = Field(2.0, description="sine: lateral amplitude, m")
    wavelength_m: PositiveFloat = Field(20.0, description="sine: wavelength, m")
    # waypoints
    points: list[tuple[FiniteFloat, FiniteFloat]] = Field(
        default_factory=list, description="waypoints: the polyline's vertices, m"
    )
    # recorded
    path: str | None = Field(None, description="csv/tlog: file, relative to the scenario file")
    segment: int | None = Field(None, description="tlog: airborne segment (default: the longest)")
    time_scale: PositiveFloat = Field(1.0, description="recorded: playback speed factor")

    @model_validator(mode="after")
    def _needs(self) -> TrackSpec:
        if self.kind == "waypoints" and len(self.points) < 2:
            raise ValueError("waypoints needs at least 2 points")
        if self.kind in ("csv", "tlog") and not self.path:
            raise ValueError(f"kind {self.kind!r} needs 'path'")
        return self


class Stage(Frozen):
    """A time window of the run: its label for the tables, and the crosswind acting in it."""

    kind: Literal["disturbed", "smooth"] = Field(description="which table column the window counts in")
    start_s: NonNegFloat
    end_s: PositiveFloat
    drift_amplitude_m: NonNegFloat = Field(
        0.0, description="peak lateral crosswind drift across the track inside the window, m"
    )
    drift_bandwidth_hz: PositiveFloat = Field(0.3, description="highest frequency of the drift, Hz")
    noise_std_m: NonNegFloat = Field(0.0, description="std of the high-frequency jitter (per axis), m")
    noise_band_hz: tuple[PositiveFloat, PositiveFloat] = Field(
        (1.0, 3.0), description="frequency band of the high-frequency jitter, Hz"
    )

    @model_validator(mode="after")
    def _order(self) -> Stage:
        if self.end_s <= self.start_s:
            raise ValueError(f"end_s ({self.end_s}) must be after start_s ({self.start_s})")
        if self.noise_band_hz[1] < self.noise_band_hz[0]:
            raise ValueError("noise_band_hz must be (low, high) with low <= high")
        return self


class Mount(Frozen):
    """^B P_T and ^B theta_T: the turntable on the body (Eq. 1, 4)."""

    x: FiniteFloat = 0.0
    y: FiniteFloat = 0.0
    yaw_deg: FiniteFloat = 0.0


class TargetBody(Frozen):
    """A small multirotor as the lidar sees it: a sparse cross of arms and motors around a body."""

    span_m: PositiveFloat = Field(0.35, description="motor-to-motor diagonal, m")
    height_m: PositiveFloat = Field(0.10, description="vertical extent of the returns, m")
    fill: Probability = Field(0.1, description="share of the span's square that returns beams (mostly air)")
    max_returns: Annotated[int, Field(ge=1)] = Field(300, description="cap on returns per frame")


class DecoySpec(Frozen):
    """A second small aerial object (another drone, a bird) flying a straight line in Sigma_G."""

    start: Point = Field(default_factory=Point, description="position at t = 0, m")
    velocity: Point = Field(default_factory=Point, description="constant ground velocity, m/s")
    altitude_m: PositiveFloat = Field(3.0, description="height above ground, m")
    body: TargetBody = Field(default_factory=TargetBody)


class ClutterSpec(Frozen):
    """Static structures around the track (Sigma_G), placed once per seed, plus airborne noise."""

    poles: Annotated[int, Field(ge=0)] = Field(0, description="lamp posts / trunks without canopy")
    pole_height_m: tuple[PositiveFloat, PositiveFloat] = Field((2.0, 6.0), description="height range, m")
    trees: Annotated[int, Field(ge=0)] = Field(0, description="trees: a trunk and a round canopy")
    canopy_radius_m: tuple[PositiveFloat, PositiveFloat] = Field((0.8, 2.0), description="radius range, m")
    canopy_base_m: tuple[PositiveFloat, PositiveFloat] = Field((1.5, 3.0), description="canopy bottom, m")
    area_margin_m: NonNegFloat = Field(15.0, description="structures lie within this of the track's box, m")
    clearance_m: NonNegFloat = Field(2.5, description="no structure this close to the drone's track, m")
    noise_points: Annotated[int, Field(ge=0)] = Field(
        0, description="spurious returns per frame (dust, rain, multipath), uniform in the volume"
    )


class PointCloudSpec(Frozen):
    """The simulated lidar's point clouds (`runtime/sim/pointcloud.py`); defaults: a clean cloud."""

    points_per_frame: Annotated[int, Field(ge=100, le=400_000)] = Field(
        40_000, description="rows per frame (ground fills what the objects leave)"
    )
    sensor_height_m: PositiveFloat = Field(0.8, description="turntable above the ground, m")
    drone_altitude_m: PositiveFloat = Field(3.0, description="the tracked drone's height above ground, m")
    h_resolution_deg: PositiveFloat = Field(0.2, description="azimuth step (RoboSense 80-line at 10 Hz)")
    v_resolution_deg: PositiveFloat = Field(0.5, description="mean elevation step (80 lines over 40 deg)")
    range_noise_m: NonNegFloat = Field(0.02, description="per-point range noise std, m")
    max_range_m: PositiveFloat = Field(40.0, description="ground returns out to this range, m")
    ground_roughness_m: NonNegFloat = Field(0.03, description="std of the ground's height, m")
    target: TargetBody = Field(default_factory=TargetBody)
    decoy: DecoySpec | None = Field(None, description="a second aerial object (None: none)")
    clutter: ClutterSpec = Field(default_factory=ClutterSpec)


class LidarSpec(Frozen):
    rate_hz: PositiveFloat = Field(10.0, description="nominal frame rate, Hz")
    jitter_std_s: NonNegFloat = Field(0.0, description="std of the frame interval's fluctuation, s")
    dropout_probability: Probability = Field(0.0, description="chance that a frame starts a dropout")
    burst_mean_frames: Annotated[float, Field(ge=1, allow_inf_nan=False)] = Field(
        1.0, description="mean length of a dropout burst (geometric), frames"
    )
    noise_std_m: NonNegFloat = Field(0.0, description="detection noise std per axis in Sigma_T, m")
    outlier_probability: Probability = Field(0.0, description="chance of a wild detection")
    outlier_std_m: NonNegFloat = Field(1.0, description="std of a wild detection's error, m")
    # The re-acquisition outlier docs/estimators.md measures with ("dropout shift"): after a dropout
    # the wide gate takes a detection 0.1-0.2 m off (a stray return in the cluster), see "Re-anchoring".
    reacquire_shift_m: NonNegFloat = Field(
        0.0,
        description="the first detection after a dropped frame is moved this far in a uniformly random "
        "direction, m (0: off; point clouds move the drone's cluster)",
    )
    reacquire_shift_probability: Probability = Field(
        1.0, description="chance that a re-acquisition is moved by reacquire_shift_m (1: every one)"
    )
    mount: Mount = Field(default_factory=Mount)
    points: PointCloudSpec = Field(default_factory=PointCloudSpec, description="point-cloud simulation")


class Pose(Frozen):
    x: FiniteFloat = 0.0
    y: FiniteFloat = 0.0
    heading_deg: FiniteFloat = 0.0


class VehicleSpec(Frozen):
    start: Pose = Field(default_factory=Pose, description="the UGV's initial pose in Sigma_G")
    lag_s: NonNegFloat = Field(
        0.3, description="scripted mode: the vehicle drives the drone's nominal track this far behind"
    )
    pose_noise_m: NonNegFloat = Field(0.0, description="localisation noise std per axis, m")
    heading_noise_deg: NonNegFloat = Field(0.0, description="localisation heading noise std, deg")
    speed_noise_mps: NonNegFloat = Field(0.0, description="odometry speed noise std, m/s")
    yaw_rate_noise_dps: NonNegFloat = Field(0.0, description="odometry yaw-rate noise std, deg/s")


class Scenario(Frozen):
    name: str
    duration_s: PositiveFloat
    seed: int = Field(0, ge=0, description="base seed; bench runs use seed, seed+1, ...")
    track: TrackSpec
    stages: list[Stage] = Field(default_factory=list)
    stage_blend: Literal["crossfade", "glide"] = Field(
        "crossfade",
        description="how the disturbance passes from stage to stage: 'crossfade' (each stage its own "
        "signals, cross-faded over 1 s; a boundary can sweep the drone sideways faster than the "
        "stages' bands allow) or 'glide' (one signal whose band and scale follow the stages)",
    )
    lidar: LidarSpec = Field(default_factory=LidarSpec)
    vehicle: VehicleSpec = Field(default_factory=VehicleSpec)
    source_dir: str = Field(".", description="set by the loader: where relative paths resolve")

    @model_validator(mode="after")
    def _stages(self) -> Scenario:
        ordered = sorted(self.stages, key=lambda s: s.start_s)
        for a, b in itertools.pairwise(ordered):
            if b.start_s < a.end_s - 1e-9:
                raise ValueError(f"stages overlap: [{a.start_s}, {a.end_s}] and [{b.start_s}, {b.end_s}]")
        return self

    def resolve(self, relative: str) -> Path:
        p = Path(relative)
        return p if p.is_absolute() else Path(self.source_dir) / p

    def stage_kind(self, t: float) -> str:
        """The table column a time counts in; outside every stage (a gap between stages, the
        scenario's last instant): 'unstaged', counted in `overall` only, not in a stage it is not
        part of; without stages: 'overall'."""
        for s in self.stages:
            if s.start_s <= t < s.end_s:
                return s.kind
        return "unstaged" if self.stages else "overall"

    @property
    def heading_rad(self) -> float:
        return math.radians(self.vehicle.start.heading_deg)


DEFAULT_SCENARIO = Path(__file__).resolve().parents[2] / "deploy" / "scenarios" / "paper.toml"


def load_scenario(path: str | Path | None = None, overrides: dict | None = None) -> Scenario:
    """Load and validate a scenario file (default: deploy/scenarios/paper.toml); `overrides`:
    dotted keys set before validation (the benches' `--scenario-set`, e.g. {"stage_blend": "glide"})."""
    path = Path(path) if path else DEFAULT_SCENARIO
    with naming_overrides(path, overrides, "source_dir"):
        return load(Scenario, path, {**(overrides or {}), "source_dir": str(path.resolve().parent)})
