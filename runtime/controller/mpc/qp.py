"""The QP-solver seam: a condensed problem in, a solution with status, iterations, time and objective out.

    minimize    1/2 z' P z + c' z
    subject to  h_l <= G z <= h_u,   x_l <= z <= x_u

The MPC builds (P, c, G, h_l, h_u, x_l, x_u) with numpy and does not know which solver runs; a
solver implements `solve(problem) -> QPResult` and never raises for a bad problem or a failed solve
(the result says so).

`PiqpDenseSolver` keeps ONE piqp.DenseSolver for the controller's life: `setup` on the first solve
and whenever the dimensions change (or after a failure, so a broken factorization is not reused),
`update` otherwise. piqp 0.7 does not report a failed `setup`/`update` (it prints to stderr and
returns), and `solve()` on a solver whose setup failed crashes the interpreter; so every problem is
validated here (shapes, finiteness, bound order) before piqp sees it, and `solve()` is only called
on a solver whose last setup/update received a validated problem.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from pydantic import Field

from runtime.config import Frozen
from runtime.controller.mpc import qp_kernel


@dataclass
class QPProblem:
    """Dense QP data; P symmetric positive semidefinite (only its upper triangle is read by piqp)."""

    P: np.ndarray  # (n, n)
    c: np.ndarray  # (n,)
    G: np.ndarray  # (m, n)
    h_l: np.ndarray  # (m,), -inf for none
    h_u: np.ndarray  # (m,), +inf for none
    x_l: np.ndarray  # (n,), -inf for none
    x_u: np.ndarray  # (n,), +inf for none

    @property
    def shape(self) -> tuple[int, int]:
        return int(self.P.shape[0]), int(self.G.shape[0])


@dataclass(frozen=True)
class QPResult:
    status: str  # "solved" | "max_iter" | "primal_infeasible" | "dual_infeasible" | "numerics" |
    #              "unsolved" | "invalid_settings" | "invalid_problem" | "setup_failed" | "bad_solution"
    x: np.ndarray | None = None
    iterations: int = 0
    solve_time_s: float = 0.0  # wall time of setup/update + solve, as measured around the calls
    objective: float = float("nan")
    reason: str = ""
    setup: bool = False  # True if this solve ran a full setup (not an update)
    info: dict[str, float] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.status == "solved" and self.x is not None


class QPSolver(Protocol):
    def solve(self, problem: QPProblem) -> QPResult: ...


class PiqpSettings(Frozen):
    max_iter: int = Field(
        60, ge=1, description="interior-point iterations before giving up (bounds the time)"
    )
    eps_abs: float = Field(1e-7, gt=0, description="absolute tolerance")
    eps_rel: float = Field(1e-8, gt=0, description="relative tolerance")


def validate_problem(problem: QPProblem) -> str:
    """'' if the problem is well formed, else the reason. Guards piqp against inputs it crashes on."""
    P, c, G = problem.P, problem.c, problem.G
    if P.ndim != 2 or P.shape[0] != P.shape[1] or P.shape[0] == 0:
        return f"P must be square and non-empty, got {P.shape}"
    n = P.shape[0]
    if c.shape != (n,):
        return f"c must have shape ({n},), got {c.shape}"
    if G.ndim != 2 or G.shape[1] != n:
        return f"G must have {n} columns, got {G.shape}"
    m = G.shape[0]
    for name, vec, size in (
        ("h_l", problem.h_l, m),
        ("h_u", problem.h_u, m),
        ("x_l", problem.x_l, n),
        ("x_u", problem.x_u, n),
    ):
        if vec.shape != (size,):
            return f"{name} must have shape ({size},), got {vec.shape}"
    # The values, in one compiled call (runtime/controller/mpc/qp_kernel.py): finiteness of P, c
    # and G, then each pair of bounds in order (NaN fails) and not excluding every value.
    arrays = (P, c, G, problem.h_l, problem.h_u, problem.x_l, problem.x_u)
    if any(a.dtype != np.float64 for a in arrays):
        return "P, c, G and the bounds must be float64 arrays"
    return _REASONS[qp_kernel.check_problem(*arrays)]


# 2 x 2: a 1-wide array is both C- and Fortran-contiguous, and numba would type G as C-ordered.
_SMALL = QPProblem(
    P=np.eye(2), c=np.zeros(2), G=np.ones((2, 2), order="F"), h_l=np.zeros(2), h_u=np.ones(2),
    x_l=np.zeros(2), x_u=np.ones(2),
)  # fmt: skip
_REASONS = {
    qp_kernel.OK: "",
    qp_kernel.NON_FINITE: "P, c or G has NaN or inf",
    qp_kernel.H_ORDER: "h bounds: NaN, or lower above upper",
    qp_kernel.H_EMPTY: "h bounds exclude every value (lower +inf or upper -inf)",
    qp_kernel.X_ORDER: "x bounds: NaN, or lower above upper",
    qp_kernel.X_EMPTY: "x bounds exclude every value (lower +inf or upper -inf)",
}


_STATUS = {
    "PIQP_SOLVED": "solved",
    "PIQP_MAX_ITER_REACHED": "max_iter",
    "PIQP_PRIMAL_INFEASIBLE": "primal_infeasible",
    "PIQP_DUAL_INFEASIBLE": "dual_infeasible",
    "PIQP_NUMERICS": "numerics",
    "PIQP_UNSOLVED": "unsolved",
    "PIQP_INVALID_SETTINGS": "invalid_settings",
}


class PiqpDenseSolver:
    """piqp's dense interior-point solver behind the seam, one instance per controller."""

    def __init__(self, settings: PiqpSettings | None = None) -> None:
        import piqp  # imported here: the seam costs nothing for a controller that does not use it

        self._piqp = piqp
        self.settings = settings or PiqpSettings()
        self._solver: object | None = None
        self._shape: tuple[int, int] | None = None
        self._ready = False  # True only after setup/update with a validated problem
        self.setups = 0
        self.updates = 0
        # The problem check's kernel, loaded (or compiled) now for the MPC's layouts (P C-ordered,
        # G Fortran-ordered), never on a control step.
        validate_problem(_SMALL)

    def reset(self) -> None:
        """Forget the solver; the next solve runs a fresh setup."""
        self._solver, self._shape, self._ready = None, None, False

    def _new_solver(self) -> object:
        s = self._piqp.DenseSolver()
        s.settings.max_iter = self.settings.max_iter
        s.settings.eps_abs = self.settings.eps_abs
        s.settings.eps_rel = self.settings.eps_rel
        s.settings.verbose = False
        s.settings.compute_timings = False  # wall time is measured around the calls instead
        return s

    def solve(self, problem: QPProblem) -> QPResult:
        reason = validate_problem(problem)
        if reason:
            return QPResult(status="invalid_problem", reason=reason)
        # piqp's dense interface wants Fortran-ordered matrices; P is symmetric, so its transpose
        # view is Fortran-ordered for free. G is built Fortran-ordered by the MPC (no copy then).
        P = problem.P.T if problem.P.flags.c_contiguous else np.asfortranarray(problem.P)
        G = np.asfortranarray(problem.G)
        t0 = time.perf_counter()
        did_setup = False
        try:
            if self._ready and self._shape == problem.shape and self._solver is not None:
                self._solver.update(  # type: ignore[attr-defined]
                    P=P, c=problem.c, G=G, h_l=problem.h_l, h_u=problem.h_u, x_l=problem.x_l, x_u=problem.x_u
                )
                self.updates += 1
            else:
                self._ready = False
                solver = self._new_solver()
                solver.setup(P, problem.c, None, None, G, problem.h_l, problem.h_u, problem.x_l, problem.x_u)
                self._solver, self._shape, self._ready = solver, problem.shape, True
                self.setups += 1
                did_setup = True
            status = self._solver.solve()  # type: ignore[attr-defined]
        except Exception as exc:  # a pybind conversion error: never reuse this solver
            self.reset()
            return QPResult(status="setup_failed", reason=f"{type(exc).__name__}: {exc}", setup=did_setup)
        elapsed = time.perf_counter() - t0
        res = self._solver.result  # type: ignore[attr-defined]
        label = getattr(status, "name", None)  # str() only when needed: the default is not free
        name = _STATUS.get(label if label is not None else str(status), "unsolved")
        info = res.info
        x = np.array(res.x, dtype=float)
        if name != "solved":
            self._ready = False  # re-setup next time rather than update a solver that just failed
            return QPResult(
                status=name,
                x=None,
                iterations=int(info.iter),
                solve_time_s=elapsed,
                setup=did_setup,
                reason=f"piqp: {name}",
            )
        # math.isfinite over the values: np.isfinite(x).all() costs ~35 us on a cold tick (docs/latency.md)
        if x.shape != (problem.shape[0],) or not all(map(math.isfinite, x.tolist())):
            self._ready = False
            return QPResult(
                status="bad_solution",
                iterations=int(info.iter),
                solve_time_s=elapsed,
                setup=did_setup,
                reason="solution has NaN/inf or wrong size",
            )
        return QPResult(
            status="solved",
            x=x,
            iterations=int(info.iter),
            solve_time_s=elapsed,
            objective=float(info.primal_obj),
            setup=did_setup,
        )
