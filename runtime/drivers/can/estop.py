"""The e-stop at the CAN driver: its copy of the ECU's latch, and which operator requests it acts on.

Pure (explicit float times, no I/O); the CAN driver node (runtime/nodes/can_driver.py) owns the bus
and the subscriptions. The protocol, for the vehicle's real ECU too, is in docs/can.md ("The e-stop").

The latch lives in the ECU: an Estop frame latches it, and only a Release frame (the DBC's
EstopRelease) at rest releases it; Standby and Auto frames never do. The driver keeps a copy
(:class:`EstopLatch`) so that every frame it sends while engaged is an Estop, whoever asked for
what: the controller's Auto and Standby commands and its own watchdog and stop frames alike. An
ECU that lost its latch (a reboot) is latched again by the next frame, and a driver that restarts
while the ECU is latched takes the latch over from the ECU's status (``FaultEstop``), so neither
restart releases it. Only an operator's release (:class:`RequestGate` admits it) turns the
frames into Release, until the ECU's status shows the latch gone or the release lapses
(``RELEASE_WINDOW_S``: the ECU refused it, the vehicle still moving).

Engaging is everyone's (an operator on ``operator/estop``, the controller's ``estop`` mode, the
ECU's own latch); releasing is the operator's alone.
"""

from __future__ import annotations

import math
from enum import StrEnum

from runtime.drivers.can.codec import Mode

# How long the driver sends Release frames for one release request before it takes the ECU's word
# that the latch holds (a status frame every 20 ms, the vehicle braked to rest within ~0.5 s from
# 2.5 m/s: docs/reliability.md); the operator's tool repeats the request until it sees the latch go.
RELEASE_WINDOW_S = 1.0
# A release older than this is not acted on: a recording replayed (`ugv replay` keeps the stamps),
# a request held up in a queue. Generous for a ground station's clock against the vehicle's.
RELEASE_MAX_AGE_S = 2.0
# A release stamped further ahead than this (the bus's StampGuard's default) is not acted on.
RELEASE_MAX_FUTURE_S = 0.25


class EstopState(StrEnum):
    """The driver's copy of the latch (the values are the CAN driver's stats and log words)."""

    CLEAR = "clear"  # frames carry the mode asked for
    ENGAGED = "engaged"  # every frame is an Estop
    RELEASING = "releasing"  # every frame is a Release, until the ECU confirms or the window ends


class EstopChange(StrEnum):
    """What a call to :class:`EstopLatch` changed, for the node to log (None: nothing)."""

    ENGAGED = "engaged"  # by a request (operator, controller)
    ADOPTED = "adopted"  # from the ECU's status: latched by someone else, or before a restart
    RELEASING = "releasing"  # an operator's release: Release frames from now on
    RELEASED = "released"  # the ECU's status shows the latch gone
    LAPSED = "lapsed"  # the release window passed with the ECU still latched: engaged again


class EstopLatch:
    """The CAN driver's copy of the ECU's e-stop latch (see the module docstring).

    Not thread-safe: the driver calls it under its send lock, so that the mode it reads is the mode
    of the frame that leaves.
    """

    def __init__(self, release_window_s: float = RELEASE_WINDOW_S) -> None:
        if not (math.isfinite(release_window_s) and release_window_s > 0):
            raise ValueError(f"release_window_s must be a positive number, got {release_window_s!r}")
        self.release_window_s = release_window_s
        self.state = EstopState.CLEAR
        self.engaged_by: str | None = None  # who engaged it last (for the log and the stats)
        self._release_t = -math.inf  # when the release under way was asked for

    def engage(self, source: str) -> EstopChange | None:
        """An e-stop request (operator, controller): engaged from now on, a release under way
        abandoned (a later engage wins)."""
        self.engaged_by = source
        if self.state is EstopState.ENGAGED:
            return None
        self.state = EstopState.ENGAGED
        return EstopChange.ENGAGED

    def request_release(self, now: float) -> EstopChange | None:
        """An operator's release (admitted by :class:`RequestGate`): Release frames for
        `release_window_s` from now. Nothing while clear: a Release is a Standby to an ECU that is
        not latched, and would stop a driving vehicle for a frame. A driver just restarted is
        clear until it hears the ECU (its first status frame, 20 ms); the operator's tool repeats
        its request until the ECU's status shows the latch gone, and the next one releases it."""
        if self.state is EstopState.CLEAR:
            return None
        was = self.state
        self.state, self._release_t = EstopState.RELEASING, now
        return None if was is EstopState.RELEASING else EstopChange.RELEASING

    def observe(self, ecu_latched: bool, now: float) -> EstopChange | None:
        """One status frame from the ECU: whether its FaultEstop is set."""
        lapsed = self.tick(now)
        if self.state is EstopState.CLEAR and ecu_latched:
            self.state, self.engaged_by = EstopState.ENGAGED, "ecu"
            return EstopChange.ADOPTED
        if self.state is EstopState.RELEASING and not ecu_latched:
            self.state = EstopState.CLEAR
            return EstopChange.RELEASED
        # Engaged and the ECU not latched: it rebooted, or has not had the Estop yet; the next
        # frame latches it. Releasing and latched: status frames sent before the release took.
        return lapsed

    def tick(self, now: float) -> EstopChange | None:
        """Time passes: a release whose window is over lapses (engaged again)."""
        if self.state is EstopState.RELEASING and now - self._release_t > self.release_window_s:
            self.state = EstopState.ENGAGED
            return EstopChange.LAPSED
        return None

    def frame_mode(self, requested: Mode) -> Mode:
        """The mode of the frame that goes out in place of `requested` (call `tick` first)."""
        if self.state is EstopState.ENGAGED:
            return Mode.ESTOP
        if self.state is EstopState.RELEASING:
            return Mode.RELEASE
        return requested


class RequestGate:
    """Which operator e-stop requests the driver acts on: the rules of the ``operator/estop`` key.

    An engage is always acted on, whatever its stamp: a late one, one from a clock behind ours, one
    behind another operator's. Stopping is never wrong, so no stamp order applies to it, and no
    other publisher's stamps can drop it (the reason the operator has a key of its own: on
    ``control/command`` one stamp guard serves every publisher). A release is acted on only when it
    is fresh (at most ``max_age_s`` old, ``max_future_s`` ahead) and newer than every engage
    admitted so far: an operator's release never undoes an engage it did not see (another
    operator's, stamped after it). A future engage counts as made at ``now + max_future_s`` for
    that comparison, so one stamped years ahead cannot block every release.
    """

    def __init__(
        self, max_age_s: float = RELEASE_MAX_AGE_S, max_future_s: float = RELEASE_MAX_FUTURE_S
    ) -> None:
        self.max_age_s = max_age_s
        self.max_future_s = max_future_s
        self.last_engage = -math.inf  # stamp of the newest engage admitted (capped as above)

    def admit(self, action: str, stamp: float, now: float) -> str | None:
        """None to act on the request, else the reason it is dropped (runtime.messages.REASONS)."""
        if action == "engage":
            self.last_engage = max(self.last_engage, min(stamp, now + self.max_future_s))
            return None
        if stamp > now + self.max_future_s:
            return "future"
        if now - stamp > self.max_age_s:
            return "stale"
        if stamp <= self.last_engage:
            return "out_of_order"
        return None
