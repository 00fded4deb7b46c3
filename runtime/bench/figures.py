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
