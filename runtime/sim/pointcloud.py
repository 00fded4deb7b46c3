"""The simulated lidar's point clouds: ground, clutter, noise, a decoy and the drone, per frame.

Same seeded schedule as the detection simulator (`runtime.sim.lidar.make_schedule`): the same
stamps, the same dropped frames (no return from the drone in a frame the schedule drops) and the
same per-frame detection error, applied to the drone's whole cluster. That error stands for what
a perfect detector would still see (turntable encoder, motion during the sweep, calibration), so
clouds and direct detections of one seed share it, and what the cloud path adds on top (sparse
returns, per-point range noise, clutter, the decoy, the detector itself) is what the bench's
estimation_error_ratio measures.

Returns on a small object follow the sensor's angular resolution: about
fill * span^2 / (r^2 * dtheta_h * dtheta_v) per frame at range r (Poisson), so a small quadrotor
gives tens of returns at 2-3 m and only a few at 10 m and beyond. Structures are static in Sigma_G
and seen from the vehicle's true pose; each frame's draws come from (seed, frame index) alone, so
a frame can be generated on its own (the world node does) and is the same in every mode.
Points are in Sigma_L = Sigma_T (the simulated lidar sits on the turntable axis).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from runtime.geometry import Pose2D, TurntableMount, global_to_turntable
from runtime.perception.cloud import PointCloud
from runtime.scenario.model import DecoySpec, PointCloudSpec, Scenario, TargetBody
from runtime.sim.lidar import LidarSchedule
from runtime.sim.world import World

_MIN_GROUND_RANGE_M = 1.5  # the vehicle's own body hides the ground closer than this


@dataclass(frozen=True)
class Structures:
    """Static clutter of one seed, in Sigma_G."""

    poles: np.ndarray  # (P, 3): x, y, height
    trees: np.ndarray  # (T, 5): x, y, trunk height (canopy base), canopy radius, canopy centre height


def expected_returns(body: TargetBody, spec: PointCloudSpec, r: float) -> float:
    """Mean returns per frame of a small body at range r (the sensor's angular resolution)."""
    cell = max(r, 0.3) ** 2 * math.radians(spec.h_resolution_deg) * math.radians(spec.v_resolution_deg)
    return min(body.fill * body.span_m**2 / cell, float(body.max_returns))


def make_structures(scenario: Scenario, world: World, seed: int) -> Structures:
    c = scenario.lidar.points.clutter
    rng = np.random.default_rng([seed, 0xC1077E])
    track = world.nominal.xy[:: max(1, world.nominal.xy.shape[0] // 400)]
    lo, hi = track.min(axis=0) - c.area_margin_m, track.max(axis=0) + c.area_margin_m

    def place(n: int, radius: np.ndarray) -> np.ndarray:
        out = np.zeros((0, 2))
        for _ in range(50):  # rejection sampling: nothing within clearance (+ its own radius) of the track
            if out.shape[0] >= n:
                break
            xy = rng.uniform(lo, hi, (4 * n, 2))
            d = np.min(np.hypot(*(xy[:, None, :] - track[None, :, :]).transpose(2, 0, 1)), axis=1)
            r = radius[out.shape[0] : out.shape[0] + xy.shape[0]]
            r = np.resize(r, xy.shape[0])
            out = np.vstack([out, xy[d > c.clearance_m + r]])
        return out[:n]

    pole_h = rng.uniform(*c.pole_height_m, c.poles)
    poles = place(c.poles, np.full(c.poles, 0.1))
    canopy_r = rng.uniform(*c.canopy_radius_m, c.trees)
    base = rng.uniform(*c.canopy_base_m, c.trees)
    trees_xy = place(c.trees, canopy_r)
    poles = np.column_stack([poles, pole_h[: poles.shape[0]]])
    k = trees_xy.shape[0]
    trees = np.column_stack([trees_xy, base[:k], canopy_r[:k], base[:k] + canopy_r[:k]])
    return Structures(poles, trees)


def _body_points(
    rng: np.random.Generator, centre: np.ndarray, body: TargetBody, n: int, spec: PointCloudSpec
) -> np.ndarray:
    """n returns on a quadrotor's cross of arms (centre (3,) in Sigma_T), with range noise."""
    if n <= 0:
        return np.zeros((0, 3))
    arm = rng.integers(0, 4, n)
    along = rng.uniform(0.0, 0.5 * body.span_m, n)  # centre hub to motor
    angle = math.pi / 4 + arm * (math.pi / 2)
    p = np.column_stack(
        [along * np.cos(angle), along * np.sin(angle), rng.uniform(-0.5, 0.5, n) * body.height_m]
    )
    p = p + centre
    ray = p / np.maximum(np.linalg.norm(p, axis=1, keepdims=True), 1e-6)
    return p + ray * (spec.range_noise_m * rng.standard_normal((n, 1)))


def _n_returns(rng: np.random.Generator, area: float, r: np.ndarray, spec: PointCloudSpec) -> np.ndarray:
    cell = np.maximum(r, 0.3) ** 2 * math.radians(spec.h_resolution_deg) * math.radians(spec.v_resolution_deg)
    return rng.poisson(np.minimum(area / cell, 4000.0))


class PointCloudSim:
    """Frame k of a seeded run as the lidar reports it: `frame(k, true_pose, mount) -> PointCloud`."""

    def __init__(self, scenario: Scenario, seed: int, world: World, schedule: LidarSchedule) -> None:
        self.scenario = scenario
        self.spec = scenario.lidar.points
        self.seed = seed
        self.world = world
        self.schedule = schedule
        self.structures = make_structures(scenario, world, seed)
        self.ground_z = -self.spec.sensor_height_m
        self.last_target_returns = 0

    def drone_in_turntable(self, k: int, pose: Pose2D, mount: TurntableMount) -> np.ndarray:
        """The true drone position in Sigma_T at frame k (x, y, z)."""
        xy = global_to_turntable(self.world.drone_position(float(self.schedule.t[k])), pose, mount)
        return np.array([xy[0], xy[1], self.spec.drone_altitude_m + self.ground_z])

    def decoy_in_turntable(self, k: int, pose: Pose2D, mount: TurntableMount) -> np.ndarray | None:
        d: DecoySpec | None = self.spec.decoy
        if d is None:
            return None
        t = float(self.schedule.t[k])
        g = np.array([d.start.x + d.velocity.x * t, d.start.y + d.velocity.y * t])
        xy = global_to_turntable(g, pose, mount)
        return np.array([xy[0], xy[1], d.altitude_m + self.ground_z])

    def frame(self, k: int, pose: Pose2D, mount: TurntableMount) -> PointCloud:
        spec, c = self.spec, self.spec.clutter
        rng = np.random.default_rng([self.seed, 0x9C10D, k])
        parts: list[np.ndarray] = []
        # The drone: its whole cluster carries the frame's detection error (see the module doc).
        n_target = 0
        if self.schedule.detected[k]:
            centre = self.drone_in_turntable(k, pose, mount)
            centre[:2] += self.schedule.noise[k]
            n_target = int(rng.poisson(expected_returns(spec.target, spec, float(np.linalg.norm(centre)))))
            parts.append(_body_points(rng, centre, spec.target, n_target, spec))
        self.last_target_returns = n_target
        decoy = self.decoy_in_turntable(k, pose, mount)
        if decoy is not None and spec.decoy is not None:
            n = int(rng.poisson(expected_returns(spec.decoy.body, spec, float(np.linalg.norm(decoy)))))
            parts.append(_body_points(rng, decoy, spec.decoy.body, n, spec))
        parts.extend(self._structures(rng, pose, mount))
        if c.noise_points:
            r = spec.max_range_m / 2
            parts.append(
                np.column_stack(
                    [
                        rng.uniform(-r, r, (c.noise_points, 2)),
                        rng.uniform(self.ground_z, self.ground_z + 10.0, c.noise_points),
                    ]
                )
            )
        objects = np.vstack(parts) if parts else np.zeros((0, 3))
        objects = objects[: spec.points_per_frame]
        n_ground = spec.points_per_frame - objects.shape[0]
        # Ground rings: returns per metre of range fall as 1/r, i.e. log-uniform ranges.
        r = np.exp(rng.uniform(math.log(_MIN_GROUND_RANGE_M), math.log(spec.max_range_m), n_ground))
        az = rng.uniform(-math.pi, math.pi, n_ground)
        ground = np.column_stack(
            [
                r * np.cos(az),
                r * np.sin(az),
                self.ground_z + spec.ground_roughness_m * rng.standard_normal(n_ground),
            ]
        )
        pts = np.vstack([objects, ground]).astype(np.float32)
        intensity = rng.uniform(0.0, 255.0, pts.shape[0]).astype(np.float32)
        return PointCloud(float(self.schedule.t[k]), pts, intensity, k, "lidar")

    def _structures(self, rng: np.random.Generator, pose: Pose2D, mount: TurntableMount) -> list[np.ndarray]:
        spec, s, gz = self.spec, self.structures, self.ground_z
        out: list[np.ndarray] = []
        if s.poles.shape[0]:
            xy = global_to_turntable(s.poles[:, :2], pose, mount).reshape(-1, 2)
            r = np.hypot(xy[:, 0], xy[:, 1])
            n = _n_returns(rng, 0.2 * s.poles[:, 2], r, spec)  # a 0.2 m-wide post, whole height
            for i in np.flatnonzero(n):
                h = rng.uniform(0.0, s.poles[i, 2], n[i])
                a = rng.uniform(-math.pi, math.pi, n[i])
                out.append(np.column_stack([xy[i, 0] + 0.1 * np.cos(a), xy[i, 1] + 0.1 * np.sin(a), gz + h]))
        if s.trees.shape[0]:
            xy = global_to_turntable(s.trees[:, :2], pose, mount).reshape(-1, 2)
            r = np.hypot(xy[:, 0], xy[:, 1])
            # The canopy's silhouette (about half of it returns: leaves and gaps), then its trunk.
            n = _n_returns(rng, 0.5 * math.pi * s.trees[:, 3] ** 2, r, spec)
            for i in np.flatnonzero(n):
                v = rng.standard_normal((n[i], 3))
                v /= np.linalg.norm(v, axis=1, keepdims=True)
                depth = s.trees[i, 3] * rng.uniform(0.7, 1.0, (n[i], 1))  # leaves inside the surface too
                centre = np.array([xy[i, 0], xy[i, 1], gz + s.trees[i, 4]])
                out.append(centre + v * depth)
            n = _n_returns(rng, 0.3 * s.trees[:, 2], r, spec)
            for i in np.flatnonzero(n):
                h = rng.uniform(0.0, s.trees[i, 2], n[i])
                a = rng.uniform(-math.pi, math.pi, n[i])
                out.append(
                    np.column_stack([xy[i, 0] + 0.15 * np.cos(a), xy[i, 1] + 0.15 * np.sin(a), gz + h])
                )
        return out
