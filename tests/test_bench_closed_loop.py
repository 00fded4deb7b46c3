"""`ugv bench closed-loop`: the closed loop's frame source seam and the per-seed events."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from runtime.bench import closed_loop
from runtime.bench.tracking import run_pipeline
from runtime.cli import main
from runtime.errors import ConfigError
from runtime.estimator.base import Estimate, LidarFrame, Odometry
from runtime.geometry import Pose2D
from runtime.perception.detector import DetectorConfig
from runtime.scenario.model import load_scenario
from runtime.sim.lidar import make_schedule
from runtime.sim.lockstep import DirectDetections
from runtime.tracker_config import load_tracker

SHORT = {"duration_s": 9.0}  # the hover, the set-off and a few seconds of gusts


class PassThrough(DirectDetections):
    """The direct detections through the source seam, recording what the loop hands it."""

    def __init__(self, world, schedule) -> None:
        super().__init__(world, schedule)
        self.previous: list[Estimate | None] = []

    def frame(
        self, i: int, truth_xy: np.ndarray, true_pose: Pose2D, odom: Odometry, previous: Estimate | None
    ) -> LidarFrame:
        self.previous.append(previous)
        return super().frame(i, truth_xy, true_pose, odom, previous)


def test_a_source_of_the_direct_detections_drives_the_same_loop_and_sees_the_last_estimate() -> None:
    scenario, tracker = load_scenario(None, SHORT), load_tracker()
    sources: list[PassThrough] = []

    def source(world, schedule):
        sources.append(PassThrough(world, schedule))
        return sources[-1]

    direct = run_pipeline(scenario, tracker, 1, "mpc")
    through = run_pipeline(scenario, tracker, 1, "mpc", source=source)
    np.testing.assert_array_equal(through.error, direct.error)
    assert through.frame_status == direct.frame_status
    # Frame i is gated against the driving estimator's output at frame i - 1 (None while it waits).
    handed = sources[0].previous
    assert len(handed) == len(direct.frame_status)
    assert handed[0] is None
    t = make_schedule(scenario, 1).t
    for i in range(1, len(handed)):
        if direct.frame_status[i - 1] == "waiting":
            assert handed[i] is None
        else:
            assert handed[i] is not None and handed[i].t == pytest.approx(t[i - 1])
    assert any(p is not None for p in handed)


def test_the_events_are_read_from_the_frames_and_forecasts() -> None:
    scenario, tracker = load_scenario(None, SHORT), load_tracker()
    run = run_pipeline(scenario, tracker, 1, "mpc")
    n = len(run.frame_status)
    t = make_schedule(scenario, 1).t
    status = ["waiting", "waiting", "init", "updated", "rejected", "init", "predicted"]
    status += ["updated"] * (n - len(status) - 2) + ["init", "rejected"]
    forecast_ok = [False, False, True, True, False, False, True, False]
    ticks = list(run.status)
    late = int(np.argmax(run.t >= tracker.tracking.warmup_s))
    ticks[late + 3] = "fallback"
    ticks[0] = "waiting"  # before the warm-up: not a stop
    crafted = replace(run, frame_status=status, forecast_ok=forecast_ok, status=ticks, reanchored=3)
    out = closed_loop.seed_outcome(crafted, scenario, tracker.tracking.warmup_s)
    # The first "init" starts the track; the two later ones re-initialise it.
    assert out["reinit_s"] == [round(float(t[5]), 3), round(float(t[n - 2]), 3)]
    assert out["rejected"] == 2
    assert out["withheld"] == 3  # not ok after the first ok forecast; the two before it are the warm-up
    assert out["stops"] == 1
    assert out["reanchored"] == 3
    assert out["frames"] == n
    with pytest.raises(ValueError, match="frame statuses"):
        closed_loop.seed_outcome(replace(run, frame_status=status[:-1]), scenario, 2.0)


def test_the_scenarios_outliers_and_shifts_are_counted() -> None:
    overrides = {
        **SHORT,
        "lidar.reacquire_shift_m": 0.3,
        "lidar.outlier_probability": 0.1,
        "lidar.outlier_std_m": 1.0,
    }
    scenario, tracker = load_scenario(None, overrides), load_tracker()
    r = closed_loop.run(scenario, tracker, [1, 2], "mpc", workers=1)
    schedule = make_schedule(scenario, 1)
    reacquired = int(np.sum(schedule.detected[1:] & ~schedule.detected[:-1]))
    first = r["per_seed"][0]
    assert first["shifted"] == reacquired > 0  # probability 1: every re-acquisition
    assert first["rejected"] > 0
    assert r["summary"]["rejected"] == sum(o["rejected"] for o in r["per_seed"])
    assert r["summary"]["seeds"] == 2
    clean = closed_loop.run(load_scenario(None, SHORT), tracker, [1], "mpc", workers=1)
    assert clean["per_seed"][0]["shifted"] == 0
    assert clean["per_seed"][0]["rejected"] < first["rejected"]


def test_on_point_clouds_the_bridge_is_in_the_loop() -> None:
    scenario, tracker = load_scenario(None, SHORT), load_tracker()
    clouds = closed_loop.run(scenario, tracker, [1], "mpc", "points", workers=1)
    direct = closed_loop.run(scenario, tracker, [1], "mpc", "detections", workers=1)
    o = clouds["per_seed"][0]
    assert sum(o["bridge_reasons"].values()) == o["frames"] == len(make_schedule(scenario, 1))
    assert o["bridge_reasons"].get("tracked", 0) > o["frames"] // 2
    assert o["rms_error_m"] != direct["per_seed"][0]["rms_error_m"]
    assert "bridge_reasons" not in direct["per_seed"][0]
    assert o["rms_error_m"] < 0.3


def test_bad_requests_are_refused_before_any_run() -> None:
    scenario, tracker = load_scenario(None, SHORT), load_tracker()
    with pytest.raises(ConfigError, match="'nope' is not in"):
        closed_loop.run(scenario, tracker, [1], "nope")
    with pytest.raises(ConfigError, match="ground_z_m"):
        closed_loop.run(scenario, tracker, [1], "mpc", "points", DetectorConfig(ground_z_m=-2.0))
    with pytest.raises(ValueError, match="no seeds"):
        closed_loop.run(scenario, tracker, [], "mpc")


def test_the_command_prints_and_writes_the_figures(tmp_path, capsys) -> None:
    out = tmp_path / "cl.json"
    args = ["bench", "closed-loop", "--seeds", "2", "--first-seed", "1001", "--per-seed", "--workers", "1"]
    args += ["--scenario-set", "duration_s=9", "--json", str(out)]
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert "seeds 1001-1002" in printed and "re-anchored" in printed
    r = json.loads(out.read_text())
    assert [o["seed"] for o in r["per_seed"]] == [1001, 1002]
    assert r["scenario_overrides"] == {"duration_s": 9}
    assert r["tracking"]["smooth"]["rms_error_m"] is None  # the 9 s run ends in the gusts
    assert r["tracking"]["disturbed"]["rms_error_m"] > 0
    assert main(["bench", "closed-loop", "--pipeline", "nope", "--seeds", "1"]) == 2
    assert "'nope' is not in" in capsys.readouterr().err


def _result(pipeline: str, rms: dict[int, tuple[float, float | None]]) -> dict:
    """A run's result as paired_comparison reads it: per seed its disturbed and smooth RMS."""
    per_seed = []
    for seed, (d, s) in rms.items():
        overall = d if s is None else (d + s) / 2
        per_seed.append({"seed": seed, "stage_rms_m": {"disturbed": d, "smooth": s, "overall": overall}})
    return {"pipeline": pipeline, "per_seed": per_seed}


def test_a_paired_comparison_gives_the_cut_its_interval_and_the_seeds_it_won() -> None:
    rng = np.random.default_rng(5)
    b_rms = {seed: (float(rng.uniform(0.1, 0.2)), float(rng.uniform(0.05, 0.1))) for seed in range(1, 41)}
    exact = closed_loop.paired_comparison(
        _result("mpc", {k: (0.9 * d, 0.8 * s) for k, (d, s) in b_rms.items()}), _result("pp", b_rms)
    )
    assert exact["disturbed"]["cut"] == pytest.approx(0.1)
    assert exact["disturbed"]["cut_95"] == pytest.approx([0.1, 0.1])
    assert exact["smooth"]["cut"] == pytest.approx(0.2)
    assert exact["disturbed"]["seeds_a_lower"] == 40 and exact["seeds"] == 40
    # Noisy pairs: the interval holds the cut, is the same on every call, and narrows with more seeds
    noisy = {
        k: (d * float(rng.uniform(0.8, 1.1)), s * float(rng.uniform(0.8, 1.1))) for k, (d, s) in b_rms.items()
    }
    a, b = _result("mpc", noisy), _result("pp", b_rms)
    c = closed_loop.paired_comparison(a, b)
    lo, hi = c["disturbed"]["cut_95"]
    assert lo < c["disturbed"]["cut"] < hi
    assert closed_loop.paired_comparison(a, b) == c
    few = closed_loop.paired_comparison(
        {**a, "per_seed": a["per_seed"][:5]}, {**b, "per_seed": b["per_seed"][:5]}
    )
    assert few["disturbed"]["cut_95"][1] - few["disturbed"]["cut_95"][0] > hi - lo
    assert 0 < c["disturbed"]["seeds_a_lower"] < 40
    with pytest.raises(ValueError, match="same seeds"):
        closed_loop.paired_comparison(a, {**b, "per_seed": b["per_seed"][1:]})


def test_a_stage_no_seed_reached_has_no_comparison() -> None:
    a = _result("mpc", {1: (0.1, None), 2: (0.12, None)})
    b = _result("pp", {1: (0.11, None), 2: (0.13, None)})
    c = closed_loop.paired_comparison(a, b)
    assert c["smooth"] is None and c["disturbed"]["seeds"] == 2


def test_the_command_compares_two_pipelines_on_the_same_seeds(tmp_path, capsys) -> None:
    out = tmp_path / "cmp.json"
    args = ["bench", "closed-loop", "--pipeline", "mpc", "--against", "pp", "--seeds", "3", "--workers", "1"]
    args += ["--scenario-set", "duration_s=9", "--json", str(out)]
    assert main(args) == 0
    assert "mpc against pp, the same 3 seeds" in capsys.readouterr().out
    r = json.loads(out.read_text())
    c = r["comparison"]
    assert r["against"]["pipeline"] == "pp" and c["against"] == "pp"
    d = c["disturbed"]
    assert d["rms_a_m"] == pytest.approx(np.mean([o["stage_rms_m"]["disturbed"] for o in r["per_seed"]]))
    assert d["cut"] == pytest.approx(1 - d["rms_a_m"] / d["rms_b_m"])
    assert c["smooth"] is None
    # An unknown pipeline on either side is refused before anything runs
    assert main(["bench", "closed-loop", "--pipeline", "mpc", "--against", "nope", "--seeds", "1"]) == 2
    captured = capsys.readouterr()
    assert "'nope' is not in" in captured.err and "seeds" not in captured.out
    assert main(["bench", "closed-loop", "--pipeline", "pp", "--against", "pp", "--seeds", "1"]) == 2
    assert "nothing to compare" in capsys.readouterr().err


def test_against_set_compares_a_pipeline_with_other_values_of_its_own(tmp_path, capsys) -> None:
    """--against-set without --against: the same pipeline, the compared run with the value on top
    of --set; its figures are those of a run with both values set directly."""
    out = tmp_path / "set.json"
    short = ["--scenario-set", "duration_s=9", "--seeds", "2", "--workers", "1"]
    lag = "tracking.pipelines.mpc.predictor_params={ lags_s = [0.15], combine = 'min_variance' }"
    args = ["bench", "closed-loop", "--pipeline", "mpc", *short, "--set", "controller.mpc.r_increment=50"]
    assert main([*args, "--against-set", lag, "--json", str(out)]) == 0
    assert "mpc against mpc with tracking.pipelines.mpc.predictor_params" in capsys.readouterr().out
    r = json.loads(out.read_text())
    b, c = r["against"], r["comparison"]
    assert b["pipeline"] == "mpc" and c["against"] == "mpc"
    assert b["tracker_overrides"] == {
        "controller.mpc.r_increment": 50,
        "tracking.pipelines.mpc.predictor_params": {"lags_s": [0.15], "combine": "min_variance"},
    }
    assert r["tracker_overrides"] == {"controller.mpc.r_increment": 50}
    direct = tmp_path / "direct.json"
    both = ["--set", "controller.mpc.r_increment=50", "--set", lag]
    assert main(["bench", "closed-loop", "--pipeline", "mpc", *short, *both, "--json", str(direct)]) == 0
    d = json.loads(direct.read_text())
    assert [o["rms_error_m"] for o in b["per_seed"]] == [o["rms_error_m"] for o in d["per_seed"]]
    # The value changes the run (else the comparison would be of a run with itself)
    assert [o["rms_error_m"] for o in b["per_seed"]] != [o["rms_error_m"] for o in r["per_seed"]]
    d_cut = c["disturbed"]
    assert d_cut["cut"] == pytest.approx(1 - d_cut["rms_a_m"] / d_cut["rms_b_m"])
    # A bad value on the compared side is refused before anything runs, naming the key
    capsys.readouterr()
    bad = ["--against-set", "tracking.pipelines.mpc.predictor_params={ lags_s = [-1] }"]
    assert main(["bench", "closed-loop", "--pipeline", "mpc", "--seeds", "1", *bad]) == 2
    captured = capsys.readouterr()
    assert "lags_s" in captured.err and "seeds" not in captured.out


def test_a_paired_cut_refuses_rows_of_unequal_seeds() -> None:
    from runtime.bench.tracking import paired_cut

    with pytest.raises(ValueError, match="equal, non-empty"):
        paired_cut([0.1, 0.2], [0.1])
    with pytest.raises(ValueError, match="equal, non-empty"):
        paired_cut([], [])
    one = paired_cut([0.09], [0.1])  # one seed: the interval is the point
    assert one["cut_95"] == pytest.approx([0.1, 0.1]) and one["seeds_a_lower"] == 1
