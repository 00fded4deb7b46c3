"""CPU idle states for the hot path: a PM QoS CPU latency request, held while the bridge runs.

Why (docs/latency.md, "CPU idle states"): the hot path is four processes that sleep ~100 ms
between lidar frames and then wake one another in turn (bridge, tracker, controller, CAN driver).
On these machines (a KVM guest whose cpuidle governor, haltpoll, halts the vCPU at once:
guest_halt_poll_ns = 0) an idle vCPU is a halted one, and the frame's code then runs cold: with
the idle CPUs polling instead, the paced zenoh hop is ~0.2 ms against ~0.4 ms and the pipeline's
p50 ~0.2-0.3 ms lower, in every stage (measured side by side, docs/latency.md). On a vehicle
computer, bare metal's deep C-states cost the same kind of exit (tens to hundreds of
microseconds) and flush the core's caches.

The kernel's own remedy is a CPU latency QoS request (the kernel's admin guide, pm/cpuidle:
"Power Management Quality of Service for CPUs"): while a process holds /dev/cpu_dma_latency open
with a value written to it, no CPU enters an idle state whose exit latency exceeds that value (0
leaves only polling); the request ends when the file is closed, so a crashed holder leaves
nothing behind. Real-time set-ups hold it for their whole life (cyclictest does; tuned's
latency-performance profile forbids the deep C-states the same way). Here the perception bridge,
the hot path's first process in every deployment, holds it. The price is idle power: with
`max_us = 0` an idle CPU polls (on bare metal a few microseconds keep the shallow C-states).

Held only around each frame (from its arrival at the bridge for 8 ms, and for 60 ms) it bought
nothing measurable: the wake-ups are cheap then, but the frame's code was already cold after the
sleep before it. So the request is held or not, with no window.

The device is root's (mode 600): on a vehicle a udev rule gives the service's group access
(docs/deploy.md). Without access the request is off and the node says so once, in its log.

The request constrains cpuidle, so it does nothing on a kernel without a cpuidle driver
(/sys/devices/system/cpu/cpuidle/current_driver reads "none": every idle CPU runs the
architecture's default idle, a plain halt on x86). It is held all the same, and the log says that
it holds nothing here (seen on 2026-12-18: these machines' kernel changed, docs/latency.md).
"""

from __future__ import annotations

import logging
import os
import struct
from collections.abc import Iterator
from contextlib import contextmanager

from pydantic import Field

from runtime.config import Frozen

log = logging.getLogger(__name__)

__all__ = ["CpuLatencyConfig", "CpuLatencyRequest", "cpuidle_driver", "held_request"]

# The kernel's "no constraint" value (PM_QOS_CPU_LATENCY_DEFAULT_VALUE, 2000 s in microseconds):
# what a request is worth until something is written to it, and what the device reads with none.
NO_CONSTRAINT_US = 2_000_000_000
CPUIDLE_DIR = "/sys/devices/system/cpu/cpuidle"


def cpuidle_driver(root: str | None = None) -> str | None:
    """The kernel's cpuidle driver ("none" when it has none), or None when that cannot be read."""
    try:
        with open(os.path.join(root or CPUIDLE_DIR, "current_driver")) as fh:
            return fh.read().strip() or None
    except OSError:
        return None


class CpuLatencyConfig(Frozen):
    hold: bool = Field(
        True,
        description="the perception bridge holds the CPU latency request for its whole life (idle CPUs then "
        "stay in shallow idle states: polling with max_us 0, at the cost of idle power); false: CPUs sleep",
    )
    max_us: int = Field(
        0,
        ge=0,
        le=100_000,
        description="the longest wake-up the CPUs may take while the request is held, microseconds: 0 leaves "
        "only polling (a VM guest like these machines); on bare metal a few microseconds keep the shallow "
        "C-states and forbid the deep ones",
    )
    device: str = Field("/dev/cpu_dma_latency", description="the kernel's CPU latency QoS device")


class CpuLatencyRequest:
    """The request on the device: `open()`, then `hold()` writes `max_us`; `close()` ends it.

    `open()` returns False (and logs why) when the device is missing or not writable: the request
    is then off and `hold()` does nothing. Never raises: a failed write is counted (`errors`), logged
    and closes the request.
    """

    def __init__(self, device: str, max_us: int) -> None:
        if not 0 <= max_us <= NO_CONSTRAINT_US:
            raise ValueError(f"max_us must be within 0..{NO_CONSTRAINT_US}, got {max_us}")
        self.device = device
        self.max_us = max_us
        self._fd: int | None = None
        self.held = False
        self.errors = 0

    @property
    def active(self) -> bool:
        return self._fd is not None

    def open(self) -> bool:
        try:
            # Write-only, never created: a missing device is a missing device, not a new file.
            self._fd = os.open(self.device, os.O_WRONLY | os.O_CLOEXEC)
        except OSError as exc:
            log.warning(
                "cpu latency request off: cannot open %s (%s): idle CPUs may sleep deeply between frames "
                "and the hot path's code then runs cold (docs/latency.md, docs/deploy.md)",
                self.device,
                exc.strerror or exc,
            )
            return False
        return True  # opened, not yet constraining: the kernel starts the request unconstrained

    def hold(self) -> None:
        if self._fd is None or self.held:
            return
        try:
            os.write(self._fd, struct.pack("=i", self.max_us))  # the binary form: one native s32
        except OSError as exc:
            self.errors += 1
            log.warning("cpu latency request off: writing %s failed (%s)", self.device, exc)
            self.close()
            return
        self.held = True

    def close(self) -> None:
        """Ends the request (the kernel drops it with the file)."""
        fd, self._fd = self._fd, None
        self.held = False
        if fd is not None:
            try:
                os.close(fd)
            except OSError as exc:
                log.debug("closing %s: %s", self.device, exc)


@contextmanager
def held_request(config: CpuLatencyConfig) -> Iterator[CpuLatencyRequest]:
    """The request held from entry to exit when `config.hold` (and the device opens); else inert."""
    request = CpuLatencyRequest(config.device, config.max_us)
    if config.hold and request.open():
        request.hold()
        if request.held:
            if cpuidle_driver() == "none":
                log.info(
                    "cpu latency request on %s held, but this kernel has no cpuidle driver: idle CPUs run "
                    "the default idle and the request constrains nothing here (docs/latency.md)",
                    config.device,
                )
            else:
                log.info(
                    "cpu latency request on %s: idle CPUs wake within %d us", config.device, config.max_us
                )
    try:
        yield request
    finally:
        request.close()
