"""ATP's per-call prediction (paper Eq. 10-19) for fit="time", compiled.

ATP runs once per lidar frame on a handful of points: a cubic fit to 10 estimates, two 30-step
recursions, a second fit through 17 points, 21 evaluations. In numpy that was some forty calls on
arrays of 2-30 elements, each paying a cold dispatch path after the rest of a frame's work
(docs/latency.md): predict() took ~125 us hot, ~600-700 us cold (tests/bench_fastcore.py). As
`atp_predict`, one call that also does the template's checks of a clean history, it is ~10 us
hot and ~180 us cold, most of the cold time in LAPACK's solve and numba's call and return path.

The kernels are the numpy code they replaced (runtime/predictor/common.py's fit, turn and
recursions as ATP used them), operation by operation: the same elementwise expressions, sums in
numpy's pairwise order, running sums where numpy's cumsum ran, and the matrix and dot products
and the normal equations' solve through BLAS and LAPACK (numba calls the same OpenBLAS build as
numpy) rather than loops; on the equality tests' inputs the results are numpy's to the bit but
for arctan2 (below). Loops and a hand-written LU were faster (4 against 6 us hot, ~80 against
~110 us cold) but differ in the last bits, and the last bits decide ties: a fitted velocity
exactly reversed between two window points (a repeated position in a 3-point warm-up window, as
in a recorded lockstep run) is a heading step of exactly pi, which the unwrap rounds one way or
the other. The one known difference: numpy's float64 arctan2 is a SIMD routine on AVX-512
machines, numba's is libm's; they differ by an ulp in a few percent of calls (1e-14 in the
forecast), which only such a tie could turn into more (numpy alone gives either answer, by
machine).

Not compiled (runtime/predictor/atp.py keeps the numpy code for them): fit="y_of_x", orders above
`MAX_ORDER` (an SVD least-squares solve), and the inputs the kernels refuse. A Gram matrix that is
singular or not finite raises LinAlgError here (numpy's solve raised on the first and went to
lstsq; it went on with the second), and a non-finite J, anchor or forecast point is reported by
the status NON_FINITE (an overflow: numpy's path decides, as before, which points are lost).
"""

from __future__ import annotations

import math

import numpy as np

from runtime.jit import kernel
from runtime.predictor.common import _NORMAL_EQ_MAX_ORDER

# The orders the numpy fit solves by normal equations: higher ones take lstsq, which stays numpy.
MAX_ORDER = _NORMAL_EQ_MAX_ORDER

# Status of a kernel call.
OK = 0
NON_FINITE = 1  # J, an anchor or a forecast point is not finite
NOT_CLEAN = 2  # atp_predict: the history needs PredictorBase's cleaning, or a query time is not finite
REFUSED = 3  # not returned by the kernels: the caller's name for an exception they raised

# Layout of the integer configuration array (`config`).
_I_ORDER, _I_FINAL_ORDER, _I_N_P, _I_STRIDE, _I_MIRRORED, _I_ORIGIN_FIT, _I_CLIP, _I_SIZE = range(8)
# Layout of the float configuration array.
_F_DT, _F_UNIT2, _F_J_MIN, _F_J_MAX, _F_OMEGA_MAX, _F_SAME_STAMP, _F_SIZE = range(7)


def config(
    *,
    order: int,
    final_order: int,
    n_p: int,
    stride: int,
    cv_mirrored: bool,
    origin_fit: bool,
    clip_j: bool,
    dt: float,
    residual_unit_m: float,
    j_min: float,
    j_max: float,
    omega_max: float,
    same_stamp_s: float,
) -> tuple[np.ndarray, np.ndarray]:
    """ATP's parameters as the kernels take them: an int64 and a float64 array (two arguments
    rather than twelve: the dispatcher type-checks every argument of every call)."""
    icfg = np.zeros(_I_SIZE, dtype=np.int64)
    icfg[_I_ORDER], icfg[_I_FINAL_ORDER], icfg[_I_N_P], icfg[_I_STRIDE] = order, final_order, n_p, stride
    icfg[_I_MIRRORED], icfg[_I_ORIGIN_FIT], icfg[_I_CLIP] = cv_mirrored, origin_fit, clip_j
    fcfg = np.zeros(_F_SIZE)
    fcfg[_F_DT], fcfg[_F_J_MIN], fcfg[_F_J_MAX], fcfg[_F_OMEGA_MAX] = dt, j_min, j_max, omega_max
    fcfg[_F_UNIT2] = residual_unit_m**2  # Python's float power, as the numpy code's
    fcfg[_F_SAME_STAMP] = same_stamp_s  # an argument, not an imported constant: numba's cache
    # would not see it change
    return icfg, fcfg


@kernel
def _block_sum(a: np.ndarray, lo: int, n: int) -> float:
    """numpy's pairwise sum of a[lo:lo + n] for n <= 128: a plain loop below 8, else 8 accumulators."""
    if n < 8:
        res = 0.0
        for i in range(lo, lo + n):
            res += a[i]
        return res
    r = np.empty(8)
    for k in range(8):
        r[k] = a[lo + k]
    i = 8
    while i < n - n % 8:
        for k in range(8):
            r[k] += a[lo + i + k]
        i += 8
    res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]))
    while i < n:
        res += a[lo + i]
        i += 1
    return res


@kernel
def _half(n: int) -> int:
    """Where numpy's pairwise sum splits n > 128 values: about half, a multiple of 8."""
    h = n // 2
    return h - h % 8


@kernel
def _pairwise_sum(a: np.ndarray) -> float:
    """a.sum() in numpy's pairwise order (np.sum's result to the bit).

    numpy recurses on the halves above 128 values; numba cannot cache a recursive function
    (numba issue 6061: a segfault on load), so the halves are walked with an explicit stack.
    """
    f_lo = np.empty(64, np.int64)  # the segments being split, outermost first
    f_n = np.empty(64, np.int64)
    f_left = np.empty(64)  # a segment's left-half sum, once known
    f_has_left = np.zeros(64, np.bool_)
    top = 0
    f_lo[0], f_n[0] = 0, a.size
    while True:
        m = f_n[top]
        if m > 128:  # descend into the left half
            top += 1
            f_lo[top], f_n[top], f_has_left[top] = f_lo[top - 1], _half(m), False
            continue
        s = _block_sum(a, f_lo[top], m)
        top -= 1
        while top >= 0 and f_has_left[top]:  # a right half completes its segment: left + right
            s = f_left[top] + s
            top -= 1
        if top < 0:
            return s
        # a left half is done: keep its sum, descend into the right half
        f_left[top], f_has_left[top] = s, True
        h = _half(f_n[top])
        top += 1
        f_lo[top], f_n[top], f_has_left[top] = f_lo[top - 1] + h, f_n[top - 1] - h, False


@kernel
def _vander(s: np.ndarray, s0: float, scale: float, order: int) -> np.ndarray:
    """common.vander((s - s0) / scale, order): increasing powers by a running product."""
    v = np.empty((s.size, order + 1))
    for i in range(s.size):
        u = (s[i] - s0) / scale
        v[i, 0] = 1.0
        for k in range(1, order + 1):
            v[i, k] = v[i, k - 1] * u
    return v


@kernel
def _fit(s: np.ndarray, y: np.ndarray, order: int) -> tuple[np.ndarray, float, float, np.ndarray]:
    """common.fit_poly_vander(s, y, order, ascending=True) for orders <= MAX_ORDER, order already
    clipped: (coef (order + 1, 2), s0, scale, the Vandermonde matrix at s)."""
    lo, hi = s[0], s[s.size - 1]
    s0 = 0.5 * (lo + hi)
    a, b = hi - s0, s0 - lo
    scale = b if b > a else a  # Python's max(a, b)
    if not scale > 0.0:
        scale = 1.0
    v = _vander(s, s0, scale, order)
    vt = v.T
    return np.linalg.solve(vt @ v, vt @ y), s0, scale, v


@kernel
def _velocity_coef(coef: np.ndarray, scale: float) -> np.ndarray:
    """Poly.derivative's coefficients: k c_k / scale for the powers k - 1 of u, (order, 2)."""
    order = coef.shape[0] - 1
    dc = np.empty((order, 2))
    for k in range(1, order + 1):
        f = k / scale
        dc[k - 1, 0] = coef[k, 0] * f
        dc[k - 1, 1] = coef[k, 1] * f
    return dc


@kernel
def _window(
    tw: np.ndarray,
    pw: np.ndarray,
    inv_d: np.ndarray,
    h_sum: float,
    icfg: np.ndarray,
    fcfg: np.ndarray,
    clav: np.ndarray,
    cv: np.ndarray,
    anchors: np.ndarray,
) -> tuple[float, float, float, float, float, float, int]:
    """Eq. 10-18 on the window (tw, pw) of n >= 2 points: fills clav, cv and anchors (N_x + 1, 2)
    and returns (J, CLAV weight, CV weight, speed, heading, omega, status)."""
    n = tw.size
    order = max(0, min(icfg[_I_ORDER], n - 1))
    dt = fcfg[_F_DT]

    # Eq. 11: the window fit x(t), y(t); Eq. 12: J from its residuals, sqrt(h_sum + sum r^2 / d).
    coef, s0, scale, v = _fit(tw, pw, order)
    d = pw - v @ coef
    r2 = d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]
    j = math.sqrt(h_sum + np.dot(r2, inv_d[inv_d.size - n :]) / fcfg[_F_UNIT2])
    j_min, j_max = fcfg[_F_J_MIN], fcfg[_F_J_MAX]
    jc = j  # Eq. 18 (atp.blend_weights), clipped as Python's min(max(j, j_min), j_max)
    if icfg[_I_CLIP]:
        jc = j_min if j_min > jc else jc
        jc = j_max if j_max < jc else jc
    span = j_max - j_min
    w0, w1 = (j_max - jc) / span, (jc - j_min) / span

    # Eq. 13's v, theta, omega fitted on the window (common.turn_from_velocity).
    dc = _velocity_coef(coef, scale)
    vel = np.ascontiguousarray(v[:, :order]) @ dc
    speed = np.sqrt(vel[:, 0] * vel[:, 0] + vel[:, 1] * vel[:, 1])
    head = np.empty(n)
    for i in range(n):
        head[i] = math.atan2(vel[i, 1], vel[i, 0])
    # common.unwrap: the wrapped steps' running sum, then the first angle added.
    two_pi = 2.0 * np.pi
    h0 = prev = head[0]
    acc = 0.0
    for i in range(1, n):
        raw = head[i]
        step = raw - prev
        step -= two_pi * np.rint(step / two_pi)
        acc += step
        head[i] = acc + h0
        prev = raw
    sw = _pairwise_sum(speed)
    v_mean = sw / n
    if not sw > 1e-9 or n < 2:
        heading, omega = head[n - 1], 0.0
    else:
        tm = np.dot(speed, tw) / sw
        hm = np.dot(speed, head) / sw
        dtm = tw - tm
        wdt = speed * dtm
        stt = np.dot(wdt, dtm)
        omega = np.dot(wdt, head - hm) / stt if stt > 1e-12 else 0.0
        om_max = fcfg[_F_OMEGA_MAX]
        omega = -om_max if -om_max > omega else omega  # Python's min(max(omega, -om_max), om_max)
        omega = om_max if om_max < omega else omega
        heading = hm - omega * tm

    # Eq. 13-17: both recursions from k0 by forward Euler, kept every `stride` steps.
    n_p, stride = icfg[_I_N_P], icfg[_I_STRIDE]
    origin = pw[n - 1]
    if icfg[_I_ORIGIN_FIT]:
        origin = (_vander(np.zeros(1), s0, scale, order) @ coef)[0]
    # CV's velocity for step k -> k+1 (Eq. 14): the fit's at the mirrored past time k0 - k dt,
    # never older than the window start (atp.mirrored_times), or the newest one held.
    mirrored = icfg[_I_MIRRORED]
    t_cv = np.zeros(n_p if mirrored else 1)
    if mirrored:
        for k in range(n_p):
            tk = -dt * k
            t_cv[k] = tk if tk >= tw[0] else tw[0]
    vel_cv = _vander(t_cv, s0, scale, order - 1) @ dc
    om_dt, v_dt = omega * dt, v_mean * dt
    clav[0] = origin
    cv[0] = origin
    ax = ay = bx = by = 0.0  # the running sums of common.clav_recursion's and cv_recursion's cumsum
    for k in range(n_p):
        th = heading + om_dt * k
        ax += math.cos(th) * v_dt
        ay += math.sin(th) * v_dt
        kv = k if mirrored else 0
        bx += vel_cv[kv, 0] * dt
        by += vel_cv[kv, 1] * dt
        if (k + 1) % stride == 0:
            a = (k + 1) // stride
            clav[a, 0], clav[a, 1] = ax + origin[0], ay + origin[1]
            cv[a, 0], cv[a, 1] = bx + origin[0], by + origin[1]
    finite = math.isfinite(j)
    for a in range(anchors.shape[0]):
        for c in range(2):
            anchors[a, c] = w0 * clav[a, c] + w1 * cv[a, c]  # Eq. 18
            finite = finite and math.isfinite(anchors[a, c])
    return j, w0, w1, v_mean, heading, omega, OK if finite else NON_FINITE


@kernel
def atp_steps(
    tw: np.ndarray, pw: np.ndarray, inv_d: np.ndarray, h_sum: float, icfg: np.ndarray, fcfg: np.ndarray
) -> tuple[float, float, float, float, float, float, np.ndarray, np.ndarray, np.ndarray, int]:
    """Eq. 10-18 on the window: (J, CLAV weight, CV weight, speed, heading, omega, CLAV anchors,
    CV anchors, blended anchors, status). For ATP.steps (tests, plots); ATP.predict runs
    `atp_forecast`: the same steps, then the final fit."""
    n_a = icfg[_I_N_P] // icfg[_I_STRIDE] + 1
    clav, cv, anchors = np.empty((n_a, 2)), np.empty((n_a, 2)), np.empty((n_a, 2))
    j, w0, w1, speed, heading, omega, status = _window(tw, pw, inv_d, h_sum, icfg, fcfg, clav, cv, anchors)
    return j, w0, w1, speed, heading, omega, clav, cv, anchors, status


@kernel
def atp_forecast(
    tw: np.ndarray,
    pw: np.ndarray,
    qr: np.ndarray,
    inv_d: np.ndarray,
    h_sum: float,
    icfg: np.ndarray,
    fcfg: np.ndarray,
) -> tuple[np.ndarray, float, float, float, int]:
    """One ATP call (Eq. 10-19) on the window (tw, pw) of clean estimates (times relative to the
    newest, increasing; positions finite; C-contiguous): (positions (Q, 2) at the times qr, J,
    CLAV weight, CV weight, status). `inv_d` is Eq. 12's 1/d for a full window, newest last;
    `h_sum` H sum(1/d) for this window's length."""
    n = tw.size
    n_a = icfg[_I_N_P] // icfg[_I_STRIDE] + 1
    clav, cv = np.empty((n_a, 2)), np.empty((n_a, 2))
    # Eq. 19's points: the window, then the anchors (0 s upwards), so the times stay sorted.
    t_all = np.empty(n + n_a)
    p_all = np.empty((n + n_a, 2))
    t_all[:n] = tw
    p_all[:n] = pw
    j, w0, w1, _, _, _, status = _window(tw, pw, inv_d, h_sum, icfg, fcfg, clav, cv, p_all[n:])
    if status != OK:
        return np.empty((qr.size, 2)), j, w0, w1, status
    dt, stride = fcfg[_F_DT], icfg[_I_STRIDE]
    for a in range(n_a):
        t_all[n + a] = (a * stride) * dt  # ATP._anchor_t: the anchor's step index times dt
    order = max(0, min(icfg[_I_FINAL_ORDER], n + n_a - 1))
    coef, s0, scale, _ = _fit(t_all, p_all, order)
    out = _vander(qr, s0, scale, order) @ coef
    for i in range(qr.size):
        if not (math.isfinite(out[i, 0]) and math.isfinite(out[i, 1])):
            status = NON_FINITE
    return out, j, w0, w1, status


@kernel
def atp_predict(
    t: np.ndarray,
    xy: np.ndarray,
    q: np.ndarray,
    inv_d: np.ndarray,
    h_sums: np.ndarray,
    icfg: np.ndarray,
    fcfg: np.ndarray,
) -> tuple[np.ndarray, float, float, float, int, int]:
    """ATP.predict's common case in one call: a history (t, xy) that PredictorBase's cleaning
    would leave as it is (at least 2 rows, all finite, stamps increasing by more than
    SAME_STAMP_S) and finite query times q (absolute). Returns (positions (Q, 2), J, CLAV weight,
    CV weight, window length, status); NOT_CLEAN: nothing computed, the template must run.

    The template's numpy checks and relative times cost as much as ATP itself when cold; here
    they are loops over the arrays, and the results are the template's (the same subtractions)."""
    n_all = t.size
    if n_all < 2 or xy.shape[0] != n_all or xy.shape[1] != 2:
        return np.empty((0, 2)), math.nan, math.nan, math.nan, 0, NOT_CLEAN
    min_step = fcfg[_F_SAME_STAMP]
    for i in range(n_all):
        if not (math.isfinite(t[i]) and math.isfinite(xy[i, 0]) and math.isfinite(xy[i, 1])):
            return np.empty((0, 2)), math.nan, math.nan, math.nan, 0, NOT_CLEAN
        if i > 0 and not t[i] - t[i - 1] > min_step:
            return np.empty((0, 2)), math.nan, math.nan, math.nan, 0, NOT_CLEAN
    for i in range(q.size):
        if not math.isfinite(q[i]):
            return np.empty((0, 2)), math.nan, math.nan, math.nan, 0, NOT_CLEAN
    t0 = t[n_all - 1]
    n = min(n_all, inv_d.size)
    tw = t[n_all - n :] - t0  # the template's t - t0, for the window only
    out, j, w0, w1, status = atp_forecast(tw, xy[n_all - n :], q - t0, inv_d, h_sums[n], icfg, fcfg)
    return out, j, w0, w1, n, status


_compiled = False


def compile_kernels() -> None:
    """Compile (or load from numba's cache) the kernels for the argument types ATP passes, once
    per process: ATP calls this when constructed, so that no frame waits for the compiler.

    Then atp_predict stops compiling: it takes the caller's arrays as they come, and one of
    another type (int, read-only, strided) must not stall a frame on the compiler; it raises
    TypeError instead, and ATP.predict hands such a history to the template."""
    global _compiled
    if _compiled:
        return
    icfg, fcfg = config(
        order=2, final_order=2, n_p=2, stride=1, cv_mirrored=True, origin_fit=False, clip_j=True,
        dt=0.1, residual_unit_m=0.01, j_min=1.0, j_max=2.0, omega_max=1.0, same_stamp_s=1e-9,
    )  # fmt: skip
    tw = np.array([-0.2, -0.1, 0.0])
    pw = np.array([[0.0, 0.0], [0.1, 0.0], [0.2, 0.1]])
    inv_d = np.ones(3)
    atp_steps(tw, pw, inv_d, 3.0, icfg, fcfg)
    atp_forecast(tw, pw, np.zeros(2), inv_d, 3.0, icfg, fcfg)
    atp_predict(tw, pw, np.zeros(2), inv_d, np.ones(4), icfg, fcfg)
    if JIT:
        atp_predict.disable_compile()
    _compiled = True


# False under NUMBA_DISABLE_JIT: the kernels are plain Python, which would run on any input.
JIT = hasattr(atp_predict, "disable_compile")
