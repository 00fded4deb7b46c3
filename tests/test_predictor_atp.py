"""ATP (paper Sec. III-B) against hand-computed values, and its behaviour on awkward histories."""

from __future__ import annotations

import math

import numpy as np
import pytest

from runtime.errors import ConfigError
from runtime.predictor import History, make_predictor
from runtime.predictor.atp import (
    ATP,
    ATPParams,
    blend_weights,
    j_denominators,
    j_floor,
    j_score,
    mirrored_times,
)
from runtime.predictor.common import TurnState, clav_recursion, cv_recursion, fit_poly


def line(n: int, dt: float = 0.1, v: tuple[float, float] = (1.0, 0.0), t0: float = 0.0) -> History:
    t = t0 + dt * np.arange(n)
    return History(t, np.column_stack((v[0] * (t - t0), v[1] * (t - t0))))


# --- the recursions (Eq. 13-15) ------------------------------------------------------------------


def test_clav_recursion_by_hand() -> None:
    # x(k+1) = x(k) + v dt cos th(k), y likewise with sin, th(k+1) = th(k) + w dt.
    # v = 1, w = 0.5, dt = 0.1: th = 0, 0.05, 0.1.
    out = clav_recursion(TurnState(np.array([0.0, 0.0]), 0.0, 1.0, 0.5), 0.1, 3)
    c05, s05, c10, s10 = 0.99875026, 0.04997917, 0.99500417, 0.09983342
    expected = [
        [0.0, 0.0],
        [0.1, 0.0],
        [0.1 + 0.1 * c05, 0.1 * s05],
        [0.1 + 0.1 * c05 + 0.1 * c10, 0.1 * s05 + 0.1 * s10],
    ]
    np.testing.assert_allclose(out, expected, atol=1e-8)


def test_clav_recursion_is_a_circle_for_small_steps() -> None:
    # With a small step, Euler converges to the arc of radius v / w.
    st = TurnState(np.array([0.0, 0.0]), 0.0, 1.0, 0.25)
    end = clav_recursion(st, 1e-4, 20000)[-1]  # 2 s
    r = 4.0
    np.testing.assert_allclose(end, [r * math.sin(0.5), r * (1 - math.cos(0.5))], atol=1e-4)


def test_cv_recursion_by_hand() -> None:
    vel = np.array([[1.0, 0.0], [2.0, 0.0], [3.0, 1.0]])
    out = cv_recursion(np.array([1.0, 1.0]), vel, 0.1)
    np.testing.assert_allclose(out, [[1.0, 1.0], [1.1, 1.0], [1.3, 1.0], [1.6, 1.1]])


def test_mirrored_times() -> None:
    # Step k0+j -> k0+j+1 uses the velocity at k0 - j dt, never older than the window start.
    np.testing.assert_allclose(mirrored_times(-1.0, 0.1, 4), [0.0, -0.1, -0.2, -0.3])
    np.testing.assert_allclose(mirrored_times(-0.15, 0.1, 4), [0.0, -0.1, -0.15, -0.15])


def accelerating() -> History:
    # x = 2 t + t^2 / 2 on t in [-1.9, 0] (20 points), y = 0: fitted exactly by a quadratic,
    # velocity 2 + t, from 0.1 m/s at the window start to 2 m/s now.
    t = -1.9 + 0.1 * np.arange(20)
    return History(t, np.column_stack((2 * t + 0.5 * t * t, np.zeros_like(t))))


def test_atp_anchors_by_hand() -> None:
    atp = ATP(ATPParams(n_l=20, order=2, n_p=10, n_x=2, dt=0.1))
    h = accelerating()
    st = atp.steps(h.t - h.t[-1], h.xy)
    np.testing.assert_allclose(st.anchor_t, [0.0, 0.5, 1.0])
    # CLAV: heading 0, omega 0, speed = mean(2 + t_i) = 2 - 0.95 = 1.05 m/s.
    assert st.speed == pytest.approx(1.05)
    assert st.omega == pytest.approx(0.0, abs=1e-9)
    np.testing.assert_allclose(st.clav[:, 0], [0.0, 0.525, 1.05], atol=1e-9)
    # CV, mirrored: x(k0+n) = sum_{j<n} 0.1 (2 - 0.1 j): 0.9 at n=5, 1.55 at n=10.
    np.testing.assert_allclose(st.cv[:, 0], [0.0, 0.9, 1.55], atol=1e-9)
    np.testing.assert_allclose(st.cv[:, 1], 0.0, atol=1e-9)
    # A perfect fit scores the floor: all weight on CLAV.
    assert st.j_score == pytest.approx(j_floor(20, 21.0))
    assert st.weights == pytest.approx((1.0, 0.0))
    np.testing.assert_allclose(st.anchors, st.clav)


def test_atp_latest_velocity_option() -> None:
    atp = ATP(ATPParams(n_l=20, order=2, n_p=10, n_x=2, cv_velocity="latest"))
    h = accelerating()
    st = atp.steps(h.t - h.t[-1], h.xy)
    np.testing.assert_allclose(st.cv[:, 0], [0.0, 1.0, 2.0], atol=1e-9)  # 2 m/s held


# --- the disturbance score and the weights (Eq. 12, 18) ---------------------------------------------


def test_j_by_hand() -> None:
    # N_L = 2, H = 3: denominators H-1 = 2 (oldest), H-2 = 1 (newest).
    np.testing.assert_allclose(j_denominators(2, 2, 3.0), [2.0, 1.0])
    # residuals 1 cm and 2 cm in units of 1 cm: sqrt((3 + 1) / 2 + (3 + 4) / 1) = 3.
    assert j_score(np.array([0.01, 0.02]), 2, 3.0, 0.01) == pytest.approx(3.0)
    assert j_floor(2, 3.0) == pytest.approx(math.sqrt(1.5 + 3.0))


def test_h_must_exceed_n_l() -> None:
    with pytest.raises(ValueError, match="H"):
        ATPParams(n_l=20, h=20.0)
    with pytest.raises(ConfigError, match="must exceed N_L"):
        make_predictor("atp", {"n_l": 20, "h": 15.0})
    assert ATPParams(n_l=20, h=20.5).h_eff == 20.5
    assert ATPParams(n_l=20).h_eff == 21.0


def test_params_consistency() -> None:
    with pytest.raises(ConfigError, match="multiple of N_x"):
        make_predictor("atp", {"n_p": 30, "n_x": 7})
    with pytest.raises(ConfigError, match="J_max"):
        make_predictor("atp", {"j_max": 5.0})  # below the floor of N_L = 20
    with pytest.raises(ConfigError, match="N_L: Extra inputs"):
        make_predictor("atp", {"N_L": 20})


def test_j_straight_line_vs_jitter() -> None:
    rng = np.random.default_rng(3)
    atp = ATP(ATPParams(n_l=20, order=2))
    h = line(20)
    straight = atp.steps(h.t - h.t[-1], h.xy)
    jitter = h.xy + rng.normal(0.0, 0.05, h.xy.shape)
    jittered = atp.steps(h.t - h.t[-1], jitter)
    assert straight.j_score == pytest.approx(j_floor(20, 21.0))
    assert jittered.j_score > straight.j_score + 3.0
    assert jittered.weights[1] > straight.weights[1]
    # The fast path inside ATP (precomputed 1/d) is Eq. 12 as written.
    tr = h.t - h.t[-1]
    resid = np.linalg.norm(jitter - fit_poly(tr, jitter, 2)(tr), axis=1)
    assert jittered.j_score == pytest.approx(j_score(resid, 20, 21.0, 0.01))


def test_weights_at_and_between_the_limits() -> None:
    assert blend_weights(10.0, 10.0, 20.0) == pytest.approx((1.0, 0.0))
    assert blend_weights(20.0, 10.0, 20.0) == pytest.approx((0.0, 1.0))
    assert blend_weights(12.5, 10.0, 20.0) == pytest.approx((0.75, 0.25))
    # Clipped outside [J_min, J_max] ...
    assert blend_weights(5.0, 10.0, 20.0) == pytest.approx((1.0, 0.0))
    assert blend_weights(30.0, 10.0, 20.0) == pytest.approx((0.0, 1.0))
    # ... unless the literal unclipped form is asked for: the weights leave [0, 1].
    assert blend_weights(30.0, 10.0, 20.0, clip=False) == pytest.approx((-1.0, 2.0))


def test_forecast_reports_j_and_weights() -> None:
    fc = make_predictor("atp", None).predict(line(40), np.array([4.0, 5.0]))
    assert fc.ok and fc.j_score == pytest.approx(j_floor(20, 21.0))
    assert fc.weights == pytest.approx((1.0, 0.0))
    np.testing.assert_allclose(fc.xy, [[4.0, 0.0], [5.0, 0.0]], atol=1e-6)


# --- awkward histories ------------------------------------------------------------------------------


def test_start_up_with_fewer_than_n_l_points() -> None:
    atp = make_predictor("atp", {"n_l": 20})
    for n in (2, 3, 5, 19):
        fc = atp.predict(line(n), np.array([3.0]))
        assert not fc.ok and "warm-up" in fc.reason
        np.testing.assert_allclose(fc.xy, [[3.0, 0.0]], atol=1e-6)  # still a sensible line
    one = atp.predict(line(1), np.array([1.0]))
    assert not one.ok and one.xy.tolist() == [[0.0, 0.0]]
    empty = atp.predict(History(np.zeros(0), np.zeros((0, 2))), np.array([1.0, 2.0]))
    assert not empty.ok and empty.xy.shape == (2, 2) and np.isfinite(empty.xy).all()
    assert atp.predict(line(20), np.array([3.0])).ok


def test_repeated_timestamps_are_merged() -> None:
    h = line(30)
    t2 = np.repeat(h.t, 2)
    xy2 = np.repeat(h.xy, 2, axis=0)
    atp = make_predictor("atp", None)
    q = np.array([3.5, 4.5])
    ref = atp.predict(h, q)
    dup = atp.predict(History(t2, xy2), q)
    np.testing.assert_allclose(dup.xy, ref.xy, atol=1e-9)
    assert "repeated" in dup.reason
    # Every stamp the same: one distinct estimate, held.
    same = atp.predict(History(np.full(10, 5.0), np.tile([1.0, 2.0], (10, 1))), q)
    assert not same.ok and np.allclose(same.xy, [1.0, 2.0])


def test_stationary_target() -> None:
    rng = np.random.default_rng(0)
    t = 0.1 * np.arange(40)
    xy = np.array([3.0, -2.0]) + rng.normal(0.0, 0.01, (40, 2))
    fc = make_predictor("atp", None).predict(History(t, xy), t[-1] + np.array([0.5, 1.0, 2.0]))
    assert np.isfinite(fc.xy).all()
    assert np.max(np.linalg.norm(fc.xy - [3.0, -2.0], axis=1)) < 0.1
    exact = make_predictor("atp", None).predict(History(t, np.tile([3.0, -2.0], (40, 1))), t[-1] + 1.0)
    assert exact.ok
    np.testing.assert_allclose(exact.xy, [[3.0, -2.0]], atol=1e-9)


def test_motion_along_y_time_fit_works_literal_does_not_crash() -> None:
    h = line(40, v=(0.0, 1.0))
    q = h.t[-1] + np.array([0.5, 1.0, 2.0])
    truth = np.column_stack((np.zeros(3), q))
    fc = make_predictor("atp", None).predict(h, q)
    assert fc.ok
    np.testing.assert_allclose(fc.xy, truth, atol=1e-6)
    literal = make_predictor("atp", {"fit": "y_of_x"}).predict(h, q)
    assert np.isfinite(literal.xy).all() and not literal.ok and "ill-posed" in literal.reason
    # With a little noise in x the literal fit runs (x spans a few cm) and stays finite.
    rng = np.random.default_rng(1)
    noisy = History(h.t, h.xy + np.column_stack((rng.normal(0, 0.03, 40), np.zeros(40))))
    literal2 = make_predictor("atp", {"fit": "y_of_x", "min_x_span_m": 0.0}).predict(noisy, q)
    assert np.isfinite(literal2.xy).all()


def test_literal_y_of_x_on_a_curve_along_x() -> None:
    # Where y(x) is well posed, the literal fit predicts about as well as the time fit. Neither is
    # exact: a quadratic through 5 s of arc (history and anchors) and Euler's heading lag of half a
    # step leave about 2 cm at 1 s.
    t = 0.1 * np.arange(60)
    r = 9.0
    xy = np.column_stack((r * np.sin(t / r), r * (1 - np.cos(t / r))))
    q = t[-1] + np.array([1.0])
    truth = [[r * math.sin(q[0] / r), r * (1 - math.cos(q[0] / r))]]
    out = {}
    for fit in ("time", "y_of_x"):
        fc = make_predictor("atp", {"fit": fit}).predict(History(t, xy), q)
        assert fc.ok, fc.reason
        np.testing.assert_allclose(fc.xy, truth, atol=0.025)
        out[fit] = fc.xy
    np.testing.assert_allclose(out["time"], out["y_of_x"], atol=0.03)


def test_epoch_stamps_lose_no_precision() -> None:
    h = line(40, t0=1.7e9)
    fc = make_predictor("atp", None).predict(h, h.t[-1] + np.array([1.0]))
    np.testing.assert_allclose(fc.xy, [[4.9, 0.0]], atol=1e-5)
