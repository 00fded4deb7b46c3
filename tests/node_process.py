"""A runtime node as a child process for integration tests, ended by its own pid whatever happens.

    with open_router(endpoint), node_process("tracker", deployment, endpoint):
        with open_session(NODE_CONFIG, connect=[endpoint]) as session:
            assert wait_alive(session, "ugv1", "tracker")
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from runtime.messages import health_key


@contextmanager
def node_process(name: str, config: Path, endpoint: str) -> Iterator[subprocess.Popen]:
    """`ugv node NAME --config CONFIG --connect ENDPOINT` in its own process group; on exit
    SIGTERM to the group, SIGKILL after 10 s."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "runtime.cli", "node", name, "--config", str(config), "--connect", endpoint],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
    )  # fmt: skip
    try:
        yield proc
    finally:
        os.killpg(proc.pid, signal.SIGTERM)  # its own process group
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def wait_alive(session: Any, vehicle_id: str, node: str, timeout_s: float = 30.0) -> bool:
    """True once the node's liveliness token is seen (it is up and subscribed), within timeout_s."""
    up = threading.Event()
    sub = session.liveliness().declare_subscriber(
        health_key(vehicle_id, node), lambda s: up.set(), history=True
    )
    try:
        return up.wait(timeout_s)
    finally:
        sub.undeclare()
