"""The backtest blend's compiled forecast (runtime/predictor/bt_blend_kernel.py) against its numpy path.

The kernel sums left to right and solves each fit by Cholesky, the numpy path pairwise and by
LAPACK: they agree to rounding, on the shipped bank and on the options around it, on histories
from warm-up (no backtest yet, capped windows) to the full 15 s, and the inputs the kernel
refuses go to the numpy path.
"""

from __future__ import annotations

import numpy as np
import pytest

from runtime.predictor import History, make_predictor
from runtime.predictor import bt_blend_kernel as K
from runtime.predictor.common import clean_history
from runtime.predictor.ours import BacktestBlend
from runtime.tracker_config import load_tracker

TOL = 1e-9
QUERY = np.arange(0.0, 2.01, 0.1)

CONFIGS = [
    None,  # the shipped bank (deploy/tracker.toml [predictor.bt_blend])
    {},  # the params model's defaults
    {"combine": "inverse_mse", "power": 1.0, "lags_s": [0.3, 1.0]},
    {"lags_s": [0.2, 0.5, 1.0], "n_backtest": 10, "stride": 3, "half_life_s": None},
    {"correlation_shrink": 0.5, "omega_max": 0.4, "models": [{"kind": "ct", "window": 5, "order": 2}]},
    {"models": [{"kind": "cv", "window": 3, "order": 2}, {"kind": "ct", "window": 30, "order": 4}]},
]


def _blend(params) -> BacktestBlend:
    if params is None:
        params = load_tracker().predictor["bt_blend"]
    blend = make_predictor("bt_blend", params)
    assert isinstance(blend, BacktestBlend)
    return blend


def _histories(n_hist: int, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    """Clean histories (times relative to the newest): irregular stamps, a target that turns and
    drifts under detection noise, from 2 estimates to 16 s."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n_hist):
        n = int(rng.integers(2, 170))
        t = np.cumsum(rng.uniform(0.04, 0.16, n))
        t -= t[-1]
        w = rng.uniform(-0.4, 0.4)
        s = t + 20.0
        xy = np.column_stack((np.cos(w * s) * s, np.sin(w * s) * s + 0.2 * np.sin(0.8 * s)))
        out.append((t, xy + rng.normal(0.0, 0.015, (n, 2))))
    return out


HISTORIES = _histories(200)


@pytest.mark.parametrize("params", CONFIGS)
def test_kernel_matches_the_numpy_path(params) -> None:
    blend = _blend(params)
    assert K.JIT
    seen = set()
    for tr, xy in HISTORIES:
        a = blend._predict(tr, xy, QUERY)
        b = blend._predict_numpy(tr, xy, QUERY)
        np.testing.assert_allclose(a.xy, b.xy, rtol=TOL, atol=TOL)
        np.testing.assert_allclose(a.weights, b.weights, rtol=TOL, atol=TOL)
        assert (a.ok, a.reason) == (b.ok, b.reason)
        seen.add(a.reason.split(":")[0])
    # The histories reach every regime: warm-up without a backtest, warm-up with one, full.
    assert {"", "warm-up"} <= seen


def test_warm_up_without_a_backtest_blends_equally() -> None:
    blend = _blend(None)
    tr = np.array([-0.2, -0.1, 0.0])
    xy = np.array([[0.0, 0.0], [0.1, 0.0], [0.2, 0.0]])
    out = blend._predict(tr, xy, QUERY)
    assert not out.ok and "no backtest yet" in out.reason
    np.testing.assert_allclose(out.xy, blend._predict_numpy(tr, xy, QUERY).xy, atol=TOL)


def test_through_the_template() -> None:
    """predict() on a raw history (absolute stamps, a NaN estimate to clean) takes the kernel and
    gives the numpy path's forecast."""
    blend = _blend(None)
    tr, xy = max(HISTORIES, key=lambda h: h[0].size)
    xy = xy.copy()
    xy[len(xy) // 2] = np.nan
    t_abs = tr + 1000.0
    fc = blend.predict(History(t_abs, xy), t_abs[-1] + QUERY)
    cl = clean_history(History(t_abs, xy))
    ref = blend._predict_numpy(cl.t - cl.t[-1], cl.xy, QUERY)
    np.testing.assert_allclose(fc.xy, ref.xy, rtol=TOL, atol=TOL)


def test_a_refused_fit_takes_the_numpy_path() -> None:
    """A window with all its stamps equal has a singular normal matrix: the kernel refuses it
    (status REFUSED) and the numpy path decides, here by raising, which the template catches."""
    blend = _blend({"models": [{"kind": "ct", "window": 4, "order": 2}]})
    tr = np.zeros(6)
    xy = np.zeros((6, 2))
    *_, status = K.btb_forecast(
        tr, xy, QUERY, blend._kinds, blend._windows, blend._orders, blend._lags, blend._icfg, blend._fcfg
    )
    assert status == K.REFUSED
    with pytest.raises(np.linalg.LinAlgError):
        blend._predict(tr, xy, QUERY)


def test_arrays_of_another_type_take_the_numpy_path() -> None:
    """The kernel is compiled for float64; an int history must not stall a frame on the compiler."""
    blend = _blend(None)
    tr = np.arange(-60, 1, dtype=np.int64)
    xy = np.column_stack((tr, np.zeros_like(tr)))
    with pytest.raises(TypeError):
        K.btb_forecast(
            tr, xy, QUERY, blend._kinds, blend._windows, blend._orders, blend._lags, blend._icfg, blend._fcfg
        )
    out = blend._predict(tr * 0.1, xy * 0.1, QUERY)  # the wrapper converts: float64 goes through
    assert out.ok
