"""Error statistics per stage, the way the paper's tables report them."""

from __future__ import annotations

import numpy as np

STAGES = ("disturbed", "smooth", "overall")


def stage_masks(labels: np.ndarray) -> dict[str, np.ndarray]:
    """Masks for 'disturbed', 'smooth' and 'overall'; a scenario without stages repeats overall."""
    overall = np.ones(labels.shape, dtype=bool)
    if not np.isin(labels, ["disturbed", "smooth"]).any():
        return {"disturbed": overall, "smooth": overall, "overall": overall}
    return {"disturbed": labels == "disturbed", "smooth": labels == "smooth", "overall": overall}


def error_stats(errors: np.ndarray) -> dict[str, float]:
    """mean / rmse / max of non-negative errors, NaN-free (missing values skipped)."""
    e = errors[np.isfinite(errors)]
    if e.size == 0:
        return {"mean": float("nan"), "rmse": float("nan"), "max": float("nan"), "n": 0}
    return {
        "mean": float(e.mean()),
        "rmse": float(np.sqrt(np.mean(e**2))),
        "max": float(e.max()),
        "n": int(e.size),
    }


def average(per_seed: list[dict[str, float]]) -> dict[str, float]:
    """Average each statistic over seeds."""
    keys = per_seed[0].keys()
    return {k: float(np.nanmean([d[k] for d in per_seed])) for k in keys}


def seed_max(per_seed: list[dict[str, float]], key: str) -> dict[str, float]:
    """`key` as the largest over the seeds and `mean_seed_<key>` as their mean: a max is a bound
    (the paper's "within 0.346 m"), which the mean of the seeds' maxima would understate."""
    values = [d[key] for d in per_seed]
    return {key: float(np.nanmax(values)), f"mean_seed_{key}": float(np.nanmean(values))}
