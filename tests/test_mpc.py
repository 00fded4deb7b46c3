"""LTV-MPC: the error models' linearization and discretization, condensing, the QP seam, fallbacks."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from runtime.controller import make_controller
from runtime.controller.base import Command, VehicleState
from runtime.controller.mpc.ltv_mpc import LtvMpcController, MpcParams, condense, lifted_solve
from runtime.controller.mpc.qp import PiqpDenseSolver, PiqpSettings, QPProblem, QPResult, validate_problem
from runtime.controller.mpc.vehicle_model import DynamicErrorModel, KinematicErrorModel
from runtime.controller.reference import build_path
from runtime.errors import ConfigError
from runtime.predictor.base import Forecast
from runtime.vehicle import VehicleParams, load_vehicle
from runtime.vehicle.models import VehicleSim, dynamic_rates
from tests.test_controllers import circle, closed_loop, line


@pytest.fixture(scope="module")
def vp() -> VehicleParams:
    return load_vehicle()


def rk4_flow(f, x0: np.ndarray, dt: float, n: int = 200) -> np.ndarray:
    h = dt / n
    x = x0.astype(float)
    for _ in range(n):
        k1 = f(x)
        k2 = f(x + 0.5 * h * k1)
        k3 = f(x + 0.5 * h * k2)
        k4 = f(x + h * k3)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


# -- linearization ---------------------------------------------------------------------------------


@pytest.mark.parametrize(("v", "kappa"), [(1.0, 0.0), (1.0, 0.125), (2.0, -0.3), (0.4, 0.6)])
def test_kinematic_discretization_matches_finite_differences_of_the_nonlinear_flow(
    vp: VehicleParams, v: float, kappa: float
) -> None:
    model = KinematicErrorModel.from_vehicle(vp)
    dt = 0.05
    A, B, W = model.discretize(v, kappa, dt)
    delta_r = float(np.arctan(0.5 * vp.geometry.wheelbase * kappa))
    x_star = np.array([0.0, 0.0, delta_r])  # the linearisation point is an equilibrium

    def flow(x0: np.ndarray, u: float) -> np.ndarray:
        return rk4_flow(lambda x: model.continuous(x, u, v, kappa), x0, dt)

    eps = 1e-6
    A_fd = np.column_stack(
        [(flow(x_star + eps * e, delta_r) - flow(x_star - eps * e, delta_r)) / (2 * eps) for e in np.eye(3)]
    )
    B_fd = (flow(x_star, delta_r + eps) - flow(x_star, delta_r - eps)) / (2 * eps)
    np.testing.assert_allclose(A, A_fd, atol=1e-7)
    np.testing.assert_allclose(B, B_fd, atol=1e-7)
    # Affine part: the discrete model reproduces the equilibrium.
    np.testing.assert_allclose(A @ x_star + B * delta_r + W, flow(x_star, delta_r), atol=1e-10)


def test_discretize_is_vectorized_over_the_horizon(vp: VehicleParams) -> None:
    model = KinematicErrorModel.from_vehicle(vp)
    v = np.array([0.5, 1.0, 1.5])
    kappa = np.array([0.0, 0.2, -0.1])
    A, B, W = model.discretize(v, kappa, 0.05)
    assert A.shape == (3, 3, 3) and B.shape == (3, 3) and W.shape == (3, 3)
    for i in range(3):
        Ai, Bi, Wi = model.discretize(float(v[i]), float(kappa[i]), 0.05)
        np.testing.assert_allclose(A[i], Ai)
        np.testing.assert_allclose(B[i], Bi)
        np.testing.assert_allclose(W[i], Wi)


def _dynamic_error_flow(vp: VehicleParams, v: float, kappa: float, tau: float):
    """Eq. 8 (the simulator's rates) rewritten in path errors, x = [e_y, e_y', e_th, e_th', delta]."""

    def f(x: np.ndarray, u: float) -> np.ndarray:
        _, e_y_rate, e_th, e_th_rate, delta = x
        # Small-angle error kinematics: e_y' = v_y + v e_theta, e_theta' = r - v kappa.
        v_y, r = e_y_rate - v * e_th, e_th_rate + v * kappa
        _, dv_y, dr = dynamic_rates(v, v_y, r, delta, v, vp)
        return np.array([e_y_rate, dv_y + v * e_th_rate, e_th_rate, dr, (u - delta) / tau])

    return f


@pytest.mark.parametrize(("v", "kappa"), [(1.5, 0.0), (1.5, 0.2), (1.0, -0.5), (2.0, 0.9)])
def test_dynamic_error_model_is_eq8_linearized_at_the_reference_turn(
    vp: VehicleParams, v: float, kappa: float
) -> None:
    """A_c, B_c are the Jacobian of Eq. 8 (via the simulator's rates) in path errors at the steady
    turn on the path (e = 0, delta_r = atan(kappa L / 2)), and A_c x* + B_c u + W_c reproduces the
    rates there. The small-angle form (linear in delta and kappa) was its Jacobian at kappa = 0
    only: 23 % too stiff in the tyre terms and 8 % short of Eq. 2's steering at kappa = 0.9."""
    model = DynamicErrorModel.from_vehicle(vp)
    A, B, W = model.continuous_matrices(np.array(v), np.array(kappa))
    f = _dynamic_error_flow(vp, v, kappa, model.tau)
    delta_r = math.atan(0.5 * vp.geometry.wheelbase * kappa)
    x_star = np.array([0.0, 0.0, 0.0, 0.0, delta_r])
    eps = 1e-6
    J = np.column_stack(
        [(f(x_star + eps * e, delta_r) - f(x_star - eps * e, delta_r)) / (2 * eps) for e in np.eye(5)]
    )
    np.testing.assert_allclose(A, J, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(A @ x_star + B * delta_r + W, f(x_star, delta_r), atol=1e-9)
    assert B[4] == pytest.approx(1.0 / vp.steering.tau)
    assert model.feedforward(np.array(kappa)) == pytest.approx(delta_r)


@pytest.mark.parametrize(("v", "steer"), [(1.0, 0.3), (1.0, 0.5), (2.0, 0.3)])
def test_the_dynamic_error_model_predicts_the_simulated_steady_turn(
    vp: VehicleParams, v: float, steer: float
) -> None:
    """On the circle the simulated vehicle drives at a constant steering, from its measured
    state (body heading: the model has the lateral velocity), the prediction stays on it over
    the 1.5 s horizon. The small-angle model predicted 16 / 76 / 56 mm outwards."""
    sim = VehicleSim(vp, VehicleState(0.0, 0.0, 0.0, 0.0, v, steer))
    for _ in range(100):
        st = sim.step(Command(v, steer), 0.05)
    beta = math.atan2(st.lateral_speed, st.speed)
    kappa = st.yaw_rate / math.hypot(st.speed, st.lateral_speed)  # of the mid-point's path
    model = DynamicErrorModel.from_vehicle(vp)
    n, dt = 30, 0.05
    A, B, W = model.discretize(np.full(n, st.speed), np.full(n, kappa), dt)
    x = model.initial_state(0.0, -beta, kappa, st)  # on the circle, along it
    worst = 0.0
    for k in range(n):
        x = A[k] @ x + B[k] * steer + W[k]
        worst = max(worst, abs(float(model.lateral_row @ x)))
    assert worst < 0.004  # 0.5 / 0.1 / 2.7 mm


@pytest.mark.parametrize(("v", "steer"), [(1.0, 0.3), (2.0, 0.3)])
def test_the_dynamic_mpc_counts_the_sideslip_once(vp: VehicleParams, v: float, steer: float) -> None:
    """The MPC's own free prediction (steering held) for a vehicle in a steady turn on the circle
    it drives: the dynamic model holds the lateral velocity, so the initial heading error must be
    the body's. With the course's (use_course, which the kinematic model needs) the sideslip was
    counted twice: 12 / 92 mm outside the turn after 1.5 s (now 0.6 / 3.6 mm; kinematic 0.1 / 1.9)."""
    sim = VehicleSim(vp, VehicleState(0.0, 0.0, 0.0, 0.0, v, steer))
    for _ in range(100):
        st = sim.step(Command(v, steer), 0.05)
    beta = math.atan2(st.lateral_speed, st.speed)
    radius = math.hypot(st.speed, st.lateral_speed) / st.yaw_rate
    # The vehicle at the origin, its course along +x: on circle(radius)'s start, along it.
    state = VehicleState(0.0, 0.0, 0.0, -beta, st.speed, st.steer, st.yaw_rate, st.lateral_speed)
    fc = circle(radius, v)(0.0)
    for model in ("dynamic", "kinematic"):
        mpc = LtvMpcController(MpcParams(model=model, horizon=30, control_horizon=4), vp)
        path = build_path(fc, vp.max_curvature, mpc.params.curvature_window)
        assert path is not None
        mpc._build(state, path, v, st.steer)
        free = mpc.R[:, :, 0] @ mpc.model.lateral_row  # e_y of the reference point, steps 1..N
        assert np.abs(free).max() < 0.006, model


def test_the_mpc_refuses_a_reversing_cascade(vp: VehicleParams) -> None:
    """The speed plan is floored at +min_speed for the linearisation: with a negative cascade
    min_speed the MPC would predict forward motion while reversing. A config error names it."""
    with pytest.raises(ConfigError, match=r"cascade: .*cascade\.min_speed = -0\.5: the MPC does not"):
        make_controller("mpc", {"cascade": {"min_speed": -0.5}}, vp)
    make_controller("mpc", {"cascade": {"min_speed": 0.0}}, vp)  # a standstill floor is fine


def test_dynamic_discretization_is_the_exact_zero_order_hold(vp: VehicleParams) -> None:
    from scipy.linalg import expm

    model = DynamicErrorModel.from_vehicle(vp)
    dt = 0.05
    v, kappa = np.array([1.0, 1.0, 1.5]), np.array([0.1, -0.2, 0.1])
    Ad, Bd, Wd = model.discretize(v, kappa, dt)
    for i in range(3):
        A, B, W = model.continuous_matrices(v[i], kappa[i])
        M = np.zeros((7, 7))
        M[:5, :5], M[:5, 5], M[:5, 6] = A, B, W
        E = expm(M * dt)
        np.testing.assert_allclose(Ad[i], E[:5, :5], atol=1e-12)
        np.testing.assert_allclose(Bd[i], E[:5, 5], atol=1e-12)
        np.testing.assert_allclose(Wd[i], E[:5, 6], atol=1e-12)
    assert np.all(np.abs(np.linalg.eigvals(Ad)) <= 1.0 + 1e-9)


def test_the_dynamic_discretization_reuses_its_exponentials_unchanged(
    vp: VehicleParams, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The memo of matrix exponentials gives what a fresh model computes, to the bit, and stays
    within its bound."""
    import runtime.controller.mpc.vehicle_model as vm

    rng = np.random.default_rng(3)
    kept = DynamicErrorModel.from_vehicle(vp)
    for _ in range(20):  # horizons sharing some rounded points with the ones before, not all
        v = rng.uniform(0.8, 1.2, 30)
        kappa = rng.uniform(-0.3, 0.3, 30)
        got = kept.discretize(v, kappa, 0.05)
        fresh = DynamicErrorModel.from_vehicle(vp).discretize(v, kappa, 0.05)
        for a, b in zip(got, fresh, strict=True):
            np.testing.assert_array_equal(a, b)
    assert 0 < len(kept._expm_memo) <= 9 * 61  # speeds 0.8-1.2 by 0.05, curvatures by 0.01
    monkeypatch.setattr(vm, "_EXPM_MEMO_SIZE", 40)
    for _ in range(5):
        kept.discretize(rng.uniform(0.3, 3.0, 30), rng.uniform(-0.9, 0.9, 30), 0.05)
        assert len(kept._expm_memo) <= 40


# -- condensing ------------------------------------------------------------------------------------


def test_lifted_solve_equals_the_recursion() -> None:
    rng = np.random.default_rng(0)
    for n_steps in (1, 2, 7, 25, 33):
        A = rng.normal(0, 0.5, (n_steps, 3, 3))
        R = rng.normal(0, 1, (n_steps, 3, 4))
        expected = R.copy()
        for k in range(1, n_steps):
            expected[k] += A[k] @ expected[k - 1]
        np.testing.assert_allclose(lifted_solve(A, R.copy()), expected, atol=1e-12)


def test_condensed_prediction_equals_simulating_the_discrete_model(vp: VehicleParams) -> None:
    model = KinematicErrorModel.from_vehicle(vp)
    N, Nc = 20, 6
    rng = np.random.default_rng(1)
    A, B, W = model.discretize(rng.uniform(0.5, 2.0, N), rng.uniform(-0.3, 0.3, N), 0.05)
    x0, u_prev = np.array([0.2, -0.1, 0.05]), 0.03
    T = (np.arange(Nc)[None, :] <= np.arange(N)[:, None]).astype(float)
    du = rng.normal(0, 0.02, Nc)
    X = condense(A, B, W, x0, u_prev, T)
    x, u = x0, u_prev
    for k in range(N):
        if k < Nc:
            u = u + du[k]
        x = A[k] @ x + B[k] * u + W[k]
        np.testing.assert_allclose(X[k, :, 0] + X[k, :, 1:] @ du, x, atol=1e-12)


# -- the QP seam -----------------------------------------------------------------------------------


def small_qp() -> QPProblem:
    return QPProblem(
        P=np.array([[2.0, 0.0], [0.0, 2.0]]),
        c=np.array([1.0, -1.0]),
        G=np.array([[1.0, 1.0]], order="F"),
        h_l=np.array([-np.inf]),
        h_u=np.array([0.25]),
        x_l=np.array([-1.0, -1.0]),
        x_u=np.array([1.0, 1.0]),
    )


def test_piqp_solves_and_reuses_its_solver() -> None:
    solver = PiqpDenseSolver()
    for _ in range(3):
        res = solver.solve(small_qp())
        assert res.ok
        np.testing.assert_allclose(res.x, [-0.5, 0.5], atol=1e-6)
    assert (solver.setups, solver.updates) == (1, 2)
    bigger = QPProblem(
        np.eye(3) * 2, np.ones(3), np.ones((1, 3)), np.array([-1.0]), np.array([1.0]), -np.ones(3), np.ones(3)
    )
    assert solver.solve(bigger).ok
    assert solver.setups == 2  # new dimensions: a fresh setup


@pytest.mark.parametrize(
    "corrupt",
    [
        lambda p: p.P.__setitem__((0, 0), np.nan),
        lambda p: p.c.__setitem__(1, np.inf),
        lambda p: p.G.__setitem__((0, 1), np.nan),
        lambda p: p.h_u.__setitem__(0, np.nan),
        lambda p: setattr(p, "c", np.ones(3)),
        lambda p: setattr(p, "x_l", np.array([2.0, -1.0])),
        lambda p: setattr(p, "G", np.ones((1, 3))),
        lambda p: p.h_l.__setitem__(0, np.inf),
        lambda p: p.x_u.__setitem__(1, -np.inf),
        lambda p: setattr(p, "G", np.asfortranarray(np.full((1, 2), np.nan))),
    ],
)
def test_bad_problems_are_rejected_before_piqp_sees_them(corrupt) -> None:
    solver = PiqpDenseSolver()
    assert solver.solve(small_qp()).ok
    bad = small_qp()
    corrupt(bad)
    assert validate_problem(bad)
    res = solver.solve(bad)
    assert res.status == "invalid_problem" and not res.ok
    assert solver.solve(small_qp()).ok  # the solver is still usable (and nothing crashed)


def _numpy_verdict(p: QPProblem) -> str:
    """The check as numpy reductions (what the compiled check replaced), for comparison."""
    if not np.isfinite(p.P.sum() + p.c.sum() + p.G.sum()):
        return "P, c or G has NaN or inf"
    for name, lo, hi in (("h", p.h_l, p.h_u), ("x", p.x_l, p.x_u)):
        if not np.all(lo <= hi):
            return f"{name} bounds: NaN, or lower above upper"
        if lo.size and (lo.max() == np.inf or hi.min() == -np.inf):
            return f"{name} bounds exclude every value (lower +inf or upper -inf)"
    return ""


_SPECIALS = st.sampled_from([0.0, 1.0, -1.0, 1e308, np.inf, -np.inf, np.nan])


@given(st.lists(st.tuples(st.integers(0, 6), st.integers(0, 1), _SPECIALS), max_size=4))
@settings(max_examples=300, deadline=None)
def test_the_compiled_check_agrees_with_numpy(edits) -> None:
    p = small_qp()
    arrays = [p.P, p.c, p.G, p.h_l, p.h_u, p.x_l, p.x_u]
    for which, index, value in edits:  # a few entries anywhere set to special values
        a = arrays[which].reshape(-1, order="A")
        a[index % a.size] = value
    with np.errstate(all="ignore"):
        assert validate_problem(p) == _numpy_verdict(p)


def test_a_problem_of_another_dtype_is_refused() -> None:
    p = small_qp()
    p.c = np.array([1, -1])
    assert "float64" in validate_problem(p)
    assert PiqpDenseSolver().solve(p).status == "invalid_problem"


def test_an_infeasible_problem_fails_cleanly_and_the_next_one_solves() -> None:
    solver = PiqpDenseSolver()
    bad = small_qp()
    bad.G = np.array([[1.0, 0.0], [-1.0, 0.0]], order="F")
    bad.h_l = np.array([-np.inf, -np.inf])
    bad.h_u = np.array([-0.5, -0.5])  # x0 <= -0.5 and x0 >= 0.5
    res = solver.solve(bad)
    assert res.status == "primal_infeasible"
    assert solver.solve(small_qp()).ok
    assert solver.setups == 2  # no update on top of a failed solve


# -- the controller --------------------------------------------------------------------------------


class FailingSolver:
    """A solver seam that fails on demand (to exercise the fallback without crafting bad QPs)."""

    def __init__(self) -> None:
        self.inner = PiqpDenseSolver()
        self.fail = False

    def solve(self, problem: QPProblem) -> QPResult:
        return QPResult(status="numerics", reason="forced") if self.fail else self.inner.solve(problem)


def moving_state(t: float = 0.0, y: float = 0.0, steer: float = 0.0) -> VehicleState:
    return VehicleState(t=t, x=t, y=y, heading=0.0, speed=1.0, steer=steer)


def test_fallback_uses_the_previous_plan_then_holds(vp: VehicleParams) -> None:
    solver = FailingSolver()
    mpc = LtvMpcController(MpcParams(), vp, solver=solver)
    fc = line(1.0)
    first = mpc.step(moving_state(0.0, y=0.4), fc(0.0))  # off the path: a non-trivial plan
    assert first.status == "ok"
    plan = mpc._plan.copy()
    solver.fail = True
    outs = [mpc.step(moving_state(0.05 * k, y=0.4), fc(0.05 * k)) for k in range(1, 12)]
    assert all(o.status == "fallback" for o in outs)
    assert [o.diagnostics["qp_failures"] for o in outs] == list(range(1, 12))
    nc = mpc.params.control_horizon
    for k, o in enumerate(outs[: nc - 1], start=1):
        assert o.diagnostics["fallback"] == 1.0
        assert o.command.steer == pytest.approx(plan[k])
    held = outs[nc - 1].command.steer
    for o in outs[nc - 1 :]:
        assert o.diagnostics["fallback"] == 2.0
        assert o.command.steer == held
    # A held steering is not driven on: the speed ramps down at the deceleration limit from the
    # last command (with the QP failing for good the vehicle circled on its last angle, at speed).
    step = mpc.cascade.max_decel * mpc.params.dt
    speeds = [o.command.speed for o in outs[nc - 2 :]]
    assert all(b == pytest.approx(max(a - step, 0.0)) for a, b in itertools.pairwise(speeds)), speeds
    solver.fail = False
    back = mpc.step(moving_state(0.6, y=0.4), fc(0.6))
    assert back.status == "ok" and back.diagnostics["fallback"] == 0.0
    assert abs(back.command.steer - held) <= mpc.max_increment + 1e-9


@pytest.mark.parametrize("gap_periods", [0.25, 0.5, 0.1])
def test_steps_sooner_than_a_period_keep_the_steering_rate(vp: VehicleParams, gap_periods: float) -> None:
    """The distributed controller's phase-locked ticks may come a quarter period apart: the
    per-period increment bound, applied per tick, commanded 4.8 rad/s against the servo's 1.2."""
    mpc = LtvMpcController(MpcParams(), vp)
    fc = line(1.0)
    dt = mpc.params.dt
    first = mpc.step(moving_state(0.0, y=0.8), fc(0.0)).command.steer  # far off: steers at the bound
    t, u = 0.0, first
    for _ in range(8):
        t += gap_periods * dt
        nxt = mpc.step(moving_state(t, y=0.8), fc(t)).command.steer
        assert abs(nxt - u) <= mpc.max_increment * gap_periods + 1e-12
        u = nxt
    assert abs(u - first) > 0  # it still steers, at the rate it may
    later = mpc.step(moving_state(t + dt, y=0.8), fc(t + dt)).command.steer
    assert abs(later - u) <= mpc.max_increment + 1e-9  # a whole period: the QP's own bound


def test_a_nan_state_falls_back_without_exception_or_crash(vp: VehicleParams) -> None:
    mpc = LtvMpcController(MpcParams(), vp)
    fc = line(1.0)
    ok = mpc.step(moving_state(), fc(0.0))
    bad = VehicleState(t=0.05, x=float("nan"), y=0.0, heading=0.0, speed=float("inf"), steer=0.0)
    out = mpc.step(bad, fc(0.05))
    assert out.status == "fallback"
    assert out.diagnostics["bad_states"] == 1.0 and out.diagnostics["fallback"] == 1.0
    assert math.isfinite(out.command.steer) and math.isfinite(out.command.speed)
    assert abs(out.command.steer - ok.command.steer) <= mpc.max_increment + 1e-12
    assert out.command.speed <= ok.command.speed
    assert mpc.step(moving_state(0.1), fc(0.1)).status == "ok"


def test_a_nan_problem_reaching_the_solver_is_a_fallback(vp: VehicleParams) -> None:
    class Corrupting(PiqpDenseSolver):
        def solve(self, problem: QPProblem) -> QPResult:
            problem.c[0] = np.nan  # as if the linearisation had overflowed
            return super().solve(problem)

    mpc = LtvMpcController(MpcParams(), vp, solver=Corrupting())
    out = mpc.step(moving_state(y=0.3), line(1.0)(0.0))
    assert out.status == "fallback" and out.diagnostics["qp_failures"] == 1.0
    assert mpc.solver.setups == 0  # piqp never saw it


def test_a_real_solver_failure_is_a_fallback(vp: VehicleParams) -> None:
    mpc = LtvMpcController(MpcParams(solver=PiqpSettings(max_iter=1)), vp)
    out = mpc.step(moving_state(y=0.5), line(1.0)(0.0))
    assert out.status == "fallback" and out.diagnostics["qp_ok"] == 0.0
    assert out.diagnostics["fallback"] == 2.0  # no plan yet: hold the measured steering


def test_a_fallback_on_the_last_plan_keeps_the_turns_steering_bound(vp: VehicleParams) -> None:
    """10 m behind a line target and 2 m to its side, speeding up at the acceleration limit (a
    vehicle that does what it is told) while the plan turns in at the lateral limit's steering
    bound; the QP then fails for three steps. The last plan's inputs were bounded at its own
    speed; the speed has risen since, and played back unbounded they steered up to 0.042 rad
    beyond this step's bound (2.28 m/s^2 against the limit of 2)."""
    wheelbase, dt = vp.geometry.wheelbase, 0.05
    solver = FailingSolver()
    mpc = LtvMpcController(MpcParams(), vp, solver=solver)
    fc = line(1.0)
    x, y, heading, speed, steer = -10.0, -2.0, 0.0, 1.2, 0.0
    fallbacks, beyond = 0, 0
    for k in range(40):
        t = k * dt
        solver.fail = 25 <= k < 28
        plan, age = mpc._plan, mpc._plan_age + 1
        out = mpc.step(VehicleState(t, x, y, heading, speed, steer), fc(t))
        v, u = out.command.speed, out.command.steer
        bound = max(min(mpc.max_steer, mpc.cascade.turn_steer_limit(max(v, speed))), abs(steer))
        assert abs(u) <= bound + 1e-9, (k, out.status, u, bound)
        if out.status == "fallback":
            assert out.diagnostics["fallback"] == 1.0  # on the last plan, not holding
            fallbacks += 1
            beyond += plan is not None and abs(plan[age]) > bound + 1e-3
        x, y = x + speed * dt * math.cos(heading), y + speed * dt * math.sin(heading)
        heading += speed * 2.0 * math.tan(steer) / wheelbase * dt
        speed, steer = v, u
    assert fallbacks == 3
    assert beyond >= 1, "the plan never left the bound: the case does not test it"


def test_late_solves_fall_back_when_a_deadline_is_set(vp: VehicleParams) -> None:
    mpc = LtvMpcController(MpcParams(deadline_ms=1e-6), vp)
    out = mpc.step(moving_state(), line(1.0)(0.0))
    assert out.status == "fallback" and out.diagnostics["qp_late"] == 1.0


def test_an_unusable_forecast_stops_the_vehicle(vp: VehicleParams) -> None:
    mpc = LtvMpcController(MpcParams(), vp)
    bad = Forecast(np.array([0.0, 0.1]), np.array([[0.0, 0.0], [np.nan, 0.0]]))
    speeds = []
    for k in range(40):
        out = mpc.step(moving_state(0.05 * k), bad)
        assert out.status == "stop" and out.command.steer == 0.0
        speeds.append(out.command.speed)
    assert np.all(np.diff(speeds) <= 0) and speeds[-1] == 0.0
    assert -np.diff(speeds).max() <= vp.drive.max_decel * mpc.params.dt + 1e-12


def test_steering_and_increment_bounds_hold_at_every_step(vp: VehicleParams) -> None:
    # A start 1.5 m beside a tight circle makes both bounds active.
    mpc = LtvMpcController(MpcParams(), vp)
    run = closed_loop(mpc, circle(3.0, 1.0), vp, seconds=12.0, start=(0.0, -1.5, 0.0))
    steer = np.array([o.command.steer for o in run.outputs])
    prev = np.concatenate([[0.0], steer[:-1]])
    assert np.abs(steer).max() <= vp.steering.max_angle + 1e-9
    assert np.abs(steer - prev).max() <= mpc.max_increment + 1e-9
    assert np.isclose(np.abs(steer).max(), vp.steering.max_angle) or np.isclose(
        np.abs(steer - prev).max(), mpc.max_increment
    )
    assert all(o.status == "ok" for o in run.outputs)
    assert max(o.diagnostics["slack"] for o in run.outputs) > 0  # the soft corridor was used
    assert run.errors[-40:].max() < 0.05


def test_the_dynamic_error_model_tracks_too(vp: VehicleParams) -> None:
    mpc = LtvMpcController(MpcParams(model="dynamic"), vp)
    run = closed_loop(mpc, circle(5.0, 1.5), vp, seconds=12.0)
    assert all(o.status == "ok" for o in run.outputs)
    assert run.errors[-100:].max() < 0.05


# -- the prediction model against the simulator, the reference's heading, the curvature bias --------


def test_the_lagged_kinematic_model_predicts_the_simulated_vehicle(vp: VehicleParams) -> None:
    # The kinematic error model with the servo's first-order lag as a state, from the measured
    # course, against the dynamic simulator (tyres, servo lag and rate limit) over the MPC's 1.5 s
    # horizon at 1 m/s, for steering walks within the increment bound: the vehicle is not where
    # the MPC loses accuracy (docs/control.md "Formulation": the reference's geometry is).
    model = KinematicErrorModel.from_vehicle(vp)
    dt, n, v = 0.05, 30, 1.0
    rng = np.random.default_rng(0)
    worst = 0.0
    for _ in range(10):
        sim = VehicleSim(vp, VehicleState(0.0, 0.0, 0.0, 0.0, v, 0.0))
        for _ in range(40):
            sim.step(Command(v, 0.0), dt)
        u = np.clip(np.cumsum(rng.uniform(-1.0, 1.0, n) * vp.steering.max_rate * dt), -0.3, 0.3)
        st = sim.state
        A, B, W = model.discretize(np.full(n, v), np.zeros(n), dt)
        x = model.initial_state(0.0, st.heading + math.atan2(st.lateral_speed, st.speed), 0.0, st)
        for k in range(n):
            x = A[k] @ x + B[k] * u[k] + W[k]
            actual = sim.step(Command(v, float(u[k])), dt)
            worst = max(worst, abs(x[0] - (actual.y - st.y)))
    assert worst < 0.03  # 2.1 cm at worst, 0.8 cm rms after 1.5 s


def test_the_chord_heading_is_exact_on_a_circle_and_averages_a_wobble(vp: VehicleParams) -> None:
    mpc = LtvMpcController(MpcParams(heading_window=0.5), vp)
    fc = circle(5.0, 1.0)(0.0)
    path = build_path(fc, vp.max_curvature, 0.5)
    assert path is not None
    for s in (0.0, 0.05, 0.3, 1.0, 1.95):  # the path's ends included (the vehicle is near its start)
        assert mpc._chord_heading(path, s, path.heading_at(s)) == pytest.approx(s / 5.0, abs=2e-3)
    # A 5 mm wobble on points 0.1 m apart turns single segments by ~0.1 rad; the chord over 0.5 m
    # sees a fifth of it.
    wobble = fc.xy + np.outer(0.005 * (-1.0) ** np.arange(len(fc.t)), [0.0, 1.0])
    noisy = build_path(Forecast(fc.t, wobble), vp.max_curvature, 0.5)
    assert noisy is not None
    local = abs(noisy.heading_at(0.25) - 0.05)  # a segment's middle: that segment's direction
    chord = abs(mpc._chord_heading(noisy, 0.25, noisy.heading_at(0.25)) - 0.05)
    assert local > 0.05 and chord < 0.25 * local


@pytest.mark.parametrize("target", [circle(5.0, 1.5), line(1.0, 0.3)])
def test_the_arc_nominal_tracks_like_the_path(vp: VehicleParams, target) -> None:
    errors = {}
    for nominal in ("path", "arc"):
        mpc = LtvMpcController(MpcParams(nominal=nominal, heading_window=0.5), vp)
        run = closed_loop(mpc, target, vp, seconds=10.0)
        assert all(o.status == "ok" for o in run.outputs)
        errors[nominal] = run.errors[-100:].max()
    assert errors["arc"] < 0.05 and errors["arc"] < errors["path"] + 0.01


class _UnderCurved:
    """A forecast from the target's true position and tangent on a circle that bends only
    `share` as much as the circle: what ATP does in paper.toml's curve, in closed form."""

    def __init__(self, radius: float, v: float, share: float) -> None:
        self.radius, self.v, self.share = radius, v, share

    def __call__(self, t: float) -> Forecast:
        phi0 = self.v * t / self.radius
        p0 = np.array([self.radius * math.sin(phi0), self.radius * (1.0 - math.cos(phi0))])
        q = np.arange(0.0, 2.0 + 1e-9, 0.1)
        r = self.radius / self.share
        h = phi0 + self.v * q / r
        xy = p0 + np.stack([r * (np.sin(h) - math.sin(phi0)), r * (math.cos(phi0) - np.cos(h))], -1)
        return Forecast(t + q, xy)

    def position(self, t: np.ndarray) -> np.ndarray:
        return circle(self.radius, self.v).position(t)

    @property
    def speed(self) -> float:
        return self.v


def test_the_curvature_bias_removes_the_offset_of_an_under_curved_forecast(vp: VehicleParams) -> None:
    target = _UnderCurved(8.0, 1.0, share=0.4)
    base = {"q_lateral": 400.0, "q_heading": 1.0, "control_horizon": 3, "trust_horizon": 0.3}
    plain = closed_loop(LtvMpcController(MpcParams(**base), vp), target, vp, seconds=20.0)
    params = MpcParams(**base, curvature_gain=2.0, curvature_error_clip=0.02, curvature_bias_max=0.25)
    biased = closed_loop(LtvMpcController(params, vp), target, vp, seconds=20.0)
    assert all("curvature_bias" not in o.diagnostics for o in plain.outputs)  # off by default
    bias = np.array([o.diagnostics["curvature_bias"] for o in biased.outputs])
    # Bounded, at most gain x clip x dt per step, and turning the same way as the curve (left).
    assert np.abs(bias).max() <= 0.25 + 1e-12
    assert np.abs(np.diff(bias)).max() <= 2.0 * 0.02 * params.dt + 1e-12
    assert bias[-40:].mean() > 0.02
    assert biased.errors[-100:].mean() < 0.5 * plain.errors[-100:].mean()


def test_the_side_by_side_benchmark_reports_its_ratios_on_the_same_qps() -> None:
    """`ugv bench mpc`'s figures (issue 4): our step, piqp bare and cvxpy on the same QPs."""
    from runtime.controller.timing import bench_mpc, shipped_params

    r = bench_mpc(40, params=shipped_params())
    assert r["qp_failures"] == 0
    assert set(r["ratios"]) == {
        "step_over_piqp_bare_p50", "seam_over_piqp_bare_p50",
        "cvxpy_over_step_p50", "cvxpy_over_piqp_bare_p50",
    }  # fmt: skip
    assert all(math.isfinite(v) and v > 0 for v in r["ratios"].values())
    assert r["cvxpy_max_solution_diff"] < 1e-4  # the same problems: the same solutions


def test_the_tail_curvature_bends_the_untrusted_horizon_with_a_persisting_curve(vp: VehicleParams) -> None:
    """tail_curvature_tau: beyond the trust horizon the reference keeps the forecasts' low-passed
    curvature (a steady curve's), instead of going straight; off by default."""
    radius = 5.0
    base = {"trust_horizon": 0.3, "curvature_window": 0.5}
    plain = LtvMpcController(MpcParams(**base), vp)
    bent = LtvMpcController(MpcParams(**base, tail_curvature_tau=0.5), vp)
    run_plain = closed_loop(plain, circle(radius, 1.0), vp, seconds=6.0)
    run_bent = closed_loop(bent, circle(radius, 1.0), vp, seconds=6.0)
    tail = bent._straight_from
    assert 0 < tail < bent.N
    assert np.all(plain._kappa[tail:] == 0.0)  # straight beyond the trust horizon
    # After 6 s (12 time constants) on the circle the tail is the circle's curvature, within the
    # path's own curvature estimate (0.5 m window), and turns the same way (left).
    assert bent._kappa[tail:] == pytest.approx(np.full(bent.N - tail, 1.0 / radius), rel=0.1)
    # And the bent reference tracks the circle at least as well as the straight one.
    assert run_bent.errors[-40:].mean() <= run_plain.errors[-40:].mean() + 1e-3


def test_the_tail_curvature_forgets_a_wobble(vp: VehicleParams) -> None:
    """A forecast whose curvature alternates in sign every step averages to ~0 in the tail."""
    mpc = LtvMpcController(MpcParams(trust_horizon=0.3, tail_curvature_tau=2.0), vp)
    state = VehicleState(0.0, 0.0, 0.0, 0.0, 1.0, 0.0)
    t = np.arange(31) * 0.1
    tails = []
    for k in range(60):
        sign = 1.0 if k % 2 else -1.0
        fc = Forecast(t + k * 0.05, np.column_stack([t, sign * 0.1 * t * t]))
        mpc.step(state, fc)
        tails.append(mpc._tail)
    assert abs(tails[-1]) < 0.1 * 0.2  # the alternating curvature is +-0.2 /m at the start


@pytest.mark.parametrize(
    ("model", "nominal"), [("kinematic", "path"), ("dynamic", "path"), ("kinematic", "arc")]
)
def test_a_gap_beyond_the_horizons_reach_is_planned_at_its_reach(
    vp: VehicleParams, model: str, nominal: str
) -> None:
    """The plan is given at most approach_heading x the horizon's distance (the speed plan's sum
    of v_k dt) of a lateral error, on the fused kernel's path and the piecewise one alike; within
    that reach the error is the plan's as measured, with no diagnostic (the paper's runs)."""
    params = MpcParams(model=model, nominal=nominal)
    mpc = LtvMpcController(params, vp)
    fc = line(1.0)
    far = mpc.step(VehicleState(0.0, 0.0, -5.0, 0.0, 1.0, 0.0), fc(0.0)).diagnostics
    reach = params.approach_heading * float(np.sum(mpc._plan_v) * params.dt)
    assert 0.5 < reach < 5.0  # the case is one the reach decides
    assert far["lateral_error"] == pytest.approx(-5.0, abs=1e-9)
    assert far["lateral_planned"] == pytest.approx(-reach, rel=1e-12)
    mpc.reset()
    near = mpc.step(VehicleState(0.0, 0.0, 0.4, 0.0, 1.0, 0.0), fc(0.0)).diagnostics
    assert "lateral_planned" not in near and near["lateral_error"] == pytest.approx(0.4, abs=1e-9)
    # Off: the whole error is planned with, as before.
    whole = LtvMpcController(params.model_copy(update={"approach_heading": None}), vp)
    assert (
        "lateral_planned" not in whole.step(VehicleState(0.0, 0.0, -5.0, 0.0, 1.0, 0.0), fc(0.0)).diagnostics
    )


def _turned_past(run) -> tuple[float, float]:
    """(the largest heading off the line's direction after the vehicle first came within 0.35 rad
    of it, the time from which the error stays below 0.5 m)."""
    h = np.array([math.remainder(s.heading, math.tau) for s in run.states])
    aligned = int(np.argmax(np.abs(h) < 0.35))
    off = np.nonzero(run.errors > 0.5)[0]
    return float(np.abs(h[aligned:]).max()), float(run.t[off[-1]]) if off.size else 0.0


@pytest.mark.parametrize("start", [(0.0, -5.0, 0.0), (0.0, -6.0, -0.5 * math.pi), (0.0, 5.0, 0.5 * math.pi)])
def test_a_gap_beyond_the_horizons_reach_is_closed_without_turning_past_the_path(
    vp: VehicleParams, tracker, start: tuple[float, float, float]
) -> None:
    """At rest 5-6 m beside a line target (1 m/s), facing along or away: the shipped MPC turns
    towards the line and joins it without turning past 90 deg to it. Planning with the whole gap
    it did (1.9-2.6 rad; `ugv bench rejoin` 2.0-2.7 rad): its linear model's e_y' = v e_theta
    asks for a heading error of the gap over the horizon's distance, 2.2 m at the lateral limit's
    1.48 m/s at the lock, and the turn past the path was unwound at the approach's 2-2.5 m/s,
    where the limit allows 0.19-0.27 rad: it joined 1.3-4.2 s later."""
    params = tracker.controller["mpc"]
    mpc = make_controller("mpc", params, vp)
    past, joined = _turned_past(closed_loop(mpc, line(1.0), vp, 25.0, start=start, speed=0.0))
    assert past < 0.5 * math.pi, f"turned {past:.2f} rad off the line's direction"
    whole = make_controller("mpc", {**params, "approach_heading": None}, vp)
    past_whole, joined_whole = _turned_past(closed_loop(whole, line(1.0), vp, 25.0, start=start, speed=0.0))
    assert past_whole > 0.5 * math.pi + 0.2, "the whole gap no longer turns it past the path: not the case"
    assert 0.0 < joined < joined_whole - 1.0, (joined, joined_whole)


def _turned_round(run) -> dict[str, float]:
    """The largest |y| (off the line y = 0), the lateral offset when the heading first came within
    0.35 rad of the line's direction, the sense of the turn over its first 2 s (+1 left), and the
    time from which the error stays below 0.5 m."""
    y = np.array([s.y for s in run.states])
    h = np.unwrap([s.heading for s in run.states])
    aligned = int(np.argmax(np.abs(np.remainder(h + math.pi, math.tau) - math.pi) < 0.35))
    off = np.nonzero(run.errors > 0.5)[0]
    return {
        "most_off": float(np.abs(y).max()),
        "off_when_aligned": float(abs(y[aligned])),
        "sense": float(np.sign(h[40] - h[0])),
        "joined": float(run.t[off[-1]]) if off.size else 0.0,
    }


@pytest.mark.parametrize("side", [1.0, -1.0])
def test_a_vehicle_facing_back_away_from_the_path_turns_round_towards_it(
    vp: VehicleParams, tracker, side: float
) -> None:
    """At rest 3 m beside a line target (1 m/s), level with it, facing back and 0.3 rad away from
    the line: the shipped MPC turns round the larger angle, towards the line, and comes out of the
    turn on it. The smaller angle (the wrapped heading error's, `turn_round` off, as until session
    21) first carried it away: out of the turn 5.2 m off the line, joined 1.3 s later (`ugv bench
    rejoin` near_oblique / ahead_facing_back: 4.3-6.4 m off, joined up to 3.7 s after Pure Pursuit)."""
    params = tracker.controller["mpc"]
    start = (0.0, 3.0 * side, side * (math.pi - 0.3))
    mpc = make_controller("mpc", params, vp)
    new = _turned_round(closed_loop(mpc, line(1.0), vp, 20.0, start=start, speed=0.0))
    assert new["sense"] == side, new  # towards the line: left when left of it and facing back-left
    assert new["most_off"] < 3.2 and new["off_when_aligned"] < 0.5, new
    old_mpc = make_controller("mpc", {**params, "turn_round": False}, vp)
    old = _turned_round(closed_loop(old_mpc, line(1.0), vp, 20.0, start=start, speed=0.0))
    assert old["most_off"] > 5.0 and old["sense"] == -side, old  # the case is one the rule decides
    assert new["joined"] < old["joined"] - 1.0, (new, old)


def test_a_vehicle_far_behind_the_target_turns_round_the_smaller_angle(vp: VehicleParams, tracker) -> None:
    """3 m behind the target instead of level with it (facing back and away, 3 m beside): the
    lateral gap closes while the vehicle catches up, and the larger angle's longer turn, facing
    away, would add to the along-track gap: the estimate keeps the smaller angle, the same run."""
    params = tracker.controller["mpc"]
    start = (-3.0, 3.0, math.pi - 0.3)
    runs = [
        closed_loop(make_controller("mpc", {**params, "turn_round": on}, vp), line(1.0), vp, 12.0, start, 0.0)
        for on in (True, False)
    ]
    assert np.array_equal(runs[0].errors, runs[1].errors)
    assert _turned_round(runs[0])["sense"] == -1.0


def test_near_dead_behind_the_turn_keeps_the_way_the_wheels_point(vp: VehicleParams, tracker) -> None:
    """On the line 5 m behind the target, facing dead back, with a forecast whose direction
    jitters by +-0.05 rad from frame to frame: the wrapped heading error's sign flips with it, and
    without the band the plan's turn flipped too (the command changed sign 30 times, the vehicle
    turned round 1.1 s later; `ugv bench rejoin` behind_facing_away drove straight away from the
    drone for over a second at up to 2.5 m/s). The shipped MPC keeps turning the way it set off
    (aligned at 3.20 s since the cascade ramps at the vehicle's 1 m/s^2, session 21; 2.95 s at 5)."""
    params = tracker.controller["mpc"]

    def turn_round(on: bool) -> tuple[int, float]:
        mpc = make_controller("mpc", params if on else {**params, "turn_round": False}, vp)
        sim = VehicleSim(vp, VehicleState(0.0, -5.0, 0.0, math.pi, 0.0, 0.0))
        state, steer, heading = sim.state, [], []
        for k in range(120):
            out = mpc.step(state, line(1.0, heading=0.05 if k % 2 else -0.05)(state.t))
            state = sim.step(out.command, mpc.params.dt)
            steer.append(out.command.steer)
            heading.append(abs(math.remainder(state.heading, math.tau)))
        aligned = int(np.argmax(np.array(heading) < 0.35))
        flips = int(np.count_nonzero(np.diff(np.sign(steer[:aligned]))))
        return flips, (aligned + 1) * mpc.params.dt

    flips, aligned = turn_round(True)
    assert flips <= 1 and aligned < 3.5, (flips, aligned)
    flips_off, aligned_off = turn_round(False)
    assert flips_off > 10 and aligned_off > aligned + 0.8, (flips_off, aligned_off, aligned)


@pytest.mark.parametrize(
    ("model", "nominal"), [("kinematic", "path"), ("dynamic", "path"), ("kinematic", "arc")]
)
def test_the_turn_round_is_reported_and_costs_nothing_near_the_path(
    vp: VehicleParams, tracker, model: str, nominal: str
) -> None:
    """`heading_planned` is in the diagnostics only on a step that turns the larger angle (facing
    back 3 m beside the line), on the fused kernel's path and the piecewise one alike; on a line
    followed from close (the paper's runs) never."""
    params = {**tracker.controller["mpc"], "model": model, "nominal": nominal}
    mpc = make_controller("mpc", params, vp)
    out = mpc.step(VehicleState(0.0, 0.0, 3.0, math.pi - 0.3, 1.0, 0.0), line(1.0)(0.0))
    assert out.diagnostics["heading_error"] == pytest.approx(math.pi - 0.3)
    assert out.diagnostics["heading_planned"] == pytest.approx(math.pi - 0.3 - math.tau)
    assert out.command.steer > 0.0  # left, towards the line
    run = closed_loop(make_controller("mpc", params, vp), line(1.0), vp, 10.0, start=(0.0, 0.5, 0.4))
    assert all("heading_planned" not in o.diagnostics for o in run.outputs)


def test_the_curvature_bias_gated_on_a_persisting_curve_still_removes_the_offset(vp: VehicleParams) -> None:
    """Session 24: `curvature_tail_gate` integrates the bias only while the tail's low-passed
    curvature says a curve persists; on the under-curved circle it opens and does the work."""
    target = _UnderCurved(8.0, 1.0, share=0.4)
    base = {"q_lateral": 400.0, "q_heading": 1.0, "control_horizon": 3, "trust_horizon": 0.3}
    plain = closed_loop(LtvMpcController(MpcParams(**base), vp), target, vp, seconds=20.0)
    gated = MpcParams(
        **base,
        tail_curvature_tau=4.0,
        curvature_gain=2.0,
        curvature_error_clip=0.02,
        curvature_tail_gate=0.03,
    )
    run = closed_loop(LtvMpcController(gated, vp), target, vp, seconds=20.0)
    bias = np.array([o.diagnostics["curvature_bias"] for o in run.outputs])
    assert bias[-40:].mean() > 0.02
    assert run.errors[-100:].mean() < 0.5 * plain.errors[-100:].mean()


def test_the_gated_curvature_bias_unwinds_where_no_curve_persists(vp: VehicleParams) -> None:
    params = MpcParams(
        trust_horizon=1.0, tail_curvature_tau=4.0, curvature_gain=1.0, curvature_error_clip=0.02,
        curvature_tail_gate=0.03,
    )  # fmt: skip
    mpc = LtvMpcController(params, vp)
    mpc._curvature_bias, mpc._tail = 0.05, 0.01  # a bias left from a curve; the tail says straight
    assert mpc._missed_curvature(0.2, 1.0) == pytest.approx(0.05 * (1.0 - params.dt / 4.0))
    mpc._tail = -0.1  # a curve persists: integrated, the error clipped
    before = mpc._curvature_bias
    assert mpc._missed_curvature(0.2, 1.0) == pytest.approx(before - 1.0 * 0.02 * params.dt)
    assert mpc._missed_curvature(0.2, 0.0) == pytest.approx(before - 1.0 * 0.02 * params.dt)  # at rest: held
    with pytest.raises(ValueError, match="curvature_tail_gate needs"):
        MpcParams(trust_horizon=1.0, curvature_gain=1.0, curvature_tail_gate=0.03)
