"""The MPC's compiled kernels: numpy's rules where they replaced numpy calls, the QP they assemble
against its plain formulas, and no compile after the controller's construction."""

from __future__ import annotations

import math

import numpy as np
import pytest

from runtime.controller import cascade_kernel, reference_kernel
from runtime.controller.base import VehicleState
from runtime.controller.mpc import mpc_kernel, qp_kernel
from runtime.controller.mpc.ltv_mpc import LtvMpcController, MpcParams, condense
from runtime.controller.mpc.vehicle_model import DynamicErrorModel, KinematicErrorModel
from runtime.controller.pure_pursuit import PurePursuit
from runtime.controller.reference import build_path
from runtime.predictor.base import Forecast
from runtime.vehicle import VehicleParams, load_vehicle


@pytest.fixture(scope="module")
def vp() -> VehicleParams:
    return load_vehicle()


def test_interp_and_searchsorted_follow_numpy() -> None:
    rng = np.random.default_rng(0)
    for n in (2, 3, 5, 17):
        xp = np.cumsum(rng.uniform(0.01, 1.0, n))
        fp = rng.normal(0, 1, n)
        queries = np.concatenate([rng.uniform(xp[0] - 1, xp[-1] + 1, 50), xp, [np.nan, -np.inf, np.inf]])
        for q in queries:
            expected = float(np.interp(q, xp, fp))
            got = reference_kernel.interp(float(q), xp, fp)
            assert got == expected or (math.isnan(got) and math.isnan(expected)), (n, q)
            assert reference_kernel.searchsorted_right(xp, float(q)) == np.searchsorted(xp, q, side="right")
            assert reference_kernel.searchsorted_left(xp, float(q)) == np.searchsorted(xp, q, side="left")


def test_clip_keeps_nan_as_numpy_minimum_maximum() -> None:
    assert math.isnan(reference_kernel.clip(math.nan, -1.0, 1.0))
    assert reference_kernel.clip(3.0, -1.0, 1.0) == 1.0
    assert reference_kernel.clip(-3.0, -1.0, 1.0) == -1.0


def test_target_state_divides_by_zero_as_python_did() -> None:
    t, xy = np.array([0.0, 0.0]), np.array([[0.0, 0.0], [1.0, 0.0]])
    with pytest.raises(ZeroDivisionError):
        reference_kernel.target_state(t, xy, 0.5)


def _plain_qp(
    A, B, W, x0, u_prev, T, row, h_idx, sqrt_q, offsets, ks, corridor, max_steer, H_const, r_steer, u_ff
):
    """The condensed QP's rows from their definitions, with plain numpy (the reference)."""
    X = condense(A, B, W, x0, u_prev, T)
    N = len(B)
    ey = np.einsum("j,kjc->kc", row, X)
    eth = X[:, h_idx, :]
    Z = np.vstack([ey * sqrt_q[:N, None], eth * sqrt_q[N:, None]])
    ey_free = ey[:, 0].copy()
    if len(offsets):
        Z[:N, 0] -= sqrt_q[:N] * offsets
        ey_free -= offsets
    M, z = Z[:, 1:], Z[:, 0]
    H = M.T @ M + H_const
    f = M.T @ z
    if r_steer > 0:
        f += r_steer * (T.T @ (u_prev - u_ff))
    return 2 * H, 2 * f, ey[ks, 1:], -corridor - ey_free[ks], corridor - ey_free[ks], float(z @ z)


@pytest.mark.parametrize("model_name", ["kinematic", "dynamic"])
@pytest.mark.parametrize("with_options", [False, True])
def test_qp_build_equals_the_plain_formulas(vp: VehicleParams, model_name: str, with_options: bool) -> None:
    rng = np.random.default_rng(1)
    model = KinematicErrorModel.from_vehicle(vp) if model_name == "kinematic" else DynamicErrorModel(vp)
    N, Nc, n = 25, 4, model.nx
    A, B, W = model.discretize(rng.uniform(0.5, 2.0, N), rng.uniform(-0.4, 0.4, N), 0.05)
    x0, u_prev = rng.normal(0, 0.1, n), 0.05
    T = (np.arange(Nc)[None, :] <= np.arange(N)[:, None]).astype(float)
    sqrt_q = np.sqrt(rng.uniform(1, 100, 2 * N))
    ks = np.array([2, 5, 11, 24])  # not a regular stride
    offsets = rng.normal(0, 0.02, N) if with_options else np.empty(0)
    r_steer = 3.0 if with_options else 0.0
    u_ff = rng.normal(0, 0.1, N) if with_options else np.empty(0)
    H_const = np.eye(Nc) + r_steer * T.T @ T
    P, c, G = np.zeros((Nc + 1, Nc + 1)), np.zeros(Nc + 1), np.zeros((Nc + 2 * len(ks), Nc + 1), order="F")
    h_l, h_u = np.full(len(G), -np.inf), np.full(len(G), np.inf)
    lateral_index = 0 if model_name == "kinematic" else -1
    cost_free = mpc_kernel.qp_build(
        A, B, W, x0, u_prev, T, np.empty((N, n, 1 + Nc)), model.lateral_row, lateral_index,
        model.heading_index, sqrt_q, offsets, ks, 0.2, 0.5, H_const, r_steer, u_ff, np.empty((2 * N, 1 + Nc)),
        P, c, G, h_l, h_u,
    )  # fmt: skip
    P_ref, c_ref, G_ref, lo_ref, hi_ref, cost_ref = _plain_qp(
        A, B, W, x0, u_prev, T, model.lateral_row, model.heading_index, sqrt_q, offsets, ks, 0.2, 0.5,
        H_const, r_steer, u_ff,
    )  # fmt: skip
    m = len(ks)
    np.testing.assert_allclose(P[:Nc, :Nc], P_ref, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(c[:Nc], c_ref, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(G[Nc : Nc + m, :Nc], G_ref, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(G[Nc + m :, :Nc], G_ref, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(h_l[Nc : Nc + m], lo_ref, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(h_u[Nc + m :], hi_ref, rtol=1e-12, atol=1e-14)
    np.testing.assert_array_equal(h_l[:Nc], -0.5 - u_prev)
    np.testing.assert_array_equal(h_u[:Nc], 0.5 - u_prev)
    assert cost_free == pytest.approx(cost_ref, rel=1e-12)


def test_discretize_writes_every_entry_of_reused_buffers(vp: VehicleParams) -> None:
    model = KinematicErrorModel.from_vehicle(vp)
    v, kappa = np.array([0.5, 1.0, 2.0]), np.array([0.0, 0.3, -9.0])  # the last beyond the steering
    fresh = model.discretize(v, kappa, 0.05)
    dirty = tuple(np.full_like(x, np.nan) for x in fresh)
    model.discretize(v, kappa, 0.05, out=dirty)
    for a, b in zip(fresh, dirty, strict=True):
        np.testing.assert_array_equal(a, b)
    strided = (np.empty((3, 3, 3), order="F"), np.empty((3, 3), order="F"), np.empty((3, 3), order="F"))
    model.discretize(v, kappa, 0.05, out=strided)  # not views after a reshape: written back
    for a, b in zip(fresh, strided, strict=True):
        np.testing.assert_array_equal(a, b)


def _dispatchers() -> dict[str, object]:
    out = {}
    for mod in (reference_kernel, mpc_kernel, cascade_kernel, qp_kernel):
        for name in dir(mod):
            obj = getattr(mod, name)
            if hasattr(obj, "signatures") and getattr(obj, "__module__", "") == mod.__name__:
                out[f"{mod.__name__}.{name}"] = obj
    return out


def test_no_kernel_compiles_after_the_controllers_are_constructed(vp: VehicleParams, tracker) -> None:
    mpc = LtvMpcController(MpcParams(**tracker.controller["mpc"]), vp)
    pp = PurePursuit(PurePursuit.Params(**tracker.controller["pp"]), vp)
    before = {k: len(d.signatures) for k, d in _dispatchers().items()}  # type: ignore[attr-defined]
    t = np.arange(16) * 0.1
    forecasts = [
        Forecast(t, np.column_stack([t, 0.1 * t])),
        Forecast(t, np.zeros((16, 2))),  # hovering: the straight path to the target
        Forecast(t[::-1].copy(), np.column_stack([t, t])),  # not increasing: stop
        Forecast(t, np.column_stack([t, t])[:, ::-1]),  # a strided view of the points
    ]
    states = [
        VehicleState(0, 0, 0, 0, 1, 0),  # ints: converted, not another specialization
        VehicleState(0.0, 0.1, -0.2, 0.3, 0.0, 0.1),
        VehicleState(0.0, math.nan, 0.0, 0.0, 1.0, 0.0),  # bad state: fallback
    ]
    for fc in forecasts:
        for st in states:
            assert mpc.step(st, fc).status in ("ok", "fallback", "stop")
            assert pp.step(st, fc).status in ("ok", "fallback", "stop")
    after = {k: len(d.signatures) for k, d in _dispatchers().items()}  # type: ignore[attr-defined]
    assert after == before


def test_the_options_off_by_default_still_build_and_solve(vp: VehicleParams, tracker) -> None:
    t = np.arange(16) * 0.1
    fc = Forecast(t, np.column_stack([t, 0.2 * t * t]))
    state = VehicleState(0.0, 0.02, -0.05, 0.05, 1.0, 0.0)
    options = ({"nominal": "arc", "heading_window": 0.3, "curvature_gain": 0.5}, {"model": "dynamic"})
    for extra in ({}, *options, {"tail_curvature_tau": 2.0}, {"tail_curvature_tau": 2.0, "model": "dynamic"}):
        mpc = LtvMpcController(MpcParams(**{**tracker.controller["mpc"], **extra}), vp)
        out = mpc.step(state, fc)
        assert out.status == "ok" and out.diagnostics["qp_ok"] == 1.0, extra


def test_a_path_of_coincident_points_is_none_and_a_single_point_raises() -> None:
    xy = np.zeros((5, 2))
    assert build_path(Forecast(np.arange(5.0), xy), 1.0) is None
    with pytest.raises(ValueError):
        build_path(Forecast(np.arange(1.0), np.zeros((1, 2))), 1.0)
