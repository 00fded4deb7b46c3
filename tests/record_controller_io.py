"""Record the MPC controller's inputs and outputs in the lockstep loop of paper.toml.

Run with the code whose results are the reference (first before the controller's speed work,
commit 4b8bfb0; again after each deliberate change of results, see the test's docstring):

    .venv/bin/python tests/record_controller_io.py tests/data/mpc_paper_io.npz

tests/test_controller_equivalence.py replays the recorded inputs through the current code and
asserts identical outputs. The per-step replays are of recorded inputs, so a change on the tracker
side does not invalidate them; the whole closed-loop run (the last test) does depend on it.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

import runtime.sim.closed_loop as closed_loop
from runtime.bench.tracking import run_pipeline
from runtime.scenario.model import load_scenario
from runtime.tracker_config import load_tracker

REPO = Path(__file__).resolve().parents[1]
SEEDS = (1, 2)
# Diagnostics that are wall-clock times (not results).
TIMING_KEYS = ("mpc_step_ms", "qp_solve_ms")


def record(seed: int) -> dict[str, np.ndarray]:
    rows: dict[str, list] = {"state": [], "t": [], "xy": [], "ok": [], "out": [], "status": [], "diag": []}
    keys: set[str] = set()
    original = closed_loop.make_controller

    def recording_controller(*args, **kwargs):
        ctl = original(*args, **kwargs)
        step = ctl.step

        def wrapped(state, forecast):
            out = step(state, forecast)
            rows["state"].append(
                [state.t, state.x, state.y, state.heading, state.speed, state.steer, state.yaw_rate,
                 state.lateral_speed]
            )
            rows["t"].append(np.array(forecast.t, dtype=float))
            rows["xy"].append(np.array(forecast.xy, dtype=float))
            rows["ok"].append(bool(forecast.ok))
            rows["out"].append([out.command.speed, out.command.steer])
            rows["status"].append(out.status)
            d = {k: v for k, v in out.diagnostics.items() if k not in TIMING_KEYS}
            keys.update(d)
            rows["diag"].append(d)
            return out

        ctl.step = wrapped
        return ctl

    closed_loop.make_controller = recording_controller
    try:
        scenario = load_scenario(REPO / "deploy" / "scenarios" / "paper.toml")
        run = run_pipeline(scenario, load_tracker(), seed, "mpc")
    finally:
        closed_loop.make_controller = original
    names = sorted(keys)
    h = max(len(t) for t in rows["t"])
    n = len(rows["t"])
    t = np.full((n, h), np.nan)
    xy = np.full((n, h, 2), np.nan)
    lens = np.zeros(n, dtype=int)
    for i, (ti, xyi) in enumerate(zip(rows["t"], rows["xy"], strict=True)):
        t[i, : len(ti)], xy[i, : len(ti)], lens[i] = ti, xyi, len(ti)
    diag = np.array([[d.get(k, np.nan) for k in names] for d in rows["diag"]])
    present = np.array([[k in d for k in names] for d in rows["diag"]])
    return {
        "state": np.array(rows["state"]),
        "t": t,
        "xy": xy,
        "len": lens,
        "ok": np.array(rows["ok"]),
        "out": np.array(rows["out"]),
        "status": np.array(rows["status"]),
        "diag": diag,
        "present": present,
        "diag_names": np.array(names),
        "run_command": run.command,
    }


def main(path: str) -> None:
    data = {}
    for seed in SEEDS:
        for k, v in record(seed).items():
            data[f"s{seed}_{k}"] = v
    np.savez_compressed(path, **data)
    print(f"wrote {path}: {[(k, v.shape) for k, v in data.items() if k.endswith('_state')]}")


if __name__ == "__main__":
    main(sys.argv[1])
