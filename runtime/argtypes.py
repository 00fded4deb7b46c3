"""argparse types light enough for any process: this imports nothing of the runtime.

Why not beside runtime.cli's own types (`positive`, `output_dir`, ...): the router's process
(`python -m runtime.bus.router --realtime PRIO`) parses its priority without importing runtime.cli,
which pulls in rich and every command's imports.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable

__all__ = ["int_in_range"]


def int_in_range(lo: int, hi: int, what: str) -> Callable[[str], int]:
    """An argparse type: an integer within lo..hi, else one line naming the range and `what` the
    number is (`'0' must be within 1..99 (a SCHED_FIFO priority)`)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if not lo <= value <= hi:
            raise argparse.ArgumentTypeError(f"{text!r} must be within {lo}..{hi} ({what})")
        return value

    return parse
