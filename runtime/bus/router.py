"""The embedded zenoh router: a zenoh-python session in router mode (no separate zenohd).

    python -m runtime.bus.router --listen tcp/127.0.0.1:7447 [--config deploy/zenoh/router.json5]

Without --config the router is `loopback_config("router", listen=[...])`; with one (e.g. the
vehicle's, with access control), --listen (repeatable) replaces the file's listen endpoints, and
without --listen the file's own endpoints stand (deploy/zenoh/vehicle-router.json5 listens on
loopback for the nodes and on TLS for the ground station). Either way multicast scouting must be
off (runtime.bus.session refuses the config otherwise).
"""

from __future__ import annotations

import argparse
import logging
import sys
import threading
from collections.abc import Mapping, Sequence

import zenoh

from runtime.bus.node import handle_stop_signals
from runtime.bus.session import (
    BusError,
    ConfigSource,
    config_value,
    load_config,
    loopback_config,
    open_loaded,
    open_session,
)
from runtime.errors import ConfigError
from runtime.launch.priority import parse_priority

__all__ = ["DEFAULT_LISTEN", "main", "open_router", "run_router"]

log = logging.getLogger(__name__)

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"


def _listen_list(listen: str | Sequence[str] | None) -> list[str] | None:
    return None if listen is None else [listen] if isinstance(listen, str) else list(listen)


def open_router(
    listen_endpoint: str | Sequence[str] | None = DEFAULT_LISTEN, *, config: ConfigSource | None = None
) -> zenoh.Session:
    """Open (and return) a router session listening on `listen_endpoint` (one or several).

    A config file must itself be a router's: turning a node's file into a router by override
    would keep its connect endpoints and make a second router that dials the first. With a
    config, `listen_endpoint=None` keeps the file's listen endpoints.
    """
    listen = _listen_list(listen_endpoint)
    if config is None:
        return open_session(loopback_config("router", listen=listen or [DEFAULT_LISTEN]))
    source = str(config) if not isinstance(config, Mapping) else "<config mapping>"
    cfg = load_config(config, listen=listen)
    mode = config_value(cfg, "mode")
    if mode != "router":
        raise ConfigError(f"{source}: not a router config (mode {mode!r}); see deploy/zenoh/router.json5")
    return open_loaded(cfg, source)


def run_router(
    listen_endpoint: str | Sequence[str] | None,
    stop_event: threading.Event,
    *,
    config: ConfigSource | None = None,
    ready: threading.Event | None = None,
    realtime_priority: int | None = None,
) -> None:
    """Route until `stop_event` is set. `ready` is set once the router listens.

    realtime_priority: SCHED_FIFO for this process once it listens (runtime/launch/priority.py).
    """
    with open_router(listen_endpoint, config=config) as session:
        log.info("zenoh router %s listening on %s", session.zid(), listen_endpoint)
        if realtime_priority is not None:
            from runtime.launch.priority import make_realtime

            make_realtime(realtime_priority, "router")
        if ready is not None:
            ready.set()
        stop_event.wait()
    log.info("zenoh router stopped")


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m runtime.bus.router", description="embedded zenoh router")
    parser.add_argument(
        "--listen",
        action="append",
        help=f"endpoint, repeatable (default: the config's endpoints, or {DEFAULT_LISTEN} without --config)",
    )
    parser.add_argument("--config", default=None, help="zenoh JSON5 config (default: loopback only)")
    parser.add_argument("--log-level", default="INFO")
    parser.add_argument(
        "--realtime",
        type=parse_priority,
        default=None,
        metavar="PRIO",
        help="SCHED_FIFO at PRIO once listening",
    )
    args = parser.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    stop = threading.Event()
    try:
        with handle_stop_signals(stop):
            listen = args.listen or (None if args.config else [DEFAULT_LISTEN])
            run_router(listen, stop, config=args.config, realtime_priority=args.realtime)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except BusError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
