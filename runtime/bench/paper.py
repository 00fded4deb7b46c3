"""`ugv bench paper`: the scenario in lockstep over seeds; results.json, results.md and figures.

Sections of results.json are a contract read by outside scripts (issue 2 and later):
  {"scenario", "seeds", "estimation": {<estimator>: {<stage>: {mean_error_m, rmse_m, max_error_m}}}}
Later sections (prediction, tracking, timing) sit beside it.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import time
from collections.abc import Callable, Mapping
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from runtime.bench import estimation, prediction, tracking
from runtime.bench.figures import estimation_figure, prediction_figure, tracking_figure
from runtime.scenario.model import Scenario, load_scenario
from runtime.sim.true_future import TrueFutureKind
from runtime.tracker_config import TrackerConfig, load_tracker


@dataclass
class PaperBench:
    scenario: Scenario
    tracker: TrackerConfig
    seeds: list[int]


def run(
    scenario_path: str | Path | None,
    tracker_path: str | Path | None,
    n_seeds: int,
    out: Path,
    progress: Callable[[str, int], Callable[[], None]] | None = None,
    tracker_overrides: Mapping[str, Any] | None = None,
    scenario_overrides: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """`tracker_overrides` / `scenario_overrides`: dotted keys set in the tracker / scenario file
    (`--set`, `--scenario-set`), kept in the results."""
    t_start = time.perf_counter()
    scenario = load_scenario(scenario_path, dict(scenario_overrides or {}))
    tracker = load_tracker(tracker_path, tracker_overrides)
    warnings = tracking.lidar_rate_warnings(scenario, tracker)
    seeds = [scenario.seed + i for i in range(n_seeds)]
    out.mkdir(parents=True, exist_ok=True)
    reference = tracker.tracking.reference_pipeline
    load_before = list(os.getloadavg())  # the timing's context: other load inflates its tail
    tracking_runs = _tracking(scenario, tracker, seeds, progress) if tracker.tracking.pipelines else {}
    closed = [r.estimation for r in tracking_runs.get(reference, [])]
    tick = progress("estimation", len(seeds)) if progress else None
    open_loop = estimation.run_seeds(scenario, tracker, seeds, progress=tick)
    from_closed = tracker.tracking.tables_from == "closed_loop" and bool(closed)
    runs = closed if from_closed else open_loop
    other = open_loop if from_closed else closed
    source = f"closed loop of pipeline {reference!r}" if from_closed else "open loop (scripted vehicle)"
    results: dict[str, Any] = {
        "scenario": scenario.name,
        "seeds": seeds,
        "tracker_overrides": dict(tracker_overrides or {}),
        "scenario_overrides": dict(scenario_overrides or {}),
        "warnings": warnings,
        # Where each table starts scoring (docs/decisions.md D7): Table I at every frame.
        "prediction_warmup_s": tracker.prediction.warmup_s,
        "tracking_warmup_s": tracker.tracking.warmup_s,
        "estimation_source": source,
        "estimation": estimation.estimation_stats(runs),
    }
    if other:
        key = "estimation_open_loop" if from_closed else "estimation_closed_loop"
        results[key] = estimation.estimation_stats(other)
    figures = [estimation_figure(runs[0], out).name]
    if tracker.predictor:
        results["prediction"], results["prediction_horizons"], timing, pruns = _prediction(
            runs, tracker, progress
        )
        results["timing"] = timing
        figures.append(prediction_figure(runs[0], pruns, SNAPSHOT_T, tracker.prediction.horizon_s, out).name)
    if tracking_runs:
        warm = tracker.tracking.warmup_s
        results["tracking"] = {
            n: tracking.tracking_stats(r, warm)
            for n, r in tracking_runs.items()
            if not n.endswith(TRUE_SUFFIX)
        }
        per_seed = {
            n: tracking.seed_stage_rms(r, warm)
            for n, r in tracking_runs.items()
            if not n.endswith(TRUE_SUFFIX)
        }
        results["tracking_comparison"] = tracking.comparisons(results["tracking"], per_seed)
        floor = {
            n.removesuffix(TRUE_SUFFIX): tracking.tracking_stats(r, warm)
            for n, r in tracking_runs.items()
            if n.endswith(TRUE_SUFFIX)
        }
        if floor:
            results["tracking_true_forecast"] = floor
        tracking_runs = {n: r for n, r in tracking_runs.items() if not n.endswith(TRUE_SUFFIX)}
        # The contract's mpc_step_ms / qp_solve_ms are the reference pipeline's (the shipped MPC);
        # every MPC pipeline's own, beside them: two MPCs differ in their QPs.
        per_pipeline = {
            n: tracking.timing_stats(r) for n, r in tracking_runs.items() if any(x.step_ms for x in r)
        }
        shipped = per_pipeline.get(reference) or next(iter(per_pipeline.values()), {})
        results.setdefault("timing", {}).update(shipped)
        if per_pipeline:
            results["timing_per_pipeline"] = per_pipeline
        results["load_average"] = {"before_tracking": load_before, "after_tracking": list(os.getloadavg())}
        figures.append(tracking_figure(tracking_runs, warm, out).name)
    results["figures"] = figures
    results["wall_time_s"] = round(time.perf_counter() - t_start, 2)
    (out / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    (out / "results.md").write_text(render_markdown(results, scenario, tracker))
    return results


SNAPSHOT_T = 9.65  # Fig. 5(a) of the paper shows the prediction at T = 9.65 s


def _prediction(runs, tracker: TrackerConfig, progress):
    h = tracker.prediction.horizon_s
    tick = progress("prediction", len(runs)) if progress else None
    pruns = []
    for run in runs:
        pruns.append(prediction.run_predictions(run, tracker, tracker.predictor, SNAPSHOT_T))
        if tick:
            tick()
    section: dict[str, Any] = {"horizon_s": h, **prediction.prediction_stats(pruns, h)}
    others = {
        str(other): prediction.prediction_stats(pruns, other)
        for other in prediction.horizons_of(tracker)
        if other != h
    }
    return section, others, prediction.timing_stats(pruns), pruns


# Runs of a pipeline driven by the true future (the controller's floor) are keyed name + this.
TRUE_SUFFIX = "+true_future"


def _tracking_job(job: tuple) -> Any:
    scenario, tracker, seed, name, with_shadows, true_forecast = job
    shadows = estimation.build_estimators(scenario, tracker) if with_shadows else None
    run = tracking.run_pipeline(scenario, tracker, seed, name, shadows=shadows, true_forecast=true_forecast)
    return name + (TRUE_SUFFIX if true_forecast is not None else ""), run


def _tracking(scenario: Scenario, tracker: TrackerConfig, seeds: list[int], progress) -> dict[str, list]:
    """Closed-loop runs, one per (pipeline, seed), spread over the machine's cores; the
    `true_forecast_pipelines` once more with the true future as their forecast."""
    ref = tracker.tracking.reference_pipeline
    pipes = tracker.tracking.pipelines
    variants: list[tuple[str, TrueFutureKind | None]] = [(name, None) for name in pipes] + [
        (name, "truth") for name in tracker.tracking.true_forecast_pipelines if name in pipes
    ]
    jobs = [
        (scenario, tracker, seed, name, name == ref and true is None, true)
        for name, true in variants
        for seed in seeds
    ]
    tick = progress("tracking", len(jobs)) if progress else None
    out: dict[str, list] = {name + (TRUE_SUFFIX if true is not None else ""): [] for name, true in variants}
    workers = min(len(jobs), os.cpu_count() or 1)
    ctx = multiprocessing.get_context("fork")
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
        for name, run in pool.map(_tracking_job, jobs):
            out[name].append(run)
            if tick:
                tick()
    return out


def _cut_intervals(c: Mapping[str, Any]) -> list[str]:
    """The comparison's 95 % bootstrap intervals over the seeds, when it has them."""
    if not c.get("rms_cut_95"):
        return []
    parts = [
        f"{s} {100 * lo:+.1f} .. {100 * hi:+.1f} % "
        f"(lower on {c['seeds_mpc_lower'][s]} of {c['seeds'][s]} seeds)"
        for s, (lo, hi) in c["rms_cut_95"].items()
    ]
    return [
        f"95 % bootstrap intervals of the cut over the seeds: {'; '.join(parts)}; `ugv bench closed-loop "
        '--against` runs more seeds (docs/control.md "The comparison over 100 seeds").'
    ]


def _pct(ours: float, base: float) -> str:
    return f"{100.0 * (1.0 - ours / base):.1f} %"


def render_markdown(results: dict[str, Any], scenario: Scenario, tracker: TrackerConfig) -> str:
    est = results["estimation"]
    lines = [
        f"# Bench `paper` on scenario `{scenario.name}`",
        "",
        f"Seeds {results['seeds']}; tracker file `{tracker.source}`"
        + "".join(f", `{k} = {v!r}`" for k, v in results.get("tracker_overrides", {}).items())
        + "".join(f", scenario `{k} = {v!r}`" for k, v in results.get("scenario_overrides", {}).items())
        + f"; wall time {results['wall_time_s']} s.",
        f"Estimation data: {results['estimation_source']}; all estimators see the same frames and odometry.",
        *(f"**Warning:** {w}." for w in results.get("warnings", [])),
        "Errors are averaged over seeds, the max the largest over every seed (results.json has the mean",
        "of the seeds' maxima too); each seed's error is taken at every lidar frame (dropped frames",
        "included: an estimator must say where the target is even when the frame has no detection).",
        "Every frame from the first counts (the hover too): acquiring the target is the estimator's job;",
        "the prediction and tracking tables start later, after their own warm-ups.",
        "",
        "## Table I: positioning error (m)",
        "",
        "| estimator | disturbed mean | smooth mean | disturbed RMSE | smooth RMSE | disturbed max"
        " | smooth max"
        " | paper disturbed | paper smooth |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, st in est.items():
        paper = estimation.PAPER_TABLE_I.get(name)
        pd = f"{paper['disturbed']:.4f}" if paper else "-"
        ps = f"{paper['smooth']:.4f}" if paper else "-"
        d, s = st["disturbed"], st["smooth"]
        lines.append(
            f"| {name} | {d['mean_error_m']:.4f} | {s['mean_error_m']:.4f} | {d['rmse_m']:.4f} | "
            f"{s['rmse_m']:.4f} | {d['max_error_m']:.4f} | {s['max_error_m']:.4f} | {pd} | {ps} |"
        )
    if "mean_filter" in est and "ekf" in est:
        mf, ekf = est["mean_filter"], est["ekf"]
        lines += [
            "",
            "Reduction of the mean error against the mean filter"
            " (paper: EKF 55.4 % disturbed, 32.5 % smooth):",
            "",
            "| estimator | disturbed | smooth |",
            "|---|---|---|",
        ]
        for name, st in est.items():
            if name == "mean_filter":
                continue
            lines.append(
                f"| {name} | {_pct(st['disturbed']['mean_error_m'], mf['disturbed']['mean_error_m'])} | "
                f"{_pct(st['smooth']['mean_error_m'], mf['smooth']['mean_error_m'])} |"
            )
        best = min(
            (n for n in est if n not in ("mean_filter", "ekf")),
            key=lambda n: est[n]["overall"]["mean_error_m"],
            default=None,
        )
        if best:
            lines += [
                "",
                f"Best of ours: `{best}`, against the paper's EKF: "
                f"{_pct(est[best]['disturbed']['mean_error_m'], ekf['disturbed']['mean_error_m'])} lower "
                f"(disturbed), {_pct(est[best]['smooth']['mean_error_m'], ekf['smooth']['mean_error_m'])} "
                "lower (smooth).",
            ]
    other_key = next((k for k in ("estimation_closed_loop", "estimation_open_loop") if k in results), None)
    if other_key:
        label = "closed loop (shadows of the reference pipeline)" if "closed" in other_key else "open loop"
        lines += [
            "",
            f"The same estimators on the {label}, same seeds (mean error, m):",
            "",
            "| estimator | disturbed | smooth | cut vs mean filter (dist. / smooth) |",
            "|---|---|---|---|",
        ]
        o = results[other_key]
        for name, st in o.items():
            cut = (
                f"{_pct(st['disturbed']['mean_error_m'], o['mean_filter']['disturbed']['mean_error_m'])} / "
                f"{_pct(st['smooth']['mean_error_m'], o['mean_filter']['smooth']['mean_error_m'])}"
                if "mean_filter" in o and name != "mean_filter"
                else "-"
            )
            d, sm = st["disturbed"]["mean_error_m"], st["smooth"]["mean_error_m"]
            lines.append(f"| {name} | {d:.4f} | {sm:.4f} | {cut} |")
    lines += [
        "",
        "Mean error on frames that had a detection (coasting through dropouts excluded):",
        "",
        "| estimator | disturbed | smooth |",
        "|---|---|---|",
    ]
    for name, st in est.items():
        lines.append(
            f"| {name} | {st['disturbed']['detected_mean_error_m']:.4f} | "
            f"{st['smooth']['detected_mean_error_m']:.4f} |"
        )
    if "prediction" in results:
        lines += render_prediction(results)
    if "tracking" in results:
        lines += render_tracking(results)
    lines += ["", "## Figures", ""] + [f"![{f}]({f})" for f in results.get("figures", [])]
    return "\n".join(lines) + "\n"


def _prediction_table(stats: dict[str, Any], with_paper: bool) -> list[str]:
    cols = ["RMSE", "max", "mean", "bias"]
    head = "| predictor | " + " | ".join([f"dist. {c}" for c in cols] + [f"smooth {c}" for c in cols]) + " |"
    lines = [
        head + (" paper dist. RMSE / max | paper smooth RMSE / max |" if with_paper else ""),
        "|---" * (9 + (2 if with_paper else 0)) + "|",
    ]
    for name, st in stats.items():
        if name == "horizon_s":
            continue
        d, s = st["disturbed"], st["smooth"]
        row = (
            f"| {name} | {d['rmse_mm']:.1f} | {d['max_error_mm']:.1f} | {d['mean_error_mm']:.1f} | "
            f"{d['bias_mm']:+.1f} | {s['rmse_mm']:.1f} | {s['max_error_mm']:.1f} | "
            f"{s['mean_error_mm']:.1f} | {s['bias_mm']:+.1f} |"
        )
        if with_paper:
            p = prediction.PAPER_TABLE_II.get(name)
            row += (
                f" {p['disturbed'][1]:g} / {p['disturbed'][2]:g} | {p['smooth'][1]:g} / {p['smooth'][2]:g} |"
                if p
                else " - | - |"
            )
        lines.append(row)
    return lines


def _from(warmup_s: float | None) -> str:
    """A scoring start as results.md says it (a results.json without it: an older run's)."""
    return "the end of the warm-up" if warmup_s is None else f"{warmup_s:g} s"


def render_prediction(results: dict[str, Any]) -> list[str]:
    pred = results["prediction"]
    h = pred["horizon_s"]
    start = _from(results.get("prediction_warmup_s"))
    lines = [
        "",
        f"## Table II: prediction error (mm) at horizon h = {h} s",
        "",
        "Error: Euclidean distance from the position predicted for t + h to the true drone position at",
        f"t + h, over every prediction (one per lidar frame from {start}), averaged over seeds; max:",
        "the largest over every seed. bias: its signed lateral",
        "component, left of the target's motion (the paper's signed \"average error\" is of this kind).",
        "The paper does not state its horizon.",
        "",
        *_prediction_table(pred, with_paper=True),
    ]
    for other, stats in results.get("prediction_horizons", {}).items():
        lines += ["", f"### At h = {other} s", "", *_prediction_table(stats, with_paper=False)]
    lines += ["", *ordering_checks(pred)]
    timing = results.get("timing", {})
    if timing:
        lines += [
            "",
            "Per-call time (ms), measured inside the bench run:",
            "",
            "| predictor | p50 | p99 | max |",
            "|---|---|---|---|",
        ]
        for key, t in timing.items():
            if key.endswith("_ms") and key != "mpc_step_ms" and key != "qp_solve_ms":
                lines.append(f"| {key[:-3]} | {t['p50']:.3f} | {t['p99']:.3f} | {t['max']:.3f} |")
    return lines


def ordering_checks(pred: dict[str, Any]) -> list[str]:
    """The shape of the paper's Table II, checked on our figures (a finding either way)."""
    baselines = [n for n in ("poly5", "kf", "cv", "clav") if n in pred]
    if "atp" not in pred or not baselines:
        return []
    atp = pred["atp"]
    lines = ["### The paper's ordering, checked", ""]
    worse_d = [n for n in baselines if atp["disturbed"]["rmse_mm"] > pred[n]["disturbed"]["rmse_mm"]]
    worse_max = [
        n for n in baselines if atp["disturbed"]["max_error_mm"] > pred[n]["disturbed"]["max_error_mm"]
    ]
    best_smooth = min(baselines, key=lambda n: pred[n]["smooth"]["rmse_mm"])
    ratio = atp["smooth"]["rmse_mm"] / pred[best_smooth]["smooth"]["rmse_mm"]
    lines.append(
        "- ATP's disturbed RMSE no worse than every baseline's: "
        + ("**holds**" if not worse_d else f"**does not hold** (better: {', '.join(worse_d)})")
    )
    lines.append(
        "- ATP's disturbed max error no worse than every baseline's: "
        + ("**holds**" if not worse_max else f"**does not hold** (better: {', '.join(worse_max)})")
    )
    lines.append(
        f"- ATP's smooth RMSE within 10 % of the best baseline's ({best_smooth}): ratio {ratio:.3f}, "
        + ("**holds**" if ratio <= 1.10 else "**does not hold**")
    )
    if worse_d or worse_max or ratio > 1.10:
        lines.append(
            "- Where the paper's ordering fails, it is a finding, not a failure: every baseline is tuned"
            ' for its own best on this scenario (docs/predictors.md, "Tuning", has the reading).'
        )
    if "poly5" in pred:
        r = pred["poly5"]["disturbed"]["max_error_mm"] / atp["disturbed"]["max_error_mm"]
        lines.append(f"- poly5's disturbed max error is {r:.1f}x ATP's (unstable under disturbance).")
    not_ok = {
        n: st["disturbed"]["not_ok"] + st["smooth"]["not_ok"] for n, st in pred.items() if n != "horizon_s"
    }
    if any(not_ok.values()):
        lines.append(
            "- Scored although flagged not ok (a warm-up: the tracker withholds them), so that every"
            " method is judged on the same frames: "
            + ", ".join(f"{n} {k}" for n, k in not_ok.items() if k)
            + " predictions (results.json: `not_ok`)."
        )
    ours = [n for n in pred if n not in ("horizon_s", "atp", "stationary", *baselines)]
    for n in ours:
        beats = all(
            pred[n][s]["rmse_mm"] < pred[m][s]["rmse_mm"]
            for s in ("disturbed", "smooth")
            for m in ["atp", *baselines]
        )
        lines.append(
            f"- ours `{n}` has a lower RMSE than ATP and every baseline in both stages: "
            + ("**yes**" if beats else "**no**")
        )
    return lines


def _tracking_table(stats: dict[str, Any]) -> list[str]:
    lines = [
        "| pipeline | dist. RMS | dist. max | dist. lateral RMS | smooth RMS | smooth max"
        " | smooth lateral RMS | overall max | mean seed max | QP failures |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, st in stats.items():
        d, s, o = st["disturbed"], st["smooth"], st["overall"]
        lines.append(
            f"| {name} | {d['rms_error_m']:.3f} | {d['max_error_m']:.3f} | {d['rms_lateral_m']:.3f} | "
            f"{s['rms_error_m']:.3f} | {s['max_error_m']:.3f} | {s['rms_lateral_m']:.3f} | "
            f"{o['max_error_m']:.3f} | {o['mean_seed_max_error_m']:.3f} | {st['qp_failures']} |"
        )
    return lines


def _lower(cut: float) -> str:
    """A relative cut as words: a negative cut is an increase."""
    return f"{100 * abs(cut):.1f} % " + ("lower" if cut >= 0 else "higher")


def _steering_table(stats: dict[str, Any]) -> list[str]:
    lines = [
        "| pipeline | dist. steer rate RMS, actual / commanded | smooth steer rate RMS, actual / commanded |",
        "|---|---|---|",
    ]
    for name, st in stats.items():
        d, s = st["disturbed"], st["smooth"]
        lines.append(
            f"| {name} | {d['rms_steer_rate_rad_s']:.3f} / {d['rms_steer_command_rate_rad_s']:.3f} | "
            f"{s['rms_steer_rate_rad_s']:.3f} / {s['rms_steer_command_rate_rad_s']:.3f} |"
        )
    return lines


def render_tracking(results: dict[str, Any]) -> list[str]:
    trk = results["tracking"]
    lines = [
        "",
        "## Tracking (closed loop)",
        "",
        "Distance: UGV reference point (mid-wheelbase) to the drone's true ground position, every control",
        f"tick from {_from(results.get('tracking_warmup_s'))} (acquisition before it); lateral: its",
        "component across the drone's path.",
        "RMS averaged over seeds; max: the largest over every seed (mean seed max: the mean of the",
        "seeds' maxima).",
        "",
    ]
    lines += _tracking_table(trk)
    paper = tracking.PAPER_TRACKING
    paper_cut = paper["mpc_vs_pp_rms_cut"]
    claim = f"paper: {_lower(paper_cut['disturbed'])} and {_lower(paper_cut['smooth'])}"
    for c in (results.get("tracking_comparison") or tracking.comparisons(trk)).values():
        mpc, pp = c["rows"]
        where = "" if c["upstream"] == "ours" else f"On {c['upstream']}, "
        lines += [
            "",
            f"{where}{mpc}'s RMS error against {pp}'s: {_lower(c['rms_cut']['disturbed'])} (disturbed), "
            f"{_lower(c['rms_cut']['smooth'])} (smooth); {claim}.",
            *_cut_intervals(c),
            f"{mpc}'s overall max error {c['mpc_max_error_m']:.3f} m over every seed, "
            f"{c['mpc_mean_seed_max_error_m']:.3f} m the mean of the seeds' maxima "
            f"(paper: within {paper['max_error_m']:.3f} m).",
        ]
    if trk:
        lines += [
            "",
            'Steering activity (the paper: with its increment bound MPC has "smaller motion mutations"',
            "than PP): RMS of the steering angle's rate tick to tick, rad/s, the wheels' and the command's.",
            "",
            *_steering_table(trk),
        ]
    floor = results.get("tracking_true_forecast", {})
    if floor:
        lines += [
            "",
            "The same pipelines driven by the true future instead of their predictor (the controller's",
            "floor on this loop; the gap to the rows above is what the forecast costs):",
            "",
        ]
        lines += _tracking_table(floor)
    per_pipeline = results.get("timing_per_pipeline", {})
    if per_pipeline:
        load = results.get("load_average", {})
        lines += [
            "",
            "MPC step (cascade, path, linearisation, QP build and solve) and its QP solve per pipeline, ms:"
            " wall time, and the controller call's thread CPU time (one closed loop per core: a wall"
            " time's tail is partly the machine's). Load average (1 / 5 / 15 min) before and after: "
            + " -> ".join(" / ".join(f"{x:.2f}" for x in load.get(k, [])) for k in load)
            + ".",
            "",
            "| pipeline | quantity | n | p50 | p99 | max |",
            "|---|---|---|---|---|---|",
        ]
        for name, timing in per_pipeline.items():
            for key in ("mpc_step_ms", "mpc_step_cpu_ms", "qp_solve_ms"):
                if key in timing:
                    t = timing[key]
                    lines.append(
                        f"| {name} | {key} | {t['n']} | {t['p50']:.3f} | {t['p99']:.3f} | {t['max']:.3f} |"
                    )
    return lines
