"""Opening zenoh sessions from one explicit config plus explicit overrides.

A config is a JSON5 file (deploy/zenoh/*.json5) or a mapping (`loopback_config`). Before a
session opens, the effective config (after overrides) must:
- disable multicast scouting explicitly (`scouting.multicast.enabled: false`): zenoh's default
  is on, and these machines, like a vehicle network, get an explicit topology instead;
- name its mode (router, peer or client) rather than fall back to zenoh's default (peer);
- name its endpoints: a client its `connect` endpoints; a router or peer its `listen` endpoints
  (zenoh's default listens on every interface: tcp/[::]:7447 for a router).
Anything else is a ConfigError naming the source and the fix. A deployment that really wants
multicast discovery says so in code (`allow_multicast=True`), not only in a file. ZENOH_CONFIG and
other environment variables are never read.
"""

from __future__ import annotations

import ipaddress
import json
import socket
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

import zenoh

from runtime.errors import ConfigError, RuntimeErrorBase

__all__ = [
    "BusError",
    "Mode",
    "check_config",
    "config_value",
    "load_config",
    "loopback_config",
    "open_loaded",
    "open_session",
]

Mode = Literal["router", "peer", "client"]
MODES: tuple[str, ...] = ("router", "peer", "client")

# zenoh's own listen defaults (zenoh 1.x), i.e. what a router or peer binds when the config
# names no listen endpoints: every interface.
_IMPLICIT_LISTEN = {"router": ["tcp/[::]:7447"], "peer": ["tcp/[::]:0"]}


class BusError(RuntimeErrorBase):
    """The bus could not be reached or used (no router at the endpoints, session closed...)."""


ConfigSource = str | Path | Mapping[str, Any]


def loopback_config(
    mode: Mode,
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    *,
    lease_ms: int = 3000,
) -> dict[str, Any]:
    """A zenoh config (plain JSON data) for an explicit topology with multicast scouting off.

    The result can be passed to `open_session`, or written to a .json5 file for child processes.
    `lease_ms`: how long a silent peer (e.g. a SIGSTOPped process) stays connected; a killed
    process's TCP link closes at once whatever the lease.
    """
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    cfg: dict[str, Any] = {
        "mode": mode,
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"link": {"tx": {"lease": int(lease_ms), "keep_alive": 4}}},
    }
    if mode == "router":
        # A router waits `scouting.delay` (500 ms) at open to gather other routers' link state;
        # with multicast off and one router per vehicle there is nothing to gather.
        cfg["scouting"]["delay"] = 0
    if listen:
        cfg["listen"] = {"endpoints": list(listen)}
    elif mode == "peer":
        cfg["listen"] = {"endpoints": []}  # a peer that only connects: never zenoh's tcp/[::]:0
    if connect:
        cfg["connect"] = {
            "endpoints": list(connect),
            # A client waits up to this long at open for its router (the launcher starts the
            # router first; this covers the race), retrying every 100 ms at first.
            "timeout_ms": {"router": -1, "peer": -1, "client": 3000},
            "retry": {"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 2},
        }
    return cfg


def _endpoints(values: Sequence[str] | None, what: str) -> list[str] | None:
    if values is None:
        return None
    if isinstance(values, str) or not all(isinstance(v, str) and "/" in v for v in values):
        raise ConfigError(f"{what} endpoints must be a list of '<proto>/<address>' strings, got {values!r}")
    return list(values)


def config_value(cfg: zenoh.Config, key: str) -> Any:
    """The value at `key` ("a/b/c") of a loaded config as plain JSON data; None where unset."""
    try:
        return json.loads(cfg.get_json(key))
    except zenoh.ZError:
        return None


def load_config(
    config: ConfigSource,
    *,
    connect: Sequence[str] | None = None,
    listen: Sequence[str] | None = None,
    mode: Mode | None = None,
    allow_multicast: bool = False,
) -> zenoh.Config:
    """Parse a config file or mapping with zenoh's own parser, apply overrides, `check_config` it.

    Overrides replace (not extend) the file's endpoint lists.
    """
    if isinstance(config, Mapping):
        source = "<config mapping>"
        try:
            cfg = zenoh.Config.from_json5(json.dumps(config))
        except (zenoh.ZError, TypeError, ValueError) as exc:
            raise ConfigError(f"{source}: not a valid zenoh config: {exc}") from exc
    else:
        path = Path(config)
        source = str(path)
        if not path.is_file():
            raise ConfigError(f"{path}: no such file")
        try:
            cfg = zenoh.Config.from_file(path)
        except zenoh.ZError as exc:
            raise ConfigError(f"{path}: not a valid zenoh config: {exc}") from exc
    overrides: list[tuple[str, Any]] = []
    if mode is not None:
        if mode not in MODES:
            raise ConfigError(f"mode override must be one of {MODES}, got {mode!r}")
        overrides.append(("mode", mode))
    if (eps := _endpoints(connect, "connect")) is not None:
        overrides.append(("connect/endpoints", eps))
    if (eps := _endpoints(listen, "listen")) is not None:
        overrides.append(("listen/endpoints", eps))
    for key, value in overrides:
        try:
            cfg.insert_json5(key, json.dumps(value))
        except zenoh.ZError as exc:
            raise ConfigError(f"{source}: override {key}={value!r} refused by zenoh: {exc}") from exc
    check_config(cfg, source, allow_multicast=allow_multicast)
    return cfg


def check_config(cfg: zenoh.Config, source: str = "<config>", *, allow_multicast: bool = False) -> None:
    """Refuse a config without multicast scouting explicitly off, a mode, or explicit endpoints."""
    multicast = config_value(cfg, "scouting/multicast/enabled")
    if multicast is not False and not allow_multicast:
        state = "enabled" if multicast else "not set (zenoh's default: enabled)"
        raise ConfigError(
            f"{source}: multicast scouting is {state}; set scouting.multicast.enabled: false "
            "and name the endpoints (these machines allow loopback only; a vehicle gets an "
            "explicit topology)"
        )
    mode = config_value(cfg, "mode")
    if mode not in MODES:
        raise ConfigError(f"{source}: mode not set; set mode to one of {MODES} (zenoh's default is peer)")
    if mode == "client":
        if not config_value(cfg, "connect/endpoints"):
            raise ConfigError(f"{source}: a client needs connect.endpoints (e.g. tcp/127.0.0.1:7447)")
        return
    listen = config_value(cfg, "listen/endpoints")
    if isinstance(listen, dict):  # zenoh allows one list per mode
        listen = listen.get(mode)
    if listen is None or listen == _IMPLICIT_LISTEN[mode]:
        raise ConfigError(
            f"{source}: a {mode} needs explicit listen.endpoints (zenoh's default {_IMPLICIT_LISTEN[mode]} "
            "listens on every interface), e.g. tcp/127.0.0.1:7447"
        )
    if wild := [ep for ep in listen if _listens_everywhere(ep)]:
        raise ConfigError(
            f"{source}: listen endpoint(s) {wild} listen on every interface; name the interface's "
            "address (tcp/127.0.0.1:7447 on this machine, the vehicle network's address on a vehicle)"
        )


def _listens_everywhere(endpoint: object) -> bool:
    """A listen endpoint on a wildcard address (tcp/0.0.0.0:7447, tcp/[::]:0): every interface."""
    if not isinstance(endpoint, str) or "/" not in endpoint:
        return False
    address = endpoint.split("/", 1)[1].split("#", 1)[0].split("?", 1)[0]
    return unspecified_host(address.rsplit(":", 1)[0])


def unspecified_host(host: str) -> bool:
    """Whether a bind on `host` (brackets allowed) is a bind on every interface."""
    host = host.strip("[]")
    if host == "":
        return True
    try:  # every spelling of the unspecified address: "[::0]" and "[0:0:0:0:0:0:0:0]" bound every interface
        return ipaddress.ip_address(host).is_unspecified
    except ValueError:
        pass
    try:  # and the resolver's short IPv4 forms ("0": 0.0.0.0)
        return socket.inet_aton(host) == b"\0\0\0\0"
    except OSError:
        return False


def open_session(
    config: ConfigSource,
    *,
    connect: Sequence[str] | None = None,
    listen: Sequence[str] | None = None,
    mode: Mode | None = None,
    allow_multicast: bool = False,
) -> zenoh.Session:
    """Open a zenoh session (a context manager: `with open_session(...) as session:`).

    ConfigError for a bad or unsafe config; BusError when zenoh cannot open it (a client whose
    router is not reachable within its connect timeout, a listen port already taken).
    """
    cfg = load_config(config, connect=connect, listen=listen, mode=mode, allow_multicast=allow_multicast)
    return open_loaded(cfg, str(config) if not isinstance(config, Mapping) else "<config mapping>")


def open_loaded(
    cfg: zenoh.Config, source: str = "<config>", *, allow_multicast: bool = False
) -> zenoh.Session:
    """Open a config from `load_config` (checked again: it may have been changed since)."""
    check_config(cfg, source, allow_multicast=allow_multicast)
    try:
        return zenoh.open(cfg)
    except zenoh.ZError as exc:
        raise BusError(f"{source}: zenoh could not open the session: {exc}") from exc
