"""Real-time scheduling for the hot path: SCHED_FIFO on every thread of this process, once it is up.

Why: the hot path's processes sleep between lidar frames, and on a loaded machine a woken process
waits for a core behind every other runnable one; a SCHED_FIFO one preempts them at once
(docs/latency.md). Why once up, not at exec: a node's start-up (imports, solver set-up) is seconds
of CPU, and under SCHED_FIFO that would take both cores from everything else on the machine.
So a node switches after its start-up, when its session is open (NodeContext.open_session), and
the router after it listens. On Linux the policy is per thread: every thread that exists is
switched (/proc/self/task), and threads created later inherit it from their creator.

The nodes are event-driven (they block between samples), so they cannot hog a core; the kernel's
RT throttling (sched_rt_runtime_us, 95 % by default) bounds a runaway anyway. Needs CAP_SYS_NICE
(or an RLIMIT_RTPRIO): without it nothing changes and the caller logs a warning.
"""

from __future__ import annotations

import logging
import os

from runtime.argtypes import int_in_range

log = logging.getLogger(__name__)

# SCHED_FIFO's priorities on Linux (sched_get_priority_min / max); `ugv node --realtime` checks
# against them at parsing, where a node that checked once up was a crash loop under the launcher.
MIN_PRIORITY, MAX_PRIORITY = 1, 99
_PRIORITY = int_in_range(MIN_PRIORITY, MAX_PRIORITY, "a SCHED_FIFO priority")


def parse_priority(text: str) -> int:
    """An argparse type for a `--realtime PRIO` option (`ugv node`, the router): a SCHED_FIFO
    priority, refused at parsing in one line (a process that checked once up crash-looped under
    the launcher)."""
    return _PRIORITY(text)


def make_realtime(priority: int, who: str = "process") -> bool:
    """Move every thread of this process to SCHED_FIFO at `priority`; False (and a warning) if refused."""
    if not MIN_PRIORITY <= priority <= MAX_PRIORITY:
        raise ValueError(f"realtime priority must be within {MIN_PRIORITY}..{MAX_PRIORITY}, got {priority!r}")
    if not hasattr(os, "sched_setscheduler"):
        log.warning("%s: no SCHED_FIFO on this platform: running under the default scheduler", who)
        return False
    param = os.sched_param(priority)
    try:
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        tids = [0]  # no /proc: this thread only
    try:
        for tid in tids:
            try:
                os.sched_setscheduler(tid, os.SCHED_FIFO, param)
            except ProcessLookupError:
                continue  # the thread ended meanwhile
    except PermissionError:
        log.warning("%s: SCHED_FIFO refused (needs CAP_SYS_NICE): running under the default scheduler", who)
        return False
    log.info("%s: SCHED_FIFO priority %d on %d threads", who, priority, len(tids))
    return True
