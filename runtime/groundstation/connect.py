"""The ground station's zenoh session: one config file, explicit overrides, reopened until it opens.

`deploy/zenoh/groundstation.json5` by default (TLS to the vehicle's router, user `groundstation`);
`--connect` replaces its endpoint, `--credentials` adds the user/password (runtime.bus.auth),
`--tls-ca` the CA. For the virtual bench's loopback router without auth, pass
`--zenoh deploy/zenoh/client.json5 --connect @runs/demo/endpoint.txt` (`ugv demo` writes its
router's endpoint there).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import zenoh

from runtime.bus.auth import apply_auth
from runtime.bus.session import BusError, load_config, open_loaded

__all__ = ["DEFAULT_CONFIG", "GroundLink", "open_with_retry"]

log = logging.getLogger(__name__)

DEFAULT_CONFIG = Path(__file__).resolve().parents[2] / "deploy" / "zenoh" / "groundstation.json5"


@dataclass(frozen=True)
class GroundLink:
    """How the ground station reaches a router (the CLI's connection flags, as values)."""

    config: Path = DEFAULT_CONFIG
    connect: tuple[str, ...] = ()
    credentials: Path | None = None
    tls_ca: Path | None = None

    def load(self) -> zenoh.Config:
        cfg = load_config(self.config, connect=list(self.connect) or None)
        return apply_auth(cfg, credentials=self.credentials, tls_root_ca=self.tls_ca, source=str(self.config))

    def open(self) -> zenoh.Session:
        """One attempt (the config's connect timeout); BusError when no router answers."""
        return open_loaded(self.load(), str(self.config))


def open_with_retry(
    link: GroundLink,
    stop: threading.Event,
    *,
    deadline_s: float | None = None,
    on_wait: Callable[[str], None] | None = None,
    retry_s: float = 1.0,
) -> zenoh.Session | None:
    """Open, retrying every `retry_s` until it opens, `stop` is set or `deadline_s` passes (None).

    A zenoh client fails to open when its router is not there; once open it reconnects by itself.
    So the monitor waits here for a vehicle that is not up yet, and zenoh handles one that goes.
    Configuration errors are not retried (ConfigError propagates).
    """
    link.load()  # fail fast on a bad file or credentials, before any waiting
    end = None if deadline_s is None else time.monotonic() + deadline_s
    while not stop.is_set():
        try:
            return link.open()
        except BusError as exc:
            log.info("no router yet: %s", exc)
            if on_wait is not None:
                on_wait(str(exc))
        if end is not None and time.monotonic() >= end:
            return None
        stop.wait(retry_s)
    return None
