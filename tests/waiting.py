"""Waiting in tests: a deadline on the condition itself, never a fixed sleep."""

from __future__ import annotations

import time
from collections.abc import Callable


def wait_for(cond: Callable[[], object], timeout: float = 5.0, poll_s: float = 0.005) -> bool:
    """True as soon as `cond()` is truthy; False if it is not within `timeout` seconds."""
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            return False
        time.sleep(poll_s)
    return True
