"""`ugv bench paper`: the scenario in lockstep over seeds; results.json, results.md and figures.

Sections of results.json are a contract read by outside scripts (issue 2 and later):
  {"scenario", "seeds", "estimation": {<estimator>: {<stage>: {mean_error_m, rmse_m, max_error_m}}}}
Later sections (prediction, tracking, timing) sit beside it.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from runtime.bench import estimation
from runtime.bench.figures import estimation_figure
from runtime.scenario.model import Scenario, load_scenario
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
) -> dict[str, Any]:
    t_start = time.perf_counter()
    scenario = load_scenario(scenario_path)
    tracker = load_tracker(tracker_path)
    seeds = [scenario.seed + i for i in range(n_seeds)]
    out.mkdir(parents=True, exist_ok=True)
    tick = progress("estimation", len(seeds)) if progress else None
    runs = estimation.run_seeds(scenario, tracker, seeds, progress=tick)
    results: dict[str, Any] = {
        "scenario": scenario.name,
        "seeds": seeds,
        "estimation": estimation.estimation_stats(runs),
    }
    figures = [estimation_figure(runs[0], out).name]
    results["figures"] = figures
    results["wall_time_s"] = round(time.perf_counter() - t_start, 2)
    (out / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    (out / "results.md").write_text(render_markdown(results, scenario, tracker))
    return results


def _pct(ours: float, base: float) -> str:
    return f"{100.0 * (1.0 - ours / base):.1f} %"


def render_markdown(results: dict[str, Any], scenario: Scenario, tracker: TrackerConfig) -> str:
    est = results["estimation"]
    lines = [
        f"# Bench `paper` on scenario `{scenario.name}`",
        "",
        f"Seeds {results['seeds']}; tracker file `{tracker.source}`; wall time {results['wall_time_s']} s.",
        "Errors are averaged over seeds; each seed's error is taken at every lidar frame (dropped frames",
        "included: an estimator must say where the target is even when the frame has no detection).",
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
    lines += ["", "## Figures", ""] + [f"![{f}]({f})" for f in results.get("figures", [])]
    return "\n".join(lines) + "\n"
