"""Side-by-side timing of the MPC step, for `ugv bench` (docs/control.md, "Timing").

For one recorded sequence of controller inputs (a closed loop at 1 m/s along a curving, wavy
path, perfect forecast, VehicleSim plant), the same QPs are timed three ways:

- our step: `LtvMpcController.step` (reference, linearize, condense, build, validate, solve),
  wall time and this thread's CPU time (the CPU time is not inflated by other processes);
- piqp bare: the same QPs through one piqp.DenseSolver, `update` + `solve` only;
- cvxpy (if importable): the same QPs as a parametrized cvxpy problem compiled once, solved with
  piqp through cvxpy (else the first available of Clarabel/OSQP), so the ratio isolates what a
  general modelling layer costs; its first solve (the compile) is timed apart (`cvxpy_compile_ms`).

Figures are milliseconds: p50, p99, max over the steps. `bench_mpc` returns plain dicts and floats.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from runtime.controller.base import VehicleState
from runtime.controller.mpc.ltv_mpc import LtvMpcController, MpcParams
from runtime.controller.mpc.qp import PiqpDenseSolver, QPProblem, QPResult
from runtime.predictor.base import Forecast
from runtime.vehicle.params import VehicleParams

_HORIZON_S = 2.0
_SPACING_S = 0.1


def _stats(values_s: Sequence[float]) -> dict[str, float]:
    ms = np.asarray(values_s, dtype=float) * 1e3
    if ms.size == 0:
        return {"p50": math.nan, "p99": math.nan, "max": math.nan}
    return {
        "p50": float(np.percentile(ms, 50)),
        "p99": float(np.percentile(ms, 99)),
        "max": float(ms.max()),
    }


def _target(t: np.ndarray) -> np.ndarray:
    """1 m/s along x with a gentle weave and then a left arc: both curvature signs, changing."""
    t = np.asarray(t, dtype=float)
    x = t
    y = 0.3 * np.sin(2 * np.pi * t / 6.0) + np.where(t > 12.0, 0.08 * (t - 12.0) ** 2, 0.0)
    return np.stack([x, y], -1)


def record_inputs(
    vehicle: VehicleParams, params: MpcParams, n_steps: int
) -> list[tuple[VehicleState, Forecast]]:
    """Closed-loop (state, forecast) pairs of the MPC on the benchmark path (not timed)."""
    from runtime.vehicle.models import VehicleSim

    ctrl = LtvMpcController(params, vehicle)
    sim = VehicleSim(vehicle, VehicleState(0.0, -0.2, 0.1, 0.0, 1.0, 0.0))
    state = sim.state
    offsets = np.arange(0.0, _HORIZON_S + 1e-9, _SPACING_S)
    pairs = []
    for _ in range(n_steps):
        q = state.t + offsets
        forecast = Forecast(q, _target(q))
        pairs.append((state, forecast))
        state = sim.step(ctrl.step(state, forecast).command, params.dt)
    return pairs


class _Recorder(PiqpDenseSolver):
    """Keeps a copy of every problem it is given (only for the recording pass)."""

    def __init__(self) -> None:
        super().__init__()
        self.problems: list[QPProblem] = []

    def solve(self, problem: QPProblem) -> QPResult:
        self.problems.append(
            QPProblem(*(np.array(a, order="F" if a.ndim == 2 else "C") for a in _arrays(problem)))
        )
        return super().solve(problem)


def _arrays(p: QPProblem) -> tuple[np.ndarray, ...]:
    return (p.P, p.c, p.G, p.h_l, p.h_u, p.x_l, p.x_u)


def _time_piqp_bare(problems: list[QPProblem], settings: Any) -> tuple[list[float], list[np.ndarray]]:
    import piqp

    solver = piqp.DenseSolver()
    solver.settings.max_iter = settings.max_iter
    solver.settings.eps_abs = settings.eps_abs
    solver.settings.eps_rel = settings.eps_rel
    first = problems[0]
    solver.setup(
        np.asfortranarray(first.P), first.c, None, None, first.G, first.h_l, first.h_u, first.x_l, first.x_u
    )
    times, sols = [], []
    for p in problems:
        P = np.asfortranarray(p.P)
        t0 = time.perf_counter()
        solver.update(P=P, c=p.c, G=p.G, h_l=p.h_l, h_u=p.h_u, x_l=p.x_l, x_u=p.x_u)
        solver.solve()
        times.append(time.perf_counter() - t0)
        sols.append(np.array(solver.result.x))
    return times, sols


def _time_cvxpy(problems: list[QPProblem]) -> dict[str, Any] | None:
    try:
        import cvxpy as cp
    except ImportError:
        return None
    installed = cp.installed_solvers()
    name = next((s for s in ("PIQP", "CLARABEL", "OSQP") if s in installed), None)
    if name is None:
        return None
    n, _ = problems[0].shape
    # Parametrized once (DPP): 1/2 z'Pz = 1/2 |L' z|^2 with P = L L', so every QP of the sequence
    # only sets parameter values. Which bounds are infinite is part of the structure (the same
    # for every QP of a controller): only the finite sides become constraints.
    first = problems[0]
    rows_l, rows_u = np.flatnonzero(np.isfinite(first.h_l)), np.flatnonzero(np.isfinite(first.h_u))
    vars_l, vars_u = np.flatnonzero(np.isfinite(first.x_l)), np.flatnonzero(np.isfinite(first.x_u))
    z = cp.Variable(n)
    Lt = cp.Parameter((n, n))
    c = cp.Parameter(n)
    G_l, G_u = cp.Parameter((len(rows_l), n)), cp.Parameter((len(rows_u), n))
    h_l, h_u = cp.Parameter(len(rows_l)), cp.Parameter(len(rows_u))
    x_l, x_u = cp.Parameter(len(vars_l)), cp.Parameter(len(vars_u))
    prob = cp.Problem(
        cp.Minimize(0.5 * cp.sum_squares(Lt @ z) + c @ z),
        [G_l @ z >= h_l, G_u @ z <= h_u, z[vars_l] >= x_l, z[vars_u] <= x_u],
    )
    times, solver_times, sols = [], [], []
    compile_s = math.nan
    for i, p in enumerate(problems):
        Lt.value = np.linalg.cholesky(p.P + 1e-12 * np.eye(n)).T
        c.value = p.c
        G = np.asarray(p.G)
        G_l.value, G_u.value = G[rows_l], G[rows_u]
        h_l.value, h_u.value = p.h_l[rows_l], p.h_u[rows_u]
        x_l.value, x_u.value = p.x_l[vars_l], p.x_u[vars_u]
        t0 = time.perf_counter()
        prob.solve(solver=name)
        if i == 0:
            # The first solve compiles the problem (DPP canonicalisation): a one-off, not a solve's
            # cost; timed apart, and the first QP solved again for its time.
            compile_s = time.perf_counter() - t0
            t0 = time.perf_counter()
            prob.solve(solver=name)
        times.append(time.perf_counter() - t0)
        stats = prob.solver_stats
        solver_times.append(stats.solve_time if stats and stats.solve_time else math.nan)
        sols.append(None if z.value is None else np.array(z.value))
    return {
        "solver": name,
        "times": times,
        "solver_times": solver_times,
        "solutions": sols,
        "compile_s": compile_s,
    }


def bench_mpc(
    n_steps: int = 400,
    vehicle: VehicleParams | None = None,
    params: MpcParams | None = None,
    *,
    with_cvxpy: bool = True,
) -> dict[str, Any]:
    """Time our MPC step against piqp's bare solve and cvxpy on the same QPs; see the module doc."""
    from runtime.vehicle.params import load_vehicle

    if n_steps < 1:  # no QP to time: piqp's bare pass indexed the first of none (IndexError)
        raise ValueError(f"n_steps must be at least 1, got {n_steps}")

    vehicle = vehicle or load_vehicle()
    params = params or MpcParams()
    pairs = record_inputs(vehicle, params, n_steps)

    # Pass 1 (timed): our step, a fresh controller replaying the recorded inputs.
    ctrl = LtvMpcController(params, vehicle)
    wall, cpu, seam, failures = [], [], [], 0
    for state, forecast in pairs:
        c0, w0 = time.thread_time(), time.perf_counter()
        out = ctrl.step(state, forecast)
        wall.append(time.perf_counter() - w0)
        cpu.append(time.thread_time() - c0)
        seam.append(out.diagnostics.get("qp_solve_ms", math.nan) / 1e3)
        failures += out.status != "ok"

    # Pass 2 (not timed): the same sequence again, recording each QP.
    recorder = _Recorder()
    replay = LtvMpcController(params, vehicle, solver=recorder)
    for state, forecast in pairs:
        replay.step(state, forecast)
    problems = recorder.problems

    bare, bare_x = _time_piqp_bare(problems, params.solver)
    result: dict[str, Any] = {
        "n_steps": len(pairs),
        "qp_variables": problems[0].shape[0],
        "qp_constraints": problems[0].shape[1],
        "horizon": params.horizon,
        "control_horizon": params.control_horizon,
        "mpc_step_ms": _stats(wall),
        "mpc_step_cpu_ms": _stats(cpu),
        "qp_solve_ms": _stats(seam),
        "piqp_bare_ms": _stats(bare),
        "qp_failures": failures,
    }
    ratios = {
        "step_over_piqp_bare_p50": result["mpc_step_ms"]["p50"] / result["piqp_bare_ms"]["p50"],
        "seam_over_piqp_bare_p50": result["qp_solve_ms"]["p50"] / result["piqp_bare_ms"]["p50"],
    }
    cv = _time_cvxpy(problems) if with_cvxpy else None
    if cv is not None:
        result["cvxpy_solver"] = cv["solver"]
        result["cvxpy_ms"] = _stats(cv["times"])
        result["cvxpy_compile_ms"] = cv["compile_s"] * 1e3
        reported = [t for t in cv["solver_times"] if math.isfinite(t)]
        if reported:  # not every solver interface reports its own time
            result["cvxpy_solver_ms"] = _stats(reported)
        diffs = [
            float(np.abs(a - b).max()) for a, b in zip(cv["solutions"], bare_x, strict=True) if a is not None
        ]
        result["cvxpy_max_solution_diff"] = max(diffs) if diffs else math.nan
        ratios["cvxpy_over_step_p50"] = result["cvxpy_ms"]["p50"] / result["mpc_step_ms"]["p50"]
        ratios["cvxpy_over_piqp_bare_p50"] = result["cvxpy_ms"]["p50"] / result["piqp_bare_ms"]["p50"]
    result["ratios"] = ratios
    return result


def shipped_params(tracker_path: str | None = None) -> MpcParams:
    """The MPC parameters of the tracker file (`[controller.mpc]`): time what ships."""
    from runtime.config import validate
    from runtime.tracker_config import load_tracker

    tracker = load_tracker(tracker_path)
    return validate(MpcParams, tracker.controller.get("mpc", {}), f"{tracker.source}: controller.mpc")


if __name__ == "__main__":
    # python -m runtime.controller.timing [tracker.toml]: the shipped MPC, our step vs piqp vs cvxpy.
    import json
    import sys

    print(json.dumps(bench_mpc(params=shipped_params(sys.argv[1] if len(sys.argv) > 1 else None)), indent=2))
