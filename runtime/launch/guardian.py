"""The launcher's guardian: stops the launch's process groups once the launcher is gone, however it died.

Run by the supervisor (runtime/launch/supervisor.py) as `python -I guardian.py <grace_s>` in a
session of its own, its stdin a pipe from the launcher: lines `+<pgid>` (a child started, in its
own group) and `-<pgid>` (that group is gone). The pipe closes when the launcher exits, a SIGKILL
included: then every group still listed gets SIGTERM, and SIGKILL after `grace_s` (the longest
stop timeout). PR_SET_PDEATHSIG reaches the launcher's direct children only; this reaches what they
spawned. Only the standard library: it starts in milliseconds and needs nothing of the launch.
"""

from __future__ import annotations

import os
import signal
import sys
import time


def _alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except OSError:
        return False
    return True


def main(grace_s: float) -> None:
    groups: set[int] = set()
    for line in sys.stdin:  # until EOF: the launcher is gone
        (groups.add if line[0] == "+" else groups.discard)(int(line[1:]))
    for sig, wait_s in ((signal.SIGTERM, grace_s), (signal.SIGKILL, 0.0)):
        for pgid in list(groups):
            try:
                os.killpg(pgid, sig)
            except OSError:  # empty already
                groups.discard(pgid)
        deadline = time.monotonic() + wait_s
        while groups and time.monotonic() < deadline:
            time.sleep(0.05)
            groups = {g for g in groups if _alive(g)}


if __name__ == "__main__":
    main(float(sys.argv[1]))
