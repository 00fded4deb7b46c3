"""How the hot path's compiled kernels are built: one decorator, one set of choices, one cache.

The per-frame cores (the IMM step, ATP, the MPC's linearisation and condensed QP) run once per
lidar frame, after 50-100 ms of other code: in numpy each of their dozens of small-array calls
pays a cold interpreter and dispatch path (docs/latency.md). Compiled with numba they are a few
kilobytes of machine code.

- `cache=True`: compiled once, then loaded in milliseconds by every process.
- `nogil=True`: zenoh's callback threads keep running while a kernel computes.
- `error_model="numpy"`: a division by zero gives inf/nan as the numpy code did, never an
  exception; the cores check finiteness where it matters.
- No fastmath: the kernels keep IEEE semantics (NaN checks stay meaningful, results reproducible).

The cache: numba invalidates a cached kernel when its own source file changes, but not when a
kernel it calls (in another file) does, so after an update a caller could keep running the old
callee's code. Hence every kernel lives in a module named `*_kernel.py` (checked by `kernel`),
and the cache directory is named by a hash of all of them and of this file: any change to any
kernel starts a fresh cache. It sits under `$NUMBA_CACHE_DIR` if set, else
`$XDG_CACHE_HOME/ugv-runtime/numba` (default `~/.cache/...`; a temporary directory when that cannot
be created); `ugv compile` fills it and removes the directories of older versions.

`NUMBA_DISABLE_JIT=1` runs the same functions as plain Python (debugging, coverage), with
Python's error model: a division by zero or a log of a negative raises where the kernels give
inf/nan (the equality tests pass so; the tests of compiled behaviour and of the kernels' error
codes do not apply).
Cores compile (or load) their kernels when constructed, never on the first frame: a node must
not stall seconds on its first detection.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

import numba
from numba import njit

F = TypeVar("F", bound=Callable[..., object])

_PACKAGE = Path(__file__).resolve().parent


def kernel_sources() -> list[Path]:
    """This file and every kernel module of the package, in a stable order."""
    return [Path(__file__).resolve(), *sorted(_PACKAGE.rglob("*_kernel.py"))]


def _sources_hash() -> str:
    h = hashlib.sha256()
    for path in kernel_sources():
        h.update(str(path.relative_to(_PACKAGE)).encode())
        h.update(path.read_bytes())
    return h.hexdigest()[:16]


def cache_root() -> Path:
    """The directory that holds one cache directory per version of the kernels."""
    if os.environ.get("NUMBA_CACHE_DIR"):
        return Path(os.environ["NUMBA_CACHE_DIR"])
    xdg = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(xdg) / "ugv-runtime" / "numba"


def _writable(path: Path) -> Path:
    """`path`, or the same version's directory under the system's temporary directory when `path`
    cannot be created (a service user without a home): numba's own fallback, `__pycache__` beside
    the sources, would lose the version naming above."""
    try:
        path.mkdir(parents=True, exist_ok=True)
        return path
    except OSError:
        fallback = Path(tempfile.gettempdir()) / f"ugv-runtime-numba-{os.getuid()}" / path.name
        fallback.mkdir(parents=True, exist_ok=True)
        return fallback


CACHE_DIR = _writable(cache_root() / _sources_hash())
# Read by numba when each kernel is decorated (its cache locator), so set before any kernel module
# is imported: they all import this module first.
numba.config.CACHE_DIR = str(CACHE_DIR)


def prune_old_caches() -> list[Path]:
    """Remove the cache directories of other kernel versions; returns what was removed."""
    removed = []
    root = CACHE_DIR.parent
    if root.is_dir():
        for old in root.iterdir():
            if old.is_dir() and old != CACHE_DIR and len(old.name) == len(CACHE_DIR.name):
                shutil.rmtree(old, ignore_errors=True)
                removed.append(old)
    return removed


def kernel(fn: F) -> F:
    """Compile `fn` in nopython mode with the runtime's settings (see the module docstring)."""
    if not fn.__module__.endswith("_kernel"):
        raise TypeError(
            f"{fn.__module__}.{fn.__name__}: a kernel lives in a *_kernel.py module (their sources"
            " name the cache directory)"
        )
    return njit(cache=True, nogil=True, error_model="numpy")(fn)  # type: ignore[no-any-return]
