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
    {"min_window": 10},  # a longer warm-up window
    {"correlation_shrink": 0.5, "omega_max": 0.4, "models": [{"kind": "ct", "window": 5, "order": 2}]},
    {"models": [{"kind": "cv", "window": 3, "order": 2}, {"kind": "ct", "window": 30, "order": 4}]},
]


def _blend(params) -> BacktestBlend:
    if params is None:
        params = load_tracker().predictor["bt_blend"]
    blend = make_predictor("bt_blend", params)
    assert isinstance(blend, BacktestBlend)
    return blend


def _kernel(blend: BacktestBlend, tr: np.ndarray, xy: np.ndarray) -> tuple:
    """One kernel call without a memo."""
    return K.btb_forecast(
        tr, xy, QUERY, blend._kinds, blend._windows, blend._orders, blend._lags, blend._icfg, blend._fcfg,
        *K.empty_memo(blend._kinds.size),
    )  # fmt: skip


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
    status = _kernel(blend, tr, xy)[3]
    assert status == K.REFUSED
    with pytest.raises(np.linalg.LinAlgError):
        blend._predict(tr, xy, QUERY)


def test_arrays_of_another_type_take_the_numpy_path() -> None:
    """The kernel is compiled for float64; an int history must not stall a frame on the compiler."""
    blend = _blend(None)
    tr = np.arange(-60, 1, dtype=np.int64)
    xy = np.column_stack((tr, np.zeros_like(tr)))
    with pytest.raises(TypeError):
        _kernel(blend, tr, xy)
    out = blend._predict(tr * 0.1, xy * 0.1, QUERY)  # the wrapper converts: float64 goes through
    assert out.ok


def _track(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    t = 500.0 + np.cumsum(rng.uniform(0.07, 0.13, n))
    xy = np.column_stack((t, 2.0 * np.sin(0.1 * t) + 0.2 * np.sin(0.7 * t)))
    return t, xy + rng.normal(0.0, 0.015, (n, 2))


@pytest.mark.parametrize("params", [None, CONFIGS[3]])
def test_the_memo_changes_nothing_but_the_cost(params) -> None:
    """A blend fed a sliding history (as the tracker feeds it: one estimate more per frame, the
    ring dropping the oldest, the same history again at a control tick in between, a jump to
    another track) gives what a fresh blend and the numpy path give, and reuses the states whose
    windows are unchanged."""
    blend = _blend(params)
    t_all, xy_all = _track(400, 5)
    t_other, xy_other = _track(200, 6)
    reused = []
    for k in range(2, 400, 1):
        lo = max(0, k - 150)
        t, xy = (t_all[lo:k], xy_all[lo:k]) if k != 300 else (t_other[:150], xy_other[:150])
        tr = t - t[-1]
        repeat = k % 7 == 0
        for _ in range(2 if repeat else 1):
            memo_before = blend._memo
            got = blend._predict(tr, xy, QUERY)
        fresh = _blend(params)._predict(tr, xy, QUERY)
        ref = blend._predict_numpy(tr, xy, QUERY)
        np.testing.assert_allclose(got.xy, fresh.xy, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(got.xy, ref.xy, rtol=1e-12, atol=1e-9)
        assert (got.ok, got.reason) == (ref.ok, ref.reason)
        shift, n_same = K._shift(tr, xy, memo_before[0], memo_before[1])
        reused.append(n_same)
        if k == 300:  # another track: nothing of the previous history is reused
            assert shift == -1
    assert min(reused[200:290]) >= 148  # a full ring slid by one: all but the newest estimate


def test_a_revised_estimate_is_not_reused() -> None:
    """A history whose past changed (one estimate moved by 1 um) shares no memo with the call
    before: the forecast is the fresh one."""
    blend = _blend(None)
    t, xy = _track(150, 7)
    tr = t - t[-1]
    blend._predict(tr, xy, QUERY)
    xy2 = xy.copy()
    xy2[20, 1] += 1e-6
    assert K._shift(tr, xy2, blend._memo[0], blend._memo[1]) == (-1, 0)
    got = blend._predict(tr, xy2, QUERY)
    np.testing.assert_array_equal(got.xy, _blend(None)._predict(tr, xy2, QUERY).xy)


def _same_forecast(a, b) -> None:
    """Bit-identical: the clean path does the template's arithmetic, only in one call."""
    np.testing.assert_array_equal(a.t, b.t)
    np.testing.assert_array_equal(a.xy, b.xy)
    assert (a.ok, a.reason, a.j_score, a.weights) == (b.ok, b.reason, b.j_score, b.weights)


ANSWERED = (K.OK, K.NO_BACKTEST)  # btb_predict's statuses with a forecast; else it declines


@pytest.fixture
def clean_path(monkeypatch) -> list[int]:
    """The status of each btb_predict call, in call order (a call that raises TypeError, a type
    it was not compiled for, records nothing)."""
    statuses: list[int] = []
    real = K.btb_predict

    def spy(*args):
        out = real(*args)
        statuses.append(out[4])
        return out

    monkeypatch.setattr(K, "btb_predict", spy)
    return statuses


def _template(blend: BacktestBlend, history: History, query) -> object:
    """The template's path (PredictorBase.predict), which the clean path must equal."""
    return super(BacktestBlend, blend).predict(history, query)


@pytest.mark.parametrize("params", [None, CONFIGS[2], CONFIGS[3]])
def test_the_clean_path_is_the_templates_forecast(params, clean_path) -> None:
    """predict() on the tracker's kind of history (absolute stamps, a sliding ring, the same
    history twice, a jump to another track, warm-up from two estimates) gives, to the bit, the
    template's forecast from a blend fed the same sequence, and takes the one-call path."""
    fast, slow = _blend(params), _blend(params)
    t_all, xy_all = _track(300, 8)
    t_other, xy_other = _track(200, 9)
    for k in range(2, 300):
        lo = max(0, k - 150)
        t, xy = (t_all[lo:k], xy_all[lo:k]) if k != 250 else (t_other[:150], xy_other[:150])
        h = History(t.copy(), xy.copy())
        q = t[-1] + QUERY
        for _ in range(2 if k % 7 == 0 else 1):
            got = fast.predict(h, q)
            ref = _template(slow, h, q)
            _same_forecast(got, ref)
        np.testing.assert_array_equal(h.t, t)  # the caller's arrays are left as they were
        np.testing.assert_array_equal(h.xy, xy)
    assert set(clean_path) <= set(ANSWERED) and clean_path.count(K.OK) > 250


@pytest.mark.parametrize(
    "case",
    ["one estimate", "nan estimate", "inf stamp", "repeated stamp", "out of order", "nan query", "list",
     "int arrays", "strided", "read-only", "2-d stamps", "three columns", "empty query"],
)  # fmt: skip
def test_what_the_clean_path_leaves_to_the_template(case, clean_path) -> None:
    """Every history or query the template would clean, convert or flag gives the template's
    forecast, to the bit (the clean path declines it)."""
    t, xy = _track(120, 10)
    q = t[-1] + QUERY
    if case == "one estimate":
        t, xy = t[-1:], xy[-1:]
    elif case == "nan estimate":
        xy = xy.copy()
        xy[60, 0] = np.nan
    elif case == "inf stamp":
        t = t.copy()
        t[10] = np.inf
    elif case == "repeated stamp":
        t = t.copy()
        t[50] = t[49]
    elif case == "out of order":
        t = t.copy()
        t[[30, 31]] = t[[31, 30]]
    elif case == "nan query":
        q = q.copy()
        q[3] = np.nan
    elif case == "list":
        t, xy = t.tolist(), xy.tolist()
    elif case == "int arrays":
        t, xy = np.round(t * 10).astype(np.int64), np.round(xy * 10).astype(np.int64)
        q = np.round(q * 10).astype(np.int64)
    elif case == "strided":
        wide = np.empty((len(t), 4))
        wide[:, 0], wide[:, 2] = xy[:, 0], xy[:, 1]
        xy = wide[:, ::2]
    elif case == "read-only":
        t, xy = t.copy(), xy.copy()
        t.flags.writeable = xy.flags.writeable = False
    elif case == "2-d stamps":
        t = t[:, None]
    elif case == "three columns":
        xy = np.column_stack((xy, xy[:, 0]))
    elif case == "empty query":
        q = np.zeros(0)
    got = _blend(None).predict(History(t, xy), q)
    ref = _template(_blend(None), History(t, xy), q)
    np.testing.assert_array_equal(got.xy, ref.xy)
    assert (got.ok, got.reason, got.weights) == (ref.ok, ref.reason, ref.weights)
    # Declined, except an empty query: nothing in it to clean, so the kernel answers (with nothing).
    assert not any(st in ANSWERED for st in clean_path) or case == "empty query"


def test_the_trackers_history_takes_the_clean_path(clean_path) -> None:
    """The tracker node's core hands the blend its history as the kernel takes it (float64,
    C-contiguous, writable copies): every frame from the second goes through btb_predict, not
    the template (a layout change would silently cost the pipeline ~0.15 ms: docs/latency.md)."""
    from runtime.messages import Detection, VehiclePose
    from runtime.nodes.settings import Deployment, mount_of
    from runtime.nodes.tracker import TrackerCore

    dep, tracker = Deployment(), load_tracker()
    core = TrackerCore(dep, tracker, mount_of(dep.perception))
    assert isinstance(core.predictor, BacktestBlend)  # the vehicle's default pipeline
    for k in range(60):
        t = 100.0 + 0.1 * k
        det = Detection.hit(t, 2.0 + 0.05 * k, 0.3 * np.sin(0.2 * k)).model_copy(update={"seq": k})
        core.step(det, VehiclePose(stamp=t, x=0.1 * k, y=0.0, heading=0.0, speed=1.0, steering=0.0))
    # The first frame's single estimate is the template's to hold; every later one is the kernel's.
    answered = [st in ANSWERED for st in clean_path]
    assert len(answered) == 60 and not answered[0] and all(answered[1:])
