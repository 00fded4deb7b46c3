"""The shipped controllers in the lockstep closed loop, and their tuning (runtime/bench/tune_control.py)."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import numpy as np
import pytest

from runtime.bench import tune_control
from runtime.bench.tracking import run_pipeline, steer_rates, tracking_stats
from runtime.cli import main
from runtime.controller import CASCADE_GRID, TUNING_GRID, make_controller
from runtime.errors import ConfigError
from runtime.scenario.model import Scenario, load_scenario
from runtime.tracker_config import TrackerConfig, load_tracker, vehicle_path
from runtime.vehicle.params import load_vehicle


def shortened(repo: Path, duration: float, smooth_from: float) -> Scenario:
    """The paper scenario cut to `duration` s, its smooth stage (weak drift) from `smooth_from`:
    both table columns get samples. The track is the paper's (straight for the first 17 s)."""
    path = repo / "deploy" / "scenarios" / "paper.toml"
    paper = load_scenario(path)
    gusts = paper.stages[0].model_dump() | {"end_s": smooth_from}
    calm = paper.stages[-1].model_dump() | {"start_s": smooth_from, "end_s": duration}
    return load_scenario(path, {"duration_s": duration, "stages": [gusts, calm]})


@pytest.fixture(scope="module")
def short_scenario(repo: Path) -> Scenario:
    # The hover, the speed-up, 5 s of gusts and 4 s of calm.
    return shortened(repo, 12.0, 8.0)


@pytest.fixture(scope="module")
def tiny_scenario(repo: Path) -> Scenario:
    return shortened(repo, 6.0, 4.5)


def test_shipped_mpc_obeys_its_bounds_at_every_step_of_a_closed_loop(
    short_scenario: Scenario, tracker: TrackerConfig
) -> None:
    vp = load_vehicle(vehicle_path(tracker))
    mpc = make_controller("mpc", tracker.controller.get("mpc", {}), vp)
    du_max = mpc.max_increment  # type: ignore[attr-defined]
    run = run_pipeline(short_scenario, tracker, 1, "mpc")
    status = np.asarray(run.status)
    active = status != "waiting"  # the controller runs once a first forecast exists
    # "stop" while the predictor warms up (no usable forecast yet: brake, hold the steering), then ok.
    assert set(status[run.t >= tracker.tracking.warmup_s]) == {"ok"}
    assert run.qp_failures == 0 and run.fallbacks == 0
    steer = run.command[:, 1]
    assert np.abs(steer).max() <= vp.steering.max_angle + 1e-9
    assert np.abs(run.vehicle[:, 4]).max() <= vp.steering.max_angle + 1e-9
    # Each step's command moves by at most the increment bound (the QP's box, to its tolerance).
    inc = np.abs(np.diff(steer))[active[1:] & active[:-1]]
    assert inc.max() <= du_max + 1e-6
    assert inc.max() > 0.5 * du_max  # the bound is reached: the check is not vacuous
    # Every tick's step is timed, but for those that stood (no plan solved: the steering held).
    assert 0 < run.standing < active.sum()
    assert len(run.step_ms) == active.sum() - run.standing


def test_shipped_pipelines_track_the_short_scenario(short_scenario: Scenario, tracker: TrackerConfig) -> None:
    for name in ("mpc", "pp"):
        st = tracking_stats([run_pipeline(short_scenario, tracker, 2, name)], tracker.tracking.warmup_s)
        assert st["disturbed"]["rms_error_m"] < 0.25, (name, st)
        assert st["qp_failures"] == 0


def test_steering_rates_are_tick_to_tick_and_bounded_by_the_servo(
    short_scenario: Scenario, tracker: TrackerConfig
) -> None:
    vp = load_vehicle(vehicle_path(tracker))
    run = run_pipeline(short_scenario, tracker, 2, "pp")
    actual, commanded = steer_rates(run)
    k = len(run.t) // 2
    dt = run.t[k] - run.t[k - 1]
    assert actual[0] == commanded[0] == 0.0
    assert actual[k] == pytest.approx((run.vehicle[k, 4] - run.vehicle[k - 1, 4]) / dt)
    assert commanded[k] == pytest.approx((run.command[k, 1] - run.command[k - 1, 1]) / dt)
    # The wheels follow the servo's rate limit; Pure Pursuit's command has none (it jumps).
    assert np.abs(actual).max() <= vp.steering.max_rate + 1e-6
    assert np.abs(actual).max() > 0.2 * vp.steering.max_rate  # not vacuous: the wheels do turn
    st = tracking_stats([run], tracker.tracking.warmup_s)
    for stage in ("disturbed", "smooth", "overall"):
        assert 0.0 < st[stage]["rms_steer_rate_rad_s"] <= vp.steering.max_rate
        assert st[stage]["rms_steer_command_rate_rad_s"] > 0.0


def test_shipped_rows_compare_controllers_on_one_upstream(tracker: TrackerConfig) -> None:
    pipes = tracker.tracking.pipelines
    assert (pipes["mpc"].controller, pipes["pp"].controller) == ("mpc", "pp")
    assert (pipes["mpc"].estimator, pipes["mpc"].predictor) == (pipes["pp"].estimator, pipes["pp"].predictor)
    for name, ctrl in (("mpc_paper", "mpc"), ("pp_paper", "pp")):
        assert (pipes[name].controller, pipes[name].estimator, pipes[name].predictor) == (ctrl, "ekf", "atp")
        # Each law at its own best on the paper's upstream, not with the IMM upstream's tuning.
        assert pipes[name].controller_params
        assert tracker.pipeline_controller_params(name) != tracker.controller[ctrl]
    # The longitudinal cascade is shared: tuned once, the same numbers for both controllers.
    assert tracker.controller["mpc"].get("cascade") == tracker.controller["pp"].get("cascade")


def test_pipelines_share_one_estimator_configuration(tracker: TrackerConfig) -> None:
    # mpc and pp compare steering laws: the same estimator with the same parameters.
    assert tracker.pipeline_estimator_params("mpc") == tracker.pipeline_estimator_params("pp")
    merged = tracker.pipeline_estimator_params("mpc")
    assert merged == {**tracker.estimator["imm"], **tracker.tracking.pipelines["mpc"].estimator_params}


def test_a_pipelines_predictor_params_reach_its_closed_loop_only(
    short_scenario: Scenario, tracker: TrackerConfig
) -> None:
    """`predictor_params` override the predictor's section for one row: the row's forecast
    changes, the section (Table II's) and the other rows do not."""
    from runtime.nodes.settings import ControlSection, Deployment
    from runtime.nodes.tracker import TrackerCore
    from runtime.sim.lidar import mount_of

    override = {"tracking.pipelines.pp.predictor_params": {"half_life_s": 3.0}}
    changed = load_tracker(None, override)
    assert changed.pipeline_predictor_params("pp")["half_life_s"] == 3.0
    assert changed.pipeline_predictor_params("mpc") == tracker.pipeline_predictor_params("mpc")
    assert changed.predictor["bt_blend"] == tracker.predictor["bt_blend"]
    before = run_pipeline(short_scenario, tracker, 2, "pp")
    after = run_pipeline(short_scenario, changed, 2, "pp")
    assert not np.array_equal(before.vehicle, after.vehicle)
    # The vehicle's tracker node runs the row's forecast too.
    dep = Deployment(control=ControlSection(pipeline="pp"))
    core = TrackerCore(dep, changed, mount_of(short_scenario.lidar))
    assert core.predictor.params.half_life_s == 3.0
    with pytest.raises(ConfigError, match=r"tracking\.pipelines\.pp\.predictor_params"):
        load_tracker(None, {"tracking.pipelines.pp.predictor_params": {"half_life_s": -1.0}})


def test_a_bad_pipeline_override_names_its_field(tmp_path: Path, repo: Path) -> None:
    from runtime.errors import ConfigError

    shipped = (repo / "deploy" / "tracker.toml").read_text()
    assert 'frame = "global",' in shipped  # the text the test breaks
    text = shipped.replace('frame = "global",', 'frame = "sideways",')
    bad = tmp_path / "tracker.toml"
    bad.write_text(text)
    with pytest.raises(ConfigError) as err:
        load_tracker(bad)
    assert str(bad) in str(err.value) and "tracking.pipelines.mpc.estimator_params" in str(err.value)


def test_the_true_future_is_the_controllers_floor(short_scenario: Scenario, tracker: TrackerConfig) -> None:
    # With the truth as its forecast the same loop must track closer than with its predictor. The
    # short run's gusts are mostly the set-off after the hover, which the truth does not shorten
    # much (the cascade's, shared): seed 3, 0.080 against 0.091 m with bt_blend (session 11's warm-up;
    # 0.096 with session 10's); since session 14 the controller sees the vehicle through its noisy
    # localisation, a floor the truth does not lower: 0.085 against 0.090 (0.94; the whole paper
    # scenario: 0.053 against 0.115).
    warm = tracker.tracking.warmup_s
    real = tracking_stats([run_pipeline(short_scenario, tracker, 3, "mpc")], warm)
    true = tracking_stats([run_pipeline(short_scenario, tracker, 3, "mpc", true_forecast="truth")], warm)
    for stage, margin in (("disturbed", 0.96), ("smooth", 0.8)):
        assert true[stage]["rms_error_m"] < margin * real[stage]["rms_error_m"], (stage, true, real)


def test_the_drift_future_is_the_truth_without_its_jitter(paper_scenario: Scenario) -> None:
    from runtime.predictor.base import History
    from runtime.sim.true_future import TrueFuture
    from runtime.sim.world import make_world

    world = make_world(paper_scenario, 1)
    t = np.arange(5.0, 30.0, 0.1)
    empty = History(np.zeros(0), np.zeros((0, 2)))
    truth = TrueFuture(world).predict(empty, t).xy
    drift = TrueFuture(world, "drift").predict(empty, t).xy
    heading = world.nominal.heading(t)
    lateral = np.interp(t, world.t, world.drift)
    on_track = np.stack([np.interp(t, world.t, world.nominal.xy[:, i]) for i in (0, 1)], -1)
    expected = on_track + lateral[:, None] * np.stack([-np.sin(heading), np.cos(heading)], -1)
    np.testing.assert_allclose(drift, expected, atol=1e-3)  # interpolation of the heading's normal
    # What is left out is the jitter: 5 mm std per axis on paper.toml.
    assert np.std(truth - drift, axis=0) == pytest.approx([0.005, 0.005], rel=0.3)
    with pytest.raises(ValueError, match="true future kind True: one of truth, drift"):
        TrueFuture(world, True)  # type: ignore[arg-type]  # a flag is not a kind (it ran the drift)


def test_merge_params_reaches_into_nested_models() -> None:
    base = {"horizon": 20, "cascade": {"position_gain": 1.2, "speed_p_gain": 0.3}}
    out = tune_control.merge_params(base, {"horizon": 30, "cascade.position_gain": 2.0})
    assert out == {"horizon": 30, "cascade": {"position_gain": 2.0, "speed_p_gain": 0.3}}
    assert base["cascade"]["position_gain"] == 1.2  # the base is not mutated
    assert tune_control.merge_params({}, {"cascade.max_accel": 3.0}) == {"cascade": {"max_accel": 3.0}}


def test_tuning_ranks_a_tiny_grid_and_skips_invalid_points(
    tiny_scenario: Scenario, tracker: TrackerConfig
) -> None:
    grids = {
        "pp": {"lookahead_distance": [0.0, 1.2], "lookahead_time": [0.5]},
        # control_horizon 11 > horizon 10: rejected by the params model, not run.
        "mpc": {"horizon": [10], "control_horizon": [3, 11]},
    }
    seeds = [1001]
    out = tune_control.tune_controllers(tiny_scenario, tracker, seeds, ["pp", "mpc"], grids=grids)
    pp, mpc = out["pp"], out["mpc"]
    assert len(pp["table"]) == 2 and len(mpc["table"]) == 1
    assert pp["best"] == pp["table"][0][0] and pp["table"][0][1] <= pp["table"][1][1]
    assert mpc["best"] == {"horizon": 10, "control_horizon": 3} and mpc["qp_failures"] == 0
    # The score is the mean of the stages' RMS errors of the same closed loop, rerun here.
    params = tune_control.merge_params(tracker.controller.get("pp", {}), pp["best"])
    run = run_pipeline(tiny_scenario, tracker, 1001, tune_control.pipeline_for(tracker, "pp"), params)
    st = tracking_stats([run], tracker.tracking.warmup_s)
    assert pp["score"] == pytest.approx(tune_control.score_of(st), rel=1e-9)
    assert pp["pipeline"] == "pp"


def test_cascade_is_tuned_once_for_all_controllers(tiny_scenario: Scenario, tracker: TrackerConfig) -> None:
    out = tune_control.tune_cascade(
        tiny_scenario, tracker, [1001], ["mpc", "pp"], {"position_gain": [0.8, 2.0]}, workers=1
    )
    assert out["controllers"] == ["mpc", "pp"] and len(out["table"]) == 2
    # Scored on every row of the two laws, the paper's upstream rows too (a pick on the main rows
    # alone raised theirs by 15-20 %), each row once.
    rows = out["per_pipeline"]
    assert out["pipelines"] == list(rows) == ["mpc", "pp", "mpc_paper", "pp_paper"]
    assert out["score"] == pytest.approx(np.mean(list(rows.values())))
    assert out["per_controller"]["mpc"] == pytest.approx(np.mean([rows["mpc"], rows["mpc_paper"]]))
    assert len(set(rows.values())) == 4
    shared = tune_control.with_cascade(tracker, out["best"], ["mpc", "pp"])
    for name in ("mpc", "pp"):
        assert shared.controller[name]["cascade"]["position_gain"] == out["best"]["position_gain"]


def test_every_cascade_grid_point_is_valid_for_every_controller(tracker: TrackerConfig) -> None:
    vp = load_vehicle(vehicle_path(tracker))
    for name in TUNING_GRID:
        for point in tune_control.grid(CASCADE_GRID):
            make_controller(name, {"cascade": point}, vp)


def test_cli_tunes_the_controller_family(
    tmp_path: Path, repo: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import runtime.controller as controller

    monkeypatch.setitem(controller.TUNING_GRID, "pp", {"lookahead_distance": [0.4, 1.0]})
    scen = tmp_path / "plain.toml"  # no stages: both table columns are the whole run
    scen.write_text('name = "plain"\nduration_s = 5.0\nseed = 1\n[track]\nkind = "sine"\n')
    out = tmp_path / "tune.json"
    argv = ["bench", "tune", "--family", "controller", "--only", "pp", "--seeds", "1"]
    assert main([*argv, "--scenario", str(scen), "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["seeds"] == [1001]
    assert len(result["controller"]["pp"]["table"]) == 2
    assert "tuning seeds [1001]" in capsys.readouterr().out


def _tune_grid_file(tmp_path: Path, grid: str) -> tuple[list[str], Path, Path, Path]:
    """`ugv bench tune` arguments for a grid file on a short plain scenario, one seed: (argv,
    scenario, grid file, --json output)."""
    scen = tmp_path / "plain.toml"
    scen.write_text('name = "plain"\nduration_s = 5.0\nseed = 1\n[track]\nkind = "sine"\n')
    grid_file = tmp_path / "grid.toml"
    grid_file.write_text(grid)
    out = tmp_path / "tune.json"
    argv = ["bench", "tune", "--family", "controller", "--seeds", "1", "--scenario", str(scen)]
    return [*argv, "--grid", str(grid_file), "--json", str(out)], scen, grid_file, out


def test_cli_tunes_a_grid_file_with_a_tracker_override(tmp_path: Path, tracker: TrackerConfig) -> None:
    grid = "[pp]\nlookahead_time = [0.5, 1.0]\ncascade.position_gain = [1.2]\n"
    argv, scen, grid_file, out = _tune_grid_file(tmp_path, grid)
    argv += ["--set", "predictor.bt_blend.omega_max=0.3"]  # the pp pipeline's predictor
    argv += ["--scenario-set", "stage_blend=glide"]  # no stages: recorded, and changes no figure
    assert main(argv) == 0
    result = json.loads(out.read_text())
    assert result["tracker_overrides"] == {"predictor.bt_blend.omega_max": 0.3}
    assert result["scenario_overrides"] == {"stage_blend": "glide"}
    assert result["grid_file"] == str(grid_file)
    assert list(result["controller"]) == ["pp"]  # the file's controllers, not the shipped grids
    points = [p for p, _ in result["controller"]["pp"]["table"]]
    assert sorted(p["lookahead_time"] for p in points) == [0.5, 1.0]
    assert all(p["cascade.position_gain"] == 1.2 for p in points)
    # The override reached the closed loop: the best point's score differs from the shipped blend's.
    best = result["controller"]["pp"]["best"]
    sc = load_scenario(scen)
    params = tune_control.merge_params(tracker.controller["pp"], best)
    shipped = tune_control.evaluate(sc, tracker, "pp", [params], [1001], workers=1)[0]["score"]
    assert result["controller"]["pp"]["score"] != pytest.approx(shipped, rel=1e-6)


def test_cli_tunes_on_the_true_future(tmp_path: Path, tracker: TrackerConfig) -> None:
    argv, scen, _, out = _tune_grid_file(tmp_path, "[pp]\nlookahead_time = [0.5]\n")
    assert main([*argv, "--true-forecast"]) == 0
    result = json.loads(out.read_text())
    assert result["true_forecast"] == "truth"
    sc = load_scenario(scen)
    params = tune_control.merge_params(tracker.controller["pp"], result["controller"]["pp"]["best"])
    on_truth, on_forecast = (
        tune_control.evaluate(sc, tracker, "pp", [params], [1001], workers=1, true_forecast=flag)[0]["score"]
        for flag in ("truth", None)
    )
    assert result["controller"]["pp"]["score"] == pytest.approx(on_truth, rel=1e-9)
    assert on_truth < on_forecast  # the truth is the better forecast: the flag reached the loop


def test_the_true_future_drives_controllers_only(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "tune", "--family", "predictor", "--true-forecast"]) == 2
    assert "--true-forecast: drives the controllers' closed loops" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("", "no grid"),
        ("[ppx]\na = [1]\n", "[ppx]: not a controller"),
        ("pp = 3\n", "[pp]: a table of parameter"),
        ("[pp]\nlookahead_time = 0.5\n", "pp.lookahead_time: a grid axis is a non-empty list"),
        ("[pp]\ncascade.position_gain = []\n", "pp.cascade.position_gain: a grid axis"),
    ],
)
def test_a_bad_grid_file_names_the_file_and_the_key(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "grid.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as err:
        tune_control.read_grids(path)
    assert str(path) in str(err.value) and message in str(err.value)


def test_a_grid_without_a_valid_point_or_for_another_controller_is_an_error(
    tiny_scenario: Scenario, tracker: TrackerConfig
) -> None:
    typo = {"pp": {"lookahead_tim": [1]}}
    with pytest.raises(ConfigError) as err:
        tune_control.tune_controllers(tiny_scenario, tracker, [1001], ["pp"], grids=typo)
    assert "no valid point" in str(err.value) and "lookahead_tim" in str(err.value)
    only_pp = {"pp": {"lookahead_time": [1]}}
    with pytest.raises(ConfigError, match="no tuning grid for mpc"):
        tune_control.tune_controllers(tiny_scenario, tracker, [1001], ["mpc"], grids=only_pp)


def test_a_pipelines_controller_params_reach_its_closed_loop_only(
    tiny_scenario: Scenario, tracker: TrackerConfig
) -> None:
    own = {"lookahead_distance": 0.6, "lookahead_time": 0.3}
    tuned = load_tracker(tracker.source, {"tracking.pipelines.pp_paper.controller_params": own})
    assert tuned.pipeline_controller_params("pp_paper") == {**tracker.controller["pp"], **own}
    assert tuned.pipeline_controller_params("pp") == tracker.controller["pp"]  # the other rows keep theirs
    with_own = run_pipeline(tiny_scenario, tuned, 1001, "pp_paper")
    explicit = run_pipeline(tiny_scenario, tracker, 1001, "pp_paper", {**tracker.controller["pp"], **own})
    section = run_pipeline(tiny_scenario, tracker, 1001, "pp_paper")
    assert np.array_equal(with_own.command, explicit.command)
    assert not np.array_equal(with_own.command, section.command)


@pytest.mark.parametrize(
    ("params", "message"),
    [
        ("{ lookahead_time = -1.0 }", "lookahead_time"),
        ("{ lookahead_tim = 1.0 }", "lookahead_tim"),
        ("{ cascade = { position_gain = 2.0 } }", "the cascade is shared"),
        ('{ "cascade.position_gain" = 2.0 }', "the cascade is shared"),
    ],
)
def test_a_bad_pipeline_controller_override_names_its_field(
    tmp_path: Path, repo: Path, params: str, message: str
) -> None:
    shipped = (repo / "deploy" / "tracker.toml").read_text()
    before, section = shipped.split("[tracking.pipelines.pp_paper]\n")
    own = next(line for line in section.splitlines() if line.startswith("controller_params = "))
    bad = tmp_path / "tracker.toml"
    section = section.replace(own, f"controller_params = {params}", 1)
    bad.write_text(before + "[tracking.pipelines.pp_paper]\n" + section)
    with pytest.raises(ConfigError) as err:
        load_tracker(bad)
    text = str(err.value)
    assert str(bad) in text and "tracking.pipelines.pp_paper.controller_params" in text and message in text


def test_cli_tunes_a_pipelines_controller_from_the_parameters_it_runs_with(
    tmp_path: Path, tracker: TrackerConfig, capsys: pytest.CaptureFixture[str]
) -> None:
    argv, scen, _, out = _tune_grid_file(tmp_path, "[pp]\nlookahead_time = [0.5, 1.0]\n")
    argv += ["--pipeline", "pp_paper"]
    # The pipeline's own override of a parameter the grid does not search is kept in every point.
    argv += ["--set", "tracking.pipelines.pp_paper.controller_params.lookahead_min=0.9"]
    assert main(argv) == 0
    result = json.loads(out.read_text())
    assert result["pipeline"] == "pp_paper" and result["controller"]["pp"]["pipeline"] == "pp_paper"
    best = result["controller"]["pp"]["best"]
    # It prints the line that ships the best: the row's override with the tuned values over it.
    line = capsys.readouterr().out.split("to ship it, in ")[1].splitlines()[1].strip()
    header, table = line.split(" controller_params = ")
    assert header == "[tracking.pipelines.pp_paper]"
    shipped = tracker.tracking.pipelines["pp_paper"].controller_params
    assert tomllib.loads(f"v = {table}")["v"] == {**shipped, "lookahead_min": 0.9, **best}
    override = {"tracking.pipelines.pp_paper.controller_params.lookahead_min": 0.9}
    tuned = load_tracker(tracker.source, override)
    params = tune_control.merge_params(tuned.pipeline_controller_params("pp_paper"), best)
    rerun = tune_control.evaluate(load_scenario(scen), tracker, "pp_paper", [params], [1001], workers=1)
    assert result["controller"]["pp"]["score"] == pytest.approx(rerun[0]["score"], rel=1e-12)
    # Not the same loop as the pp row's (another upstream), nor without the pipeline's override.
    for pipeline, base in (("pp", tracker.controller["pp"]), ("pp_paper", tracker.controller["pp"])):
        other = tune_control.merge_params(base, best)
        score = tune_control.evaluate(load_scenario(scen), tracker, pipeline, [other], [1001], workers=1)[0]
        assert score["score"] != pytest.approx(rerun[0]["score"], rel=1e-6), pipeline


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--pipeline", "nope"], "no tracking pipeline 'nope'"),
        (["--pipeline", "pp_paper", "--only", "mpc"], "runs controller 'pp'"),
        (["--pipeline", "pp_paper", "--only", "cascade"], "the cascade is shared"),
        (["--pipeline", "pp_paper", "--family", "predictor"], "--family controller"),
    ],
)
def test_cli_refuses_a_pipeline_it_cannot_tune(
    extra: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["bench", "tune", "--family", "controller", "--seeds", "1", *extra]
    assert main(argv) == 2
    assert message in capsys.readouterr().err


def test_the_printed_override_is_toml_and_leaves_none_to_the_section(tracker: TrackerConfig) -> None:
    best = {"q_lateral": 50.0, "horizon": 40, "curvature_error_gate": None}
    best |= {"nominal": "arc", "use_course": False}
    line = tune_control.pipeline_override(tracker, "mpc_paper", best)
    header, table = line.split(" controller_params = ")
    assert header == "[tracking.pipelines.mpc_paper]"
    parsed = tomllib.loads(f"v = {table}")["v"]
    shipped = tracker.tracking.pipelines["mpc_paper"].controller_params
    assert parsed == {**shipped, "q_lateral": 50.0, "horizon": 40, "nominal": "arc", "use_course": False}
    # What it prints is what the tracker file accepts for that row.
    merged = {**tracker.controller["mpc"], **parsed}
    make_controller("mpc", merged, load_vehicle(vehicle_path(tracker)))


def test_the_controller_sees_the_vehicle_through_its_localisation(
    tiny_scenario: Scenario, tracker: TrackerConfig, monkeypatch: pytest.MonkeyPatch
) -> None:
    # As the distributed controller does (the world node's noisy poses); the errors are measured
    # from the true vehicle. Every tick of a lockstep run draws its own localisation error.
    import runtime.sim.closed_loop as closed_loop

    seen: list = []
    original = closed_loop.make_controller

    def recording(*args, **kwargs):
        ctl = original(*args, **kwargs)
        step = ctl.step

        def wrapped(state, forecast):
            seen.append(state)
            return step(state, forecast)

        ctl.step = wrapped
        return ctl

    monkeypatch.setattr(closed_loop, "make_controller", recording)
    run = run_pipeline(tiny_scenario, tracker, 1, "pp")
    index = {float(t): k for k, t in enumerate(run.t)}
    rows = np.array([index[s.t] for s in seen])
    dx = np.array([s.x for s in seen]) - run.vehicle[rows, 0]
    dv = np.array([s.speed for s in seen]) - run.vehicle[rows, 3]
    veh = tiny_scenario.vehicle
    assert np.std(dx) == pytest.approx(veh.pose_noise_m, rel=0.3)
    assert np.std(dv) == pytest.approx(veh.speed_noise_mps, rel=0.3)
    assert all(s.lateral_speed == 0.0 for s in seen)  # a pose carries none
    # The wheels' angle is measured, not estimated: as the vehicle holds it.
    assert np.array([s.steer for s in seen]) == pytest.approx(run.vehicle[rows, 4])


def test_the_progress_total_of_a_cascade_only_grid_counts_every_controller(tracker: TrackerConfig) -> None:
    # A grid file of only a [cascade] table tunes the cascade with every controller (tune_cascade
    # takes none as all); the bar's total had counted none: "480/0".
    grids = {"cascade": {"position_gain": [1.2, 2.0, 3.0]}}
    assert tune_control.n_runs(["cascade"], 8, grids) == 3 * len(TUNING_GRID) * 8
    # With the tracker file: once per row the cascade is scored on (four: two laws x two upstreams)
    assert tune_control.n_runs(["cascade"], 8, grids, tracker) == 3 * 4 * 8
    assert tune_control.cascade_controllers([], grids) == list(TUNING_GRID)
    assert tune_control.cascade_controllers(["pp"], grids) == ["pp"]
