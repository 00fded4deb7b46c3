"""ATP's compiled kernels (runtime/predictor/atp_kernel.py) against the numpy code they replaced.

tests/test_fastcore_equality.py holds both to the recorded results of the old code; here the
kernels meet the numpy path (kept for y(x), lstsq orders and refused inputs) on more options and
histories, the fused predict meets the template, and odd inputs take the paths they should.
"""

from __future__ import annotations

import numpy as np
import pytest

from runtime.predictor import History, make_predictor
from runtime.predictor import atp_kernel as K
from runtime.predictor.atp import ATP
from runtime.predictor.common import PredictorBase, clean_history
from tests.fastcore_inputs import FORECAST_OFFSETS, atp_calls

TOL = 1e-12

# The shipped parameters (deploy/tracker.toml [predictor.atp]) and the compiled options around them.
CONFIGS = [
    {"n_l": 10, "order": 3, "j_max": 12.0, "omega_max": 0.1},
    {"n_l": 20, "order": 2, "j_max": 12.0, "omega_max": 1.5},
    {"n_l": 10, "order": 3, "j_max": 12.0, "omega_max": 0.1, "clip_j": False, "h": 40.0},
    {"n_l": 10, "order": 3, "j_max": 12.0, "cv_velocity": "latest", "origin": "fit", "final_order": 4},
    {"n_l": 30, "order": 1, "j_max": 25.0, "n_p": 20, "n_x": 4, "dt": 0.05},
    {"n_l": 200, "order": 4, "j_max": 40.0},  # pairwise sums above 128 points
]


def _random_histories(n_hist: int, seed: int = 0) -> list[tuple[History, np.ndarray]]:
    """Irregular stamps, random walks, and often a position repeated (a tie in the velocities)."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n_hist):
        n = int(rng.integers(2, 260))
        t = 50.0 + np.cumsum(rng.uniform(0.02, 0.2, n))
        xy = np.cumsum(rng.normal(0.0, 0.1, (n, 2)), axis=0)
        if rng.uniform() < 0.3:
            k = int(rng.integers(0, n - 1))
            xy[k + 1] = xy[k]
        out.append((History(t, xy), t[-1] + FORECAST_OFFSETS))
    return out


CALLS = atp_calls() + _random_histories(300)


def _close(a, b) -> bool:
    return bool(np.allclose(np.asarray(a, float), np.asarray(b, float), rtol=TOL, atol=TOL))


@pytest.mark.parametrize("params", CONFIGS)
def test_kernels_match_the_numpy_path(params) -> None:
    atp = make_predictor("atp", params)
    assert isinstance(atp, ATP) and atp._compiled
    for i, (history, query) in enumerate(CALLS):
        cl = clean_history(history)
        if cl.t.size < 2:
            continue
        t0 = cl.t[-1]
        tr, qr = cl.t - t0, query - t0
        new, old = atp._predict(tr, cl.xy, qr), atp._predict_numpy(tr, cl.xy, qr)
        assert (new.ok, new.reason) == (old.ok, old.reason), i
        assert _close(new.xy, old.xy) and _close(new.j_score, old.j_score), i
        assert _close(new.weights, old.weights), i
        s_new, s_old = atp.steps(tr, cl.xy), atp._steps_numpy(tr, cl.xy)
        for field in ("j_score", "weights", "anchor_t", "clav", "cv", "anchors", "speed", "heading", "omega"):
            assert _close(getattr(s_new, field), getattr(s_old, field)), (i, field)
        assert (s_new.mode, s_new.notes) == (s_old.mode, s_old.notes), i


def _same_forecast(a, b) -> bool:
    return (
        np.array_equal(a.t, b.t, equal_nan=True)
        and np.array_equal(a.xy, b.xy)
        and (a.ok, a.reason, a.j_score, a.weights) == (b.ok, b.reason, b.j_score, b.weights)
    )


@pytest.mark.parametrize("params", CONFIGS[:2])
def test_fused_predict_is_the_template(params) -> None:
    """atp_predict (clean history, finite queries) gives the template's forecast to the bit."""
    atp = make_predictor("atp", params)
    for i, (history, query) in enumerate(CALLS):
        assert _same_forecast(atp.predict(history, query), PredictorBase.predict(atp, history, query)), i


def test_odd_inputs_take_the_template_without_compiling() -> None:
    atp = make_predictor("atp", CONFIGS[0])
    sigs = {k: len(k.signatures) for k in (K.atp_predict, K.atp_forecast, K.atp_steps)}
    t = 100.0 + 0.1 * np.arange(30)
    xy = np.column_stack((np.sin(t), np.cos(t)))
    query = t[-1] + FORECAST_OFFSETS
    read_only = xy.copy()
    read_only.flags.writeable = False
    bad_query = query.copy()
    bad_query[3] = np.nan
    dirty = xy.copy()
    dirty[4] = np.inf
    cases = [
        (History(t, xy), query),  # the fused path
        (History(list(t), xy.tolist()), query),  # lists
        (History(np.arange(30), xy), query),  # int stamps
        (History(t, read_only), query),  # read-only
        (History(t, np.asfortranarray(xy)), query),  # Fortran order
        (History(t[::-1].copy(), xy[::-1].copy()), query),  # to sort
        (History(t, xy), bad_query),  # a NaN query time
        (History(t, dirty), query),  # a non-finite row
        (History(t[:1], xy[:1]), query),  # one estimate: hold it
        (History(t, xy[:5]), query),  # shapes that do not match
    ]
    for i, (history, q) in enumerate(cases):
        assert _same_forecast(atp.predict(history, q), PredictorBase.predict(atp, history, q)), i
    assert sigs == {k: len(k.signatures) for k in sigs}  # compiled at construction, never since


def test_refused_inputs_take_the_numpy_path() -> None:
    atp = make_predictor("atp", CONFIGS[0])
    # An overflow: numpy's path decides what is lost, as before.
    t = 0.1 * np.arange(12)
    xy = np.column_stack((1e300 * t, np.zeros(12)))
    q = t[-1] + FORECAST_OFFSETS
    assert _same_forecast(atp.predict(History(t, xy), q), PredictorBase.predict(atp, History(t, xy), q))
    tr = t - t[-1]
    qr = q - t[-1]
    with np.errstate(all="ignore"):  # as the template calls them
        new, old = atp._predict(tr, xy, qr), atp._predict_numpy(tr, xy, qr)
    assert np.array_equal(new.xy, old.xy, equal_nan=True) and new.reason == old.reason
    # A singular Gram matrix (repeated abscissae, which clean_history would have merged): the
    # kernel's solve raises, the numpy path's lstsq copes.
    tr = np.array([-0.2, -0.1, -0.1, 0.0])
    pts = np.array([[0.0, 0.0], [0.1, 0.0], [0.1, 0.0], [0.2, 0.1]])
    with pytest.raises(np.linalg.LinAlgError):
        K.atp_steps(tr[1:], pts[1:], atp._inv_d, atp._h_sums[3], atp._icfg, atp._fcfg)
    st, ref = atp.steps(tr[1:], pts[1:]), atp._steps_numpy(tr[1:], pts[1:])
    assert np.array_equal(st.anchors, ref.anchors) and st.j_score == ref.j_score


def test_uncompiled_options_stay_on_numpy() -> None:
    assert not make_predictor("atp", {"fit": "y_of_x"})._compiled
    assert not make_predictor("atp", {"order": 3, "final_order": 5})._compiled
    assert not make_predictor("atp", {"order": 5})._compiled


@pytest.mark.parametrize("n", [1, 2, 7, 8, 9, 16, 127, 128, 129, 130, 256, 300, 1000, 4097])
def test_pairwise_sum_is_numpy_sum(n: int) -> None:
    a = np.random.default_rng(n).normal(size=n) * np.logspace(-8, 8, n)
    assert K._pairwise_sum(a) == a.sum()
