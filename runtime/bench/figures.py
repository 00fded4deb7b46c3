"""Figures like the paper's (Fig. 4: estimation; Fig. 5: prediction; Fig. 6: tracking)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # headless: benches run on machines with no display
import matplotlib.pyplot as plt
import numpy as np

from runtime.sim.lockstep import EstimationRun


def _stage_spans(ax, run_t: np.ndarray, labels: np.ndarray) -> None:
    disturbed = labels == "disturbed"
    if disturbed.any() and not disturbed.all():
        ax.axvspan(
            run_t[disturbed].min(), run_t[disturbed].max(), color="0.92", zorder=0, label="disturbed stage"
        )


def estimation_figure(run: EstimationRun, out: Path) -> Path:
    fig, (ax_path, ax_err) = plt.subplots(1, 2, figsize=(13, 5))
    ax_path.plot(run.truth[:, 0], run.truth[:, 1], "r-", lw=2, label="truth (drone)")
    ax_path.plot(run.detection[:, 0], run.detection[:, 1], ".", color="0.5", ms=3, label="detections")
    for name, est in run.estimates.items():
        ax_path.plot(est[:, 0], est[:, 1], "-", lw=1, label=name)
    ax_path.set_xlabel("x (m)")
    ax_path.set_ylabel("y (m)")
    ax_path.set_title(f"(a) target estimation, seed {run.seed}")
    ax_path.axis("equal")
    ax_path.legend(fontsize=8)
    _stage_spans(ax_err, run.t, run.stage)
    for name, est in run.estimates.items():
        ax_err.plot(run.t, np.hypot(*(est - run.truth).T), lw=1, label=name)
    ax_err.set_xlabel("t (s)")
    ax_err.set_ylabel("position error (m)")
    ax_err.set_title("(b) estimation error")
    ax_err.legend(fontsize=8)
    fig.tight_layout()
    path = out / "fig4_estimation.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def prediction_figure(run, pruns, snapshot_t: float, horizon: float, out: Path) -> Path:
    """Fig. 5: (a) each method's predicted trajectory at snapshot_t; (b) error over time at the horizon."""
    fig, (ax_a, ax_b) = plt.subplots(1, 2, figsize=(13, 5))
    pr = pruns[0]
    t_future = np.linspace(snapshot_t, snapshot_t + 3.0, 31)
    truth_future = run.world.drone_position(t_future)
    past = run.world.drone_position(np.linspace(max(0.0, snapshot_t - 6.0), snapshot_t, 61))
    ax_a.plot(past[:, 0], past[:, 1], "r-", lw=2, label="truth (past)")
    ax_a.plot(truth_future[:, 0], truth_future[:, 1], "r--", lw=2, label="truth (next 3 s)")
    for name, (xy, _history) in pr.snapshots.items():
        if name == "stationary":
            continue
        ax_a.plot(xy[:, 0], xy[:, 1], "-", lw=1.2, label=name)
    first = next(iter(pr.snapshots.values()), None)
    if first is not None:
        ax_a.plot(first[1][-60:, 0], first[1][-60:, 1], ".", color="0.5", ms=3, label="estimates")
        lo, hi = np.vstack([past, truth_future]).min(axis=0), np.vstack([past, truth_future]).max(axis=0)
        pad = 0.6
        ax_a.set_xlim(lo[0] - pad, hi[0] + pad)
        ax_a.set_ylim(lo[1] - pad, hi[1] + pad)
    ax_a.set_title(f"(a) predicted trajectory at t = {snapshot_t} s")
    ax_a.set_xlabel("x (m)")
    ax_a.set_ylabel("y (m)")
    ax_a.legend(fontsize=7)
    h = int(np.argmin(np.abs(pr.horizons - horizon)))
    _stage_spans(ax_b, pr.t, pr.stage)
    for name, err in pr.errors.items():
        if name in ("poly5", "stationary"):
            continue  # off the scale; their figures are in the tables
        ax_b.plot(pr.t, np.hypot(*err[:, h].T), lw=1, label=name)
    ax_b.set_title(f"(b) prediction error at h = {pr.horizons[h]} s (poly5, stationary: see tables)")
    ax_b.set_xlabel("t (s)")
    ax_b.set_ylabel("error (m)")
    ax_b.legend(fontsize=8)
    fig.tight_layout()
    path = out / "fig5_prediction.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def tracking_figure(runs_by_pipeline: dict, warmup_s: float, out: Path) -> Path:
    """Fig. 6: (a) drone and UGV paths per pipeline; (b) tracking error (and its lateral part) over time."""
    fig, (ax_a, ax_b) = plt.subplots(1, 2, figsize=(13, 5))
    first = next(iter(runs_by_pipeline.values()))[0]
    ax_a.plot(first.truth[:, 0], first.truth[:, 1], "r-", lw=2, label="drone (truth)")
    for name, runs in runs_by_pipeline.items():
        r = runs[0]
        ax_a.plot(r.vehicle[:, 0], r.vehicle[:, 1], "-", lw=1.2, label=f"UGV, {name}")
    ax_a.set_title(f"(a) tracking trajectory, seed {first.seed}")
    ax_a.set_xlabel("x (m)")
    ax_a.set_ylabel("y (m)")
    ax_a.axis("equal")
    ax_a.legend(fontsize=8)
    _stage_spans(ax_b, first.t, first.stage)
    for name, runs in runs_by_pipeline.items():
        r = runs[0]
        line = ax_b.plot(r.t, r.error, lw=1.2, label=f"{name}: distance")[0]
        ax_b.plot(r.t, np.abs(r.lateral), lw=0.8, ls=":", color=line.get_color(), label=f"{name}: |lateral|")
    ax_b.axvline(warmup_s, color="0.5", lw=0.8, ls="--")
    ax_b.axhline(0.346, color="k", lw=0.8, ls="--", label="paper's 0.346 m")
    ax_b.set_title("(b) tracking error (distance to the drone; lateral part dotted)")
    ax_b.set_xlabel("t (s)")
    ax_b.set_ylabel("error (m)")
    ax_b.legend(fontsize=7)
    fig.tight_layout()
    path = out / "fig6_tracking.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
