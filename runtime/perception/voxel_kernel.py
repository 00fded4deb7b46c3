"""The compiled step of the detector's voxel clustering (runtime.perception.detector): occupied
cells -> connected components of their 26-neighbourhood.

The cells come as sorted unique int64 keys whose z is the low field, so a cell's three neighbours
in the column (dx, dy) ahead are the consecutive keys base, base + 1, base + 2 (base = key plus
the column's offset at dz = -1). One merge walk per column finds all three: four walks (and the
z neighbour, the next key) cover the 13 forward neighbours. In numpy the same look-ups were 13
binary searches of every cell plus a sparse graph for scipy's connected_components: most of a
400 000-point frame's time (docs/perception.md, "Detector").
"""

from __future__ import annotations

import numpy as np

from runtime.jit import kernel


@kernel
def _root(parent: np.ndarray, i: int) -> int:
    while parent[i] != i:
        parent[i] = parent[parent[i]]  # path halving: later finds take fewer steps
        i = parent[i]
    return i


@kernel
def _join(parent: np.ndarray, a: int, b: int) -> None:
    ra = _root(parent, a)
    rb = _root(parent, b)
    # The smaller index is the root: a component's root is its first cell, so the labels below
    # number components in the order of their first cell, as scipy's connected_components did.
    if ra < rb:
        parent[rb] = ra
    elif rb < ra:
        parent[ra] = rb


@kernel
def cell_labels(keys: np.ndarray, column_offsets: np.ndarray) -> np.ndarray:
    """Labels (U,) 0..K-1 of sorted unique cell keys; `column_offsets`: the forward columns' key
    offsets at dz = -1. Touching cells share a label; labels follow the order of first cells."""
    u = keys.size
    parent = np.arange(u)
    for i in range(u - 1):
        if keys[i + 1] == keys[i] + 1:
            _join(parent, i, i + 1)
    for k in range(column_offsets.size):
        offset = column_offsets[k]
        j = 0
        for i in range(u):
            lo = keys[i] + offset
            while j < u and keys[j] < lo:
                j += 1
            if j == u:
                break  # the bases only grow with i: no later cell has a neighbour in this column
            m = j
            while m < u and keys[m] <= lo + 2:
                _join(parent, i, m)
                m += 1
    labels = np.empty(u, dtype=np.int64)
    label_of_root = np.full(u, -1, dtype=np.int64)
    n = 0
    for i in range(u):
        r = _root(parent, i)
        if label_of_root[r] < 0:
            label_of_root[r] = n
            n += 1
        labels[i] = label_of_root[r]
    return labels
