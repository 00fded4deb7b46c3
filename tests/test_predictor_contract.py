"""One contract, every registered predictor: finite forecasts of the right shape, whatever comes in.

The protocol (runtime/predictor/base.py): pure, no hidden state, never raises, never returns NaN,
inputs never mutated; odd input gives ok=False with a reason, or a degraded method.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from runtime.errors import ConfigError
from runtime.predictor import PREDICTORS, TUNING_GRID, History, make_predictor, params_model

NAMES = sorted(PREDICTORS)
# Each predictor once, built with defaults: construction is not what these tests exercise.
BUILT = {name: make_predictor(name, None) for name in NAMES}


def check(fc, query: np.ndarray) -> None:
    q = np.asarray(query, dtype=float).reshape(-1)
    assert fc.xy.shape == (q.size, 2)
    assert np.isfinite(fc.xy).all(), fc.reason
    np.testing.assert_array_equal(fc.t, q)
    assert isinstance(fc.ok, bool) and isinstance(fc.reason, str)
    assert fc.ok or fc.reason  # a degraded forecast says why
    if fc.j_score is not None:
        assert np.isfinite(fc.j_score)
    if fc.weights is not None:
        assert len(fc.weights) == 2 and np.isfinite(fc.weights).all()


def frozen(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.flags.writeable = False  # a write into a caller's array would raise inside the core
    return a


# --- the registry -----------------------------------------------------------------------------------


def test_registry_names() -> None:
    assert {"atp", "poly5", "kf", "cv", "clav", "stationary"} <= set(NAMES)
    assert set(TUNING_GRID) == set(NAMES)


def test_unknown_name_lists_the_known_ones() -> None:
    with pytest.raises(ConfigError, match=r"unknown predictor 'nope'.*atp.*poly5"):
        make_predictor("nope", None)


@pytest.mark.parametrize("name", NAMES)
def test_params_models_are_documented(name: str) -> None:
    model = params_model(name)
    assert model.model_config.get("frozen") and model.model_config.get("extra") == "forbid"
    for field_name, field in model.model_fields.items():
        assert field.description, f"{name}.{field_name} has no description"
    with pytest.raises(ConfigError, match="Extra inputs"):
        make_predictor(name, {"no_such_parameter": 1})


@pytest.mark.parametrize("name", NAMES)
def test_tuning_grid_names_real_fields(name: str) -> None:
    fields = params_model(name).model_fields
    for key, values in TUNING_GRID[name].items():
        assert key in fields and values, f"{name}: grid key {key!r}"
        for v in values:  # every value is valid on its own, with the other fields at defaults
            try:
                make_predictor(name, {key: v})
            except ConfigError as exc:  # only cross-field checks may reject a lone value
                assert "must exceed" in str(exc), exc


def test_params_model_instance_is_accepted() -> None:
    model = params_model("cv")(window=7)
    assert make_predictor("cv", model).params.window == 7  # type: ignore[attr-defined]
    with pytest.raises(ConfigError):
        make_predictor("cv", params_model("kf")())


# --- fixed awkward inputs ----------------------------------------------------------------------------


def _histories() -> dict[str, History]:
    t = 0.1 * np.arange(60)
    line = np.column_stack((t, 0.5 * t))
    nan_rows = line.copy()
    nan_rows[[3, 17, 40], 0] = np.nan
    nan_t = t.copy()
    nan_t[[5, 59]] = np.nan
    return {
        "empty": History(np.zeros(0), np.zeros((0, 2))),
        "one": History(t[:1], line[:1]),
        "two": History(t[:2], line[:2]),
        "three": History(t[:3], line[:3]),
        "line": History(t, line),
        "stationary": History(t, np.tile([2.0, -1.0], (60, 1))),
        "same_stamp": History(np.full(60, 3.0), line),
        "repeated": History(np.repeat(t[:30], 2), np.repeat(line[:30], 2, axis=0)),
        "unsorted": History(t[::-1], line[::-1]),
        "nan_rows": History(t, nan_rows),
        "nan_stamps": History(nan_t, line),
        "all_nan": History(t, np.full((60, 2), np.nan)),
        "inf": History(t, np.where(t[:, None] > 3, np.inf, line)),
        "epoch": History(1.7e9 + t, line),
        "far_away": History(t, line + 1e6),
        "tiny_steps": History(1e-7 * np.arange(60), line),
        "huge_gap": History(np.append(t[:30], 1e4 + t[30:]), line),
        "bad_shape": History(t, line[:, :1]),
        "mismatch": History(t[:10], line),
    }


HISTORIES = _histories()


@pytest.mark.parametrize("case", sorted(HISTORIES))
@pytest.mark.parametrize("name", NAMES)
def test_awkward_histories(name: str, case: str) -> None:
    h = HISTORIES[case]
    t_last = float(np.nanmax(h.t)) if h.t.size and np.isfinite(h.t).any() else 0.0
    q = t_last + np.array([-0.5, 0.0, 0.5, 1.0, 2.0, 3.0])
    fc = BUILT[name].predict(h, q)
    check(fc, q)
    if case in ("empty", "all_nan", "bad_shape", "mismatch", "nan_rows", "nan_stamps"):
        assert not fc.ok
    if case in ("one", "same_stamp") and name != "stationary":  # one distinct estimate: only a hold
        assert not fc.ok


@pytest.mark.parametrize("name", NAMES)
def test_odd_query_times(name: str) -> None:
    h = HISTORIES["line"]
    for q in (np.array([]), np.array(7.0), np.array([np.nan, 7.0, np.inf]), np.array([[6.0, 7.0]])):
        fc = BUILT[name].predict(h, q)
        check(fc, q)
    fc = BUILT[name].predict(h, np.array([np.nan, 7.0]))
    assert not fc.ok


@pytest.mark.parametrize("name", NAMES)
def test_inputs_are_not_mutated(name: str) -> None:
    rng = np.random.default_rng(5)
    t = np.cumsum(rng.uniform(0.05, 0.15, 150))
    xy = np.column_stack((t, np.sin(t))) + rng.normal(0, 0.02, (150, 2))
    q = t[-1] + np.linspace(0.0, 2.0, 20)
    copies = (t.copy(), xy.copy(), q.copy())
    fc = BUILT[name].predict(History(frozen(t), frozen(xy)), frozen(q))
    check(fc, q)
    assert fc.ok, fc.reason
    for a, b in zip((t, xy, q), copies, strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("name", NAMES)
def test_pure_no_hidden_state(name: str) -> None:
    rng = np.random.default_rng(6)
    t = 0.1 * np.arange(80)
    a = History(t, rng.normal(0, 1, (80, 2)))
    b = History(t, np.column_stack((t, -t)))
    q = t[-1] + np.array([0.5, 1.0])
    p = make_predictor(name, None)
    first = p.predict(a, q).xy
    p.predict(b, q)
    np.testing.assert_array_equal(p.predict(a, q).xy, first)


# --- property tests ----------------------------------------------------------------------------------

finite = st.floats(-1e3, 1e3, allow_nan=False)


@st.composite
def histories(draw: st.DrawFn) -> tuple[History, np.ndarray]:
    n = draw(st.integers(0, 90))
    steps = draw(
        st.lists(st.sampled_from([0.0, 1e-6, 0.05, 0.1, 0.1, 0.1, 0.15, 0.5, 3.0]), min_size=n, max_size=n)
    )
    t = draw(st.floats(-1e4, 2e9, allow_nan=False)) + np.cumsum(np.asarray(steps, dtype=float))
    kind = draw(st.sampled_from(["random", "walk", "line", "constant"]))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    scale = draw(st.sampled_from([1e-3, 1.0, 100.0]))
    if kind == "random":
        xy = rng.normal(0, scale, (n, 2))
    elif kind == "walk":
        xy = np.cumsum(rng.normal(0, scale, (n, 2)), axis=0)
    elif kind == "line":
        xy = np.outer(t - (t[0] if n else 0.0), rng.normal(0, 1, 2)) + draw(finite)
    else:
        xy = np.full((n, 2), draw(finite))
    if n and draw(st.booleans()):
        bad = rng.random(n) < draw(st.floats(0.0, 1.0))
        xy = xy.copy()
        xy[bad, rng.integers(0, 2)] = draw(st.sampled_from([np.nan, np.inf, -np.inf]))
    t_last = float(t[-1]) if n else 0.0
    offsets = draw(st.lists(st.floats(-3.0, 5.0, allow_nan=False), min_size=0, max_size=25))
    return History(t, xy), t_last + np.asarray(offsets, dtype=float)


@pytest.mark.parametrize("name", NAMES)
@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(case=histories())
def test_property_finite_and_shaped(name: str, case: tuple[History, np.ndarray]) -> None:
    history, q = case
    check(BUILT[name].predict(history, q), q)


@settings(max_examples=80, deadline=None)
@given(case=histories(), window=st.integers(2, 60), order=st.integers(1, 8))
def test_poly5_never_nan(case: tuple[History, np.ndarray], window: int, order: int) -> None:
    history, q = case
    p = make_predictor("poly5", {"window": window, "order": order})
    check(p.predict(history, q), q)
