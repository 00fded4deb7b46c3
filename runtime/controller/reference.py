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

These functions run every control step; they favour few numpy calls over brevity (each call on a
20-point array costs about as much as the arithmetic in it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from runtime.controller.base import VehicleState
from runtime.predictor.base import Forecast

# Points closer than this to their predecessor carry no direction (a hovering target's jitter).
MIN_SEGMENT_M = 1e-3
_TWO_PI = 2.0 * math.pi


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
        first, last = float(self.s_mid[0]), float(self.s_mid[-1])
        if s < first:
            return float(self.heading[0]) + float(self.curvature[0]) * (max(s, 0.0) - first)
        if s > last:
            return float(self.heading[-1]) + float(self.curvature[-1]) * (min(s, float(self.s[-1])) - last)
        return float(np.interp(s, self.s_mid, self.heading))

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
    if not math.isfinite(float(t.sum()) + float(xy.sum())):
        return "forecast has NaN or inf"
    if not bool((t[1:] > t[:-1]).all()):
        return "forecast times not increasing"
    return ""


def state_is_usable(state: VehicleState) -> str:
    """'' if the vehicle state is finite, else the reason (a localisation glitch must not reach
    the arithmetic: NaN would propagate into the commands)."""
    values = (
        state.t,
        state.x,
        state.y,
        state.heading,
        state.speed,
        state.steer,
        state.yaw_rate,
        state.lateral_speed,
    )
    if not all(math.isfinite(v) for v in values):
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
    xy = np.asarray(forecast.xy, dtype=float)
    d = xy[1:] - xy[:-1]
    seg = np.hypot(d[:, 0], d[:, 1])
    if seg.min() <= MIN_SEGMENT_M:
        # Rare (a hovering or stopping target): drop the points that do not move away from their
        # predecessor, so that every segment has a direction.
        keep = np.concatenate(([True], seg > MIN_SEGMENT_M))
        if keep.sum() < 2:
            return None
        xy = xy[keep]
        d = xy[1:] - xy[:-1]
        seg = np.hypot(d[:, 0], d[:, 1])
    k = len(xy)
    s = np.zeros(k)
    seg.cumsum(out=s[1:])  # the array methods: np.cumsum & co. add a Python wrapper
    s_mid = s[:-1] + 0.5 * seg
    raw = np.arctan2(d[:, 1], d[:, 0])
    heading = np.empty(k - 1)
    heading[0] = raw[0]
    if k > 2:
        turn = np.remainder(raw[1:] - raw[:-1] + math.pi, _TWO_PI) - math.pi  # wrapped heading steps
        turn.cumsum(out=heading[1:])
        heading[1:] += raw[0]
        if curvature_window > 0.0:
            kappa = _windowed_curvature(s, s_mid, heading, curvature_window)  # a fresh array
            np.minimum(np.maximum(kappa, -max_curvature), max_curvature, out=kappa)
        else:
            kappa = np.empty(k)
            k_mid = turn / (0.5 * (seg[:-1] + seg[1:]))
            np.minimum(np.maximum(k_mid, -max_curvature), max_curvature, out=kappa[1:-1])
            kappa[0], kappa[-1] = kappa[1], kappa[-2]
    else:
        kappa = np.zeros(k)
    return ReferencePath(xy=xy, s=s, d=d, seg=seg, s_mid=s_mid, heading=heading, curvature=kappa)


def _windowed_curvature(s: np.ndarray, s_mid: np.ndarray, heading: np.ndarray, window: float) -> np.ndarray:
    """Curvature from the mean heading over the halves of a window (see `build_path`).

    H(s) is the heading, linear between the segment mid-points; F its integral. The mean heading
    over [c, c + h] minus that over [c - h, c], divided by h, is (F(c+h) - 2 F(c) + F(c-h)) / h^2:
    exact where H is linear (a circle), and an average of the segments' noisy headings elsewhere.

    Written for few numpy calls (it runs every control step on ~20 points, where each call costs
    more than its arithmetic): slices instead of np.diff, minimum/maximum instead of np.clip, the
    three query sets written into one buffer. The arithmetic is that of the plain formulas.
    """
    x, h_mid = s_mid, heading
    dx = x[1:] - x[:-1]
    slope = (h_mid[1:] - h_mid[:-1]) / dx
    f_knot = np.zeros(len(x))
    (0.5 * (h_mid[:-1] + h_mid[1:]) * dx).cumsum(out=f_knot[1:])
    lo, hi = float(x[0]), float(x[-1])
    h = 0.5 * window
    n = len(s)
    q = np.empty(3 * n)  # [centre - reach, centre, centre + reach]
    centre = q[n : 2 * n]
    if hi - lo >= window:
        np.minimum(np.maximum(s, lo + h), hi - h, out=centre)
        reach = h
    else:  # too short to resolve a curve over the window: its two halves, divided by w / 2
        reach = 0.5 * (hi - lo)
        centre.fill(lo + reach)
    np.subtract(centre, reach, out=q[:n])
    np.add(centre, reach, out=q[2 * n :])
    # The segment of each query, clipped to [0, len(slope) - 1]: searching the inner knots only
    # gives exactly that (x is strictly increasing), in one call.
    i = x[1:-1].searchsorted(q, side="right")
    d = q - x[i]
    f = f_knot[i] + h_mid[i] * d + 0.5 * slope[i] * d * d
    return (f[2 * n :] - 2.0 * f[n : 2 * n] + f[:n]) / (reach * h) if reach > 0.0 else np.zeros(n)


def project(path: ReferencePath, x: float, y: float) -> Projection:
    """Foot point of (x, y) on the polyline (first and last segment extended as lines)."""
    d, seg = path.d, path.seg
    rel = np.array([x, y]) - path.xy[:-1]
    tau = np.add.reduce(rel * d, axis=1) / (seg * seg)  # = .sum(axis=1), without its Python wrapper
    # Clip to the segments, except that the first extends backwards and the last forwards.
    lo = tau.copy()
    np.maximum(tau[1:], 0.0, out=lo[1:])
    np.minimum(lo[:-1], 1.0, out=lo[:-1])
    gap = rel - lo[:, None] * d
    i = int(np.add.reduce(gap * gap, axis=1).argmin())
    dx, dy = float(d[i, 0]), float(d[i, 1])
    gx, gy = float(gap[i, 0]), float(gap[i, 1])
    length = float(seg[i])
    s = float(path.s[i]) + float(lo[i]) * length
    return Projection(s=s, lateral=(dx * gy - dy * gx) / length, heading=path.heading_at(s))


def target_at(forecast: Forecast, t: float) -> tuple[float, float, float, float]:
    """(x, y, vx, vy) of the target at time t: linear interpolation in the forecast, extrapolated
    along the first/last segment outside it; the velocity is that segment's."""
    ft = forecast.t
    i = int(ft.searchsorted(t)) - 1
    i = min(max(i, 0), len(ft) - 2)
    t0, t1 = float(ft[i]), float(ft[i + 1])
    (x0, y0), (x1, y1) = forecast.xy[i].tolist(), forecast.xy[i + 1].tolist()
    vx, vy = (x1 - x0) / (t1 - t0), (y1 - y0) / (t1 - t0)
    return x0 + (t - t0) * vx, y0 + (t - t0) * vy, vx, vy
