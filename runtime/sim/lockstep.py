"""Lockstep runs: the world, the sensor and the cores called in-process on simulated time."""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from runtime.estimator.base import Estimate, Estimator, LidarFrame, Odometry
from runtime.geometry import Pose2D, TurntableMount, turntable_to_global
from runtime.scenario.model import Scenario
from runtime.sim.lidar import LidarSchedule, make_schedule, measured_odometry, mount_of, observe
from runtime.sim.vehicle_script import ScriptedVehicle
from runtime.sim.world import World, make_world


@dataclass
class EstimationRun:
    """One seed's open-loop run: per lidar frame, truth, detection and every estimator's output."""

    seed: int
    world: World
    t: np.ndarray  # (K,) frame stamps
    truth: np.ndarray  # (K, 2) drone ground position at the frame stamps
    detection: np.ndarray  # (K, 2) detections converted to Sigma_G with the measured pose; NaN if none
    vehicle: np.ndarray  # (K, 3) true vehicle pose (x, y, heading)
    stage: np.ndarray  # (K,) stage labels
    estimates: dict[str, np.ndarray] = field(default_factory=dict)  # name -> (K, 2), NaN while waiting
    covariances: dict[str, np.ndarray] = field(default_factory=dict)  # name -> (K, 2, 2)
    step_seconds: dict[str, float] = field(default_factory=dict)  # name -> total core time

    @classmethod
    def start(
        cls,
        scenario: Scenario,
        seed: int,
        world: World,
        schedule: LidarSchedule,
        estimators: Mapping[str, Estimator],
    ) -> EstimationRun:
        """An empty record for every frame of `schedule`; resets the estimators it will record."""
        k = len(schedule)
        run = cls(
            seed=seed,
            world=world,
            t=schedule.t,
            truth=world.drone_position(schedule.t),
            detection=np.full((k, 2), np.nan),
            vehicle=np.zeros((k, 3)),
            stage=np.array([scenario.stage_kind(float(t)) for t in schedule.t]),
        )
        for name, est in estimators.items():
            est.reset()
            run.estimates[name] = np.full((k, 2), np.nan)
            run.covariances[name] = np.full((k, 2, 2), np.nan)
            run.step_seconds[name] = 0.0
        return run

    def record_frame(
        self,
        i: int,
        frame: LidarFrame,
        odom: Odometry,
        true_pose: Pose2D,
        mount: TurntableMount,
        estimators: Mapping[str, Estimator],
    ) -> dict[str, Estimate]:
        """Frame i: the true pose, the detection in Sigma_G, and each estimator stepped (timed);
        returns their outputs."""
        self.vehicle[i] = (true_pose.x, true_pose.y, true_pose.heading)
        if frame.position is not None:
            self.detection[i] = turntable_to_global(frame.position, odom.pose, mount)
        outs: dict[str, Estimate] = {}
        for name, est in estimators.items():
            t0 = time.perf_counter()
            out = outs[name] = est.step(frame, odom)
            self.step_seconds[name] += time.perf_counter() - t0
            if out.valid:
                self.estimates[name][i] = out.position
                self.covariances[name][i] = out.covariance
        return outs


class FrameSource(Protocol):
    """Where frame i's detection comes from when it is not the simulator's direct detection.

    `previous` is the gating estimator's last output (None before its first): a perception chain
    gates its candidates against it, as the distributed bridge gates against target/estimate.
    """

    def frame(
        self, i: int, truth_xy: np.ndarray, true_pose: Pose2D, odom: Odometry, previous: Estimate | None
    ) -> LidarFrame: ...


class DirectDetections:
    """The simulator's own detections (`observe`: the true relative position plus the schedule's
    noise, or none): the frame source of a run that names no other, and the one a test wraps to
    drop or shift frames."""

    def __init__(self, world: World, schedule: LidarSchedule) -> None:
        self.schedule = schedule
        self.mount = mount_of(world.scenario.lidar)

    def frame(
        self, i: int, truth_xy: np.ndarray, true_pose: Pose2D, odom: Odometry, previous: Estimate | None
    ) -> LidarFrame:
        return observe(self.schedule, i, truth_xy, true_pose, self.mount)


def run_estimation(
    scenario: Scenario,
    seed: int,
    estimators: Mapping[str, Estimator],
    source: Callable[[World, LidarSchedule], FrameSource] | None = None,
    gate_on: str | None = None,
) -> EstimationRun:
    """One seed in lockstep. `source` (built from the run's world and schedule) replaces the direct
    detections (`DirectDetections`), e.g. by the point-cloud chain; `gate_on` names the estimator it
    gates against."""
    world = make_world(scenario, seed)
    schedule = make_schedule(scenario, seed)
    mount = mount_of(scenario.lidar)
    frames = (source or DirectDetections)(world, schedule)
    previous: Estimate | None = None
    vehicle = ScriptedVehicle(world.nominal, scenario.vehicle.lag_s)
    run = EstimationRun.start(scenario, seed, world, schedule, estimators)
    for i in range(len(schedule)):
        true = vehicle.odometry(float(schedule.t[i]))
        odom = measured_odometry(schedule, i, true)
        frame = frames.frame(i, run.truth[i], true.pose, odom, previous)
        outs = run.record_frame(i, frame, odom, true.pose, mount, estimators)
        if gate_on is not None:
            out = outs[gate_on]
            previous = out if out.valid else None
    return run
