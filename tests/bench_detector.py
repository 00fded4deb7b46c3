"""The detector's voxel clustering: the kernel beside the searchsorted code it replaced, same clouds.

    .venv/bin/python -m tests.bench_detector [repeats]

Clouds (float32, Sigma_T, all inside the default band and range): "band" is points spread
uniformly over the whole band (80 x 80 x 14 m), the worst case (nearly every point its own cell);
"surfaces" is walls and canopies (many points per cell), what a real sensor's band looks like.
Prints the median per call of the clustering alone (kernel, reference, ratio) and of the whole
`find_candidates` with the kernel.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable

import numpy as np

from runtime.perception.detector import DetectorConfig, find_candidates, voxel_clusters, warm_detector
from tests.voxel_reference import searchsorted_voxel_clusters


def band_cloud(rng: np.random.Generator, n: int) -> np.ndarray:
    return np.column_stack([rng.uniform(-28, 28, (n, 2)), rng.uniform(0.3, 14, n)]).astype(np.float32)


def surface_cloud(rng: np.random.Generator, n: int) -> np.ndarray:
    parts = []
    for _ in range(30):  # canopies: spheres of 1-4 m
        c, r = rng.uniform(-25, 25, 2), rng.uniform(1, 4)
        d = rng.normal(size=(n // 60, 3))
        d /= np.linalg.norm(d, axis=1)[:, None]
        parts.append(np.column_stack([c[0] + r * d[:, 0], c[1] + r * d[:, 1], 5 + r * d[:, 2]]))
    for _ in range(10):  # walls 5-30 m long, 0.3-6 m up
        a, p0, length = rng.uniform(0, 2 * np.pi), rng.uniform(-20, 20, 2), rng.uniform(5, 20)
        s, h = rng.uniform(0, length, n // 20), rng.uniform(0.3, 6, n // 20)
        parts.append(np.column_stack([p0[0] + s * np.cos(a), p0[1] + s * np.sin(a), h]))
    return np.vstack(parts).astype(np.float32)


def median_ms(fn: Callable[[np.ndarray], object], pts: np.ndarray, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn(pts)
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times))


def main(repeats: int = 7) -> None:
    warm_detector()
    cfg = DetectorConfig()
    rng = np.random.default_rng(17)
    print(
        f"{'cloud':<10} {'points':>8} {'cells':>8} {'kernel ms':>10} {'reference ms':>13} {'ratio':>6}"
        f" {'find_candidates ms':>19}"
    )
    for name, make in (("band", band_cloud), ("surfaces", surface_cloud)):
        for n in (40_000, 400_000):
            pts = make(rng, n)
            pts[:, 2] += cfg.ground_z_m  # heights above the ground
            np.testing.assert_array_equal(voxel_clusters(pts, 0.3), searchsorted_voxel_clusters(pts, 0.3))
            cells = np.unique(np.floor(pts / 0.3).astype(np.int64), axis=0).shape[0]
            k = median_ms(lambda p: voxel_clusters(p, 0.3), pts, repeats)
            r = median_ms(lambda p: searchsorted_voxel_clusters(p, 0.3), pts, repeats)
            f = median_ms(lambda p: find_candidates(p, cfg), pts, repeats)
            print(f"{name:<10} {pts.shape[0]:>8} {cells:>8} {k:>10.1f} {r:>13.1f} {r / k:>6.2f} {f:>19.1f}")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 7)
