"""Open a python-can bus from a typed config: the only place where the vehicle and the bench differ.

A real vehicle::

    interface = "socketcan"
    channel = "can0"        # bitrate is set by `ip link`, not here (docs/can.md)

The virtual bench (the simulated bus, runtime/drivers/can/simbus.py)::

    interface = "socketcand"
    channel = "vcan0"
    options = { host = "127.0.0.1", port = 29536, tcp_tune = true }

In-process tests: ``interface = "virtual"`` with any channel name.

Everything above the bus (codec, driver, ECU) is the same code for all three.
"""

from __future__ import annotations

import errno
import socket
import time
from pathlib import Path
from typing import Any

import can
from pydantic import Field, field_validator, model_validator

from runtime.config import Frozen
from runtime.drivers.can.netif import (
    BUS_OFF,
    SYS_CLASS_NET,
    SysfsMissing,
    bus_off_fix,
    is_interface_name,
    read_net_interface,
)
from runtime.errors import DriverError

# Options a backend cannot open without; checked up front so a bad file names the missing key
# instead of failing with a TypeError deep inside python-can.
_REQUIRED_OPTIONS: dict[str, tuple[str, ...]] = {"socketcand": ("host", "port")}


class CanFilter(Frozen):
    """One python-can acceptance filter: a frame passes when ``id & can_mask == can_id & can_mask``."""

    can_id: int = Field(ge=0, le=0x1FFFFFFF, description="id to match")
    can_mask: int = Field(0x7FF, ge=0, le=0x1FFFFFFF, description="bits of the id that must match")
    extended: bool = Field(False, description="match 29-bit ids instead of 11-bit ones")


class BusConfig(Frozen):
    """Which python-can backend to open, and how."""

    interface: str = Field(description="python-can interface name: socketcan, socketcand, virtual, ...")
    channel: str = Field(
        description="can0 / vcan0 (socketcan), the served bus name (socketcand), any (virtual)"
    )
    bitrate: int | None = Field(
        None, gt=0, description="bit/s, for backends that set it; socketcan's comes from `ip link`"
    )
    receive_own_messages: bool = Field(False, description="see our own frames (off: like a real node)")
    can_filters: tuple[CanFilter, ...] = Field((), description="acceptance filters; none: receive every id")
    options: dict[str, str | int | float | bool] = Field(
        default_factory=dict, description="backend-specific keyword arguments passed to can.Bus"
    )
    connect_timeout_s: float = Field(
        5.0,
        gt=0,
        le=60,
        description="how long to wait for a network backend's server to accept, or a SocketCAN interface"
        " to be there and up",
    )

    @field_validator("interface")
    @classmethod
    def _known_interface(cls, name: str) -> str:
        if name not in can.VALID_INTERFACES:
            raise ValueError(
                f"unknown CAN interface {name!r}; known: {', '.join(sorted(can.VALID_INTERFACES))}"
            )
        return name

    @model_validator(mode="after")
    def _required_options(self) -> BusConfig:
        missing = [k for k in _REQUIRED_OPTIONS.get(self.interface, ()) if k not in self.options]
        if missing:
            raise ValueError(f"interface {self.interface!r} needs options {missing}")
        return self

    def bus_kwargs(self) -> dict[str, Any]:
        """The keyword arguments for ``can.Bus``."""
        kwargs: dict[str, Any] = {
            "interface": self.interface,
            "channel": self.channel,
            "receive_own_messages": self.receive_own_messages,
            **self.options,
        }
        if self.bitrate is not None:
            kwargs["bitrate"] = self.bitrate
        if self.can_filters:
            kwargs["can_filters"] = [f.model_dump() for f in self.can_filters]
        return kwargs


def sim_bus_config(port: int, host: str = "127.0.0.1", channel: str = "vcan0") -> BusConfig:
    """The config of the simulated bus served by ``python -m runtime.drivers.can.simbus --port P``."""
    return BusConfig(
        interface="socketcand", channel=channel, options={"host": host, "port": port, "tcp_tune": True}
    )


def _wait_for_server(host: str, port: int, timeout_s: float) -> None:
    # python-can's socketcand client retries connect() in a tight loop for 10 s, logging a warning
    # each time, when nothing listens. Probe first so that a missing server is one clear error.
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            with socket.create_connection((host, port), timeout=min(1.0, timeout_s)):
                return
        except OSError as exc:
            if time.monotonic() >= deadline:
                raise DriverError(
                    f"no CAN server accepts on {host}:{port} after {timeout_s:g} s: {exc}"
                ) from exc
            time.sleep(0.05)


def has_af_can() -> bool:
    """Whether this kernel opens SocketCAN sockets. Python defines AF_CAN wherever its headers did,
    also on a kernel without CAN support (the virtual bench's machines: EAFNOSUPPORT), so a socket
    is opened to ask (it binds nothing; the kernel loads can_raw on demand where it can). The
    launch's preflight asks the same (runtime/launch/preflight.py)."""
    if not hasattr(socket, "AF_CAN"):
        return False
    try:
        with socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW):
            return True
    except OSError as exc:  # another refusal (EPERM in a sandbox) is not a missing AF_CAN
        return exc.errno not in (errno.EAFNOSUPPORT, errno.EPROTONOSUPPORT)


def interface_problem(channel: str, root: Path | None = None) -> str | None:
    """What keeps a SocketCAN node off `channel` now (sysfs under `root`, default SYS_CLASS_NET), or
    None: there, CAN and up. What sysfs cannot say is not a problem here (a file unreadable, no
    sysfs at all): the kernel's bind says what it is."""
    root = SYS_CLASS_NET if root is None else root
    if not is_interface_name(channel):
        return "no interface name"
    try:
        interface = read_net_interface(channel, root)
    except SysfsMissing:
        return None
    if interface is None:
        return "no such interface"
    if not interface.is_can:
        return f"not a CAN interface ({interface.link_type()})"
    if interface.bus_off:
        return BUS_OFF
    return None if interface.is_up else "down"


# The problems of an interface on its way up (`interface_problem`): waited out, up to connect_timeout_s
# (`restart-ms` ends a bus-off)
_PASSING = ("no such interface", "down", BUS_OFF)


def wait_for_interface(channel: str, timeout_s: float, root: Path | None = None) -> str | None:
    """`interface_problem` until it is None or `timeout_s` passed (at boot, can0 appears, then
    systemd-networkd or `ip link` brings it up): None, or the problem that stayed. A problem that
    no waiting mends (no interface name, not a CAN interface) is returned at once."""
    deadline = time.monotonic() + timeout_s
    while (problem := interface_problem(channel, root)) in _PASSING and time.monotonic() < deadline:
        time.sleep(0.1)
    return problem


def _socketcan_fix(channel: str, problem: str | None = None) -> str:
    if problem == BUS_OFF:
        return bus_off_fix(channel)
    return (
        f"bring it up (`ip link set {channel} up type can bitrate 500000`, docs/can.md), or set [can.bus]"
        " channel to the vehicle's CAN interface (`ip -br link` lists them)"
    )


_CHANNEL_FIX = (
    "set [can.bus] channel to the vehicle's CAN interface (`ip -br link` lists them; `ip link` shows it"
    " as link/can)"
)


def _open_socketcan(config: BusConfig, kwargs: dict[str, Any]) -> can.BusABC:
    # One line naming the channel and the fix for each way this fails on a vehicle, instead of
    # python-can's traceback (a unit restarting every 0.5 s wrote 38 lines each time).
    channel, where = config.channel, f"socketcan:{config.channel}"
    if not has_af_can():
        raise DriverError(
            f"cannot open CAN bus {where}: this kernel has no SocketCAN (AF_CAN): load it"
            " (`modprobe can_raw`) or run the node on the vehicle's computer"
        )
    if (problem := wait_for_interface(channel, config.connect_timeout_s)) in _PASSING:
        raise DriverError(
            f"cannot open CAN bus {where}: {problem} after {config.connect_timeout_s:g} s:"
            f" {_socketcan_fix(channel, problem)}"
        )
    if problem is not None:  # `lo`, `eth0`: their state reads like a CAN interface's, the bind refuses
        raise DriverError(f"cannot open CAN bus {where}: {problem}: {_CHANNEL_FIX}")
    try:
        return can.Bus(**kwargs)
    except OSError as exc:
        if exc.errno == errno.ENODEV:
            what = f"no such interface: {_socketcan_fix(channel)}"
        elif exc.errno == errno.ENETDOWN:
            what = f"down: {_socketcan_fix(channel)}"
        elif exc.errno in (errno.EPERM, errno.EACCES):
            what = "permission denied: run the node as a user the interface allows (docs/deploy.md step 1)"
        else:
            what = f"{type(exc).__name__}: {exc}"
        raise DriverError(f"cannot open CAN bus {where}: {what}") from exc
    except (can.CanError, ValueError, TypeError) as exc:
        raise DriverError(f"cannot open CAN bus {where}: {type(exc).__name__}: {exc}") from exc


def open_bus(config: BusConfig) -> can.BusABC:
    """Open the bus or raise DriverError (with the backend's error chained; one line naming the
    channel and the fix for SocketCAN). Close it with ``shutdown()`` or use it as a context manager."""
    kwargs = config.bus_kwargs()
    if config.interface == "socketcan":
        return _open_socketcan(config, kwargs)
    attempts = 1
    if config.interface == "socketcand":
        _wait_for_server(str(config.options["host"]), int(config.options["port"]), config.connect_timeout_s)
        # A real socketcand daemon on a busy bus can send a frame in the same TCP read as the
        # handshake's `< ok >`, which python-can's client refuses; a new connection succeeds.
        attempts = 3
    for attempt in range(1, attempts + 1):
        try:
            return can.Bus(**kwargs)
        except (can.CanError, OSError, ValueError, TypeError) as exc:
            if attempt == attempts:
                where = f"{config.interface}:{config.channel}"
                raise DriverError(f"cannot open CAN bus {where}: {type(exc).__name__}: {exc}") from exc
    raise AssertionError("unreachable")
