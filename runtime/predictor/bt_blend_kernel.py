"""The backtest blend's per-call forecast (runtime/predictor/ours.py), compiled.

In numpy one call of the shipped bank is some sixty array operations on ~160 small fits: 1.4 ms
hot, after a frame's other work (docs/latency.md), which the pipeline's 2 ms budget cannot carry.
Here it is one call of loops over the members, the backtest origins and their windows (0.18 ms),
and with the memo (`btb_forecast`'s memo_* arguments: the previous call's states, reused where a
window's estimates are unchanged) the tracker's sliding history costs 0.05 ms a frame.

The kernel is the numpy code's arithmetic, not its evaluation order: sums run left to right
(numpy's are pairwise), each fit's normal equations are solved by a Cholesky factorisation written
out (numpy's LAPACK solve pivots), a small heading step is an atan series rather than the
difference of two arctan2 (`_turn`), and a memoised state was fitted in the previous call's
relative times; so results agree with the numpy path to rounding (tests/test_bt_blend_kernel.py),
not to the bit. That numpy path stays for what the kernel refuses: a normal matrix that is not
positive definite (numpy raises or solves it) and anything non-finite.
"""

from __future__ import annotations

import math

import numpy as np

from runtime.jit import kernel

OK = 0
REFUSED = 1  # a fit's normal matrix is not positive definite, or a value is not finite
NO_BACKTEST = 2  # no backtest pair yet: the members blended with equal weights
NOT_CLEAN = 3  # btb_predict: the history or the query needs the template's cleaning and checks

KIND_CV, KIND_CT = 0, 1
COMBINE_MIN_VARIANCE, COMBINE_INVERSE_MSE = 0, 1

# Layout of the integer and float configuration arrays (`config`).
_I_N_BACKTEST, _I_STRIDE, _I_COMBINE, _I_HALF_LIFE, _I_MIN_WINDOW, _I_SIZE = range(6)
_F_OMEGA_MAX, _F_HALF_LIFE, _F_FLOOR2, _F_POWER, _F_SHRINK, _F_SIZE = range(6)


def config(
    *,
    n_backtest: int,
    stride: int,
    min_window: int,
    combine: str,
    half_life_s: float | None,
    omega_max: float,
    floor_m: float,
    power: float,
    correlation_shrink: float,
) -> tuple[np.ndarray, np.ndarray]:
    """The blend's scalar parameters as the kernel takes them: an int64 and a float64 array."""
    icfg = np.zeros(_I_SIZE, dtype=np.int64)
    icfg[_I_N_BACKTEST], icfg[_I_STRIDE], icfg[_I_MIN_WINDOW] = n_backtest, stride, min_window
    icfg[_I_COMBINE] = COMBINE_MIN_VARIANCE if combine == "min_variance" else COMBINE_INVERSE_MSE
    icfg[_I_HALF_LIFE] = half_life_s is not None
    fcfg = np.zeros(_F_SIZE)
    fcfg[_F_OMEGA_MAX], fcfg[_F_FLOOR2], fcfg[_F_POWER] = omega_max, floor_m**2, power
    fcfg[_F_HALF_LIFE] = 1.0 if half_life_s is None else half_life_s
    fcfg[_F_SHRINK] = correlation_shrink
    return icfg, fcfg


def spec(
    kinds: np.ndarray, windows: np.ndarray, orders: np.ndarray, lags: np.ndarray, icfg: np.ndarray,
    fcfg: np.ndarray, same_stamp_s: float,
) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """btb_predict's constant arguments in two arrays (a compiled call's cold cost grows with
    its array arguments, docs/latency.md): ints [icfg | kinds | windows | orders], floats
    [fcfg | same_stamp_s | lags]."""
    ispec = np.concatenate((icfg, kinds, windows, orders)).astype(np.int64)
    fspec = np.concatenate((fcfg, np.array([same_stamp_s]), lags)).astype(np.float64)
    return ispec, fspec


@kernel
def _fit(
    tr: np.ndarray, xy: np.ndarray, o: int, window: int, order: int, coef: np.ndarray, a: np.ndarray,
    b: np.ndarray, pw: np.ndarray,
) -> float:  # fmt: skip
    """Least-squares x(u), y(u) of the given order on the `window` estimates ending at index o,
    u = (t - t_o) / span in [-1, 0]; coef (order+1, 2) is filled (a, b, pw: scratch of at least
    (order+1)^2, (order+1) x 2 and 2 (order+1)). Returns span, or -1.0 when the normal matrix is not
    positive definite."""
    k1 = order + 1
    lo = o - window + 1
    span = max(tr[o] - tr[lo], 1e-6)
    a[:k1, :k1] = 0.0
    b[:k1] = 0.0
    inv = 1.0 / span
    for i in range(lo, o + 1):
        u = (tr[i] - tr[o]) * inv
        pw[0] = 1.0
        for j in range(1, 2 * k1 - 1):
            pw[j] = pw[j - 1] * u
        for r in range(k1):
            b[r, 0] += pw[r] * xy[i, 0]
            b[r, 1] += pw[r] * xy[i, 1]
            for c in range(r + 1):
                a[r, c] += pw[r + c]
    # Cholesky, lower triangle in place: the normal matrix of a polynomial fit is symmetric.
    for c in range(k1):
        d = a[c, c]
        for m in range(c):
            d -= a[c, m] * a[c, m]
        if not d > 1e-300:
            return -1.0
        d = math.sqrt(d)
        a[c, c] = d
        for r in range(c + 1, k1):
            s = a[r, c]
            for m in range(c):
                s -= a[r, m] * a[c, m]
            a[r, c] = s / d
    for col in range(2):
        for r in range(k1):  # L z = b
            s = b[r, col]
            for m in range(r):
                s -= a[r, m] * coef[m, col]
            coef[r, col] = s / a[r, r]
        for r in range(k1 - 1, -1, -1):  # L' c = z
            s = coef[r, col]
            for m in range(r + 1, k1):
                s -= a[m, r] * coef[m, col]
            coef[r, col] = s / a[r, r]
    return span


@kernel
def _turn(px: float, py: float, vx: float, vy: float) -> float:
    """The heading step from velocity (px, py) to (vx, vy), in (-pi, pi]: the numpy path's
    wrapped difference of two arctan2.

    A fitted velocity turns by a few milliradians from one window point to the next, where
    atan(cross / dot) is its odd series to a few ulps for ten times less than two atan2 calls
    (the bank's turn members evaluate some 3000 headings a call). Larger steps, and a zero
    velocity (whose arctan2 is 0, not the direction of its neighbours), take the two atan2.
    """
    cross = px * vy - py * vx
    dot = px * vx + py * vy
    if dot > 0.0 and abs(cross) < 0.1 * dot:
        x = cross / dot
        x2 = x * x
        # atan x = x - x^3/3 + ... - x^15/15 + x^17/17: the next term is below 1e-18 x for |x| < 0.1
        s = 1.0 / 17.0
        for k in (15.0, 13.0, 11.0, 9.0, 7.0, 5.0, 3.0):
            s = 1.0 / k - x2 * s
        return x * (1.0 - x2 * s)
    d = math.atan2(vy, vx) - math.atan2(py, px)
    return d - 2.0 * math.pi * np.rint(d / (2.0 * math.pi))


@kernel
def _ct_state(
    tr: np.ndarray, o: int, window: int, coef: np.ndarray, span: float, omega_max: float, out: np.ndarray,
    work: np.ndarray,
) -> None:  # fmt: skip
    """[x, y, heading, speed, omega] at origin o from its fit (ours.ct_state, one origin); work:
    scratch of at least 3 window + 2 order."""
    k = coef.shape[0] - 1
    lo = o - window + 1
    speed = work[:window]
    head = work[window : 2 * window]
    tt = work[2 * window : 3 * window]
    dcx = work[3 * window : 3 * window + k]  # p'(u) = sum_j j c_j u^(j-1) / span
    dcy = work[3 * window + k : 3 * window + 2 * k]
    for j in range(1, k + 1):
        dcx[j - 1] = j * coef[j, 0] / span
        dcy[j - 1] = j * coef[j, 1] / span
    px = py = 0.0
    for i in range(window):
        u = (tr[lo + i] - tr[o]) / span
        vx = dcx[k - 1]  # Horner
        vy = dcy[k - 1]
        for j in range(k - 2, -1, -1):
            vx = vx * u + dcx[j]
            vy = vy * u + dcy[j]
        speed[i] = math.sqrt(vx * vx + vy * vy)
        if i == 0:
            head[0] = math.atan2(vy, vx)
        else:
            head[i] = head[i - 1] + _turn(px, py, vx, vy)
        px, py = vx, vy
        tt[i] = u * span
    sw = 0.0
    st = 0.0
    sh = 0.0
    for i in range(window):
        sw += speed[i]
        st += speed[i] * tt[i]
        sh += speed[i] * head[i]
    sw = max(sw, 1e-12)
    tm = st / sw
    hm = sh / sw
    stt = 0.0
    sth = 0.0
    for i in range(window):
        dt = tt[i] - tm
        stt += speed[i] * dt * dt
        sth += speed[i] * dt * (head[i] - hm)
    omega = sth / max(stt, 1e-12) if stt > 1e-12 else 0.0
    omega = min(max(omega, -omega_max), omega_max)
    out[0] = coef[0, 0]
    out[1] = coef[0, 1]
    out[2] = hm - omega * tm
    out[3] = sw / window
    out[4] = omega


@kernel
def _extrapolate(state: np.ndarray, is_ct: bool, tau: float) -> tuple[float, float]:
    """A member's position tau after its origin: p + v tau (cv), or the constant turn's chord
    form (ct: no 1/omega singularity)."""
    if not is_ct:
        return state[0] + tau * state[2], state[1] + tau * state[3]
    half = 0.5 * state[4] * tau
    sinc = math.sin(half) / half if half != 0.0 else 1.0
    chord = state[3] * tau * sinc
    ang = state[2] + half
    return state[0] + chord * math.cos(ang), state[1] + chord * math.sin(ang)


@kernel
def _solve_ones(g: np.ndarray) -> np.ndarray:
    """g a = 1 by Gaussian elimination with partial pivoting (g is m x m, small); NaN if singular."""
    m = g.shape[0]
    a = g.copy()
    x = np.ones(m)
    for c in range(m):
        p = c
        for r in range(c + 1, m):
            if abs(a[r, c]) > abs(a[p, c]):
                p = r
        if a[p, c] == 0.0:
            x[:] = np.nan
            return x
        if p != c:
            for j in range(m):
                a[c, j], a[p, j] = a[p, j], a[c, j]
            x[c], x[p] = x[p], x[c]
        for r in range(c + 1, m):
            f = a[r, c] / a[c, c]
            for j in range(c, m):
                a[r, j] -= f * a[c, j]
            x[r] -= f * x[c]
    for r in range(m - 1, -1, -1):
        s = x[r]
        for j in range(r + 1, m):
            s -= a[r, j] * x[j]
        x[r] = s / a[r, r]
    return x


@kernel
def _combine(gram: np.ndarray, icfg: np.ndarray, fcfg: np.ndarray) -> np.ndarray:
    """Weights (M,) from one lag's error Gram matrix (M, M): ours.BacktestBlend._combine."""
    m = gram.shape[0]
    floor2 = fcfg[_F_FLOOR2]
    w = np.empty(m)
    if icfg[_I_COMBINE] == COMBINE_INVERSE_MSE:
        for i in range(m):
            w[i] = (gram[i, i] + floor2) ** -fcfg[_F_POWER]
        return w / w.sum()
    shrink = fcfg[_F_SHRINK]
    g = (1.0 - shrink) * gram
    for i in range(m):
        g[i, i] += shrink * gram[i, i] + floor2
    a = _solve_ones(g)
    total = 0.0
    for i in range(m):
        a[i] = max(a[i], 0.0)  # NaN (singular) becomes 0: then equal weights below
        total += a[i]
    if total > 0.0:
        return a / total
    w[:] = 1.0 / m
    return w


@kernel
def _shift(tr: np.ndarray, xy: np.ndarray, memo_tr: np.ndarray, memo_xy: np.ndarray) -> tuple[int, int]:
    """Where this history's oldest estimates sit in the previous call's: (s, m) with
    xy[:m] == memo_xy[s:s + m] exactly and the same stamps (relative times differ by one constant,
    the newest estimate's advance, to 1 ns), m the whole rest of the previous history; (-1, 0)
    when there is no such overlap (another track, a reset, a revised estimate)."""
    n, k = tr.size, memo_tr.size
    for s in range(k):
        if xy[0, 0] != memo_xy[s, 0] or xy[0, 1] != memo_xy[s, 1]:
            continue
        m = min(n, k - s)
        d0 = memo_tr[s] - tr[0]
        same = True
        for i in range(m):
            if (
                xy[i, 0] != memo_xy[s + i, 0]
                or xy[i, 1] != memo_xy[s + i, 1]
                or abs(memo_tr[s + i] - tr[i] - d0) > 1e-9
            ):
                same = False
                break
        if same:
            return s, m
    return -1, 0


@kernel
def btb_forecast(
    tr: np.ndarray,
    xy: np.ndarray,
    qr: np.ndarray,
    kinds: np.ndarray,
    windows: np.ndarray,
    orders: np.ndarray,
    lags: np.ndarray,
    icfg: np.ndarray,
    fcfg: np.ndarray,
    memo_tr: np.ndarray,
    memo_xy: np.ndarray,
    memo_state: np.ndarray,
    memo_win: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, int, int, np.ndarray, np.ndarray]:
    """The blend's forecast at the query offsets qr, on clean estimates (times tr relative to the
    newest, increasing). Returns (forecast (Q, 2), the members' weights at the last query (M,),
    the lags with a backtest, status, the members' states (M, n, 5) and windows (M, n) by origin);
    with NO_BACKTEST the members are blended equally, with REFUSED nothing is meaningful.

    memo_*: the previous call's history and states (`_shift`); a state whose whole window is
    unchanged since is taken from there instead of fitted again. Fed back each call, they turn the
    ~160 fits of a call into the few at the new estimates."""
    n = tr.size
    n_models = kinds.size
    n_lags = lags.size
    q = qr.size
    longest = windows.max()
    dt = float(np.median(np.diff(tr))) if n > 1 else 0.1
    lag_pts = math.ceil(lags.max() / max(dt, 1e-3)) + 1
    n_bt, stride = icfg[_I_N_BACKTEST], icfg[_I_STRIDE]
    cap = max(min(n, icfg[_I_MIN_WINDOW]), n - (stride * n_bt + lag_pts))
    need = min(longest, n, cap) - 1

    # Backtest pairs, lag-major as in the numpy code: the target is one of the newest estimates,
    # the origin the latest estimate at least `lag` older than it.
    pair_lag = np.empty(n_lags * n_bt, np.int64)
    pair_tgt = np.empty(n_lags * n_bt, np.int64)
    pair_org = np.empty(n_lags * n_bt, np.int64)
    nb = 0
    for li in range(n_lags):
        for b in range(n_bt):
            tgt = (n - 1) - stride * b
            if tgt <= need:
                continue
            org = np.searchsorted(tr, tr[tgt] - lags[li], side="right") - 1
            if org >= need:
                pair_lag[nb], pair_tgt[nb], pair_org[nb] = li, tgt, org
                nb += 1

    # Every member at the newest estimate (the forecast) and at each backtest origin.
    now = np.empty((n_models, q, 2))
    bt = np.empty((nb, n_models, 2))
    states = np.empty((n_models, n, 5))
    wins = np.zeros((n_models, n), np.int64)  # the window each state was fitted on; 0: none
    shift, n_same = _shift(tr, xy, memo_tr, memo_xy)
    coef = np.empty((5, 2))
    fit_a = np.empty((5, 5))  # scratch of the fits and turn states
    fit_b = np.empty((5, 2))
    fit_pw = np.empty(10)
    work = np.empty(3 * longest + 8)
    for mi in range(n_models):
        window = min(windows[mi], n, cap)
        order = min(orders[mi], window - 1)
        is_ct = kinds[mi] == KIND_CT and order >= 2
        c = coef[: order + 1]
        for b in range(-1, nb):
            o = n - 1 if b < 0 else pair_org[b]
            state = states[mi, o]
            if wins[mi, o] != window:  # not yet this call
                if shift >= 0 and o < n_same and memo_win[mi, o + shift] == window:
                    state[:] = memo_state[mi, o + shift]  # its window's estimates are unchanged
                else:
                    span = _fit(tr, xy, o, window, order, c, fit_a, fit_b, fit_pw)
                    if span < 0.0:
                        return now[0], np.zeros(n_models), 0, REFUSED, states, wins
                    if is_ct:
                        _ct_state(tr, o, window, c, span, fcfg[_F_OMEGA_MAX], state, work)
                    else:
                        state[0], state[1] = c[0, 0], c[0, 1]
                        state[2], state[3] = c[1, 0] / span, c[1, 1] / span
                wins[mi, o] = window
            if b < 0:
                for j in range(q):
                    now[mi, j, 0], now[mi, j, 1] = _extrapolate(state, is_ct, qr[j])
            else:
                bt[b, mi, 0], bt[b, mi, 1] = _extrapolate(state, is_ct, tr[pair_tgt[b]] - tr[o])
    if nb == 0:  # nothing to judge the members by yet: equal weights
        eq = np.full(n_models, 1.0 / n_models)
        out = np.zeros((q, 2))
        for mi in range(n_models):
            for j in range(q):
                out[j, 0] += eq[mi] * now[mi, j, 0]
                out[j, 1] += eq[mi] * now[mi, j, 1]
        return out, eq, 0, NO_BACKTEST, states, wins

    # Per lag, the age-weighted error Gram matrix G_ij = mean <e_i, e_j>.
    gram = np.zeros((n_lags, n_models, n_models))
    wsum = np.zeros(n_lags)
    half_life = fcfg[_F_HALF_LIFE]
    err = np.empty((n_models, 2))
    for b in range(nb):
        tgt = pair_tgt[b]
        aw = 0.5 ** (-tr[tgt] / half_life) if icfg[_I_HALF_LIFE] else 1.0
        li = pair_lag[b]
        wsum[li] += aw
        for i in range(n_models):
            err[i, 0] = bt[b, i, 0] - xy[tgt, 0]
            err[i, 1] = bt[b, i, 1] - xy[tgt, 1]
        for i in range(n_models):
            for j in range(n_models):
                gram[li, i, j] += aw * (err[i, 0] * err[j, 0] + err[i, 1] * err[j, 1])
    n_have = 0
    have_lags = np.empty(n_lags)
    w_lag = np.empty((n_lags, n_models))
    for li in range(n_lags):
        if wsum[li] > 0.0:
            w_lag[n_have] = _combine(gram[li] / wsum[li], icfg, fcfg)
            have_lags[n_have] = lags[li]
            n_have += 1
    if n_have == 0:  # every backtest weight underflowed: the numpy path decides
        return now[0], np.zeros(n_models), 0, REFUSED, states, wins

    # Weights interpolated over the query offset (held outside the lags), then the blend.
    out = np.zeros((q, 2))
    w_last = w_lag[n_have - 1].copy()
    for mi in range(n_models):
        wq = np.interp(qr, have_lags[:n_have], w_lag[:n_have, mi].copy())
        for j in range(q):
            out[j, 0] += wq[j] * now[mi, j, 0]
            out[j, 1] += wq[j] * now[mi, j, 1]
        if q:
            w_last[mi] = wq[q - 1]
    for j in range(q):
        if not (math.isfinite(out[j, 0]) and math.isfinite(out[j, 1])):
            return out, w_last, n_have, REFUSED, states, wins
    return out, w_last, n_have, OK, states, wins


@kernel
def _nothing(
    m: int, status: int
) -> tuple[np.ndarray, np.ndarray, float, int, int, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """btb_predict's answer when it has none: empty arrays and the status."""
    return (
        np.empty(0), np.empty((0, 2)), 0.0, 0, status, np.empty((m, 0, 5)), np.empty((m, 0), np.int64),
        np.empty(0), np.empty((0, 2)),
    )  # fmt: skip


@kernel
def btb_predict(
    t: np.ndarray,
    xy: np.ndarray,
    q: np.ndarray,
    ispec: np.ndarray,
    fspec: np.ndarray,
    memo_tr: np.ndarray,
    memo_xy: np.ndarray,
    memo_state: np.ndarray,
    memo_win: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, float, int, int, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """btb_forecast on the history and query as given (absolute times), for the common case in
    which the predictor template (runtime/predictor/common.py) would change nothing: at least two
    estimates, every value finite, stamps increasing by more than same_stamp_s, every query time
    finite, and a finite forecast. The template's dozen array calls cost more than the forecast
    itself after a frame's other work (docs/latency.md); here they are loops in the same call.

    Returns (query times, forecast (Q, 2), the turn members' share of the weights at the last
    query, the lags with a backtest, status, states, windows, and the relative times and
    positions for the memo: copies, never the caller's arrays). Status NOT_CLEAN or REFUSED: the
    caller takes the template's path, which decides as before."""
    n = t.size
    m = (ispec.size - _I_SIZE) // 3
    if n < 2 or xy.shape[0] != n or xy.shape[1] != 2:
        return _nothing(m, NOT_CLEAN)
    same = fspec[_F_SIZE]
    for i in range(n):
        if not (math.isfinite(t[i]) and math.isfinite(xy[i, 0]) and math.isfinite(xy[i, 1])):
            return _nothing(m, NOT_CLEAN)
        if i and not t[i] - t[i - 1] > same:
            return _nothing(m, NOT_CLEAN)
    for j in range(q.size):
        if not math.isfinite(q[j]):
            return _nothing(m, NOT_CLEAN)
    t0 = t[n - 1]
    tr = t - t0
    xyc = xy.copy()
    kinds = ispec[_I_SIZE : _I_SIZE + m]
    out, w, n_have, status, states, wins = btb_forecast(
        tr, xyc, q - t0, kinds, ispec[_I_SIZE + m : _I_SIZE + 2 * m], ispec[_I_SIZE + 2 * m :],
        fspec[_F_SIZE + 1 :], ispec[:_I_SIZE], fspec[:_F_SIZE], memo_tr, memo_xy, memo_state, memo_win,
    )  # fmt: skip
    if status == REFUSED:
        return _nothing(m, REFUSED)
    for j in range(q.size):  # NO_BACKTEST's equal blend is not checked by btb_forecast
        if not (math.isfinite(out[j, 0]) and math.isfinite(out[j, 1])):
            return _nothing(m, NOT_CLEAN)
    w_ct = 0.0
    for i in range(m):
        if kinds[i] == KIND_CT:
            w_ct += w[i]
    return q.copy(), out, w_ct, n_have, status, states, wins, tr, xyc


def empty_memo(n_models: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The memo arguments of a first call: no history, no states."""
    return np.empty(0), np.empty((0, 2)), np.empty((n_models, 0, 5)), np.empty((n_models, 0), np.int64)


_compiled = False


def compile_kernels() -> None:
    """Compile (or load from numba's cache) the kernel for the argument types the blend passes,
    once per process: BacktestBlend calls this when constructed, so that no frame waits for the
    compiler. Then the kernel stops compiling: arrays of another type raise TypeError, and the
    blend takes its numpy path for them."""
    global _compiled
    if _compiled:
        return
    icfg, fcfg = config(
        n_backtest=2, stride=1, min_window=3, combine="min_variance", half_life_s=1.0, omega_max=0.1,
        floor_m=0.01, power=2.0, correlation_shrink=0.0,
    )  # fmt: skip
    tr = np.arange(-0.5, 0.01, 0.1)
    xy = np.column_stack((tr, 0.1 * tr * tr))
    kinds = np.array([KIND_CV, KIND_CT], dtype=np.int64)
    windows, orders = np.array([3, 3]), np.array([1, 2])
    memo = empty_memo(2)
    btb_forecast(tr, xy, np.array([0.1]), kinds, windows, orders, np.array([0.1]), icfg, fcfg, *memo)
    ispec, fspec = spec(kinds, windows, orders, np.array([0.1]), icfg, fcfg, 1e-9)
    btb_predict(tr, xy, np.array([0.1]), ispec, fspec, *memo)
    if JIT:
        btb_forecast.disable_compile()
        btb_predict.disable_compile()
    _compiled = True


JIT = hasattr(btb_forecast, "disable_compile")
