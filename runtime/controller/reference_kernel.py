"""Compiled cores of the reference path (runtime.controller.reference), run every control step.

The controllers turn each forecast into a path, project the vehicle on it and read the target's
position and velocity from it, on 10-30 points. In numpy that was ~40 small-array calls a step,
each paying the cold interpreter and dispatch path after the 50-100 ms between ticks
(docs/latency.md); compiled they are a few loops over the points.

The arithmetic is that of the numpy code it replaced, operation for operation (the same sums in
the same order, numpy's `interp` and `searchsorted` rules, NaN propagated where np.minimum /
np.maximum / argmin propagated it), so the paths, foot points and commands are unchanged.
"""

from __future__ import annotations

import math

import numpy as np

from runtime.jit import kernel

# Points closer than this to their predecessor carry no direction (a hovering target's jitter).
MIN_SEGMENT_M = 1e-3
_TWO_PI = 2.0 * math.pi


@kernel
def _lt(a: float, b: float) -> bool:
    """numpy's sort order: NaN after every number (searchsorted's comparison)."""
    return a < b or (b != b and a == a)


@kernel
def searchsorted_right(a: np.ndarray, q: float) -> int:
    """np.searchsorted(a, q, side="right") on sorted a: the first index whose value is above q."""
    lo, hi = 0, len(a)
    while lo < hi:
        mid = (lo + hi) >> 1
        if _lt(q, a[mid]):
            hi = mid
        else:
            lo = mid + 1
    return lo


@kernel
def searchsorted_left(a: np.ndarray, q: float) -> int:
    """np.searchsorted(a, q, side="left") on sorted a: the first index whose value is not below q."""
    lo, hi = 0, len(a)
    while lo < hi:
        mid = (lo + hi) >> 1
        if _lt(a[mid], q):
            lo = mid + 1
        else:
            hi = mid
    return lo


@kernel
def interp(x: float, xp: np.ndarray, fp: np.ndarray) -> float:
    """np.interp(x, xp, fp) for one x (numpy's formula and its NaN fallbacks, ends held)."""
    n = len(xp)
    if x != x:
        return x
    if _lt(x, xp[0]):
        return fp[0]
    if _lt(xp[n - 1], x):
        return fp[n - 1]
    j = searchsorted_right(xp, x) - 1  # xp[j] <= x < xp[j + 1], or j = n - 1 at the last point
    if j >= n - 1:
        return fp[n - 1]
    if xp[j] == x:
        return fp[j]
    slope = (fp[j + 1] - fp[j]) / (xp[j + 1] - xp[j])
    res = slope * (x - xp[j]) + fp[j]
    if res != res:
        res = slope * (x - xp[j + 1]) + fp[j + 1]
        if res != res and fp[j] == fp[j + 1]:
            res = fp[j]
    return res


@kernel
def clip(v: float, lo: float, hi: float) -> float:
    """np.minimum(np.maximum(v, lo), hi): NaN stays NaN."""
    if v != v:
        return v
    return min(max(v, lo), hi)


@kernel
def forecast_check(t: np.ndarray, xy: np.ndarray) -> int:
    """0: finite and increasing times; 1: NaN or inf (also a sum that overflows); 2: times not
    increasing. The sums are taken in index order (numpy's were pairwise over more than 8 values:
    only a sum of values near 1e308 could tell the two apart)."""
    total_t = 0.0
    for v in t:
        total_t += v
    total_xy = 0.0
    for i in range(xy.shape[0]):
        for j in range(xy.shape[1]):
            total_xy += xy[i, j]
    if not math.isfinite(total_t + total_xy):
        return 1
    for i in range(1, len(t)):
        if not t[i] > t[i - 1]:
            return 2
    return 0


@kernel
def path_geometry(
    xy_in: np.ndarray, max_curvature: float, window: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(xy, s, d, seg, s_mid, heading, curvature) of `reference.build_path` (see its doc); the
    returned xy has fewer than 2 rows when no two points are MIN_SEGMENT_M apart."""
    xy = xy_in
    k = xy.shape[0]
    seg = np.empty(k - 1)
    small, nan = False, False
    for i in range(k - 1):
        seg[i] = math.hypot(xy[i + 1, 0] - xy[i, 0], xy[i + 1, 1] - xy[i, 1])
        if seg[i] != seg[i]:
            nan = True  # np.min was NaN then, and NaN <= MIN_SEGMENT_M is False: nothing dropped
        elif seg[i] <= MIN_SEGMENT_M:
            small = True
    if small and not nan:
        # Rare (a hovering or stopping target): drop the points that do not move away from their
        # predecessor, so that every segment has a direction.
        kept = 1
        for i in range(k - 1):
            if seg[i] > MIN_SEGMENT_M:
                kept += 1
        xy = np.empty((kept, 2))
        xy[0] = xy_in[0]
        m = 1
        for i in range(k - 1):
            if seg[i] > MIN_SEGMENT_M:
                xy[m] = xy_in[i + 1]
                m += 1
        k = kept
        seg = np.empty(max(k - 1, 0))
        for i in range(k - 1):
            seg[i] = math.hypot(xy[i + 1, 0] - xy[i, 0], xy[i + 1, 1] - xy[i, 1])
    nseg = max(k - 1, 0)
    d = np.empty((nseg, 2))
    s = np.zeros(max(k, 1))
    s_mid = np.empty(nseg)
    heading = np.empty(nseg)
    kappa = np.zeros(max(k, 1))
    if k < 2:
        return xy, s, d, seg, s_mid, heading, kappa
    acc = 0.0
    for i in range(nseg):
        d[i, 0] = xy[i + 1, 0] - xy[i, 0]
        d[i, 1] = xy[i + 1, 1] - xy[i, 1]
        acc += seg[i]
        s[i + 1] = acc
        s_mid[i] = s[i] + 0.5 * seg[i]
    raw0 = math.atan2(d[0, 1], d[0, 0])
    heading[0] = raw0
    if k > 2:
        turn = np.empty(nseg - 1)
        prev = raw0
        acc = 0.0
        for i in range(nseg - 1):
            raw = math.atan2(d[i + 1, 1], d[i + 1, 0])
            # The wrapped heading step: np.remainder is Python's float modulo (fmod, sign of 2 pi).
            turn[i] = ((raw - prev + math.pi) % _TWO_PI) - math.pi
            prev = raw
            acc += turn[i]
            heading[i + 1] = acc + raw0
        if window > 0.0:
            _windowed_curvature(s, s_mid, heading, window, kappa)
            for i in range(k):
                kappa[i] = clip(kappa[i], -max_curvature, max_curvature)
        else:
            for i in range(nseg - 1):
                k_mid = turn[i] / (0.5 * (seg[i] + seg[i + 1]))
                kappa[i + 1] = clip(k_mid, -max_curvature, max_curvature)
            kappa[0], kappa[k - 1] = kappa[1], kappa[k - 2]
    return xy, s, d, seg, s_mid, heading, kappa


@kernel
def _windowed_curvature(
    s: np.ndarray, s_mid: np.ndarray, heading: np.ndarray, window: float, out: np.ndarray
) -> None:
    """Curvature from the mean heading over the halves of a window (see `build_path`).

    H(s) is the heading, linear between the segment mid-points; F its integral. The mean heading
    over [c, c + h] minus that over [c - h, c], divided by h, is (F(c+h) - 2 F(c) + F(c-h)) / h^2:
    exact where H is linear (a circle), and an average of the segments' noisy headings elsewhere.
    """
    x, h_mid = s_mid, heading
    m = len(x)
    slope = np.empty(m - 1)
    f_knot = np.zeros(m)
    acc = 0.0
    for i in range(m - 1):
        dx = x[i + 1] - x[i]
        slope[i] = (h_mid[i + 1] - h_mid[i]) / dx
        acc += 0.5 * (h_mid[i] + h_mid[i + 1]) * dx
        f_knot[i + 1] = acc
    lo, hi = x[0], x[m - 1]
    h = 0.5 * window
    wide = hi - lo >= window
    reach = h if wide else 0.5 * (hi - lo)  # too short for the window: its two halves
    if not reach > 0.0:
        out[:] = 0.0
        return
    inner = x[1 : m - 1]
    for n in range(len(s)):
        centre = clip(s[n], lo + h, hi - h) if wide else lo + reach
        f_lo = _heading_integral(centre - reach, inner, x, f_knot, h_mid, slope)
        f_c = _heading_integral(centre, inner, x, f_knot, h_mid, slope)
        f_hi = _heading_integral(centre + reach, inner, x, f_knot, h_mid, slope)
        out[n] = (f_hi - 2.0 * f_c + f_lo) / (reach * h)


@kernel
def _heading_integral(
    q: float, inner: np.ndarray, x: np.ndarray, f_knot: np.ndarray, h_mid: np.ndarray, slope: np.ndarray
) -> float:
    """F(q), the integral of the piecewise-linear heading (see `_windowed_curvature`)."""
    # The segment of q, clipped to [0, len(slope) - 1]: searching the inner knots only gives
    # exactly that (x is strictly increasing).
    i = searchsorted_right(inner, q)
    dq = q - x[i]
    return f_knot[i] + h_mid[i] * dq + 0.5 * slope[i] * dq * dq


@kernel
def heading_at(
    s: float, path_s: np.ndarray, s_mid: np.ndarray, heading: np.ndarray, curvature: np.ndarray
) -> float:
    """`ReferencePath.heading_at` (see its doc)."""
    first, last = s_mid[0], s_mid[len(s_mid) - 1]
    if s < first:
        return heading[0] + curvature[0] * (max(s, 0.0) - first)
    if s > last:
        end = path_s[len(path_s) - 1]
        return heading[len(heading) - 1] + curvature[len(curvature) - 1] * (min(s, end) - last)
    return interp(s, s_mid, heading)


@kernel
def foot_point(
    x: float,
    y: float,
    xy: np.ndarray,
    path_s: np.ndarray,
    d: np.ndarray,
    seg: np.ndarray,
    s_mid: np.ndarray,
    heading: np.ndarray,
    curvature: np.ndarray,
) -> tuple[float, float, float]:
    """(s, lateral, heading) of `reference.project` (see its doc)."""
    nseg = len(seg)
    best, best_d2, best_lo = 0, np.inf, 0.0
    found_nan = False
    for i in range(nseg):
        rx, ry = x - xy[i, 0], y - xy[i, 1]
        tau = (rx * d[i, 0] + ry * d[i, 1]) / (seg[i] * seg[i])
        # Clipped to the segment, except that the first extends backwards and the last forwards.
        lo = tau
        if i > 0:
            lo = tau if tau != tau else max(tau, 0.0)
        if i < nseg - 1:
            lo = lo if lo != lo else min(lo, 1.0)
        gx, gy = rx - lo * d[i, 0], ry - lo * d[i, 1]
        d2 = gx * gx + gy * gy
        if found_nan:
            continue
        if d2 != d2:  # argmin returns the first NaN
            best, best_lo, found_nan = i, lo, True
        elif d2 < best_d2 or i == 0:
            best, best_d2, best_lo = i, d2, lo
    i = best
    rx, ry = x - xy[i, 0], y - xy[i, 1]
    gx, gy = rx - best_lo * d[i, 0], ry - best_lo * d[i, 1]
    length = seg[i]
    s = path_s[i] + best_lo * length
    lateral = (d[i, 0] * gy - d[i, 1] * gx) / length
    return s, lateral, heading_at(s, path_s, s_mid, heading, curvature)


@kernel
def target_state(ft: np.ndarray, fxy: np.ndarray, t: float) -> tuple[float, float, float, float]:
    """(x, y, vx, vy) of `reference.target_at` (see its doc)."""
    i = searchsorted_left(ft, t) - 1
    i = min(max(i, 0), len(ft) - 2)
    t0, t1 = ft[i], ft[i + 1]
    x0, y0, x1, y1 = fxy[i, 0], fxy[i, 1], fxy[i + 1, 0], fxy[i + 1, 1]
    if t1 - t0 == 0.0:  # as Python's float division did (the numpy error model would give inf)
        raise ZeroDivisionError("float division by zero")
    vx, vy = (x1 - x0) / (t1 - t0), (y1 - y0) / (t1 - t0)
    return x0 + (t - t0) * vx, y0 + (t - t0) * vy, vx, vy


_loaded = False


def load_kernels() -> None:
    """Compile or load (numba's cache) every kernel of this module, once per process: called by
    the constructors of the cores that use them, so that no control step waits for a compile."""
    global _loaded
    if _loaded:
        return
    t = np.array([0.0, 0.1, 0.2, 0.3])
    xy = np.array([[0.0, 0.0], [0.1, 0.0], [0.2, 0.01], [0.2, 0.01]])
    forecast_check(t, xy)
    target_state(t, xy, 0.05)
    for window in (0.0, 0.5):
        p = path_geometry(xy, 1.0, window)
        foot_point(0.05, 0.01, p[0], p[1], p[2], p[3], p[4], p[5], p[6])
        heading_at(0.05, p[1], p[4], p[5], p[6])
    _loaded = True
