"""The paper bench end to end: the contract of results.json, and Table I's claims on paper.toml."""

from __future__ import annotations

import json

import pytest

from runtime.bench import estimation
from runtime.cli import main


@pytest.fixture(scope="module")
def table_i(paper_scenario, tracker):
    seeds = [paper_scenario.seed + i for i in range(5)]
    return estimation.estimation_stats(estimation.run_seeds(paper_scenario, tracker, seeds))


def test_paper_ekf_beats_mean_filter_by_the_papers_ratios(table_i):
    mf, ekf = table_i["mean_filter"], table_i["ekf"]
    for stage, ratio in (("disturbed", 0.554), ("smooth", 0.325)):
        cut = 1.0 - ekf[stage]["mean_error_m"] / mf[stage]["mean_error_m"]
        assert cut >= ratio, (stage, cut)


def test_our_estimator_beats_the_paper_ekf_in_both_stages(table_i):
    for stage in ("disturbed", "smooth"):
        assert table_i["imm"][stage]["mean_error_m"] < table_i["ekf"][stage]["mean_error_m"], stage


def test_mean_filter_error_is_of_the_papers_order(table_i):
    # Table I: about 4 cm. Ours is within a factor 1.5 of it.
    assert 0.03 < table_i["mean_filter"]["disturbed"]["mean_error_m"] < 0.066


def test_bench_paper_command_writes_the_contract(tmp_path, capsys):
    out = tmp_path / "bench"
    # An override equal to the shipped value: the figures stay the shipped ones, the record says it.
    argv = ["bench", "paper", "--seeds", "2", "--out", str(out), "--set", "predictor.atp.omega_max=0.1"]
    argv += ["--scenario-set", "stage_blend=crossfade"]
    assert main(argv) == 0
    results = json.loads((out / "results.json").read_text())
    assert results["tracker_overrides"] == {"predictor.atp.omega_max": 0.1}
    assert results["scenario_overrides"] == {"stage_blend": "crossfade"}
    assert results["scenario"] == "paper"
    assert results["seeds"] == [1, 2]
    for name in ("mean_filter", "ekf", "imm"):
        for stage in ("disturbed", "smooth", "overall"):
            row = results["estimation"][name][stage]
            assert {"mean_error_m", "rmse_m", "max_error_m"} <= row.keys()
            assert row["mean_error_m"] > 0
    for name in ("mpc", "pp"):
        for stage in ("disturbed", "smooth", "overall"):
            row = results["tracking"][name][stage]
            assert row["rms_steer_rate_rad_s"] > 0 and row["rms_steer_command_rate_rad_s"] > 0
    # The paper's comparison as data, on both upstreams: 1 - MPC / PP RMS per stage.
    comparison = results["tracking_comparison"]
    assert set(comparison) == {"mpc_vs_pp", "mpc_paper_vs_pp_paper"}
    for c in comparison.values():
        mpc, pp = (results["tracking"][row] for row in c["rows"])
        for stage in ("disturbed", "smooth"):
            cut = 1 - mpc[stage]["rms_error_m"] / pp[stage]["rms_error_m"]
            assert c["rms_cut"][stage] == pytest.approx(cut)
        assert c["mpc_max_error_m"] == mpc["overall"]["max_error_m"]
        # What two seeds can tell: the interval of the cut over them, and who won each seed
        for stage in ("disturbed", "smooth"):
            lo, hi = c["rms_cut_95"][stage]
            assert lo <= c["rms_cut"][stage] <= hi
            assert c["seeds"][stage] == 2 and 0 <= c["seeds_mpc_lower"][stage] <= 2
    assert results["warnings"] == []
    md = (out / "results.md").read_text()
    assert "95 % bootstrap intervals of the cut over the seeds: disturbed" in md
    assert md.startswith("# Bench") and "`predictor.atp.omega_max = 0.1`" in md
    assert "scenario `stage_blend = 'crossfade'`" in md
    # Where each table starts scoring, as the tracker file says (docs/decisions.md D7).
    assert (results["prediction_warmup_s"], results["tracking_warmup_s"]) == (5.0, 2.0)
    assert "one per lidar frame from 5 s" in md and "tick from 2 s (acquisition before it)" in md
    assert "Steering activity" in md and "| mpc | " in md.split("Steering activity")[1]
    assert (out / "fig4_estimation.png").stat().st_size > 10_000
    assert "wall time" in capsys.readouterr().out


def test_tracking_report_says_higher_for_a_negative_cut():
    from runtime.bench.paper import render_tracking

    def row(rms: float) -> dict:
        stage = {"rms_error_m": rms, "max_error_m": 2 * rms, "rms_lateral_m": rms}
        stage |= {"mean_seed_max_error_m": 1.5 * rms}
        stage |= {"rms_steer_rate_rad_s": 0.5, "rms_steer_command_rate_rad_s": 0.7}
        smooth = stage | {"rms_error_m": 2 * rms}
        return {"disturbed": stage, "smooth": smooth, "overall": stage, "qp_failures": 0}

    mpc, pp = row(0.1), row(0.2)
    mpc["smooth"] = mpc["smooth"] | {"rms_error_m": 0.5}  # pp's smooth RMS is 0.4: mpc 25 % above it
    text = "\n".join(render_tracking({"tracking": {"mpc": mpc, "pp": pp}}))
    assert "50.0 % lower (disturbed), 25.0 % higher (smooth); paper: 41.0 % lower and 52.7 % lower" in text
    assert "| mpc | 0.500 / 0.700 | 0.500 / 0.700 |" in text
    assert "paper's upstream" not in text  # without its rows
    # The paper's literal upstream is compared on its own rows, the same way.
    rows = {"mpc": mpc, "pp": pp, "mpc_paper": row(0.3), "pp_paper": row(0.4)}
    text = "\n".join(render_tracking({"tracking": rows}))
    line = "upstream (its EKF -> ATP), mpc_paper's RMS error against pp_paper's: 25.0 % lower (disturbed)"
    assert line in text


def test_bench_on_a_scenario_without_stages(tmp_path):
    scen = tmp_path / "plain.toml"
    scen.write_text('name = "plain"\nduration_s = 8.0\n[track]\nkind = "sine"\n[lidar]\nnoise_std_m = 0.02\n')
    out = tmp_path / "b"
    assert main(["bench", "paper", "--scenario", str(scen), "--seeds", "1", "--out", str(out)]) == 0
    res = json.loads((out / "results.json").read_text())["estimation"]["ekf"]
    assert res["disturbed"] == res["smooth"] == res["overall"]


def test_bad_scenario_is_a_clear_error(tmp_path, capsys):
    scen = tmp_path / "bad.toml"
    scen.write_text('name = "bad"\nduration_s = 8.0\n[track]\nkind = "straight"\nspeed_mps = -2\n')
    assert main(["bench", "paper", "--scenario", str(scen), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert str(scen) in err and "track.speed_mps" in err
