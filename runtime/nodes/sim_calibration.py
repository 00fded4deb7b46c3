"""In simulation, the vehicle's calibration must be the simulated lidar's: the pairs, compared.

The world node simulates the lidar the scenario describes; the perception bridge and the tracker
place what it sees with the deployment's `[perception]`. On a vehicle the deployment is measured
from the vehicle; in simulation nothing measures it, so each figure both sides use must be written
twice, and a difference is a calibration error no figure of the run shows as one: with
perception.mount_x 0.50 against the scenario's lidar.mount.x 0.30 every detection was placed
0.2 m off, the demo's estimation error 0.208 m (0.019 m matched), tracking RMS 0.266 m (0.093 m),
and the preflight said 0 failed. The pairs:

| deployment (`[perception]`)     | simulated (the world node)                                       |
| ------------------------------- | ---------------------------------------------------------------- |
| mount_x, mount_y, mount_yaw_deg | the scenario's lidar.mount x, y, yaw_deg (^B P_T, ^B theta_T)    |
| extrinsic (x, y, z, roll, ...)  | the simulated lidar sits on the turntable's axis: all 0          |
| detector.ground_z_m             | minus the scenario's lidar.points.sensor_height_m                |
| min_score (sensor "detections") | the score of the world's detections, SIM_DETECTION_SCORE         |

The rates need no pair: the bridge and the tracker take each frame's stamp, the controller learns
the frame period from the stamps (runtime/nodes/tick_schedule.py), and the MAVLink emulator and
bridge read one `[mavlink]` section.

`check_sim_calibration` is what the world node and `ugv demo` run at their start, and the
preflight compares each world's scenario with every perception and tracker node's deployment: a
difference refuses the start (a ConfigError naming both files and fields), unless the world's
deployment sets `sim.allow_calibration_mismatch = true`, a calibration-error experiment's
explicit opt-in: then each difference is a warning, in the preflight and in the world's log.
Pure: no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

from runtime.errors import ConfigError

if TYPE_CHECKING:
    from runtime.nodes.settings import Deployment, PerceptionSection
    from runtime.scenario.model import Scenario

# The score of the world's simulated 3-D detections (runtime/nodes/world.py).
SIM_DETECTION_SCORE = 0.9
# Mounts are measured and written to the millimetre; a millimetre off is a millimetre of bias in
# every estimate, well under the 0.019 m estimation error of the shipped demo.
POSITION_TOLERANCE_M = 1e-3
# 0.05 deg turns a detection 10 m away by 9 mm.
ANGLE_TOLERANCE_DEG = 0.05
# As `ugv bench perception`: the detector's band starts 1 m above the ground, whose returns are
# 3 cm rough; a few centimetres move nothing, a wrong sign or height empties or floods the band.
GROUND_TOLERANCE_M = 0.05
# Where the opt-in lives (the world's deployment), for the messages.
OPT_IN = "sim.allow_calibration_mismatch = true"


@dataclass(frozen=True)
class Mismatch:
    """One pair that differs: the deployment's field and value, and the simulated one."""

    field: str  # the deployment's, e.g. "perception.mount_x"
    value: float
    simulated_field: str  # the scenario's field (e.g. "lidar.mount.x"), or what the world does
    simulated_value: float
    effect: str  # what the difference does to the run
    in_scenario: bool = True  # simulated_field is a field of the scenario file

    def describe(self, deployment: str, scenario: str) -> str:
        """One line naming both files and fields."""
        where = f"the scenario's {self.simulated_field} = {self.simulated_value:g} ({scenario})"
        if not self.in_scenario:
            where = f"{self.simulated_field} ({self.simulated_value:g})"
        return f"{self.field} = {self.value:g} ({deployment}) but {where}: {self.effect}"


def sim_mismatches(perception: PerceptionSection, scenario: Scenario, sensor: str) -> list[Mismatch]:
    """Every pair of the module's table on which `perception` (a deployment's) and the lidar the
    world simulates from `scenario` differ; `sensor`: the world's output (sim.sensor)."""
    out: list[Mismatch] = []
    mount = scenario.lidar.mount
    for axis, ours, theirs in (("x", perception.mount_x, mount.x), ("y", perception.mount_y, mount.y)):
        if abs(ours - theirs) > POSITION_TOLERANCE_M:
            out.append(
                Mismatch(
                    f"perception.mount_{axis}",
                    ours,
                    f"lidar.mount.{axis}",
                    theirs,
                    f"the tracker places every detection {abs(ours - theirs):.3g} m off in {axis}",
                )
            )
    turn = math.remainder(perception.mount_yaw_deg - mount.yaw_deg, 360.0)
    if abs(turn) > ANGLE_TOLERANCE_DEG:
        out.append(
            Mismatch(
                "perception.mount_yaw_deg",
                perception.mount_yaw_deg,
                "lidar.mount.yaw_deg",
                mount.yaw_deg,
                f"the tracker turns every detection by {turn:.3g} deg about the turntable",
            )
        )
    extrinsic = perception.extrinsic
    for name, tolerance in (
        ("x", POSITION_TOLERANCE_M),
        ("y", POSITION_TOLERANCE_M),
        ("z", POSITION_TOLERANCE_M),
        ("roll_deg", ANGLE_TOLERANCE_DEG),
        ("pitch_deg", ANGLE_TOLERANCE_DEG),
        ("yaw_deg", ANGLE_TOLERANCE_DEG),
    ):
        value = getattr(extrinsic, name)
        if abs(value) > tolerance:
            out.append(
                Mismatch(
                    f"perception.extrinsic.{name}",
                    value,
                    "the simulated lidar, on the turntable's axis (runtime/sim/pointcloud.py)",
                    0.0,
                    "the bridge moves every simulated point and detection by it",
                    in_scenario=False,
                )
            )
    ground = -scenario.lidar.points.sensor_height_m
    ground_z = perception.detector.ground_z_m
    if abs(ground_z - ground) > GROUND_TOLERANCE_M:
        out.append(
            Mismatch(
                "perception.detector.ground_z_m",
                ground_z,
                "lidar.points.sensor_height_m",
                scenario.lidar.points.sensor_height_m,
                f"the ground lies at z = {ground:g} in Sigma_T; the detector's height band hangs "
                f"{abs(ground_z - ground):.3g} m off it",
            )
        )
    if sensor == "detections" and perception.min_score > SIM_DETECTION_SCORE:
        out.append(
            Mismatch(
                "perception.min_score",
                perception.min_score,
                "the score the world gives its detections (runtime/nodes/world.py)",
                SIM_DETECTION_SCORE,
                "the bridge ignores every simulated detection",
                in_scenario=False,
            )
        )
    return out


def check_sim_calibration(
    dep: Deployment, scenario: Scenario, deployment: str, scenario_path: str
) -> list[str]:
    """What the world node and `ugv demo` run at their start, on the world's own deployment `dep`
    (named `deployment` in the messages) and its scenario: a ConfigError naming every difference,
    or, with the opt-in (sim.allow_calibration_mismatch), the differences as lines to warn with."""
    lines = [
        m.describe(deployment, scenario_path)
        for m in sim_mismatches(dep.perception, scenario, dep.sim.sensor)
    ]
    if lines and not dep.sim.allow_calibration_mismatch:
        raise ConfigError(
            f"{deployment}: the vehicle's calibration is not the simulated lidar's: {'; '.join(lines)}."
            f" Set them equal, or {OPT_IN} for a calibration-error experiment (docs/deploy.md)"
        )
    return lines
