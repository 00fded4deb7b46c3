"""Per-call time of every predictor (pytest-benchmark).

Benchmarks are disabled by default (addopts --benchmark-disable): each test then runs its body
once, as a plain test. Measure with `pytest tests/test_predictor_bench.py --benchmark-enable`.
Input: 10 Hz history (15 s), 20 query points over a 2 s horizon.
"""

from __future__ import annotations

import numpy as np
import pytest

from runtime.predictor import PREDICTORS, make_predictor
from runtime.predictor.timing import N_QUERY, sample_inputs, time_predictors

INPUTS = sample_inputs(50)


@pytest.mark.parametrize("name", sorted(PREDICTORS))
def test_predict_time(benchmark, name: str) -> None:  # type: ignore[no-untyped-def]
    pred = make_predictor(name, None)
    it = iter(range(10**9))

    def call():  # type: ignore[no-untyped-def]
        h, q = INPUTS[next(it) % len(INPUTS)]
        return pred.predict(h, q)

    fc = benchmark(call)
    assert fc.xy.shape == (N_QUERY, 2) and np.isfinite(fc.xy).all()


def test_time_predictors_reports_percentiles() -> None:
    res = time_predictors(["atp", "cv"], n_calls=30, warmup=2)
    assert set(res) == {"atp", "cv"}
    for r in res.values():
        assert 0.0 < r["p50_ms"] <= r["p99_ms"] <= r["max_ms"]
