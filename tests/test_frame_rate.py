"""The lidar's frame rate against the rate the predictors' windows were tuned at."""

from __future__ import annotations

import logging
import math
import re

import numpy as np
import pytest

from runtime.bench.tracking import lidar_rate_warnings
from runtime.errors import ConfigError
from runtime.messages import Detection, VehiclePose
from runtime.predictor.frame_rate import EVERY, WINDOW, FrameRateWatch, departs
from runtime.scenario.model import load_scenario
from runtime.tracker_config import load_tracker

T0 = 1_800_000_000.0


def _stamps(rate_hz: float, n: int, start: float = T0, seed: int = 0, drop: float = 0.0) -> np.ndarray:
    """`n` frames at `rate_hz` with 5 % jitter, a fraction `drop` of them missing."""
    rng = np.random.default_rng(seed)
    t = start + (np.arange(n) + 0.05 * rng.standard_normal(n)) / rate_hz
    return t[rng.random(n) >= drop]


def _feed(watch: FrameRateWatch, stamps) -> list:
    return [c for c in (watch.add(float(s)) for s in stamps) if c is not None]


def test_the_tuned_rate_with_jitter_and_dropped_frames_raises_nothing() -> None:
    watch = FrameRateWatch(10.0, 0.2)
    assert _feed(watch, _stamps(10.0, 600, drop=0.2)) == []
    assert watch.rate_hz == pytest.approx(10.0, rel=0.05)
    assert watch.departures == 0


def test_a_lidar_at_twice_the_rate_departs_once_and_comes_back_once() -> None:
    watch = FrameRateWatch(10.0, 0.2)
    fast = _stamps(20.0, 400)
    changes = _feed(watch, fast)
    assert len(changes) == 1 and changes[0].departed
    assert changes[0].rate_hz == pytest.approx(20.0, rel=0.05)
    # Judged at most WINDOW + EVERY frames after the change (here: from the start)
    back = _feed(watch, _stamps(10.0, 400, start=float(fast[-1]) + 0.1, seed=1))
    assert len(back) == 1 and not back[0].departed
    assert watch.departures == 1
    assert _feed(watch, _stamps(20.0, 400, start=T0 + 100.0, seed=2))[0].departed
    assert watch.departures == 2


def test_the_first_judgement_waits_for_a_full_window() -> None:
    watch = FrameRateWatch(10.0, 0.2)
    stamps = _stamps(20.0, WINDOW + EVERY + 1)
    changes = [watch.add(float(s)) for s in stamps]
    first = next(i for i, c in enumerate(changes) if c is not None)
    assert WINDOW <= first <= WINDOW + EVERY
    assert watch.rate_hz is not None


def test_a_clock_step_a_repeated_stamp_and_nan_move_no_judgement() -> None:
    watch = FrameRateWatch(10.0, 0.2)
    t = list(_stamps(10.0, 300))
    t[120:] = [s + 3600.0 for s in t[120:]]  # the clock steps an hour forward
    t[200:] = [s - 7200.0 for s in t[200:]]  # and back, past where it was
    t.insert(150, t[150])  # a repeated frame
    t.insert(90, math.nan)
    t.insert(60, math.inf)
    assert _feed(watch, t) == []
    assert watch.rate_hz == pytest.approx(10.0, rel=0.05)


def test_the_band_is_a_fraction_of_the_tuned_rate() -> None:
    assert not departs(11.9, 10.0, 0.2) and not departs(8.1, 10.0, 0.2)
    assert departs(12.1, 10.0, 0.2) and departs(7.9, 10.0, 0.2)
    with pytest.raises(ValueError):
        FrameRateWatch(10.0, 1.5)


def _core():
    from runtime.demo import SIM_DEPLOYMENT
    from runtime.nodes.settings import load_deployment, mount_of
    from runtime.nodes.tracker import TrackerCore

    dep = load_deployment(SIM_DEPLOYMENT)
    return TrackerCore(dep, load_tracker(dep.resolve(dep.tracker)), mount_of(dep.perception))


@pytest.mark.parametrize("rate_hz, warned", [(10.0, False), (20.0, True)])
def test_the_tracker_warns_of_a_lidar_off_its_tuned_rate(rate_hz: float, warned: bool, caplog) -> None:
    core = _core()
    caplog.set_level(logging.INFO, logger="runtime.nodes.tracker")
    for k, t in enumerate(_stamps(rate_hz, 200)):
        det = Detection.hit(float(t), 3.0 + 0.1 * k / rate_hz, 0.0).model_copy(update={"seq": k})
        pose = VehiclePose(stamp=float(t), x=0.0, y=0.0, heading=0.0, speed=0.0, steering=0.0)
        core.step(det, pose)
        core.watch_rate(det.stamp)
    said = [r for r in caplog.records if "frame_rate_hz" in r.getMessage()]
    assert len(said) == int(warned)
    assert core.stats()["frame_rate_departures"] == int(warned)
    if warned:
        assert said[0].levelno == logging.WARNING
        assert re.search(r"(19\.[5-9]|20\.[0-5]) Hz", said[0].getMessage()), said[0].getMessage()
        assert "tracker.toml" in said[0].getMessage()


def test_a_bench_on_a_lidar_off_the_tuned_rate_says_so() -> None:
    tracker = load_tracker()
    assert lidar_rate_warnings(load_scenario(None), tracker) == []
    (w,) = lidar_rate_warnings(load_scenario(None, {"lidar.rate_hz": 20.0}), tracker)
    assert "lidar.rate_hz" in w and "20.0 Hz" in w and "10 Hz" in w
    tuned = load_tracker(None, {"prediction.frame_rate_hz": 20.0})
    assert lidar_rate_warnings(load_scenario(None, {"lidar.rate_hz": 20.0}), tuned) == []


def test_a_tolerance_out_of_range_is_a_config_error_naming_the_field() -> None:
    with pytest.raises(ConfigError, match="frame_rate_tolerance"):
        load_tracker(None, {"prediction.frame_rate_tolerance": 1.5})
