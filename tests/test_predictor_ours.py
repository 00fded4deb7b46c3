"""Our backtest-weighted blend: its batched fits agree with the one-off ones, and its weights
go to the model that has been predicting better."""

from __future__ import annotations

import numpy as np
import pytest

from runtime.errors import ConfigError
from runtime.predictor import History, make_predictor
from runtime.predictor.common import fit_poly
from runtime.predictor.ours import BacktestBlend, BacktestBlendParams, batched_fits
from runtime.tracker_config import load_tracker

T = 0.1 * np.arange(150)


def circle(t: np.ndarray, r: float = 8.0) -> np.ndarray:
    return np.column_stack((r * np.sin(t / r), r * (1.0 - np.cos(t / r))))


def test_batched_fits_match_single_fits() -> None:
    rng = np.random.default_rng(0)
    t = np.cumsum(rng.uniform(0.05, 0.15, 50))
    tr = t - t[-1]
    xy = rng.normal(0, 1, (50, 2))
    origins = np.array([20, 35, 49])
    coef, _, span = batched_fits(tr, xy, origins, 12, 2)
    for k, o in enumerate(origins):
        w = slice(o - 11, o + 1)
        ref = fit_poly(tr[w], xy[w], 2, s0=float(tr[o]))
        pos = ref(np.array([tr[o]]))[0]
        vel = ref.derivative(np.array([tr[o]]))[0]
        np.testing.assert_allclose(coef[k, 0], pos, atol=1e-9)
        np.testing.assert_allclose(coef[k, 1] / span[k, 0], vel, atol=1e-9)


def test_ct_member_agrees_with_the_clav_baseline() -> None:
    rng = np.random.default_rng(1)
    xy = circle(T) + rng.normal(0, 0.02, (150, 2))
    q = T[-1] + np.array([0.5, 1.0, 2.0])
    ours = make_predictor("bt_blend", {"models": [{"kind": "ct", "window": 40, "order": 2}]})
    clav = make_predictor("clav", {"window": 40, "order": 2})
    np.testing.assert_allclose(
        ours.predict(History(T, xy), q).xy, clav.predict(History(T, xy), q).xy, atol=1e-9
    )


@pytest.mark.parametrize("combine", ["min_variance", "inverse_mse"])
def test_weights_follow_the_better_model(combine: str) -> None:
    q = T[-1] + np.array([0.5, 1.0, 2.0])
    # Backtests at the horizons themselves, so the weights at 2 s judge 2 s forecasts.
    p = make_predictor("bt_blend", {"combine": combine, "lags_s": [0.5, 1.0, 2.0]})
    # On a circle, the turning members predict better than the straight line: ct takes the weight.
    on_curve = p.predict(History(T, circle(T)), q)
    assert on_curve.ok, on_curve.reason
    assert on_curve.weights[0] > 0.9
    np.testing.assert_allclose(on_curve.xy, circle(q), atol=0.02)
    # On a straight with a lateral wiggle of period 2.5 s, a short cubic extrapolates the wiggle
    # badly at 2 s; the 10 s line is the better guess there and takes the weight.
    rng = np.random.default_rng(2)
    wiggle = np.column_stack((T, 0.2 * np.sin(2.0 * np.pi * 0.4 * T + 1.0))) + rng.normal(0, 0.02, (150, 2))
    truth = np.column_stack((q, 0.2 * np.sin(2.0 * np.pi * 0.4 * q + 1.0)))
    on_line = p.predict(History(T, wiggle), q)
    assert on_line.weights[1] > 0.5  # at the last query, 2 s
    assert sum(on_line.weights) == pytest.approx(1.0)
    ct_only = make_predictor("clav", {"window": 20, "order": 3, "omega_max": 0.15})
    err = np.linalg.norm(on_line.xy - truth, axis=1)
    err_ct = np.linalg.norm(ct_only.predict(History(T, wiggle), q).xy - truth, axis=1)
    assert err[-1] < 0.5 * err_ct[-1]


def test_one_short_lag_gives_one_weight_for_every_horizon() -> None:
    p = make_predictor("bt_blend", {"lags_s": [0.3]})
    fc = p.predict(History(T, circle(T)), T[-1] + np.array([0.5, 3.0]))
    assert fc.ok and fc.weights[0] > 0.9


def test_short_history_caps_the_windows_and_still_backtests() -> None:
    # 30 estimates: shorter than the 10 s line member. Its window is capped so every member can
    # be backtested, and on a circle the turning members win the weight.
    p = make_predictor("bt_blend", None)
    fc = p.predict(History(T[:30], circle(T[:30])), np.array([3.5]))
    assert fc.ok and "warm-up" in fc.reason and "no backtest" not in fc.reason
    assert np.isfinite(fc.xy).all()
    assert fc.weights[0] > 0.5


def test_very_short_history_degrades_to_equal_weights() -> None:
    p = make_predictor("bt_blend", None)
    fc = p.predict(History(T[:3], circle(T[:3])), np.array([3.5]))
    assert not fc.ok and "no backtest" in fc.reason
    assert np.isfinite(fc.xy).all()
    assert fc.weights == pytest.approx((2 / 3, 1 / 3))  # two ct members of three


def test_lags_must_increase() -> None:
    with pytest.raises(ConfigError, match="increasing"):
        make_predictor("bt_blend", {"lags_s": [1.0, 0.5]})
    with pytest.raises(ConfigError):
        make_predictor("bt_blend", {"models": []})


def test_history_needed_is_documented_by_the_defaults() -> None:
    # With 15 s of history (150 estimates at 10 Hz) the defaults run without degradation.
    p = BacktestBlend(BacktestBlendParams())
    assert p.predict(History(T, circle(T)), np.array([T[-1] + 1.0])).ok


def _hover_then_set_off(rng: np.random.Generator, n: int = 50) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Stamps, true and measured positions: 2 s of hover, then 1 m/s^2 up to 1 m/s along x."""
    t = 0.1 * np.arange(n) + rng.uniform(-0.01, 0.01, n)
    s = np.clip(t - 2.0, 0.0, None)
    xy = np.column_stack((np.where(s < 1.0, 0.5 * s**2, s - 0.5), np.zeros(n))) + np.array([3.0, 1.0])
    return t, xy, xy + rng.normal(0.0, 0.015, xy.shape)


def test_the_shipped_warm_up_holds_a_hover_and_still_follows_the_set_off() -> None:
    # The shipped bank floors the warm-up windows at 7 estimates and adds a never-capped line on
    # 3 (docs/predictors.md "Warm-up"): against session 10's floor of 3 (every member a fit on
    # 3 noisy points), its 1 s forecasts of a hovering target wander less, and it follows the
    # set-off nearly as fast. Measured: hover 0.117 against 0.169 m, set-off 0.322 against 0.305.
    shipped = dict(load_tracker().pipeline_predictor_params("mpc"))  # the tracker's (the vehicle's)
    assert shipped["min_window"] > 3 and min(m["window"] for m in shipped["models"]) < shipped["min_window"]
    floor3 = {**shipped, "models": [m for m in shipped["models"] if m["window"] >= 10], "min_window": 3}
    rms = {}
    for name, params in (("shipped", shipped), ("floor3", floor3)):
        rng = np.random.default_rng(1)
        hover, set_off = [], []
        for _run in range(20):
            t, _truth, meas = _hover_then_set_off(rng)
            blend = make_predictor("bt_blend", params)
            for k in range(7, 48):
                q = t[k - 1] + 1.0
                fc = blend.predict(History(t[:k], meas[:k]), np.array([q]))
                s = max(q - 2.0, 0.0)
                true_q = np.array([3.0 + (0.5 * s**2 if s < 1.0 else s - 0.5), 1.0])
                (hover if q < 2.0 else set_off).append(float(np.hypot(*(fc.xy[0] - true_q))))
        rms[name] = (np.sqrt(np.mean(np.square(hover))), np.sqrt(np.mean(np.square(set_off))))
    assert rms["shipped"][0] < 0.8 * rms["floor3"][0]
    assert rms["shipped"][1] < 1.15 * rms["floor3"][1]


def test_the_shipped_warm_up_acts_within_a_second_of_the_first_estimate() -> None:
    # The floor's price (docs/predictors.md "Warm-up"): the first backtest, and so the first forecast
    # the tracker publishes, needs 7-point windows; at 10 Hz it comes with the 11th estimate, as
    # ATP's with its 10th. Later would keep the vehicle in standby longer at every (re)acquisition.
    blend = make_predictor("bt_blend", load_tracker().pipeline_predictor_params("mpc"))  # the tracker's
    rng = np.random.default_rng(0)
    t = 0.1 * np.arange(30)
    xy = np.column_stack((t, np.zeros_like(t))) + rng.normal(0.0, 0.01, (30, 2))
    oks = [blend.predict(History(t[:k], xy[:k]), np.array([t[k - 1] + 1.0])).ok for k in range(2, 30)]
    first = 2 + oks.index(True)
    assert first <= 11
    assert all(oks[first - 2 :])  # and it stays fit to act on
