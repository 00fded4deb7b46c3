"""The controller's tick schedule (runtime/nodes/tick_schedule.py), on simulated time."""

from __future__ import annotations

import math

import numpy as np
import pytest

from runtime.nodes.tick_schedule import TickSchedule, simulate_ticks

PERIOD = 0.05


def simulate(
    sched: TickSchedule, stamps: np.ndarray, lag: float, until: float
) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Predictions arrive `lag` after their stamp: tick times, newest detection's age, reasons."""
    ticks, reasons, used = simulate_ticks(sched, stamps, stamps + lag, until)
    t = np.array(ticks)
    ages = np.array([np.nan if u is None else tk - u for tk, u in zip(ticks, used, strict=True)])
    return t, ages, list(reasons)


def lidar(n: int, seed: int = 1, period: float = 0.1, jitter: float = 0.015) -> np.ndarray:
    """Frame stamps like the simulated lidar's: jittered intervals, clipped like make_schedule."""
    rng = np.random.default_rng(seed)
    intervals = np.clip(period + jitter * rng.standard_normal(n), 0.3 * period, 3 * period)
    return 1.0 + np.cumsum(intervals)


def test_phase_locked_keeps_20_hz_on_average_and_fresh_detections():
    stamps = lidar(600)
    ticks, ages, reasons = simulate(TickSchedule(PERIOD), stamps, lag=0.003, until=stamps[-1])
    inside = ticks > stamps[20]  # after the frame period is learned
    rate = (inside.sum() - 1) / (ticks[inside][-1] - ticks[inside][0])
    frames = 1 / np.mean(np.diff(stamps))
    assert rate == pytest.approx(2 * frames, rel=0.02)  # two ticks per frame: 20 Hz for a 10 Hz lidar
    a = ages[inside]
    # Follow-ups sit one period after the detection's stamp: age = period (+ nothing else here).
    assert np.percentile(a, 99) <= PERIOD + 0.005
    assert a.max() <= 2 * PERIOD + 0.01  # a late frame: the coast tick, never older than that
    assert set(reasons) <= {"clock", "arrival", "follow", "coast"}


def test_fixed_clock_leaves_every_other_command_a_frame_old():
    """The baseline the rule replaces: a 20 Hz clock beside the same lidar."""
    stamps = lidar(600)
    ticks, ages, _ = simulate(TickSchedule(PERIOD, "fixed"), stamps, lag=0.003, until=stamps[-1])
    inside = ticks > stamps[20]
    assert np.mean(np.diff(ticks[inside])) == pytest.approx(PERIOD, rel=1e-6)
    assert np.percentile(ages[inside], 99) > 0.09  # the 107-122 ms, in miniature


def test_arrival_is_used_at_once():
    sched = TickSchedule(PERIOD)
    sched.ticked(0.0, "clock")
    sched.on_prediction(0.097, 0.1)
    assert sched.next_tick(0.1) == (0.1, "arrival")
    sched.ticked(0.1, "arrival")
    due, reason = sched.next_tick(0.1)
    assert reason == "coast"  # one tick per frame until the frame period is known
    assert due == pytest.approx(0.1 + 2 * PERIOD)


def test_follow_up_one_period_after_the_stamp():
    sched = TickSchedule(PERIOD)
    for k in range(5):
        stamp = 0.1 * k
        sched.on_prediction(stamp, stamp + 0.004)
        sched.ticked(stamp + 0.004, "arrival")
        if k >= 2:
            due, reason = sched.next_tick(stamp + 0.004)
            assert reason == "follow" and due == pytest.approx(stamp + PERIOD)
            sched.ticked(due, reason)
    assert sched.frame_period() == pytest.approx(0.1)
    assert sched.ticks_per_frame() == 2


def test_coasts_every_period_when_predictions_stop():
    """No prediction: the node still ticks (its stale-input watchdog commands the stop)."""
    sched = TickSchedule(PERIOD, coast_after=2.0)
    ticks, _, reasons = simulate(sched, np.array([0.1, 0.2, 0.3]), lag=0.002, until=2.0)
    late = ticks[ticks > 0.5]
    assert set(np.array(reasons)[ticks > 0.5]) == {"coast"}
    assert np.diff(late).max() == pytest.approx(PERIOD)
    assert np.diff(ticks).max() <= 2 * PERIOD + 1e-9  # the longest gap: inside the ECU's 0.2 s


def test_a_burst_of_predictions_cannot_burst_commands():
    sched = TickSchedule(PERIOD, min_gap=0.25)
    stamps = 1.0 + 0.001 * np.arange(200)  # a misbehaving publisher at 1 kHz
    ticks, _, _ = simulate(sched, stamps, lag=0.0, until=1.2)
    assert np.diff(ticks).min() >= 0.25 * PERIOD - 1e-12


def test_old_or_repeated_stamps_change_nothing():
    sched = TickSchedule(PERIOD)
    sched.ticked(0.0, "clock")
    sched.on_prediction(1.0, 1.001)
    sched.ticked(1.001, "arrival")
    sched.on_prediction(1.0, 1.01)  # the same detection again
    sched.on_prediction(0.9, 1.02)  # an older one
    assert sched.next_tick(1.02)[1] == "coast"
    sched.on_prediction(float("nan"), 1.03)
    assert sched.next_tick(1.03)[1] == "coast"


def test_lead_starts_follow_ups_early_and_keeps_the_rate():
    stamps = lidar(600)
    plain = simulate(TickSchedule(PERIOD), stamps, lag=0.003, until=stamps[-1])
    early = simulate(TickSchedule(PERIOD, lead=0.003), stamps, lag=0.003, until=stamps[-1])
    assert abs(len(early[0]) - len(plain[0])) <= 1  # as many ticks (but the last): the same rate
    follow = np.array(early[2]) == "follow"
    assert np.allclose(early[1][follow], PERIOD - 0.003)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"period": 0.0},
        {"period": float("nan")},
        {"mode": "wild"},
        {"coast_after": 0.5},
        {"min_gap": 2.0},
        {"lead": -0.001},
        {"lead": 0.02},
    ],
)
def test_bad_parameters_are_refused(kwargs):
    args = {"period": PERIOD, **kwargs}
    with pytest.raises(ValueError):
        TickSchedule(**args)


def test_bench_tick_helpers_on_the_paper_schedule():
    """The lockstep comparison's inputs: the rule's ticks for the scenario's real frame stamps."""
    from runtime.bench.ticks import DEPLOY, fixed_ages, phase_locked_ticks
    from runtime.scenario.model import load_scenario
    from runtime.sim.lidar import make_schedule

    scenario = load_scenario(DEPLOY / "scenarios" / "paper.toml")
    stamps = make_schedule(scenario, 1).t
    ticks, ages = phase_locked_ticks(stamps, PERIOD, scenario.duration_s, lag_s=0.004, lead_s=0.003)
    assert np.all(np.diff(ticks) > 0) and ticks[-1] <= scenario.duration_s
    assert len(ticks) / scenario.duration_s == pytest.approx(20.0, rel=0.03)
    assert np.nanpercentile(ages, 99) < PERIOD + 0.005
    fixed = np.arange(int(scenario.duration_s / PERIOD) + 1) * PERIOD
    assert np.nanpercentile(fixed_ages(stamps, fixed, 0.004), 99) > 0.09


def test_closed_loop_refuses_bad_tick_times():
    from runtime.bench.ticks import DEPLOY
    from runtime.bench.tracking import run_pipeline
    from runtime.scenario.model import load_scenario
    from runtime.tracker_config import load_tracker

    scenario = load_scenario(DEPLOY / "scenarios" / "paper.toml")
    with pytest.raises(ValueError, match="strictly increasing"):
        run_pipeline(
            scenario, load_tracker(DEPLOY / "tracker.toml"), 1, "mpc", tick_times=np.array([0.1, 0.1])
        )


def test_a_clock_stepped_back_is_a_new_start_not_a_stall():
    """After a wall clock stepped back 100 s the next tick was due at the old clock's time and
    every new prediction was older than the last one seen: no tick for 100 s."""
    sched = TickSchedule(PERIOD)
    stamps = 1000.0 + 0.1 * np.arange(40)
    simulate_ticks(sched, stamps, stamps + 0.003, until=stamps[-1] + 0.01)
    back = stamps[-1] - 100.0 + 0.1 * np.arange(1, 6)  # the new clock's predictions
    due, reason = sched.next_tick(back[0] - 0.05)
    assert (due, reason) == (back[0] - 0.05, "clock")  # at once
    sched.ticked(due, reason)
    sched.on_prediction(float(back[0]), float(back[0]) + 0.003)
    due, reason = sched.next_tick(float(back[0]) + 0.003)
    assert reason == "arrival" and due == pytest.approx(back[0] + 0.003)


def test_a_stamp_jump_queues_a_bounded_number_of_follow_ups():
    from runtime.nodes.tick_schedule import MAX_FOLLOW_UPS

    sched = TickSchedule(PERIOD)
    sched.on_prediction(1.0, 1.0)
    sched.ticked(1.0, "arrival")
    sched.on_prediction(1.0 + 1e5, 1.0 + 1e5)  # its median frame period: 1e5 s (2e6 follow-ups)
    assert len(sched._follow) == MAX_FOLLOW_UPS - 1


@pytest.mark.parametrize("ahead", [0.1, 0.2])
def test_stamps_ahead_of_the_clock_keep_the_rate_and_the_gaps(ahead: float):
    """Detections stamped ahead of the controller's clock (the bus admits 0.25 s): the follow-ups
    sat a period after the stamp, out of reach: 10 Hz instead of 20, gaps of 0.25 s (beyond the
    ECU's 0.2 s timeout) when predictions stopped."""
    stamps = lidar(200)
    ticks, _, _ = simulate_ticks(TickSchedule(PERIOD), stamps + ahead, stamps + 0.003, until=stamps[-1] + 1)
    t = np.array(ticks)
    inside = (t > stamps[20]) & (t < stamps[-1])
    rate = (inside.sum() - 1) / (t[inside][-1] - t[inside][0])
    assert rate == pytest.approx(2 / np.mean(np.diff(stamps)), rel=0.03)
    assert np.diff(t).max() <= 2.0 * PERIOD + 1e-9  # coast_after periods at most


def test_a_prediction_first_after_a_new_start_is_ticked_once():
    """The clock 0.4 s back, seen first by a prediction (stamped before the newest): the new start
    ticked it as "clock", its arrival stayed pending, and it was ticked again 12.5 ms later."""
    sched = TickSchedule(PERIOD, lead=0.003)
    stamps = 100.0 + 0.1 * np.arange(10)
    simulate_ticks(sched, stamps, stamps + 0.03, until=stamps[-1] + 0.06)
    stamp = stamps[-1] + 0.1 - 0.4
    sched.on_prediction(stamp, stamp + 0.03)
    ticks = []
    for now in stamp + 0.03 + 0.0005 * np.arange(180):  # 90 ms
        due, reason = sched.next_tick(float(now))
        if due <= now:
            sched.ticked(float(now), reason)
            ticks.append(reason)
    assert ticks == ["arrival"]


def test_a_shift_moves_the_schedule_with_its_clock():
    """A step the caller measured (the controller node): the next tick is due when it was, the
    frame period and the follow-ups kept, and the next prediction on the new clock is news."""
    sched, plain = TickSchedule(PERIOD, lead=0.003), TickSchedule(PERIOD, lead=0.003)
    stamps = 100.0 + 0.1 * np.arange(20)
    for s in (sched, plain):
        simulate_ticks(s, stamps[:-1], stamps[:-1] + 0.03, until=stamps[-2] + 0.06)
        s.on_prediction(stamps[-1], stamps[-1] + 0.03)
        s.ticked(stamps[-1] + 0.03, "arrival")
    due, reason = plain.next_tick(stamps[-1] + 0.035)
    assert reason == "follow"
    sched.shift(-0.15)
    assert sched.next_tick(stamps[-1] + 0.035 - 0.15) == (pytest.approx(due - 0.15), "follow")
    assert sched.frame_period() == pytest.approx(0.1) and sched.ticks_per_frame() == 2
    stamp = stamps[-1] + 0.1 - 0.15  # the next frame, on the new clock
    sched.on_prediction(stamp, stamp + 0.03)
    assert sched.next_tick(stamp + 0.03) == (pytest.approx(stamp + 0.03), "arrival")
    plain.on_prediction(stamp, stamp + 0.03)  # unshifted: older than the newest it saw, no news
    assert plain.next_tick(stamp + 0.03)[1] != "arrival"
    for bad in (math.nan, math.inf, 0.0):
        sched.shift(bad)  # nothing to move by
    assert sched.frame_period() == pytest.approx(0.1)
