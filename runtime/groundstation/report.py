"""`ugv report FILE.mcap --out DIR`: the paper-style figures and a summary table from a recording.

Writes DIR/paths.png (the drone's truth, the estimate, the UGV, and the predicted horizons' end
points), DIR/errors.png (estimation, prediction at the horizon's end, and tracking errors over
time), DIR/summary.json and DIR/summary.md. Figures as in runtime.bench.figures: matplotlib with
the Agg backend, nothing shown. The summary says what the figures leave out: the records skipped
as invalid ("invalid") and the warnings of a cut-off or damaged recording ("warnings").
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from runtime.groundstation.mcapfile import RecordingError, read_records
from runtime.groundstation.metrics import Series, error_series, summarize, to_series

__all__ = ["make_report", "summary_markdown"]


def _gapped(t: np.ndarray, y: np.ndarray, max_gap_s: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """A NaN in every gap longer than `max_gap_s`, so a line plot does not bridge an outage."""
    if t.size < 2:
        return t, y
    cut = np.flatnonzero(np.diff(t) > max_gap_s) + 1
    return np.insert(t.astype(float), cut, np.nan), np.insert(y.astype(float), cut, np.nan)


def _figures(s: Series, out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    fig, ax = plt.subplots(figsize=(7, 6))
    if s.truth.size:
        ax.plot(s.truth[:, 1], s.truth[:, 2], "k-", lw=1.5, label="drone (MAVLink truth)")
    if s.estimates.size:
        ax.plot(s.estimates[:, 1], s.estimates[:, 2], ".", ms=3, color="tab:blue", label="target estimate")
    if s.poses.size:
        ax.plot(s.poses[:, 1], s.poses[:, 2], "-", lw=1.2, color="tab:orange", label="UGV")
    if s.predictions:
        ends = np.array([xy[-1] for _, _, xy in s.predictions])
        label = "prediction (horizon end)"
        ax.plot(ends[:, 0], ends[:, 1], "x", ms=3, color="tab:green", alpha=0.5, label=label)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    if ax.lines:  # matplotlib warns of a legend without lines (a recording without these keys)
        ax.legend(loc="best", fontsize=8)
    ax.set_title(f"paths, vehicle {s.vehicle}")
    fig.tight_layout()
    written.append(out / "paths.png")
    fig.savefig(written[-1], dpi=120)
    plt.close(fig)

    e = error_series(s)
    fig, axes = plt.subplots(3, 1, figsize=(8, 8), sharex=True)
    panels = [
        ("estimation", "estimation error (m)", [("estimation", "|estimate - truth|")]),
        ("prediction", "prediction error (m)", [("prediction", "horizon end")]),
        (
            "tracking",
            "tracking error (m)",
            [("tracking", "UGV to drone ground position"), ("tracking_lateral", "lateral (body y)")],
        ),
    ]
    for ax, (name, label, lines) in zip(axes, panels, strict=True):
        t = e.get(f"{name}_t")
        for key, legend in lines:
            if t is not None and key in e and e[key].size:
                ax.plot(*_gapped(t, e[key]), lw=1, label=legend)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        if ax.lines:
            ax.legend(loc="upper right", fontsize=8)
        else:
            msg = "no data (needs target/truth)"
            ax.text(0.5, 0.5, msg, ha="center", va="center", transform=ax.transAxes)
    axes[-1].set_xlabel("time from the epoch (s)")
    fig.tight_layout()
    written.append(out / "errors.png")
    fig.savefig(written[-1], dpi=120)
    plt.close(fig)
    return written


def summary_markdown(summary: dict[str, Any]) -> str:
    horizon = summary.get("prediction_horizon_s", 0.0)
    rows = [
        ("estimation error (m)", summary["estimation_m"]),
        (f"prediction error at {horizon:.1f} s (m)", summary["prediction_final_m"]),
        ("prediction error, every point (m)", summary["prediction_all_m"]),
        ("tracking error, UGV to drone (m)", summary["tracking_m"]),
        ("tracking error, lateral (m)", summary["tracking_lateral_m"]),
    ]
    lines = [f"# Report: vehicle {summary['vehicle']}", ""]
    lines += ["| figure | n | mean | RMSE | max |", "| --- | --- | --- | --- | --- |"]
    for name, st in rows:
        if st.get("n"):
            lines.append(f"| {name} | {st['n']} | {st['mean']:.4f} | {st['rmse']:.4f} | {st['max']:.4f} |")
        else:
            lines.append(f"| {name} | 0 | - | - | - |")
    names = {
        "estimation_m": "estimation error (m)",
        "prediction_final_m": f"prediction error at {horizon:.1f} s (m)",
        "tracking_m": "tracking error, UGV to drone (m)",
        "tracking_lateral_m": "tracking error, lateral (m)",
    }
    for stage, figures in summary.get("stages", {}).items():
        for name, st in figures.items():
            if st.get("n"):
                figures_ = f"{st['n']} | {st['mean']:.4f} | {st['rmse']:.4f} | {st['max']:.4f}"
                lines.append(f"| {names.get(name, name)}, {stage} stage | {figures_} |")
    solve = summary["solve_ms"]
    if solve:
        figures = f"p50 {solve['p50']:.2f}, p99 {solve['p99']:.2f}, max {solve['max']:.2f}"
        lines += ["", f"MPC solve time (ms): {figures}"]
    lines += ["", "QP status: " + ", ".join(f"{k} {v}" for k, v in sorted(summary["qp_status"].items()))]
    if invalid := summary.get("invalid"):
        skipped = ", ".join(f"{k} {v}" for k, v in sorted(invalid.items()))
        lines += ["", f"Records skipped, invalid payloads (the bus's validation): {skipped}"]
    if duplicates := summary.get("duplicates"):
        skipped = ", ".join(f"{k} {v}" for k, v in sorted(duplicates.items()))
        lines += ["", f"Records skipped, recorded twice (same stamp and seq): {skipped}"]
    for warning in summary.get("warnings", []):
        lines += ["", f"WARNING: {warning}"]
    lines += [
        "",
        "Lateral error is signed (mean signed, max of |e|); the others are distances. Errors are taken",
        "from 2 s after the epoch, against the MAVLink truth interpolated at each stamp.",
    ]
    return "\n".join(lines) + "\n"


def make_report(
    path: str | Path, out: str | Path, vehicle: str | None = None, scenario: str | Path | None = None
) -> dict[str, Any]:
    """Read the recording, write the figures and the summary; returns the summary.

    `scenario`: the run's scenario file, for the figures per stage (disturbed / smooth); its time
    0 is the bench's epoch (sim/epoch), so it applies to recordings of the virtual bench."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    warnings: list[str] = []  # a cut-off recording's: the figures cover only what it recovered
    records = list(read_records(path, warn=warnings.append))
    # A report of nothing is an error, not a summary of zeros (a vehicle id mistyped, an empty file)
    vehicles = sorted(
        {parts[1] for r in records if len(parts := r.key.split("/")) >= 3 and parts[0] == "ugv"}
    )
    if not vehicles:
        raise RecordingError(f"{path}: no ugv/<vehicle>/... records in {len(records)} messages")
    if vehicle is not None and vehicle not in vehicles:
        raise RecordingError(
            f"{path}: no records of vehicle {vehicle!r} (the recording has {', '.join(vehicles)})"
        )
    s = to_series(records, vehicle)
    stage_of = None
    if scenario is not None:
        from runtime.scenario.model import load_scenario

        stage_of = load_scenario(scenario).stage_kind
    summary = summarize(s, stage_of=stage_of)
    summary["warnings"] = warnings
    summary["figures"] = [str(p) for p in _figures(s, out)]
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    (out / "summary.md").write_text(summary_markdown(summary))
    return summary
