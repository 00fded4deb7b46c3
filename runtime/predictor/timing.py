"""Per-call time of each predictor on a representative input (the bench command prints it).

The input is what the lockstep runner and the node hand a predictor: 15 s of 10 Hz estimates
(150 points, jittered stamps, 2 cm noise on a gentle curve) and 20 query times over a 2 s
horizon. Each call gets a fresh, slightly different history so no cache or branch predictor
sees the same numbers twice; the timings are wall-clock (time.perf_counter_ns) per call.

    python -m runtime.predictor.timing [n_calls] [name ...]
"""

from __future__ import annotations

import sys
import time
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

from runtime.predictor import PREDICTORS, History, make_predictor

HISTORY_S = 15.0
RATE_HZ = 10.0
HORIZON_S = 2.0
N_QUERY = 20


def sample_inputs(n: int, seed: int = 0) -> list[tuple[History, np.ndarray]]:
    """n (history, query_t) pairs: a 1 m/s curve of radius 9 m with a small lateral wiggle."""
    rng = np.random.default_rng(seed)
    k = int(HISTORY_S * RATE_HZ)
    out = []
    for i in range(n):
        t = 100.0 + i * 0.1 + np.arange(k) / RATE_HZ + rng.uniform(-0.015, 0.015, k)
        s = t - t[0]
        xy = np.column_stack((9.0 * np.sin(s / 9.0), 9.0 * (1.0 - np.cos(s / 9.0))))
        xy[:, 1] += 0.1 * np.sin(0.8 * s + rng.uniform(0, 6.3))
        xy += rng.normal(0.0, 0.02, xy.shape)
        out.append((History(t, xy), t[-1] + np.linspace(HORIZON_S / N_QUERY, HORIZON_S, N_QUERY)))
    return out


def time_predictors(
    names: Iterable[str] | None = None,
    n_calls: int = 1000,
    params: Mapping[str, Mapping[str, Any]] | None = None,
    warmup: int = 20,
) -> dict[str, dict[str, float]]:
    """{name: {"p50_ms", "p99_ms", "mean_ms", "max_ms"}} over n_calls calls each, after a warm-up.

    `params` optionally gives per-name parameters (e.g. the tuned ones); defaults otherwise.
    """
    names = list(PREDICTORS) if names is None else list(names)
    inputs = sample_inputs(n_calls + warmup)
    result: dict[str, dict[str, float]] = {}
    for name in names:
        pred = make_predictor(name, (params or {}).get(name))
        for h, q in inputs[:warmup]:
            pred.predict(h, q)
        ns = np.empty(n_calls)
        for i, (h, q) in enumerate(inputs[warmup:]):
            t0 = time.perf_counter_ns()
            pred.predict(h, q)
            ns[i] = time.perf_counter_ns() - t0
        ms = ns * 1e-6
        result[name] = {
            "p50_ms": float(np.percentile(ms, 50)),
            "p99_ms": float(np.percentile(ms, 99)),
            "mean_ms": float(ms.mean()),
            "max_ms": float(ms.max()),
        }
    return result


def main(argv: list[str]) -> int:
    n_calls = int(argv[0]) if argv else 1000
    names = argv[1:] or None
    res = time_predictors(names, n_calls)
    print(
        f"{'predictor':12s} {'p50 ms':>8s} {'p99 ms':>8s}  ({n_calls} calls, {N_QUERY} points, {HORIZON_S} s)"
    )
    for name, r in res.items():
        print(f"{name:12s} {r['p50_ms']:8.3f} {r['p99_ms']:8.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
