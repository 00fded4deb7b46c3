"""Rehearsals (runtime/nodes/rehearsal.py): when they run, when they are skipped, and that a twin's
rehearsal never changes what the real core computes."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import numpy as np
import pytest

from runtime.nodes.rehearsal import Rehearsal
from tests.waiting import wait_for


def test_a_cue_runs_the_act_in_its_own_thread():
    threads: list[str] = []
    with Rehearsal("t", lambda: threads.append(threading.current_thread().name), min_interval_s=0.0) as r:
        r.cue()
        assert wait_for(lambda: r.runs == 1)
        assert threads == ["rehearsal-t"]
        assert r.last_end > 0
        skipped = {"late": 0, "too_soon": 0, "nothing": 0}
        assert r.stats() == {"runs": 1, "skipped": skipped, "errors": 0}


def test_a_cue_already_served_is_skipped_as_late():
    gate = threading.Event()
    ran: list[int] = []

    def act() -> None:
        gate.wait(5.0)
        ran.append(1)

    with Rehearsal("t", act, min_interval_s=0.0) as r:
        r.cue()  # runs, blocked on the gate
        assert wait_for(lambda: r._cue.is_set() is False)
        r.cue()
        r.served()  # the real input came before the second cue was taken up
        gate.set()
        assert wait_for(lambda: r.skipped["late"] == 1)
        assert ran == [1] and r.runs == 1


def test_span_fields_say_how_long_before_the_input_it_ran():
    with Rehearsal("t", lambda: time.sleep(0.002), min_interval_s=0.0) as r:
        r.cue()
        assert wait_for(lambda: r.runs == 1)
        time.sleep(0.005)
        span = r.span_fields(time.time())
    assert span["rehearsal_ms"] >= 2.0
    assert 5.0 <= span["rehearsed_ms_ago"] < span["cued_ms_ago"]


def test_cues_closer_than_the_interval_are_skipped():
    with Rehearsal("t", lambda: None, min_interval_s=10.0) as r:
        r.cue()
        assert wait_for(lambda: r.runs == 1)
        r.cue()
        assert wait_for(lambda: r.skipped["too_soon"] == 1)
        assert r.runs == 1


def test_a_failing_act_is_counted_and_logged_never_raised(caplog):
    def act() -> None:
        raise RuntimeError("boom")

    with Rehearsal("t", act, min_interval_s=0.0) as r:
        for k in range(3):
            r.cue()
            assert wait_for(lambda k=k: r.errors == k + 1)
        assert r.runs == 0
    assert [rec.message for rec in caplog.records].count("rehearsal t failed (1 so far)") == 1
    assert len([rec for rec in caplog.records if "rehearsal t failed" in rec.message]) == 1  # rate limited


def test_an_act_with_nothing_to_rehearse_is_not_a_run():
    with Rehearsal("t", lambda: False, min_interval_s=0.0) as r:
        r.cue()
        assert wait_for(lambda: r.skipped["nothing"] == 1)
        assert r.runs == 0 and r.last_end == 0.0


def test_a_node_that_does_not_rehearse_calls_the_same_methods_and_nothing_runs():
    cued: list[str] = []

    class FakeNode:
        def cue(self, short: str, callback: Callable[[], None]) -> None:
            cued.append(short)

    r = Rehearsal("t", None)
    r.cue_on(FakeNode(), ("a", "b"))
    r.cue()
    r.served()
    assert not r.enabled and cued == [] and r.span_fields(time.time()) == {}
    assert not any(t.name == "rehearsal-t" for t in threading.enumerate())
    r.close()
    on = Rehearsal("u", lambda: None)
    on.cue_on(FakeNode(), ("a", "b"))
    on.close()
    assert on.enabled and cued == ["a", "b"]


def test_close_ends_the_thread():
    r = Rehearsal("t", lambda: None)
    r.close()
    assert not r._thread.is_alive()


def test_the_controllers_twin_leaves_the_real_commands_unchanged():
    """The controller node's rehearsal (a twin ControllerCore ticked on the previous inputs before
    each real tick) must not change one bit of the real commands: the cores share no state."""
    from tests.bench_controller_tick import inputs, make_core

    seq = inputs()[:60]

    def run(rehearse: bool) -> list[tuple[float, float, str]]:
        core, twin = make_core(), make_core()
        out = []
        for k, (pose, pred) in enumerate(seq):
            if rehearse and k:
                twin.tick(pose.stamp, *seq[k - 1], seq[k - 1][0].stamp)
            cmd = core.tick(pose.stamp, pose, pred, pose.stamp)
            out.append((cmd.speed, cmd.steer, cmd.qp_status))
        return out

    plain, rehearsed = run(False), run(True)
    assert plain == rehearsed
    # The MPC ran (the comparison is not vacuous); "none" is the hover's degenerate forecast (a path
    # shorter than 5 cm) or a tick standing at rest (docs/control.md "Standing"): the steering
    # held, no QP, which the twin must not change either. 37 of the 60 solve (42 until the cascade
    # ramped at the vehicle's 1 m/s^2, session 21: the vehicle sets off later and stands longer).
    statuses = [s for _, _, s in plain]
    assert set(statuses) <= {"solved", "none"} and statuses.count("solved") >= 35
    assert np.ptp([steer for _, steer, _ in plain]) > 0.01


def test_the_trackers_twin_leaves_the_real_payloads_unchanged():
    """The tracker node's rehearsal feeds each detection to a twin TrackerCore a frame late; the
    real core's predictions and estimates stay bit-identical."""
    from runtime.messages import Detection, VehiclePose
    from runtime.nodes.settings import Deployment, mount_of
    from runtime.nodes.tracker import TrackerCore
    from runtime.tracker_config import load_tracker

    dep, tracker = Deployment(), load_tracker()
    rng = np.random.default_rng(3)
    frames = []
    for k in range(80):
        t = 100.0 + 0.1 * k
        det = Detection.hit(t, 2.0 + 0.1 * k + rng.normal(0, 0.02), 0.5 * np.sin(0.2 * k)).model_copy(
            update={"seq": k}
        )
        pose = VehiclePose(stamp=t, x=0.1 * k, y=0.0, heading=0.0, speed=1.0, steering=0.0)
        frames.append((det, pose))

    def run(rehearse: bool) -> list[tuple]:
        core = TrackerCore(dep, tracker, mount_of(dep.perception))
        twin = TrackerCore(dep, tracker, mount_of(dep.perception))
        out = []
        for k, (det, pose) in enumerate(frames):
            if rehearse and k:
                _, finish = twin.step_prediction_first(*frames[k - 1])
                finish()
            pred, finish = core.step_prediction_first(det, pose)
            est = finish()
            out.append((None if pred is None else (pred.x, pred.y), None if est is None else (est.x, est.y)))
        return out

    plain, rehearsed = run(False), run(True)
    assert plain == rehearsed
    assert sum(p is not None for p, _ in plain) > 40  # forecasts were made


@pytest.mark.skipif(not hasattr(__import__("os"), "sched_setscheduler"), reason="no SCHED_FIFO here")
def test_a_real_time_nodes_rehearsal_runs_one_priority_below_it():
    import os

    seen: list[tuple[int, int]] = []

    def act() -> None:
        seen.append((os.sched_getscheduler(0), os.sched_getparam(0).sched_priority))

    def node_thread() -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
        except PermissionError:
            seen.append((-1, -1))
            return
        with Rehearsal("t", act, min_interval_s=0.0) as r:  # its thread inherits FIFO 10
            for k in range(3):
                r.cue()
                assert wait_for(lambda k=k: r.runs == k + 1)

    th = threading.Thread(target=node_thread)
    th.start()
    th.join()
    if seen == [(-1, -1)]:
        pytest.skip("SCHED_FIFO needs CAP_SYS_NICE")
    assert seen == [(os.SCHED_FIFO, 9)] * 3  # set once, below the node, not once per run


def test_a_bad_rehearse_setting_names_the_file_and_the_field(tmp_path):
    from runtime.errors import ConfigError
    from runtime.nodes.settings import load_deployment

    path = tmp_path / "dep.toml"
    path.write_text('[control]\nrehearse = ["controller", "perception"]\n')
    with pytest.raises(ConfigError) as err:
        load_deployment(path)
    assert "dep.toml" in str(err.value) and "rehearse" in str(err.value)
    path.write_text("[control]\nrehearsal_priority = 1\n")
    with pytest.raises(ConfigError, match="rehearsal_priority"):
        load_deployment(path)
    path.write_text('[control]\nrehearse = []\n')
    assert load_deployment(path).control.rehearse == ()
