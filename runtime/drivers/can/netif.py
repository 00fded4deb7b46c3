"""A SocketCAN interface as sysfs describes it: the one reader of /sys/class/net/<name>.

The CAN driver reads it at its start (runtime/drivers/can/bus.py: it waits for the interface, and
refuses one that is not CAN), and the launch's preflight in its table (runtime/launch/preflight.py):
one reading, so that the two agree on what is there, what is CAN and what is up.

What the kernel's CAN socket asks at its bind (net/can/raw.c, raw_bind), read here beforehand:
the link type (`type`, ARPHRD_CAN or ENODEV) and IFF_UP in `flags` (else ENETDOWN). `operstate`
says the rest: 'down' on an interface that is up is a CAN controller's bus-off (no carrier),
'unknown' a vcan's once up; it stands in for the flags where they cannot be read. A file that
cannot be read is None, not a refusal: the bind says then.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

SYS_CLASS_NET = Path("/sys/class/net")
# linux/if_arp.h: the link type of every CAN interface (a controller's, vcan, slcan). The kernel's
# CAN sockets bind to no other (raw_bind: ENODEV), so `lo` or `eth0` as the channel ends the node.
ARPHRD_CAN = 280
LINK_TYPES = {1: "Ethernet", 772: "loopback", 65534: "no link layer (a tun, a WireGuard)"}
IFF_UP = 0x1  # linux/if.h: the interface is up (`ip link set DEV up`)
IFNAMSIZ = 16  # linux/if.h: an interface name and its NUL
BUS_OFF = "bus-off (up, no carrier)"


class SysfsMissing(Exception):
    """The sysfs directory of network interfaces is not there (sysfs not mounted: a container
    without /sys, a chroot): whether an interface exists cannot be read, only the bind can say."""


@dataclass(frozen=True)
class NetInterface:
    """A network interface as sysfs describes it; each field None where its file is unreadable."""

    operstate: str | None  # 'up', 'down', 'unknown' (a vcan once up), ...
    type: int | None  # its link type (ARPHRD_*, /sys/class/net/<name>/type)
    flags: int | None = None  # IFF_* (/sys/class/net/<name>/flags)

    @property
    def is_can(self) -> bool:
        """Its link type is CAN's, or unknown (then the bind says)."""
        return self.type is None or self.type == ARPHRD_CAN

    @property
    def is_up(self) -> bool:
        """IFF_UP, as the CAN socket's bind asks; from the operstate where the flags are unreadable
        ('unknown' is a vcan's once up); either unreadable: up (the bind says)."""
        if self.flags is not None:
            return bool(self.flags & IFF_UP)
        return self.operstate is None or self.operstate in ("up", "unknown")

    @property
    def bus_off(self) -> bool:
        """Up (IFF_UP) without a carrier (operstate 'down'): a CAN controller that stopped after too
        many errors (bus-off; the kernel turns its carrier off). Its socket binds, its frames go
        nowhere; `restart-ms` restarts it by itself (docs/can.md), else `ip link set DEV down` and up."""
        return self.flags is not None and self.is_up and self.operstate == "down"

    def link_type(self) -> str:
        """Its link type against CAN's, for a message: 'its link type 772, loopback; a CAN
        interface's is 280'."""
        kind = LINK_TYPES.get(self.type, "not CAN") if self.type is not None else "unknown"
        return f"its link type {self.type}, {kind}; a CAN interface's is {ARPHRD_CAN}"


def bus_off_fix(channel: str) -> str:
    """What ends a bus-off: the controller restarted, and the bus's fault mended."""
    return (
        f"restart it (`ip link set {channel} down`, then up; `restart-ms 100` restarts it by itself,"
        f" docs/can.md), and check the bus (`ip -details -statistics link show {channel}`: its error"
        " counters; wiring, termination, bit rate)"
    )


def is_interface_name(name: str) -> bool:
    """Whether the kernel takes `name` for an interface (net/core/dev.c, dev_valid_name): not
    empty, '.' or '..', shorter than IFNAMSIZ, no '/', ':' or white space. Checked before any path
    is built of it: '../etc' is no interface, and no file outside the root is read."""
    if name in ("", ".", "..") or "\0" in name or len(name.encode()) >= IFNAMSIZ:
        return False
    return not any(c in "/: \t\n\v\f\r" for c in name)


def _read(path: Path) -> str | None:
    try:
        return path.read_text().strip()
    except (OSError, ValueError):  # ValueError: not text
        return None


def _read_int(path: Path, base: int) -> int | None:
    text = _read(path)
    try:
        return None if text is None else int(text, base)
    except ValueError:
        return None


def read_net_interface(name: str, root: Path = SYS_CLASS_NET) -> NetInterface | None:
    """The interface `name` under `root` (sysfs's /sys/class/net, or a test's own), or None: no
    such interface, or no interface name. Raises SysfsMissing where `root` is not a directory."""
    if not is_interface_name(name):
        return None
    here = root / name
    if not here.is_dir():  # sysfs: a link to the device's directory, there exactly while it is
        if not root.is_dir():
            raise SysfsMissing(f"{root} is missing")
        return None
    return NetInterface(
        operstate=_read(here / "operstate"),
        type=_read_int(here / "type", 10),
        flags=_read_int(here / "flags", 16),  # '0x1003'
    )
