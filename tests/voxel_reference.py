"""Voxel clusterings to check the detector's kernel (runtime/perception/voxel_kernel.py) against.

- `pairwise_voxel_clusters`: every pair of occupied cells whose indices differ by at most 1 on each
  axis is an edge (all pairs compared: small clouds only), scipy labels the components;
- `searchsorted_voxel_clusters`: what runtime/perception/detector.py ran before the kernel
  (session 17): 13 binary searches of the sorted cell keys, one per forward neighbour, and scipy's
  connected_components. `python -m tests.bench_detector` times it beside the kernel.

Both number components in the order of their first cell (cells sorted by x, y, z), as the kernel
does: the tests compare labels exactly.
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components

from runtime.perception.detector import _BITS, _cell_keys

_FORWARD = np.array(
    [(dx, dy, dz) for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1) if (dx, dy, dz) > (0, 0, 0)],
    dtype=np.int64,
)
_FORWARD_KEYS = (_FORWARD[:, 0] << (2 * _BITS)) + (_FORWARD[:, 1] << _BITS) + _FORWARD[:, 2]


def pairwise_voxel_clusters(points: np.ndarray, eps: float) -> np.ndarray:
    if points.shape[0] == 0:
        return np.zeros(0, dtype=np.int64)
    cells, inverse = np.unique(np.floor(points / eps).astype(np.int64), axis=0, return_inverse=True)
    touch = np.abs(cells[:, None, :] - cells[None, :, :]).max(axis=2) <= 1
    return connected_components(csr_matrix(touch), directed=False)[1][inverse.ravel()]


def searchsorted_voxel_clusters(points: np.ndarray, eps: float) -> np.ndarray:
    if points.shape[0] == 0:
        return np.zeros(0, dtype=np.int64)
    uniq, inverse = np.unique(_cell_keys(np.floor(points / eps).astype(np.int64)), return_inverse=True)
    rows, cols = [], []
    for off in _FORWARD_KEYS:
        j = np.minimum(np.searchsorted(uniq, uniq + off), uniq.size - 1)
        hit = uniq[j] == uniq + off
        rows.append(np.nonzero(hit)[0])
        cols.append(j[hit])
    r, c = np.concatenate(rows), np.concatenate(cols)
    graph = csr_matrix((np.ones(r.size, dtype=np.int8), (r, c)), shape=(uniq.size, uniq.size))
    return connected_components(graph, directed=False)[1][inverse.ravel()]
