"""Compiled cores of the LTV-MPC's step (runtime.controller.mpc.ltv_mpc): the horizon's speed plan
and linearisation points, the kinematic model's discretization, the condensed prediction and the
QP's matrices.

They run once per control step on arrays of N_p = 20-30 steps. In numpy that was ~60 small-array
calls, each paying the cold interpreter and dispatch path after the 50-100 ms between ticks
(docs/latency.md): ~0.5 ms of a cold step around a 0.1 ms solve. Compiled they are a few loops.

The arithmetic is that of the numpy code it replaced, term for term, with two exceptions that
change results only in the last bits: the lifted recursion X_k = A_k X_{k-1} + R_k is run step by
step (the numpy code doubled: the same products, associated differently), and the sums of the
QP's products (H = M'M, f = M'z, the free cost z'z) run in index order (BLAS's order is its own).
The transcendental functions are libm's (numpy's SIMD loops differ from it by an ulp at times).
"""

from __future__ import annotations

import math

import numpy as np

from runtime.controller.reference_kernel import clip, interp
from runtime.jit import kernel


@kernel
def speed_plan(
    s0: float,
    v0: float,
    v_cmd: float,
    decay: np.ndarray,
    dt: float,
    min_speed: float,
    path_s: np.ndarray,
    path_curvature: np.ndarray,
    straight_from: int,
    bias: float,
    tail: float,
    v_lin: np.ndarray,
    advance: np.ndarray,
    kappa: np.ndarray,
) -> None:
    """The horizon's linearisation points, written into v_lin, advance, kappa (N,).

    v_k approaches the command with the ECU's lag (`decay` = exp(-t_k / tau), floored at
    min_speed); the reference point advances by v_k dt and kappa_k is the path's curvature at
    mid-step, `tail` from step `straight_from` on (the trust horizon: 0, or the forecasts'
    filtered curvature), plus `bias` (the learnt curvature bias; 0 when off or applied as offsets
    instead)."""
    travelled = 0.0
    for k in range(len(decay)):
        v = v_cmd + (v0 - v_cmd) * decay[k]
        if v == v:  # np.maximum: NaN stays NaN
            v = max(v, min_speed)
        v_lin[k] = v
        a = v * dt
        advance[k] = a
        travelled += a
        # 0.5 (v dt) = (0.5 v) dt exactly (a power of two): one product serves both terms.
        kappa[k] = interp(s0 + travelled - 0.5 * a, path_s, path_curvature) if k < straight_from else tail
        if bias != 0.0:
            kappa[k] += bias


@kernel
def planned_lateral(lateral: float, advance: np.ndarray, approach_heading: float) -> float:
    """The lateral error the plan is given: `lateral` within +-approach_heading x the horizon's
    distance (the sum of `advance`); NaN stays NaN (the solver seam rejects it). Why: ltv_mpc's
    `MpcParams.approach_heading`."""
    reach = 0.0
    for a in advance:
        reach += a
    return clip(lateral, -approach_heading * reach, approach_heading * reach)


@kernel
def discretize_kinematic(
    v: np.ndarray,
    kappa: np.ndarray,
    dt: float,
    wheelbase: float,
    tau: float,
    max_steer: float,
    A: np.ndarray,
    B: np.ndarray,
    W: np.ndarray,
) -> None:
    """`KinematicErrorModel.discretize` (see its doc) for 1-D v, kappa into A (n, 3, 3), B, W (n, 3)."""
    n = len(v)
    half_l = 0.5 * wheelbase
    tan_r = np.empty(n)
    delta_r = np.empty(n)
    clipped = False
    for k in range(n):
        tan_r[k] = half_l * kappa[k]
        delta_r[k] = math.atan(tan_r[k])
        if abs(delta_r[k]) > max_steer:
            clipped = True
    if clipped:  # then every tan is taken again (tan(atan(x)) is not always x): as the numpy code did
        for k in range(n):
            delta_r[k] = clip(delta_r[k], -max_steer, max_steer)
            tan_r[k] = math.tan(delta_r[k])
    two_l = 2.0 / wheelbase
    a = 1.0 / tau
    alpha = math.exp(-a * dt)
    phi1 = (1.0 - alpha) / a  # integral of exp(-a t) over the step
    phi2 = (dt - phi1) / a  # integral of (1 - exp(-a t)) / a over the step
    half_dt2 = 0.5 * dt * dt
    for k in range(n):
        t, vk = tan_r[k], v[k]
        # d(e_theta')/d(delta) at delta_r: 2 v / (L cos^2 delta_r) = 2 v (1 + tan^2) / L.
        g = two_l * vk * (1.0 + t * t)
        # Affine part: e_theta' at the linearisation point minus g delta_r; the first two terms
        # cancel unless delta_r is clipped at the steering limit.
        w = two_l * vk * t - vk * kappa[k] - g * delta_r[k]
        vg = vk * g
        A[k, 0, 0] = 1.0
        A[k, 0, 1] = vk * dt
        A[k, 0, 2] = vg * phi2
        A[k, 1, 0] = 0.0
        A[k, 1, 1] = 1.0
        A[k, 1, 2] = g * phi1
        A[k, 2, 0] = 0.0
        A[k, 2, 1] = 0.0
        A[k, 2, 2] = alpha
        B[k, 0] = vg * (half_dt2 - phi2)
        B[k, 1] = g * (dt - phi1)
        B[k, 2] = 1.0 - alpha
        W[k, 0] = (half_dt2 * vk) * w
        W[k, 1] = dt * w
        W[k, 2] = 0.0


@kernel
def lifted_solve(A: np.ndarray, R: np.ndarray) -> np.ndarray:
    """X_0 = R_0, X_k = A_k X_{k-1} + R_k for k = 1..N-1, in place in R (returned)."""
    N, n, m = R.shape
    row = np.empty(m)
    for k in range(1, N):
        for i in range(n):
            row[:] = 0.0
            for j in range(n):
                a = A[k, i, j]
                for c in range(m):
                    row[c] += a * R[k - 1, j, c]
            for c in range(m):
                R[k, i, c] += row[c]
    return R


@kernel
def condense_into(
    A: np.ndarray, B: np.ndarray, W: np.ndarray, x0: np.ndarray, u_prev: float, T: np.ndarray, R: np.ndarray
) -> np.ndarray:
    """`ltv_mpc.condense` (see its doc) into R (N, n, 1 + N_c), returned."""
    N, n = B.shape
    nc = T.shape[1]
    for k in range(N):
        for i in range(n):
            R[k, i, 0] = B[k, i] * u_prev + W[k, i]
            for j in range(nc):
                R[k, i, 1 + j] = B[k, i] * T[k, j]
    for i in range(n):
        acc = 0.0
        for j in range(n):
            acc += A[0, i, j] * x0[j]
        R[0, i, 0] += acc
    return lifted_solve(A, R)


@kernel
def qp_build(
    A: np.ndarray,
    B: np.ndarray,
    W: np.ndarray,
    x0: np.ndarray,
    u_prev: float,
    T: np.ndarray,
    R: np.ndarray,
    lateral_row: np.ndarray,
    lateral_index: int,
    heading_index: int,
    sqrt_q: np.ndarray,
    offsets: np.ndarray,
    corridor_steps: np.ndarray,
    corridor: float,
    max_steer: float,
    H_const: np.ndarray,
    r_steer: float,
    u_ff: np.ndarray,
    Z: np.ndarray,
    P: np.ndarray,
    c: np.ndarray,
    G: np.ndarray,
    h_l: np.ndarray,
    h_u: np.ndarray,
) -> float:
    """Steps 4-5 of the MPC (module doc of ltv_mpc): condense, then write the QP's cost and
    constraint rows that change with the step into P, c, G, h_l, h_u; returns the free cost z'z.

    Z (2N, 1 + N_c) receives the weighted outputs [sqrt(q_y) e_y ; sqrt(q_th) e_theta] (column 0
    the free response, then one column per increment). `lateral_index` >= 0: e_y is that state,
    else lateral_row @ x. `offsets` (N or empty): the reference points' offsets from the nominal
    (nominal = "arc"). `u_ff` (N, used when r_steer > 0): the feed-forward steering."""
    N = B.shape[0]
    n = B.shape[1]
    Nc = T.shape[1]
    nc = len(corridor_steps)
    condense_into(A, B, W, x0, u_prev, T, R)
    has_offsets = len(offsets) > 0
    for k in range(N):
        for col in range(1 + Nc):
            if lateral_index >= 0:
                ey = R[k, lateral_index, col]
            else:
                ey = 0.0
                for j in range(n):
                    ey += lateral_row[j] * R[k, j, col]
            Z[k, col] = ey * sqrt_q[k]
            Z[N + k, col] = R[k, heading_index, col] * sqrt_q[N + k]
        if has_offsets:  # e_y - offset is the error to the reference point
            Z[k, 0] -= sqrt_q[k] * offsets[k]
    cost_free = 0.0
    for k in range(2 * N):
        cost_free += Z[k, 0] * Z[k, 0]
    for i in range(Nc):
        for j in range(Nc):
            acc = 0.0
            for k in range(2 * N):
                acc += Z[k, 1 + i] * Z[k, 1 + j]
            P[i, j] = 2.0 * (acc + H_const[i, j])
        f = 0.0
        for k in range(2 * N):
            f += Z[k, 1 + i] * Z[k, 0]
        if r_steer > 0:
            acc = 0.0
            for k in range(N):
                acc += T[k, i] * (u_prev - u_ff[k])
            f += r_steer * acc
        c[i] = 2.0 * f
        h_l[i] = -max_steer - u_prev
        h_u[i] = max_steer - u_prev
    for r in range(nc):
        k = corridor_steps[r]
        for j in range(Nc):
            if lateral_index >= 0:
                ey = R[k, lateral_index, 1 + j]
            else:
                ey = 0.0
                for i in range(n):
                    ey += lateral_row[i] * R[k, i, 1 + j]
            G[Nc + r, j] = ey
            G[Nc + nc + r, j] = ey
        if lateral_index >= 0:
            ey0 = R[k, lateral_index, 0]
        else:
            ey0 = 0.0
            for i in range(n):
                ey0 += lateral_row[i] * R[k, i, 0]
        if has_offsets:
            ey0 = ey0 - offsets[k]
        h_l[Nc + r] = -corridor - ey0
        h_u[Nc + nc + r] = corridor - ey0
    return cost_free


@kernel
def kinematic_qp(
    s0: float,
    v0: float,
    v_cmd: float,
    bias: float,
    tail: float,
    lateral0: float,
    e_th0: float,
    steer: float,
    u_prev: float,
    path_s: np.ndarray,
    path_curvature: np.ndarray,
    decay: np.ndarray,
    dt: float,
    min_speed: float,
    straight_from: int,
    v_lin: np.ndarray,
    advance: np.ndarray,
    kappa: np.ndarray,
    wheelbase: float,
    tau: float,
    model_max_steer: float,
    A: np.ndarray,
    B: np.ndarray,
    W: np.ndarray,
    x0: np.ndarray,
    T: np.ndarray,
    R: np.ndarray,
    sqrt_q: np.ndarray,
    corridor_steps: np.ndarray,
    corridor: float,
    approach_heading: float,
    max_steer: float,
    H_const: np.ndarray,
    Z: np.ndarray,
    P: np.ndarray,
    c: np.ndarray,
    G: np.ndarray,
    h_l: np.ndarray,
    h_u: np.ndarray,
) -> float:
    """The shipped configuration's steps 2-5 in one call: `speed_plan`, `discretize_kinematic`,
    x0 = [e_y, e_theta, delta] (the kinematic model's state, e_y as `planned_lateral` gives it)
    and `qp_build` without offsets or feed-forward (nominal = "path", r_steer = 0). One kernel
    entry instead of three: each costs a cold dispatch at the control rate."""
    speed_plan(
        s0,
        v0,
        v_cmd,
        decay,
        dt,
        min_speed,
        path_s,
        path_curvature,
        straight_from,
        bias,
        tail,
        v_lin,
        advance,
        kappa,
    )
    discretize_kinematic(v_lin, kappa, dt, wheelbase, tau, model_max_steer, A, B, W)
    x0[0], x0[1], x0[2] = planned_lateral(lateral0, advance, approach_heading), e_th0, steer
    none = np.empty(0)
    return qp_build(
        A, B, W, x0, u_prev, T, R, x0, 0, 1, sqrt_q, none, corridor_steps, corridor, max_steer, H_const, 0.0,
        none, Z, P, c, G, h_l, h_u,
    )  # fmt: skip
