"""The predicted target trajectory as a reference for the controllers.

A `Forecast` is a list of timed target positions. The lateral controllers (MPC, Pure Pursuit) need
it as a path (arc length, heading, curvature, the vehicle's foot point on it); the longitudinal
cascade needs it as a trajectory in time (the target's position and velocity now and a little
ahead). Both views are built here once per control step.

Geometry of the path: the forecast's points joined by segments. The heading is the segment's
direction at each segment's mid-point and linear in arc length between mid-points; the curvature
is that heading's slope (piecewise constant between mid-points, sampled linearly between the
vertices), clipped to what the vehicle can drive. Outside the forecast the path is extended: before
its first point along the first segment, after its last point as an arc of the last curvature (the
constant-turn assumption of CLAV) for the curvature and for `point`; the foot point and its heading
use the first and last segments extended as straight lines, so lateral and heading errors stay
consistent with each other however far outside the forecast the vehicle is.

These functions run every control step: their arithmetic is compiled (runtime.controller.
reference_kernel); the cores that call them load the kernels when constructed (`load_kernels`).
`ReferencePath.points` stays numpy: it serves Pure Pursuit's goal point and the MPC's options.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from runtime.controller import reference_kernel as rk
from runtime.controller.base import VehicleState
from runtime.controller.reference_kernel import MIN_SEGMENT_M, load_kernels
from runtime.predictor.base import Forecast

__all__ = [
    "MIN_SEGMENT_M",
    "Projection",
    "ReferencePath",
    "build_path",
    "forecast_is_usable",
    "load_kernels",
    "project",
    "state_is_usable",
    "target_at",
]


@dataclass(frozen=True)
class ReferencePath:
    """The forecast's points as a path; see the module doc for the geometry."""

    xy: np.ndarray  # (K, 2) vertices
    s: np.ndarray  # (K,) arc length of the vertices, s[0] = 0, strictly increasing
    d: np.ndarray  # (K-1, 2) segment vectors
    seg: np.ndarray  # (K-1,) segment lengths
    s_mid: np.ndarray  # (K-1,) arc length of the segment mid-points
    heading: np.ndarray  # (K-1,) segment headings, unwrapped
    curvature: np.ndarray  # (K,) curvature at the vertices, 1/m

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def curvature_at(self, s: np.ndarray) -> np.ndarray:
        """Curvature at arc lengths s; held at the end values outside the forecast (constant turn)."""
        return np.interp(s, self.s, self.curvature)

    def heading_at(self, s: float) -> float:
        """Heading at arc length s, consistent with `project`: straight lines outside the polyline.

        Between a vertex and the nearest segment mid-point the heading keeps turning at the end
        curvature (exact on a circle): a vehicle near the first point, where it usually is, must
        not see the first chord's direction, which is half a segment ahead.
        """
        return rk.heading_at(float(s), self.s, self.s_mid, self.heading, self.curvature)

    def point(self, s: float) -> np.ndarray:
        """Position at arc length s (see `points`)."""
        return self.points(np.array([s]))[0]

    def points(self, s: np.ndarray) -> np.ndarray:
        """Positions (K, 2) at arc lengths s: on the polyline, straight before its start, along
        the arc of the last curvature after its end."""
        out = np.empty((len(s), 2))
        out[:, 0] = np.interp(s, self.s, self.xy[:, 0])
        out[:, 1] = np.interp(s, self.s, self.xy[:, 1])
        before = s < 0.0
        if before.any():
            out[before] = self.xy[0] + s[before, None] * (self.d[0] / self.seg[0])
        ds = s - self.s[-1]
        after = ds > 0.0
        if after.any():
            # The arc starts at the last vertex with the tangent there (half a segment past the
            # last chord's direction).
            k = float(self.curvature[-1])
            h0 = float(self.heading[-1]) + 0.5 * k * float(self.seg[-1])
            ds = ds[after]
            if abs(k) * float(ds.max()) < 1e-6:
                step = np.stack([ds * math.cos(h0), ds * math.sin(h0)], -1)
            else:  # exact points on the arc of curvature k started at the last vertex
                h = h0 + k * ds
                step = np.stack([(np.sin(h) - math.sin(h0)) / k, (math.cos(h0) - np.cos(h)) / k], -1)
            out[after] = self.xy[-1] + step
        return out


@dataclass(frozen=True)
class Projection:
    """Where the vehicle's reference point is relative to the path."""

    s: float  # arc length of the foot point (< 0 behind the first point, > length past the last)
    lateral: float  # signed distance, left of the path positive, m
    heading: float  # path heading at the foot point, rad (on the path's unwrapped branch)


def forecast_is_usable(forecast: Forecast) -> str:
    """'' if the forecast can serve as a reference, else the reason why not."""
    if not forecast.ok:
        return f"forecast not ok: {forecast.reason}" if forecast.reason else "forecast not ok"
    t, xy = forecast.t, forecast.xy
    if not isinstance(t, np.ndarray) or not isinstance(xy, np.ndarray):
        return "forecast t and xy must be numpy arrays"
    if t.ndim != 1 or xy.shape != (t.shape[0], 2) or t.shape[0] < 2:
        return f"forecast shapes t{t.shape} xy{xy.shape}: need (H,), (H, 2), H >= 2"
    check = rk.forecast_check(np.ascontiguousarray(t, dtype=float), np.ascontiguousarray(xy, dtype=float))
    if check == 1:
        return "forecast has NaN or inf"
    if check == 2:
        return "forecast times not increasing"
    return ""


def state_is_usable(state: VehicleState) -> str:
    """'' if the vehicle state is finite, else the reason (a localisation glitch must not reach
    the arithmetic: NaN would propagate into the commands)."""
    finite = math.isfinite
    if not (
        finite(state.t)
        and finite(state.x)
        and finite(state.y)
        and finite(state.heading)
        and finite(state.speed)
        and finite(state.steer)
        and finite(state.yaw_rate)
        and finite(state.lateral_speed)
    ):  # one expression: a generator over the fields cost more than the checks
        return "vehicle state has NaN or inf"
    return ""


def build_path(
    forecast: Forecast, max_curvature: float, curvature_window: float = 0.0
) -> ReferencePath | None:
    """The forecast as a path; None if fewer than two of its points are MIN_SEGMENT_M apart.

    `curvature_window` (m): the curvature at a vertex is the turn between the two chords of
    length w/2 that meet at the path point there (the window moved inside the path at its ends),
    divided by w/2, instead of the turn between neighbouring segments. A forecast's points are
    0.1 s apart, 2-10 cm at a slow target, so a centimetre of position noise makes the
    neighbour-to-neighbour curvature noise of +-0.5 /m; with chords of w/2 the direction noise is
    that of w/2 of path. A path shorter than w gets the turn of its two halves divided by w/2: a
    short forecast cannot tell a curve and is taken as (nearly) straight. Exact on a circle for
    either choice; 0: neighbours.
    """
    xy = np.ascontiguousarray(forecast.xy, dtype=float)
    if xy.shape[0] < 2:  # as np.min of no segments did
        raise ValueError(f"a path needs at least two points, got {xy.shape[0]}")
    xy, s, d, seg, s_mid, heading, kappa = rk.path_geometry(xy, float(max_curvature), float(curvature_window))
    if len(xy) < 2:
        return None
    return ReferencePath(xy=xy, s=s, d=d, seg=seg, s_mid=s_mid, heading=heading, curvature=kappa)


def project(path: ReferencePath, x: float, y: float) -> Projection:
    """Foot point of (x, y) on the polyline (first and last segment extended as lines)."""
    s, lateral, heading = rk.foot_point(
        float(x), float(y), path.xy, path.s, path.d, path.seg, path.s_mid, path.heading, path.curvature
    )
    return Projection(s=s, lateral=lateral, heading=heading)


def target_at(forecast: Forecast, t: float) -> tuple[float, float, float, float]:
    """(x, y, vx, vy) of the target at time t: linear interpolation in the forecast, extrapolated
    along the first/last segment outside it; the velocity is that segment's."""
    ft = np.ascontiguousarray(forecast.t, dtype=float)
    return rk.target_state(ft, np.ascontiguousarray(forecast.xy, dtype=float), float(t))
