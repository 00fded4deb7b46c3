"""The baselines against closed forms: each is exact on the motion its model assumes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from runtime.predictor import History, make_predictor
from runtime.predictor.common import TurnState, fit_poly, fit_turn, turn_closed_form, unwrap

T = 0.1 * np.arange(60)
Q = T[-1] + np.array([0.0, 0.5, 1.0, 2.0])


def circle(t: np.ndarray, r: float = 9.0, v: float = 1.0) -> np.ndarray:
    return np.column_stack((r * np.sin(v * t / r), r * (1.0 - np.cos(v * t / r))))


def test_cv_exact_on_a_line() -> None:
    xy = np.column_stack((1.0 + 0.8 * T, 2.0 - 0.6 * T))
    for order in (1, 2):
        for origin in ("fit", "estimate"):
            fc = make_predictor("cv", {"order": order, "origin": origin}).predict(History(T, xy), Q)
            assert fc.ok
            np.testing.assert_allclose(fc.xy, np.column_stack((1.0 + 0.8 * Q, 2.0 - 0.6 * Q)), atol=1e-9)


def test_kf_converges_on_a_line() -> None:
    # A CV Kalman filter on noiseless CV data converges to the true position and velocity.
    xy = np.column_stack((1.0 + 0.8 * T, 2.0 - 0.6 * T))
    fc = make_predictor("kf", {"window": 60, "accel_psd": 0.01}).predict(History(T, xy), Q)
    np.testing.assert_allclose(fc.xy, np.column_stack((1.0 + 0.8 * Q, 2.0 - 0.6 * Q)), atol=2e-3)


def test_kf_covariance_recursion_matches_matrix_form() -> None:
    # The scalar (P11, P12, P22) loop is the matrix Kalman filter written out: check one step.
    q, r2, dt = 0.5, 0.03**2, 0.1
    p0 = np.diag([r2, 4.0])
    f = np.array([[1.0, dt], [0.0, 1.0]])
    qm = q * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]])
    pp = f @ p0 @ f.T + qm
    k = pp[:, :1] / (pp[0, 0] + r2)
    pu = (np.eye(2) - k @ np.array([[1.0, 0.0]])) @ pp
    # Two estimates: the filter's velocity after one update is k2 * innovation.
    xy = np.array([[0.0, 0.0], [0.1, 0.0]])
    fc = make_predictor("kf", {"accel_psd": q, "meas_std": 0.03, "init_speed_std": 2.0}).predict(
        History(np.array([0.0, dt]), xy), np.array([dt, dt + 1.0])
    )
    pos = (1.0 - k[0, 0]) * 0.0 + k[0, 0] * 0.1
    vel = k[1, 0] * 0.1
    np.testing.assert_allclose(fc.xy[:, 0], [pos, pos + vel], atol=1e-12)
    assert pu[0, 1] == pytest.approx(pu[1, 0])  # the symmetric form the loop relies on


def test_clav_exact_on_a_circle() -> None:
    xy = circle(T)
    fc = make_predictor("clav", {"window": 30, "order": 3}).predict(History(T, xy), Q)
    np.testing.assert_allclose(fc.xy, circle(Q), atol=2e-3)


def test_turn_closed_form_limits() -> None:
    st = TurnState(np.array([1.0, 1.0]), math.pi / 2, 2.0, 0.0)
    np.testing.assert_allclose(
        turn_closed_form(st, np.array([0.0, 1.5])), [[1.0, 1.0], [1.0, 4.0]], atol=1e-12
    )
    st = TurnState(np.zeros(2), 0.0, 1.0, 0.5)  # radius 2, a quarter turn in pi s
    np.testing.assert_allclose(turn_closed_form(st, np.array([math.pi])), [[2.0, 2.0]], atol=1e-12)


def test_fit_turn_on_a_circle() -> None:
    xy = circle(T[-30:] - T[-1])
    tr = T[-30:] - T[-1]
    speed, heading, omega = fit_turn(tr, fit_poly(tr, xy, 3), omega_max=2.0)
    assert speed == pytest.approx(1.0, abs=1e-3)
    assert omega == pytest.approx(1.0 / 9.0, abs=1e-3)
    assert heading == pytest.approx(0.0, abs=1e-3)
    _, _, clipped = fit_turn(tr, fit_poly(tr, xy, 3), omega_max=0.05)
    assert clipped == 0.05


def test_unwrap_matches_numpy() -> None:
    a = np.random.default_rng(0).uniform(-np.pi, np.pi, 50)
    np.testing.assert_allclose(unwrap(a), np.unwrap(a))


def test_poly5_exact_on_a_quintic() -> None:
    tr = T[-20:]
    xy = np.column_stack((0.01 * tr**5 - tr**2, tr**3))
    fc = make_predictor("poly5", {"window": 20}).predict(History(tr, xy), Q)
    np.testing.assert_allclose(fc.xy, np.column_stack((0.01 * Q**5 - Q**2, Q**3)), rtol=1e-7)


def test_poly5_unstable_under_jitter_but_finite() -> None:
    rng = np.random.default_rng(2)
    xy = np.column_stack((T, 0.1 * np.sin(2.0 * T))) + rng.normal(0, 0.03, (60, 2))
    far = make_predictor("poly5", None).predict(History(T, xy), T[-1] + np.array([2.0, 3.0]))
    steady = make_predictor("cv", None).predict(History(T, xy), T[-1] + np.array([2.0, 3.0]))
    assert np.isfinite(far.xy).all()
    assert np.linalg.norm(far.xy - steady.xy, axis=1).max() > 0.5  # a quintic swings away


def test_poly5_reduces_its_order_on_few_points() -> None:
    fc = make_predictor("poly5", None).predict(
        History(T[:3], np.column_stack((T[:3], T[:3]))), np.array([1.0])
    )
    assert not fc.ok and np.isfinite(fc.xy).all()


def test_stationary_holds_the_mean_of_its_window() -> None:
    xy = np.column_stack((T, -T))
    fc = make_predictor("stationary", {"window": 3}).predict(History(T, xy), Q)
    np.testing.assert_allclose(fc.xy, np.tile([5.8, -5.8], (4, 1)))


@pytest.mark.parametrize("name", ["cv", "kf", "clav", "poly5", "atp", "bt_blend"])
def test_motion_along_y(name: str) -> None:
    # The time fits have no preferred axis: motion along y is as easy as along x.
    xy = np.column_stack((np.zeros_like(T), T))
    fc = make_predictor(name, None).predict(History(T, xy), Q)
    np.testing.assert_allclose(fc.xy, np.column_stack((np.zeros(4), Q)), atol=5e-3)
