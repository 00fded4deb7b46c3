"""The IMM's per-frame arithmetic, compiled (runtime.jit): mixing, prediction, gate, update, combination.

Why compiled: the IMM runs once per lidar frame after ~100 ms of other code, and in numpy each of
its few dozen 2x2 and 4x4 operations paid a cold dispatch path (docs/latency.md): ~440 us a step.
These kernels are the same arithmetic in ~6000 machine instructions: ~2 us hot, ~50 us cold
(the numba call itself ~25 us of it; tests/bench_fastcore.py).

The same results: every product is summed in the order of its inner index, as numpy's loops do,
on the full matrices (zeros and ones included, so an inf or a NaN spreads as it did), in the order
the numpy expressions were written (`f @ p @ f.T` is `(f @ p) @ f.T`); scalar formulas are the old
ones verbatim, and Python's `max`/`min` and float exceptions are kept explicitly (see `imm_step`).
tests/test_fastcore_equality.py compares against the numpy code's recorded results (1e-12).

Small on purpose: no array is allocated or built by an expression inside the loops. Temporaries
are matrices of one workspace (`_workspace`, allocated once a call; every helper gets the rest of
it, `w`, for its own), all products go through one loop (`_mm`). Array expressions and literals
each inline their own allocation and broadcasting code: written that way this module compiled to
~21000 instructions, and a cold step cost ~35 us more than its numba call.

Everything a kernel reads or writes is one float64 buffer (`BUF_SIZE`): a numba call costs a few
microseconds per array argument on a cold cache, a fraction of that per scalar. It holds two slots
of the belief, the current one and the tentative update of the detection being gated, so that
accepting the update is an index flip (runtime.estimator.imm); then the estimator's constants
(`CFG_*`) and the 5x5 noise R of (detection, pose). `slot` gives a slot's arrays as views.
"""

from __future__ import annotations

import math

import numpy as np

from runtime.jit import kernel

# The buffer: two slots, then the constants, then R
_S, _P, _MU, _X, _PC, SLOT_SIZE = 0, 8, 40, 42, 46, 62  # s (2, 4), p (2, 4, 4), mu, x (4,), pc (4, 4)
CFG = 2 * SLOT_SIZE
CFG_Q_QUIET, CFG_Q_MANOEUVRE, CFG_SOJOURN, CFG_FOLLOW_TURN = CFG, CFG + 1, CFG + 2, CFG + 3
CFG_MOUNT_X, CFG_MOUNT_Y, CFG_MOUNT_YAW, CFG_ANY_MODEL = CFG + 4, CFG + 5, CFG + 6, CFG + 7
CFG_ROBUST_DOF = CFG + 8
R = CFG + 9
BUF_SIZE = R + 25

# imm_step's code: which Python float exception the numpy code raised (a zero or negative
# determinant of an innovation covariance: unreachable with a positive detection noise)
OK, GATE_ZERO_DIVISION, UPDATE_ZERO_DIVISION, UPDATE_DOMAIN_ERROR = 0, 1, 2, 3

_LOG_2PI = math.log(2.0 * math.pi)
_WORKSPACE = 27  # 5x5 matrices: the most imm_step and its helpers use at once
_TINY = 1e-300  # floor of a mode probability before its logarithm or a division


def slot(buf: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Slot k's views: the models' s (2, 4), p (2, 4, 4), mu (2,) and the combined x (4,), pc (4, 4)."""
    o = k * SLOT_SIZE
    return (
        buf[o + _S : o + _P].reshape((2, 4)),
        buf[o + _P : o + _MU].reshape((2, 4, 4)),
        buf[o + _MU : o + _X],
        buf[o + _X : o + _PC],
        buf[o + _PC : o + SLOT_SIZE].reshape((4, 4)),
    )


_slot = kernel(slot)  # the same views inside the kernels


@kernel
def _py_max(a: float, b: float) -> float:
    """Python's max(a, b): a unless b is greater, so a NaN a stays (numba's max differs on NaN)."""
    return b if b > a else a


@kernel
def _py_min(a: float, b: float) -> float:
    """Python's min(a, b): a unless b is smaller."""
    return b if b < a else a


@kernel
def _workspace() -> np.ndarray:
    """A call's temporaries: 5x5 matrices, each used as its top-left block."""
    return np.empty((_WORKSPACE, 5, 5))


@kernel
def _mm(
    a: np.ndarray, at: bool, b: np.ndarray, bt: bool, out: np.ndarray, n: int, inner: int, m: int
) -> None:
    """out[:n, :m] = A @ B, A being a[:n, :inner] (or a[:inner, :n].T when `at`) and B likewise;
    each element summed in the order of the inner index."""
    for i in range(n):
        for j in range(m):
            acc = (a[0, i] if at else a[i, 0]) * (b[j, 0] if bt else b[0, j])
            for k in range(1, inner):
                acc += (a[k, i] if at else a[i, k]) * (b[j, k] if bt else b[k, j])
            out[i, j] = acc


@kernel
def _combine(s: np.ndarray, p: np.ndarray, mu: np.ndarray, x: np.ndarray, pc: np.ndarray) -> None:
    """The combined estimate: x = mu @ s, pc = sum_i mu_i (P_i + d_i d_i^T) with d_i = s_i - x."""
    for k in range(4):
        x[k] = mu[0] * s[0, k] + mu[1] * s[1, k]
    for a in range(4):
        for b in range(4):
            d0a, d0b, d1a, d1b = s[0, a] - x[a], s[0, b] - x[b], s[1, a] - x[a], s[1, b] - x[b]
            pc[a, b] = mu[0] * (p[0, a, b] + d0a * d0b) + mu[1] * (p[1, a, b] + d1a * d1b)


@kernel
def _mix(
    s: np.ndarray,
    p: np.ndarray,
    mu: np.ndarray,
    dt: float,
    sojourn: float,
    s_mix: np.ndarray,
    p_mix: np.ndarray,
) -> None:
    """Markov mixing: s_mix[j], p_mix[j] model j's mixed prior; mu becomes the predicted mode
    probabilities c = mu @ trans, with trans = [[stay, move], [move, stay]] for a mean sojourn.

    The modes are a continuous-time chain: `sojourn` is a mode's mean holding time, so it is left
    at rate 1/sojourn (for M modes, to each other one at 1/((M-1) sojourn)). Over dt the chain may
    switch and switch back: trans = exp(G dt), whose diagonal is 1/M + (1-1/M) exp(-M dt/((M-1)
    sojourn)) and whose off-diagonal spreads the rest evenly; for two modes stay = (1 + exp(-2 dt /
    sojourn)) / 2 >= 1/2. exp(-dt / sojourn), used before, is the probability of no switch at all:
    the same to first order in dt, but it tends to 0, and below 1/2 (dt > 0.69 sojourn) it swapped
    the beliefs ([0.99, 0.01] after 30 s with sojourn 8 became [0.01, 0.99], not [0.5, 0.5])."""
    move = -0.5 * math.expm1(-2.0 * dt / sojourn)  # expm1: 1 - exp would lose digits at a frame's dt
    stay = 1.0 - move
    mu0, mu1 = mu[0], mu[1]
    c0, c1 = mu0 * stay + mu1 * move, mu0 * move + mu1 * stay
    d0, d1 = _py_max(c0, _TINY), _py_max(c1, _TINY)
    for j in range(2):
        # w_ij = P(was i | now j)
        w0, w1 = (stay * mu0 / d0, move * mu1 / d0) if j == 0 else (move * mu0 / d1, stay * mu1 / d1)
        for k in range(4):
            s_mix[j, k] = w0 * s[0, k] + w1 * s[1, k]
        for a in range(4):
            for b in range(4):
                d0a, d0b = s[0, a] - s_mix[j, a], s[0, b] - s_mix[j, b]
                d1a, d1b = s[1, a] - s_mix[j, a], s[1, b] - s_mix[j, b]
                p_mix[j, a, b] = w0 * (p[0, a, b] + d0a * d0b) + w1 * (p[1, a, b] + d1a * d1b)
    mu[0], mu[1] = c0, c1


@kernel
def _predict_shared(
    s_mix: np.ndarray,
    p_mix: np.ndarray,
    buf: np.ndarray,
    dt: float,
    yaw_rate: float,
    s: np.ndarray,
    p: np.ndarray,
    w: np.ndarray,
) -> None:
    """Both models' GlobalCv prediction into s, p: s_j = F s_j, P_j = F P_j F^T + Q_j (motion.py:
    F is shared, turned by the gyro when following the turn; Q_j white acceleration of PSD q_j)."""
    if buf[CFG_FOLLOW_TURN] != 0.0:
        turn = yaw_rate * dt
        c, sn = math.cos(turn), math.sin(turn)
    else:
        c, sn = 1.0, 0.0
    f, fp = w[0], w[1]
    f[:4, :4] = 0.0
    f[0, 0] = f[1, 1] = 1.0
    f[0, 2] = f[1, 3] = dt
    f[2, 2], f[2, 3], f[3, 2], f[3, 3] = c, -sn, sn, c
    _mm(s_mix, False, f, True, s, 2, 4, 4)
    # math.pow as Python's float ** int (numba's ** with an integer power multiplies, rounding apart)
    dt3, dt2 = math.pow(dt, 3.0), math.pow(dt, 2.0)
    for j in range(2):
        q = buf[CFG_Q_QUIET + j]
        pp, pv, vv = q * dt3 / 3.0, q * dt2 / 2.0, q * dt
        _mm(f, False, p_mix[j], False, fp, 4, 4, 4)
        _mm(fp, False, f, True, p[j], 4, 4, 4)
        for a in range(4):
            for b in range(4):
                # Q's entries, zeros included (as the numpy sum of the full matrices)
                p[j, a, b] += (pp if a < 2 else vv) if a == b else (pv if abs(a - b) == 2 else 0.0)


@kernel
def _nis(nu0: float, nu1: float, s: np.ndarray) -> float:
    """nu^T S^-1 nu for a 2-vector and a 2x2 S, written out (the gate's formula)."""
    a, b, c, d = s[0, 0], s[0, 1], s[1, 0], s[1, 1]
    return (nu0 * (d * nu0 - b * nu1) + nu1 * (a * nu1 - c * nu0)) / (a * d - b * c)


@kernel
def _linearisation(heading: float, buf: np.ndarray, lin: np.ndarray) -> None:
    """The frame's parts of h, H and M that depend only on the pose (observation.jacobians) into
    lin[0..3]: R_B, R_T, H = R_T^T R_B^T and A = R_T^T (R_B J)^T, M's heading column being
    A (X - P_B); lin[4] scratch."""
    r_b, r_t, h_x, a_th, r_bj = lin[0], lin[1], lin[2], lin[3], lin[4]
    cb, sb = math.cos(heading), math.sin(heading)
    ct, st = math.cos(buf[CFG_MOUNT_YAW]), math.sin(buf[CFG_MOUNT_YAW])
    r_b[0, 0], r_b[0, 1], r_b[1, 0], r_b[1, 1] = cb, -sb, sb, cb
    r_t[0, 0], r_t[0, 1], r_t[1, 0], r_t[1, 1] = ct, -st, st, ct
    _mm(r_t, True, r_b, True, h_x, 2, 2, 2)
    # R_B J, J = [[0, -1], [1, 0]], as the product numpy computed
    for i in range(2):
        r_bj[i, 0] = r_b[i, 0] * 0.0 + r_b[i, 1] * 1.0
        r_bj[i, 1] = r_b[i, 0] * -1.0 + r_b[i, 1] * 0.0
    _mm(r_t, True, r_bj, True, a_th, 2, 2, 2)


@kernel
def _innovation(
    x: np.ndarray,
    p: np.ndarray,
    z0: float,
    z1: float,
    px: float,
    py: float,
    buf: np.ndarray,
    lin: np.ndarray,
    out: np.ndarray,
    w: np.ndarray,
) -> None:
    """At state x: nu = z - h(x) into out[0][0, :2], S = H P H^T + M R M^T into out[1], M R M^T
    into out[2] (Eq. 6, kalman.innovation); M = [I, -H, A (x - P_B)]."""
    r_b, r_t, h_x, a_th = lin[0], lin[1], lin[2], lin[3]
    m, mr, hp, rel, v, hz = w[0], w[1], w[2], w[3], w[4], w[5]
    nu, s_cov, mrm = out[0], out[1], out[2]
    rel[0, 0], rel[0, 1] = x[0] - px, x[1] - py
    _mm(rel, False, a_th, True, v, 1, 2, 2)
    for i in range(2):
        m[i, 0], m[i, 1] = 1.0 if i == 0 else 0.0, 1.0 if i == 1 else 0.0
        m[i, 2], m[i, 3], m[i, 4] = -h_x[i, 0], -h_x[i, 1], v[0, i]
    _mm(m, False, buf[R : R + 25].reshape((5, 5)), False, mr, 2, 5, 5)
    _mm(mr, False, m, True, mrm, 2, 5, 2)
    _mm(h_x, False, p, False, hp, 2, 2, 2)
    _mm(hp, False, h_x, True, s_cov, 2, 2, 2)
    for i in range(2):
        for j in range(2):
            s_cov[i, j] += mrm[i, j]
    _mm(rel, False, r_b, False, v, 1, 2, 2)
    v[0, 0] -= buf[CFG_MOUNT_X]
    v[0, 1] -= buf[CFG_MOUNT_Y]
    _mm(v, False, r_t, False, hz, 1, 2, 2)
    nu[0, 0], nu[0, 1] = z0 - hz[0, 0], z1 - hz[0, 1]


@kernel
def _robust_noise(inn: np.ndarray, nis: float, dof: float) -> float:
    """Student-t detection noise of `dof` degrees of freedom: the model's detection noise M R M^T
    (inn[2], and with it S, inn[1]) scaled by 1/w, w = (dof + 2) / (dof + nis) capped at 1 (the
    weight a 2-d Student-t gives a residual at NIS `nis`, one step of the variational update of
    Roth et al. 2013); returns the new det S. A detection the model explains (nis <= 2) keeps
    its full weight."""
    s_cov, mrm = inn[1], inn[2]
    w = _py_min(1.0, (dof + 2.0) / (dof + nis))
    scale = 1.0 / w - 1.0
    for i in range(2):
        for j in range(2):
            s_cov[i, j] += scale * mrm[i, j]
            mrm[i, j] += scale * mrm[i, j]
    return s_cov[0, 0] * s_cov[1, 1] - s_cov[0, 1] * s_cov[1, 0]


@kernel
def _update(
    s: np.ndarray,
    p: np.ndarray,
    inn: np.ndarray,
    det: float,
    h_x: np.ndarray,
    s_new: np.ndarray,
    p_new: np.ndarray,
    w: np.ndarray,
) -> float:
    """The EKF update of Eq. 9 (Joseph form with M R M^T) of one model into s_new, p_new, given its
    `_innovation` `inn` and det S; returns the detection's log-likelihood."""
    nu, s_cov, mrm = inn[0], inn[1], inn[2]
    s_inv, t_row, nis, ph, k, kh, i_kh, ip, ipi, km, kmk, kn = (
        w[0], w[1], w[2], w[3], w[4], w[5], w[6], w[7], w[8], w[9], w[10], w[11]
    )  # fmt: skip
    a, b, c, d = s_cov[0, 0], s_cov[0, 1], s_cov[1, 0], s_cov[1, 1]
    s_inv[0, 0], s_inv[0, 1], s_inv[1, 0], s_inv[1, 1] = d / det, -b / det, -c / det, a / det
    _mm(nu, False, s_inv, False, t_row, 1, 2, 2)
    _mm(t_row, False, nu, True, nis, 1, 2, 1)
    # H is zero beyond the position: K = P[:, :2] H^T S^-1, and I - K H differs from I in two columns
    _mm(p, False, h_x, True, ph, 4, 2, 2)
    _mm(ph, False, s_inv, False, k, 4, 2, 2)
    _mm(k, False, h_x, False, kh, 4, 2, 2)
    for i in range(4):
        for j in range(4):
            eye = 1.0 if i == j else 0.0
            i_kh[i, j] = eye - kh[i, j] if j < 2 else eye
    _mm(i_kh, False, p, False, ip, 4, 4, 4)
    _mm(ip, False, i_kh, True, ipi, 4, 4, 4)
    _mm(k, False, mrm, False, km, 4, 2, 2)
    _mm(km, False, k, True, kmk, 4, 2, 4)
    _mm(k, False, nu, True, kn, 4, 2, 1)
    for i in range(4):
        s_new[i] = s[i] + kn[i, 0]
        for j in range(4):
            p_new[i, j] = ipi[i, j] + kmk[i, j]
    return -0.5 * nis[0, 0] - _LOG_2PI - 0.5 * math.log(det)


@kernel
def imm_mix(buf: np.ndarray, cur: int, dt: float) -> None:
    """Mixing only, in place on slot `cur` (the `relative` frame: its models then predict in numpy)."""
    s, p, mu, _, _ = _slot(buf, cur)
    w = _workspace()
    _mix(s, p, mu, dt, buf[CFG_SOJOURN], w[0], w[1:3])
    s[:] = w[0, :2, :4]
    p[:] = w[1:3, :4, :4]


@kernel
def imm_step(
    buf: np.ndarray,
    cur: int,
    dt: float,
    yaw_rate: float,
    has_z: bool,
    z0: float,
    z1: float,
    px: float,
    py: float,
    heading: float,
) -> tuple[float, int]:
    """One frame on slot `cur`: predict when dt > 0 (mixing and both GlobalCv models with the
    previous frame's yaw rate), the combined estimate; with a detection z, the gate's NIS and the
    tentative update of both models into the other slot (its models, mode probabilities and
    combined estimate), which the caller accepts or drops. The pose (px, py, heading) is the
    current frame's.

    Returns (nis, code): nis NaN without z; code says which exception the numpy code raised on a
    singular innovation covariance, at the gate or when the update is applied (Python's float
    division and math.log raise where numba's give inf or NaN).
    """
    s, p, mu, x, pc = _slot(buf, cur)
    w = _workspace()
    if dt > 0.0:
        _mix(s, p, mu, dt, buf[CFG_SOJOURN], w[0], w[1:3])
        _predict_shared(w[0], w[1:3], buf, dt, yaw_rate, s, p, w[3:])
    _combine(s, p, mu, x, pc)
    if not has_z:
        return np.nan, OK
    # Innovations of the combined state and of both models: w[5 + 3 i : 8 + 3 i] for i = 0, 1, 2
    lin = w[0:5]
    _linearisation(heading, buf, lin)
    for i in range(3):
        xi, pi = (x, pc) if i == 0 else (s[i - 1], p[i - 1])
        _innovation(xi, pi, z0, z1, px, py, buf, lin, w[5 + 3 * i : 8 + 3 * i], w[14:])
    det = w[14, 0]
    for i in range(3):
        s_cov = w[6 + 3 * i]
        det[i] = s_cov[0, 0] * s_cov[1, 1] - s_cov[0, 1] * s_cov[1, 0]
    code = GATE_ZERO_DIVISION if det[0] == 0.0 else OK
    nis = _nis(w[5, 0, 0], w[5, 0, 1], w[6])
    if buf[CFG_ANY_MODEL] != 0.0:
        # The most permissive of the combined and the models' NIS
        for i in (1, 2):
            if det[i] == 0.0:
                code = GATE_ZERO_DIVISION
            nis_i = _nis(w[5 + 3 * i, 0, 0], w[5 + 3 * i, 0, 1], w[6 + 3 * i])
            nis = _py_min(nis, nis_i)
    if code == OK:
        if det[1] == 0.0 or det[2] == 0.0:
            code = UPDATE_ZERO_DIVISION
        elif det[1] < 0.0 or det[2] < 0.0:
            code = UPDATE_DOMAIN_ERROR
    # The tentative update: each model's, then Bayes on the mode probabilities in the log domain
    s_up, p_up, mu_up, x_up, pc_up = _slot(buf, 1 - cur)
    log_mu = w[14, 1]
    # With `robust_dof`, each model's update takes the detection through a heavy-tailed noise
    # (`_robust_noise`: a detection several sigma off moves the state by less than its Gaussian
    # gain), while the mode probabilities keep the Gaussian likelihood: whether the target
    # manoeuvres is still judged on the model's own S. Why: a shifted detection after a dropout
    # passed the gate (NIS ~6) and, taken at full gain by the manoeuvring model, put 0.42 m/s of
    # error into the velocity against its std of 0.14 m/s, and the coast after it ran off
    # (docs/estimators.md "Coasting after a dropout"). A t-likelihood for the modes as well made
    # the mode switch at a gust's onset sluggish (closed loop, seeds 1-5 without outliers, with
    # sojourn_s 2: RMS 0.1058 m against 0.1033 with Gaussian modes).
    dof = buf[CFG_ROBUST_DOF]
    robust = dof > 0.0 and code == OK
    for j in range(2):
        inn = w[8 + 3 * j : 11 + 3 * j]
        log_l_gauss = 0.0
        if robust:
            nis_j = _nis(inn[0, 0, 0], inn[0, 0, 1], inn[1])
            log_l_gauss = -0.5 * nis_j - _LOG_2PI - 0.5 * math.log(det[j + 1])
            det[j + 1] = _robust_noise(inn, nis_j, dof)
        log_l = _update(s[j], p[j], inn, det[j + 1], lin[2], s_up[j], p_up[j], w[15:])
        log_mu[j] = math.log(_py_max(mu[j], _TINY)) + (log_l_gauss if robust else log_l)
    top = _py_max(log_mu[0], log_mu[1])
    e0, e1 = math.exp(log_mu[0] - top), math.exp(log_mu[1] - top)
    mu_up[0], mu_up[1] = e0 / (e0 + e1), e1 / (e0 + e1)
    _combine(s_up, p_up, mu_up, x_up, pc_up)
    return nis, code
