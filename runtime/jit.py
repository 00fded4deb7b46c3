"""How the hot path's compiled kernels are built: one decorator, one set of choices.

The per-frame cores (the IMM step, ATP, the MPC's linearisation and condensed QP) run once per
lidar frame, after 50-100 ms of other code: in numpy each of their dozens of small-array calls
pays a cold interpreter and dispatch path (docs/latency.md). Compiled with numba they are a few
kilobytes of machine code.

- `cache=True`: compiled once per source version into `__pycache__` (or numba's user-wide cache
  when the package directory is read-only), so a node loads its kernels in milliseconds.
- `nogil=True`: zenoh's callback threads keep running while a kernel computes.
- `error_model="numpy"`: a division by zero gives inf/nan as the numpy code did, never an
  exception; the cores check finiteness where it matters.
- No fastmath: the kernels keep IEEE semantics (NaN checks stay meaningful, results reproducible).

`NUMBA_DISABLE_JIT=1` runs the same functions as plain Python (debugging, coverage).
Cores compile (or load) their kernels when constructed, never on the first frame: a node must
not stall seconds on its first detection.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TypeVar

from numba import njit

F = TypeVar("F", bound=Callable[..., object])


def kernel(fn: F) -> F:
    """Compile `fn` in nopython mode with the runtime's settings (see the module docstring)."""
    return njit(cache=True, nogil=True, error_model="numpy")(fn)  # type: ignore[no-any-return]
