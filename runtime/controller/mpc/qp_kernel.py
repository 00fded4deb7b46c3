"""The QP seam's problem check (runtime.controller.mpc.qp.validate_problem) as one compiled call.

The check runs before every piqp update: a dozen numpy reductions, each paying the cold-call
penalty of a 20 Hz step (docs/latency.md), cost ~0.1 ms cold; one kernel call with the seven
arrays costs about half. The arrays are read where they are (P C-ordered, G Fortran-ordered as
the MPC builds them: no ravel, no copy). The shapes are checked in Python before the call.
"""

from __future__ import annotations

import math

import numpy as np

from runtime.jit import kernel

OK, NON_FINITE, H_ORDER, H_EMPTY, X_ORDER, X_EMPTY = 0, 1, 2, 3, 4, 5


@kernel
def _order(lo: np.ndarray, hi: np.ndarray) -> bool:
    for i in range(lo.shape[0]):  # noqa: SIM110 (a loop: numba compiles no generator in all())
        if not lo[i] <= hi[i]:  # also where either is NaN
            return False
    return True


@kernel
def _empty(lo: np.ndarray, hi: np.ndarray) -> bool:
    for i in range(lo.shape[0]):  # noqa: SIM110 (a loop: numba compiles no generator in any())
        if lo[i] == math.inf or hi[i] == -math.inf:
            return True
    return False


@kernel
def check_problem(
    P: np.ndarray,
    c: np.ndarray,
    G: np.ndarray,
    h_l: np.ndarray,
    h_u: np.ndarray,
    x_l: np.ndarray,
    x_u: np.ndarray,
) -> int:
    """OK, or the first failed check in validate_problem's order (the module's codes)."""
    # One sum over P, c and G: a NaN or inf anywhere makes it non-finite (a finite sum that
    # overflows is rejected too, as by the numpy reductions this replaces).
    s = 0.0
    for j in range(P.shape[1]):
        for i in range(P.shape[0]):
            s += P[i, j]
    for i in range(c.shape[0]):
        s += c[i]
    for j in range(G.shape[1]):
        for i in range(G.shape[0]):
            s += G[i, j]
    if not math.isfinite(s):
        return NON_FINITE
    if not _order(h_l, h_u):
        return H_ORDER
    if _empty(h_l, h_u):
        return H_EMPTY
    if not _order(x_l, x_u):
        return X_ORDER
    if _empty(x_l, x_u):
        return X_EMPTY
    return OK
