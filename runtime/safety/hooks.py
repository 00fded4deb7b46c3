"""Thin adapters between the safety cores and the bus payloads, for the nodes' small hooks."""

from __future__ import annotations

import numpy as np

from runtime.controller.base import VehicleState
from runtime.geometry import Pose2D, TurntableMount, turntable_to_global
from runtime.messages import ControlCommand, Detection, TargetEstimate, VehiclePose
from runtime.safety.divergence import DivergenceDetector, Verdict
from runtime.safety.governor import SpeedGovernor

UPDATED = ("updated", "init")  # estimate statuses that used a real detection


def govern_command(
    gov: SpeedGovernor,
    cmd: ControlCommand,
    last_update: float | None,
    cov_trace: float,
    measured: float,
    mono: float | None = None,
) -> ControlCommand:
    """The controller's command with the governor's speed cap (only Auto commands are governed;
    any other tells the governor the vehicle is stopping). `mono`: the monotonic clock at the
    tick (SpeedGovernor.step)."""
    if cmd.mode != "auto":
        gov.disengaged(cmd.stamp, measured, mono)
        return cmd
    st = gov.step(cmd.stamp, last_update, cov_trace, cmd.speed, measured, mono)
    if st.standby:
        return cmd.model_copy(update={"speed": 0.0, "mode": "standby"})
    return cmd if st.speed == cmd.speed else cmd.model_copy(update={"speed": st.speed})


def check_estimate(
    det: DivergenceDetector,
    frame: Detection,
    pose: VehiclePose | VehicleState,
    est: TargetEstimate,
    mount: TurntableMount,
) -> Verdict:
    """The detector on one published estimate and the detection it was made from."""
    z = None
    if frame.detected and frame.x is not None and frame.y is not None:
        z = turntable_to_global(np.array([frame.x, frame.y]), Pose2D(pose.x, pose.y, pose.heading), mount)
    return det.check(np.array([est.x, est.y]), np.array(est.covariance), z)
