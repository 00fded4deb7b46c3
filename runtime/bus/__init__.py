"""The bus layer over zenoh-python: sessions from explicit configs, typed nodes, the router.

- `runtime.bus.session`: `open_session(config, connect=, listen=, mode=)`, `loopback_config(...)`;
  refuses any config whose multicast scouting is not explicitly off (ConfigError).
- `runtime.bus.node`: `Node` (liveliness token for its lifetime, typed publishers, validated
  subscriptions with drop accounting), `run_until_stopped` / `handle_stop_signals`.
- `runtime.bus.router`: `run_router(listen, stop_event)`, `python -m runtime.bus.router`.

Payload models and the key table are in `runtime.messages`. See docs/bus.md.
"""

from typing import Any

from runtime.bus.node import Node, Subscription, TypedPublisher, handle_stop_signals, run_until_stopped
from runtime.bus.session import (
    BusError,
    check_config,
    load_config,
    loopback_config,
    open_loaded,
    open_session,
)

__all__ = [
    "BusError",
    "Node",
    "Subscription",
    "TypedPublisher",
    "check_config",
    "handle_stop_signals",
    "load_config",
    "loopback_config",
    "open_loaded",
    "open_router",
    "open_session",
    "run_router",
    "run_until_stopped",
]


def __getattr__(name: str) -> Any:
    # The router module is imported on first use, not here: `python -m runtime.bus.router`
    # would otherwise find it already imported by this package and warn (runpy).
    if name in ("open_router", "run_router"):
        from runtime.bus import router

        return getattr(router, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
