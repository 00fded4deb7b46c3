"""The command lines' number types (argparse), light enough for any process: this imports nothing
of the runtime.

Why not in runtime.cli beside its other types (`output_dir`, `vehicle_id`, ...): the router's
process (`python -m runtime.bus.router --realtime PRIO`) parses its priority without importing
runtime.cli, which pulls in rich and every command's imports. One home for the three, so that a
number is refused alike everywhere ("'x' is not an integer").
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable

__all__ = ["int_in_range", "non_negative", "positive"]


def int_in_range(lo: int, hi: int, what: str) -> Callable[[str], int]:
    """An argparse type: an integer within lo..hi, else one line naming the range and `what` the
    number is (`'0' must be within 1..99 (a SCHED_FIFO priority)`)."""

    def parse(text: str) -> int:
        value = int(_number(int, text))
        if not lo <= value <= hi:
            raise argparse.ArgumentTypeError(f"{text!r} must be within {lo}..{hi} ({what})")
        return value

    return parse


def _number(kind: type[int] | type[float], text: str) -> int | float:
    try:
        return kind(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{text!r} is not {'an integer' if kind is int else 'a number'}"
        ) from None


def positive(kind: type[int] | type[float]) -> Callable[[str], int | float]:
    """An argparse type: a finite number above 0 (a rate of 0 divided by zero after the bench had
    started, a count of -5 reported -5 payloads sent and passed, 0 seeds failed in the pool)."""

    def parse(text: str) -> int | float:
        value = _number(kind, text)
        if not (math.isfinite(value) and value > 0):
            raise argparse.ArgumentTypeError(f"{text!r} must be a finite number above 0")
        return value

    return parse


def non_negative(kind: type[int] | type[float]) -> Callable[[str], int | float]:
    """An argparse type: a finite number of 0 or more (a seed of -1: numpy refused it in the world
    node, and the demo said only that the bench did not start)."""

    def parse(text: str) -> int | float:
        value = _number(kind, text)
        if not (math.isfinite(value) and value >= 0):
            raise argparse.ArgumentTypeError(f"{text!r} must be a finite number of 0 or more")
        return value

    return parse
