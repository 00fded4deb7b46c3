"""The cloud detector: points of one frame -> target-like clusters (candidates), no I/O.

Steps (docs/perception.md, "Detector"), each vectorised over the frame:
1. drop non-finite rows (counted: a ROS cloud with is_dense false marks "no return" with NaN);
2. keep the height band above the ground (`ground_z_m` is the ground's z in Sigma_T) and the range;
3. voxel clustering: points fall into cubic cells of `cluster_eps_m`; occupied cells that touch
   (26-neighbourhood) form one cluster. The cells are sorted keys, their neighbours found by merge
   walks and joined by union-find (runtime.perception.voxel_kernel), so the cost is O(M log M) in
   the M band points, independent of how dense a cluster is (a k-d tree's pair query explodes on
   a dense canopy);
4. target-like clusters: few enough points, small extent, not cut by the band's floor (a pole or
   a tree trunk rising from the ground is cut there and so rejected);
5. each one's position from its returns less its strays (`stray_returns`): a spurious return that
   a touching voxel joined to the target's cluster moved the box's side, and the position, by up
   to half its distance.
Selection among the candidates (gating against the tracker's prediction) is `runtime.perception.target`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import Field, model_validator

from runtime.config import Frozen
from runtime.messages import MAX_RANGE_M
from runtime.perception.voxel_kernel import cell_labels

_BITS = 21  # cell index bits per axis: +-1M cells of 0.3 m = +-300 km, beyond any range
_BIAS = 1 << (_BITS - 1)
# The 13 "forward" neighbours of a cell (with their mirrors the 26-neighbourhood): the next cell
# up, and the columns (dx, dy) below, three cells each. Keys are additive in the biased cell
# coordinates, so a column's cells are key + offset + (0, 1, 2), offset taken at dz = -1.
_FORWARD_COLUMNS = np.array([(0, 1), (1, -1), (1, 0), (1, 1)], dtype=np.int64)
_COLUMN_OFFSETS = (_FORWARD_COLUMNS[:, 0] << (2 * _BITS)) + (_FORWARD_COLUMNS[:, 1] << _BITS) - 1
# Fewer returns than this: none is told a stray. A target seen with a few returns (the paper's
# drone gives ~4 at 10 m) leaves wide gaps of its own, so only a far stray would pass the test:
# the tracker's gate is the better judge of such a frame.
STRAY_MIN_RETURNS = 6


class DetectorConfig(Frozen):
    """The cloud detector and target selection (defaults: a small quadrotor a few metres up)."""

    ground_z_m: float = Field(-0.8, allow_inf_nan=False, description="the ground's z in Sigma_T, m")
    min_height_m: float = Field(1.0, ge=0, allow_inf_nan=False, description="band floor above ground, m")
    max_height_m: float = Field(15.0, gt=0, allow_inf_nan=False, description="band ceiling above ground, m")
    # At most what perception/detection can carry (its x and y are within +-MAX_RANGE_M): a
    # candidate inside this range is always a publishable hit, never a frame without a result.
    max_range_m: float = Field(
        40.0, gt=0, le=MAX_RANGE_M, allow_inf_nan=False, description="planar range kept, m"
    )
    # At least 1 cm (finer than any lidar's range noise): the cells across max_range_m must fit
    # the cell keys' _BITS per axis (500 m / 1 cm = 5e4 of the 1e6), or distant clusters would
    # alias onto one key and merge.
    cluster_eps_m: float = Field(
        0.3, ge=0.01, allow_inf_nan=False, description="voxel size: points of touching cells cluster, m"
    )
    min_points: int = Field(2, ge=1, description="a target cluster has at least this many returns")
    max_points: int = Field(400, ge=1, description="... and at most this many (larger: a structure)")
    max_extent_m: float = Field(
        0.9, gt=0, allow_inf_nan=False, description="largest side of a target cluster's box, m"
    )
    floor_margin_m: float = Field(
        0.15,
        ge=0,
        allow_inf_nan=False,
        description="a cluster reaching this close to the band floor rises from the ground: rejected, m",
    )
    stray_gap_p: float = Field(
        0.001,
        ge=0,
        lt=1,
        allow_inf_nan=False,
        description="a cluster's outermost return along x or y is a stray (dust, multipath), left out of"
        " its position, when returns spread evenly over the rest would leave a gap that wide with less"
        " than this probability (0: none is; docs/perception.md)",
    )
    gate_m: float = Field(0.5, gt=0, allow_inf_nan=False, description="gate radius around the prediction, m")
    gate_sigma: float = Field(
        3.0, ge=0, allow_inf_nan=False, description="the gate also spans this many predicted std"
    )
    max_gate_m: float = Field(2.0, gt=0, allow_inf_nan=False, description="the gate never exceeds this, m")
    acquire_range_m: float = Field(
        1.5,
        gt=0,
        allow_inf_nan=False,
        description="no prediction: acquire the nearest target-like candidate this close to the sensor, m",
    )
    lost_after_frames: int = Field(
        10, ge=1, description="consecutive frames without the target: report it lost"
    )
    reacquire_after_frames: int = Field(
        30,
        ge=0,
        description="clouds: after this many frames without the target, the one target-like cluster"
        " that moves (below) is taken wherever it is (0: never; docs/perception.md)",
    )
    reacquire_frames: int = Field(10, ge=2, description="... seen through this many frames (Sigma_G) ...")
    reacquire_motion_m: float = Field(
        0.3, gt=0, allow_inf_nan=False, description="... going at least this far over them, straight on, m"
    )
    reacquire_range_m: float = Field(
        15.0, gt=0, allow_inf_nan=False, description="... and within this of the sensor, m"
    )
    reacquire_cue: Literal["none", "truth"] = Field(
        "none",
        description="after the same wait, with the drone's own position fresh (target/truth, MAVLink):"
        " the target-like cluster nearest it within reacquire_cue_radius_m, moving or hovering, and no"
        " other; without a fresh one the motion rule ('none': the motion rule only; docs/perception.md)",
    )
    reacquire_cue_radius_m: float = Field(
        1.0,
        gt=0,
        le=10.0,
        allow_inf_nan=False,
        description="... within this of the drone's reported position, m (its GNSS error and the"
        " vehicle's localisation error together; the decoys it must tell apart are farther)",
    )
    reacquire_cue_max_age_s: float = Field(
        0.5, gt=0, le=5.0, allow_inf_nan=False, description="... a report at most this old, s"
    )

    @model_validator(mode="after")
    def _order(self) -> DetectorConfig:
        if self.max_height_m <= self.min_height_m:
            raise ValueError("max_height_m must exceed min_height_m")
        if self.max_points < self.min_points:
            raise ValueError("max_points must be >= min_points")
        if self.max_gate_m < self.gate_m:
            raise ValueError("max_gate_m must be >= gate_m")
        return self


@dataclass(frozen=True)
class Candidates:
    """Target-like clusters of one frame, and what the frame had."""

    centers: np.ndarray  # (C, 3) centroid of each target-like cluster, Sigma_T
    counts: np.ndarray  # (C,) returns per cluster
    extents: np.ndarray  # (C,) largest box side, m
    n_points: int  # rows in the frame
    n_nonfinite: int  # rows dropped for NaN/inf
    n_band: int  # rows inside the height band and range
    n_clusters: int  # clusters of any shape

    def __len__(self) -> int:
        return int(self.centers.shape[0])


def _cell_keys(cells: np.ndarray) -> np.ndarray:
    c = cells + _BIAS
    return (c[:, 0] << (2 * _BITS)) | (c[:, 1] << _BITS) | c[:, 2]


def voxel_clusters(points: np.ndarray, eps: float) -> np.ndarray:
    """Cluster labels (M,) 0..K-1: points whose cubic cells of side eps touch share a label."""
    if points.shape[0] == 0:
        return np.zeros(0, dtype=np.int64)
    cells = np.floor(points / eps).astype(np.int64)
    uniq, inverse = np.unique(_cell_keys(cells), return_inverse=True)
    return cell_labels(uniq, _COLUMN_OFFSETS)[inverse.ravel()]


def stray_returns(
    points: np.ndarray, starts: np.ndarray, lo: np.ndarray, hi: np.ndarray, gap_p: float
) -> np.ndarray:
    """(M,) True for the returns that are no part of their cluster's target: `points` (M, 3) grouped
    by cluster, each from `starts`, with its box `lo`, `hi` (K, 3); a cluster of fewer than
    STRAY_MIN_RETURNS has none.

    Per cluster and planar axis, each outermost return is tested against the rest: n returns
    spread evenly over a width leave a gap g at one end beyond the width w of the others with
    probability (1 + g / w)^-(n - 2) (the spacings of uniform points are exchangeable: the end
    gap's share of the n - 1 gaps is Beta(1, n - 2)); below `gap_p` the outermost one is a stray.
    A target's returns fill its silhouette, so its own end gaps are about one spacing: 80 returns
    over 0.25 m leave ~3 mm, and at p = 0.001 a gap must exceed 0.09 w (~2 cm) to be a stray; 8
    returns, 2.2 w; 6, 4.6 w. A spurious return that a touching voxel joined to the cluster lies
    0.1-0.6 m out. One per end and axis (two at the same extreme: neither), so a tested cluster
    keeps at least 2 returns; a second stray beyond the same end is left in.
    """
    counts = np.diff(np.r_[starts, points.shape[0]])
    tested = counts >= STRAY_MIN_RETURNS
    if gap_p <= 0.0 or not tested.any():
        return np.zeros(points.shape[0], dtype=bool)
    # Min and max reduced again without the outermost: the second smallest and largest per axis
    xy, lo, hi = points[:, :2], lo[:, :2], hi[:, :2]
    at_lo, at_hi = xy == np.repeat(lo, counts, axis=0), xy == np.repeat(hi, counts, axis=0)
    lo2 = np.minimum.reduceat(np.where(at_lo, np.inf, xy), starts, axis=0)
    hi2 = np.maximum.reduceat(np.where(at_hi, -np.inf, xy), starts, axis=0)
    # The gap beyond which an end return is a stray, as a multiple of the rest's width
    ratio = (gap_p ** (-1.0 / np.maximum(counts - 2.0, 1.0)) - 1.0)[:, None]
    single_lo = tested[:, None] & (np.add.reduceat(at_lo, starts, axis=0) == 1)
    single_hi = tested[:, None] & (np.add.reduceat(at_hi, starts, axis=0) == 1)
    stray_lo = single_lo & (lo2 - lo > ratio * (hi - lo2))
    stray_hi = single_hi & (hi - hi2 > ratio * (hi2 - lo))
    stray = (at_lo & np.repeat(stray_lo, counts, axis=0)) | (at_hi & np.repeat(stray_hi, counts, axis=0))
    return stray.any(axis=1)


def warm_detector() -> None:
    """Compile (or load) the clustering kernel now: a node must not stall on its first cloud."""
    voxel_clusters(np.zeros((2, 3), dtype=np.float32), 0.3)


def find_candidates(points: np.ndarray, cfg: DetectorConfig) -> Candidates:
    """A frame's points (N, 3) in Sigma_T -> its target-like clusters. The input is not mutated."""
    pts = np.asarray(points, dtype=np.float32)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must be N x 3, got {pts.shape}")
    n = pts.shape[0]
    finite = np.isfinite(pts).all(axis=1)
    n_nonfinite = int(n - np.count_nonzero(finite))
    z = pts[:, 2]
    floor = cfg.ground_z_m + cfg.min_height_m
    # NaN rows fail every comparison (already counted); a float32 coordinate past ~1.8e19 m squares
    # to inf, which is beyond the range anyway: neither is worth a warning.
    with np.errstate(invalid="ignore", over="ignore"):
        keep = (
            finite
            & (z >= floor)
            & (z <= cfg.ground_z_m + cfg.max_height_m)
            & (pts[:, 0] * pts[:, 0] + pts[:, 1] * pts[:, 1] <= cfg.max_range_m**2)
        )
    band = pts[keep]
    empty = Candidates(
        np.zeros((0, 3)), np.zeros(0, dtype=int), np.zeros(0), n, n_nonfinite, band.shape[0], 0
    )
    if band.shape[0] == 0:
        return empty
    labels = voxel_clusters(band, cfg.cluster_eps_m)
    n_clusters = int(labels.max()) + 1
    # Only clusters of a target's size need their box: a canopy's thousands of points skip the sort.
    sizes = np.bincount(labels, minlength=n_clusters)
    small = (sizes >= cfg.min_points) & (sizes <= cfg.max_points)
    pick = small[labels]
    if not pick.any():
        return Candidates(
            np.zeros((0, 3)), np.zeros(0, dtype=int), np.zeros(0), n, n_nonfinite, band.shape[0], n_clusters
        )
    sub_lab = labels[pick]
    order = np.argsort(sub_lab, kind="stable")
    sorted_pts = band[pick][order].astype(np.float64)
    sorted_lab = sub_lab[order]
    starts = np.flatnonzero(np.r_[True, sorted_lab[1:] != sorted_lab[:-1]])
    counts = np.diff(np.r_[starts, sorted_lab.size])
    lo = np.minimum.reduceat(sorted_pts, starts, axis=0)
    hi = np.maximum.reduceat(sorted_pts, starts, axis=0)
    # The shape tests (extent, floor) take every return; the position leaves the strays out.
    extents = (hi - lo).max(axis=1)
    ok = (extents <= cfg.max_extent_m) & (lo[:, 2] >= floor + cfg.floor_margin_m)
    if not ok.any():
        return Candidates(
            np.zeros((0, 3)), np.zeros(0, dtype=int), np.zeros(0), n, n_nonfinite, band.shape[0], n_clusters
        )
    # Only the target-like clusters' returns, in the same order: their sums are the same
    rows = np.repeat(ok, counts)
    pts, lab, counts, lo, hi = sorted_pts[rows], sorted_lab[rows], counts[ok], lo[ok], hi[ok]
    starts = np.r_[0, np.cumsum(counts[:-1])]
    stray = stray_returns(pts, starts, lo, hi, cfg.stray_gap_p)
    kept, kept_starts, kept_counts = pts, starts, counts
    if stray.any():  # at most 4 of a tested cluster's >= STRAY_MIN_RETURNS: none empties
        kept, kept_lab = pts[~stray], lab[~stray]
        kept_starts = np.flatnonzero(np.r_[True, kept_lab[1:] != kept_lab[:-1]])
        kept_counts = np.diff(np.r_[kept_starts, kept_lab.size])
        lo = np.minimum.reduceat(kept, kept_starts, axis=0)
        hi = np.maximum.reduceat(kept, kept_starts, axis=0)
    centroids = np.add.reduceat(kept, kept_starts, axis=0) / kept_counts[:, None]
    centers = 0.5 * (0.5 * (lo + hi) + centroids)
    return Candidates(centers, counts, extents[ok], n, n_nonfinite, band.shape[0], n_clusters)
