"""The one reader of /sys/class/net/<name> (runtime/drivers/can/netif.py), on sysfs trees of the
tests' own: the CAN driver's start and the launch's preflight both read an interface through it."""

from __future__ import annotations

from pathlib import Path

import pytest

from runtime.drivers.can.netif import (
    ARPHRD_CAN,
    NetInterface,
    SysfsMissing,
    is_interface_name,
    read_net_interface,
)


def netdev(root: Path, name: str, **files: str) -> Path:
    (root / name).mkdir(parents=True, exist_ok=True)
    for file, text in files.items():
        (root / name / file).write_text(f"{text}\n")
    return root


@pytest.mark.parametrize(
    ("name", "valid"),
    [
        ("can0", True),
        ("x" * 15, True),
        ("x" * 16, False),  # IFNAMSIZ counts the NUL
        ("", False),
        (".", False),
        ("..", False),
        ("../etc", False),
        ("can0:1", False),  # an alias, not an interface
        ("can 0", False),
        ("can\t0", False),
        ("can\0", False),
    ],
)
def test_interface_names_are_the_kernels(name: str, valid: bool) -> None:
    assert is_interface_name(name) is valid


def test_each_file_is_read_and_an_unreadable_one_is_none(tmp_path: Path) -> None:
    root = netdev(tmp_path, "can0", type="280", flags="0x1003", operstate="up")
    assert read_net_interface("can0", root) == NetInterface("up", ARPHRD_CAN, 0x1003)
    netdev(root, "can1", flags="0x81")  # the driver's tests' trees: flags alone
    assert read_net_interface("can1", root) == NetInterface(None, None, 0x81)
    netdev(root, "can2", type="CAN", flags="up")  # not numbers
    assert read_net_interface("can2", root) == NetInterface(None, None, None)
    assert read_net_interface("can9", root) is None
    assert read_net_interface("../net/can0", root) is None


def test_a_missing_sysfs_is_not_a_missing_interface(tmp_path: Path) -> None:
    with pytest.raises(SysfsMissing, match="is missing"):
        read_net_interface("can0", tmp_path / "sys" / "class" / "net")
    assert read_net_interface("can0", tmp_path) is None  # sysfs there, no can0 in it


@pytest.mark.parametrize(
    ("interface", "up", "bus_off"),
    [
        (NetInterface("up", ARPHRD_CAN, 0x81), True, False),
        (NetInterface("unknown", ARPHRD_CAN, 0x81), True, False),  # a vcan once up
        (NetInterface("down", ARPHRD_CAN, 0x80), False, False),
        (NetInterface("down", ARPHRD_CAN, 0x81), True, True),  # up, no carrier
        (NetInterface("down", ARPHRD_CAN), False, False),  # flags unreadable: the operstate says
        (NetInterface("unknown", ARPHRD_CAN), True, False),
        (NetInterface(None, ARPHRD_CAN), True, False),  # nothing readable: the bind says
    ],
)
def test_up_is_iff_up_as_the_bind_asks(interface: NetInterface, up: bool, bus_off: bool) -> None:
    assert interface.is_up is up and interface.bus_off is bus_off


def test_can_is_the_link_type_280_or_unknown() -> None:
    assert NetInterface("up", ARPHRD_CAN).is_can and NetInterface("up", None).is_can
    lo = NetInterface("unknown", 772, 0x9)
    assert not lo.is_can and lo.link_type() == "its link type 772, loopback; a CAN interface's is 280"
    assert NetInterface("up", 512).link_type() == "its link type 512, not CAN; a CAN interface's is 280"
