"""Expected key rates and the sliding-window rate meter (pure: explicit times, no I/O).

One source of truth for expected rates: the key table (`runtime.messages.KEYS` / `AUX_KEYS`,
`rate_hz`), where a deployment that sets a publisher's rate overrides its key's entry (the
world's pose rate, the ECU's status frame rate, the drone emulator's MAVLink rate, the ECU's
state rate), so the monitor judges each key against the rate the deployment asked for.
"""

from __future__ import annotations

from collections import deque
from typing import Any

from runtime.messages import AUX_KEYS, KEYS

__all__ = ["RateMeter", "expected_rates", "within"]


def expected_rates(deployment: Any | None = None) -> dict[str, float]:
    """{short key: expected Hz}: the key table's nominal rates, then the deployment's settings. An
    event key (rate 0: operator/estop) has none: a rate judged against 0 would read as a fault."""
    rates = {short: spec.rate_hz for short, spec in {**KEYS, **AUX_KEYS}.items() if spec.rate_hz > 0}
    if deployment is not None:
        rates["vehicle/pose"] = float(deployment.control.pose_rate_hz)
        rates["vehicle/status"] = float(deployment.can.status_rate_hz)
        rates["target/truth"] = float(deployment.mavlink.rate_hz)
        rates["sim/vehicle_truth"] = float(deployment.sim.state_rate_hz)
    return rates


def within(rate_hz: float, expected_hz: float, tolerance: float = 0.10) -> bool:
    """True when `rate_hz` is within `tolerance` (relative) of `expected_hz`."""
    return expected_hz > 0 and abs(rate_hz - expected_hz) <= tolerance * expected_hz


class RateMeter:
    """Arrival rate of one key over the last `window_s` seconds.

    While the key is flowing, the rate is (n - 1) / (last - first) over the arrivals in the window
    (no edge bias from where the window starts). Once the newest arrival is older than
    `stale_factor` times the mean interval (and at least `min_stale_s`), the key has stopped: the
    rate becomes n / window_s, which falls to 0 as the window empties. That is what makes a dead
    publisher visible at once instead of after a whole window.
    """

    def __init__(self, window_s: float = 5.0, *, stale_factor: float = 3.0, min_stale_s: float = 0.5) -> None:
        if window_s <= 0:
            raise ValueError(f"window_s must be positive, got {window_s}")
        self.window_s = window_s
        self.stale_factor = stale_factor
        self.min_stale_s = min_stale_s
        self._t: deque[float] = deque()
        self.count = 0  # every arrival since the start
        self.last: float | None = None

    def add(self, t: float) -> None:
        self._t.append(t)
        self.count += 1
        self.last = t if self.last is None else max(self.last, t)

    def _trim(self, now: float) -> None:
        while self._t and self._t[0] < now - self.window_s:
            self._t.popleft()

    def rate(self, now: float) -> float:
        self._trim(now)
        n = len(self._t)
        if n == 0:
            return 0.0
        span = self._t[-1] - self._t[0]
        if n >= 2 and span > 0:
            interval = span / (n - 1)
            if now - self._t[-1] <= max(self.min_stale_s, self.stale_factor * interval):
                return (n - 1) / span
        return n / self.window_s

    def age(self, now: float) -> float | None:
        return None if self.last is None else max(0.0, now - self.last)
