"""The controller's speed work changed no result: replay recorded inputs, compare to the reference.

tests/data/mpc_paper_io.npz holds every MPC step's inputs (vehicle state, forecast) and outputs
(command, status, diagnostics) of the lockstep loop of paper.toml, seeds 1 and 2 (recorded by
tests/record_controller_io.py). First recorded with the code before the speed work (commit 4b8bfb0):
the speed work passed against that recording. Re-recorded since only for deliberate changes of
results, each in its own commit, never to make a refactoring pass: the cascade's along-track axis
blending towards the UGV's heading for a slow target (docs/control.md), and the closed-loop
pipelines' IMM gate (`gate_on = "any_model"`, docs/estimators.md), which changes the whole run the
last test compares, and the MPC's retuning of 2026-12-18 (q_lateral 400, q_terminal 10, r_increment
100, the tail curvature on; deploy/tracker.toml), whose kernel path with the tail is checked against
the plain formulas in tests/test_mpc_kernel.py, and the main rows' upstream of session 10 (ATP ->
bt_blend, the MPC retuned on it: trust_horizon 0.6 s, tail_curvature_tau 4 s), and the blend's
warm-up of session 11 (a cv/3 member, windows floored at 7: docs/predictors.md "Warm-up"), which
changes the whole run (the per-step replays passed on the old recording), and, in session 14,
the lockstep controller's state seen through the localisation noise, the simulator's tyres (slip
angles from the wheels' velocity directions, forces resolved by the wheel angle: the steady turn
is Eq. 2's) and the IMM's mode transition over dt (docs/estimators.md), which change the whole run
and the plant (the per-step replays passed on the old recording), and, in session 19, the
lateral acceleration limit's steering bound (docs/control.md "Longitudinal cascade"): never
active on these runs, it changes the QP's bound rows where the speed command passes 1.48 m/s,
and the solutions there by ~1e-11 (29 of 1438 steps; the closed loop's commands by 2e-9 at most),
and, in session 24, the main rows' curvature bias, on and gated on a persisting curve
(`curvature_tail_gate`; with it off the per-step replays and the closed loop passed on the old
recording).
The replay goes
through the current MPC and through the node's ControllerCore.tick from payloads: every command,
QP objective, slack and piqp iteration count must agree to 1e-12 (iterations exactly).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from runtime.controller import make_controller
from runtime.controller.base import VehicleState
from runtime.messages import ControlCommand, TargetPrediction, VehiclePose
from runtime.nodes.controller import ControllerCore
from runtime.predictor.base import Forecast
from runtime.safety import SpeedGovernor
from runtime.safety.hooks import govern_command
from runtime.tracker_config import vehicle_path
from runtime.vehicle.params import load_vehicle

DATA = Path(__file__).resolve().parent / "data" / "mpc_paper_io.npz"
TOL = 1e-12


def _controller(tracker):
    return make_controller("mpc", tracker.controller.get("mpc", {}), load_vehicle(vehicle_path(tracker)))


def _same(a: ControlCommand, b: ControlCommand) -> bool:
    """Equal fields; floats to TOL (pytest.approx does not take the strings in a payload)."""
    da, db = a.model_dump(), b.model_dump()
    if da.keys() != db.keys():
        return False
    for k, va in da.items():
        vb = db[k]
        if isinstance(va, float) and isinstance(vb, float):
            if not math.isclose(va, vb, rel_tol=TOL, abs_tol=TOL):
                return False
        elif va != vb or type(va) is not type(vb):
            return False
    return True


def _rows(d, seed: int):
    p = f"s{seed}_"
    for i in range(len(d[p + "state"])):
        n = int(d[p + "len"][i])
        yield i, d[p + "state"][i], d[p + "t"][i, :n], d[p + "xy"][i, :n], bool(d[p + "ok"][i])


@pytest.mark.parametrize("seed", [1, 2])
def test_mpc_steps_match_the_reference(tracker, seed):
    d = np.load(DATA)
    p = f"s{seed}_"
    names = [str(n) for n in d[p + "diag_names"]]
    ctl = _controller(tracker)
    for i, st, t, xy, ok in _rows(d, seed):
        out = ctl.step(VehicleState(*(float(v) for v in st)), Forecast(t.copy(), xy.copy(), ok=ok))
        assert out.status == str(d[p + "status"][i]), i
        np.testing.assert_allclose([out.command.speed, out.command.steer], d[p + "out"][i], rtol=0, atol=TOL)
        diag = {k: v for k, v in out.diagnostics.items() if k not in ("mpc_step_ms", "qp_solve_ms")}
        expected = [k for k, present in zip(names, d[p + "present"][i], strict=True) if present]
        assert sorted(diag) == expected, i
        for k, present, ref in zip(names, d[p + "present"][i], d[p + "diag"][i], strict=True):
            if not present:
                continue
            if k == "qp_iterations":
                assert diag[k] == ref, (i, k)
            else:
                assert math.isclose(diag[k], ref, rel_tol=TOL, abs_tol=TOL), (i, k, diag[k], ref)


def _reference_tick(controller, now, pose, pred, pred_arrival, due) -> ControlCommand:
    """ControllerCore.tick as it was before the speed work (the fresh-input path; stale and error
    paths unchanged)."""
    detection = {"detection_stamp": pred.stamp, "detection_seq": pred.detection_seq}
    until = now if due is None else min(now, due)
    wait = {"wait_ms": max(0.0, (until - pred_arrival) * 1e3)}
    state = VehicleState(now, pose.x, pose.y, pose.heading, pose.speed, pose.steering, pose.yaw_rate)
    forecast = Forecast(np.asarray(pred.t), np.column_stack([pred.x, pred.y]))
    out = controller.step(state, forecast)
    d = out.diagnostics
    status = "none" if "qp_ok" not in d else ("solved" if d["qp_ok"] else "failed")
    mode = "auto" if out.status != "stop" else "standby"
    return ControlCommand(
        stamp=now,
        speed=float(np.clip(out.command.speed, -3.0, 3.0)),
        steer=float(out.command.steer),
        mode=mode,
        qp_status=status,
        solve_ms=float(min(d.get("mpc_step_ms", 0.0), 1000.0)),
        **detection,
        **wait,
    )


def _reference_govern(gov, cmd, last_update, cov_trace, measured) -> ControlCommand:
    """govern_command as it was before the speed work."""
    if cmd.mode != "auto":
        return cmd
    st = gov.step(cmd.stamp, last_update, cov_trace, cmd.speed, measured)
    if st.standby:
        return cmd.model_copy(update={"speed": 0.0, "mode": "standby"})
    return cmd if st.speed == cmd.speed else cmd.model_copy(update={"speed": st.speed})


@pytest.mark.parametrize("seed", [1, 2])
def test_controller_core_ticks_match_the_reference(tracker, seed):
    """The node's stage from payloads (ControllerCore.tick, then the governor hook) against the
    reference tick on a second controller fed the same payloads. The payloads carry no lateral
    speed, so the MPC's own outputs are compared in the test above, not here."""
    d = np.load(DATA)
    core = ControllerCore(_controller(tracker), 1.0, 1.0)
    ref_ctl = _controller(tracker)
    gov, ref_gov = SpeedGovernor(), SpeedGovernor()
    for i, st, t, xy, ok in _rows(d, seed):
        now, x, y, heading, speed, steer, yaw_rate, _ = (float(v) for v in st)
        if not ok:  # the tracker node publishes no unfit forecast; keep both memories in step
            for ctl in (core.controller, ref_ctl):
                ctl.step(VehicleState(*(float(v) for v in st)), Forecast(t, xy, ok=False))
            continue
        pose = VehiclePose(
            stamp=now, x=x, y=y, heading=heading, speed=speed, steering=steer, yaw_rate=yaw_rate
        )
        pred = TargetPrediction(
            stamp=now,
            t=tuple(t.tolist()),
            x=tuple(xy[:, 0].tolist()),
            y=tuple(xy[:, 1].tolist()),
            method="atp",
            detection_seq=i,
        )
        cmd = core.tick(now, pose, pred, now - 0.003, now - 0.001)
        ref = _reference_tick(ref_ctl, now, pose, pred, now - 0.003, now - 0.001)
        ref = ref.model_copy(update={"solve_ms": cmd.solve_ms})  # a wall time
        assert type(cmd) is ControlCommand
        assert _same(cmd, ref), (i, cmd, ref)
        cov = 0.01 * (1 + i % 7)  # the governor's regimes: uncertain, coasting, stopping
        last = now - 0.1 * (i % 23)
        governed = govern_command(gov, cmd, last, cov, speed)
        ref = _reference_govern(ref_gov, ref, last, cov, speed)
        assert _same(governed, ref), (i, governed, ref)


def test_closed_loop_commands_match_the_reference(paper_scenario, tracker):
    """The whole lockstep loop: the commands of seed 1 equal the recorded run's (this also depends
    on the tracker side, which must keep its own results)."""
    from runtime.bench.tracking import run_pipeline

    d = np.load(DATA)
    run = run_pipeline(paper_scenario, tracker, 1, "mpc")
    # 1e-9, not TOL: the tracker side's rewritten 2x2 algebra (tests/test_fastcore_equality.py)
    # rounds differently in the last bits, and 36 s of closed loop grow that to ~2e-12 here. The
    # controller's own equality is the step-by-step replay above, at TOL.
    np.testing.assert_allclose(run.command, d["s1_run_command"], rtol=0, atol=1e-9)
