"""The CPU latency request (runtime/launch/cpu_latency.py): what it writes, and how it fails.

Most tests point the request at a regular file, which records every value written (native s32s);
one holds the real /dev/cpu_dma_latency where this process may, and reads the kernel's effective
value back from it.
"""

from __future__ import annotations

import logging
import os
import struct
from pathlib import Path

import pytest

from runtime.errors import ConfigError
from runtime.launch.cpu_latency import NO_CONSTRAINT_US, CpuLatencyConfig, CpuLatencyRequest, held_request
from runtime.nodes.settings import load_deployment

DEVICE = "/dev/cpu_dma_latency"


def written(path: Path) -> list[int]:
    return [v for (v,) in struct.iter_unpack("=i", path.read_bytes())]


def fake_device(tmp_path: Path) -> Path:
    dev = tmp_path / "cpu_dma_latency"
    dev.touch()
    return dev


def test_hold_writes_the_bound_once_and_close_ends_it(tmp_path):
    dev = fake_device(tmp_path)
    req = CpuLatencyRequest(str(dev), 5)
    assert req.open() and req.active and not req.held
    assert written(dev) == []  # opened: the kernel's request starts unconstrained
    req.hold()
    req.hold()  # already held: nothing written
    assert req.held and written(dev) == [5]
    req.close()
    assert not req.active and not req.held
    req.hold()  # closed: a no-op, no error
    assert written(dev) == [5]


def test_held_request_holds_from_entry_to_exit(tmp_path):
    dev = fake_device(tmp_path)
    with held_request(CpuLatencyConfig(device=str(dev), max_us=3)) as req:
        assert req.held and written(dev) == [3]
    assert not req.active


@pytest.mark.parametrize(
    ("driver", "says"), [("none", "no cpuidle driver"), ("haltpoll", "wake within 3 us")]
)
def test_the_log_says_whether_the_kernel_has_idle_states_to_constrain(
    tmp_path, monkeypatch, caplog, driver, says
):
    import runtime.launch.cpu_latency as cpu_latency

    sysfs = tmp_path / "cpuidle"
    sysfs.mkdir()
    (sysfs / "current_driver").write_text(driver + "\n")
    monkeypatch.setattr(cpu_latency, "CPUIDLE_DIR", str(sysfs))
    assert cpu_latency.cpuidle_driver() == driver
    caplog.set_level("INFO", logger="runtime.launch.cpu_latency")
    with held_request(CpuLatencyConfig(device=str(fake_device(tmp_path)), max_us=3)) as req:
        assert req.held  # held either way: the same file runs on kernels that have the states
    assert says in caplog.text


def test_an_unreadable_cpuidle_directory_is_no_driver_known(tmp_path):
    from runtime.launch.cpu_latency import cpuidle_driver

    assert cpuidle_driver(str(tmp_path / "missing")) is None


def test_hold_false_never_opens_the_device(tmp_path):
    dev = fake_device(tmp_path)
    with held_request(CpuLatencyConfig(device=str(dev), hold=False)) as req:
        assert not req.active and not req.held
    assert written(dev) == []


def test_a_missing_device_turns_the_request_off_with_one_warning(tmp_path, caplog):
    absent = tmp_path / "absent"
    with (
        caplog.at_level(logging.WARNING, logger="runtime.launch.cpu_latency"),
        held_request(CpuLatencyConfig(device=str(absent))) as req,
    ):
        assert not req.active and not req.held
    assert not absent.exists()  # never created
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and str(absent) in warnings[0].getMessage()


def test_a_failing_write_is_counted_and_never_raised():
    # /dev/full accepts open() and refuses every write (ENOSPC): like a device that goes away.
    if not os.access("/dev/full", os.W_OK):
        pytest.skip("no writable /dev/full")
    with held_request(CpuLatencyConfig(device="/dev/full")) as req:
        assert req.errors == 1 and not req.held and not req.active
        req.hold()
        assert req.errors == 1


def test_bad_config_names_the_file_and_the_field(tmp_path):
    text = Path("deploy/config/sim.toml").read_text().replace("max_us = 0 ", "max_us = -1 ", 1)
    assert "max_us = -1" in text
    path = tmp_path / "deployment.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as exc:
        load_deployment(path)
    assert str(path) in str(exc.value) and "cpu_latency.max_us" in str(exc.value)


def test_shipped_deployments_hold_it():
    for name in ("sim", "vehicle"):
        cfg = load_deployment(Path("deploy/config") / f"{name}.toml").cpu_latency
        assert cfg.hold and cfg.max_us == 0 and cfg.device == DEVICE, name


@pytest.mark.skipif(not os.access(DEVICE, os.R_OK | os.W_OK), reason=f"{DEVICE} not accessible")
def test_the_kernel_applies_the_request_while_it_is_held():
    """The effective CPU latency bound, as the kernel reports it on the device, is 0 while held."""

    def effective() -> int:
        with open(DEVICE, "rb") as f:
            return struct.unpack("=i", f.read(4))[0]

    if effective() != NO_CONSTRAINT_US:
        pytest.skip("another process holds a CPU latency request")
    with held_request(CpuLatencyConfig()) as req:
        assert req.held
        assert effective() == 0
    assert effective() == NO_CONSTRAINT_US  # ended with the file


def test_the_udev_rule_grants_the_services_user_the_device():
    """deploy/udev's rule names the device the deployments hold and the group the units run as."""
    rule = next(
        line
        for line in Path("deploy/udev/90-ugv-cpu-latency.rules").read_text().splitlines()
        if line and not line.startswith("#")
    )
    pairs = (part.strip().replace('"', "") for part in rule.split(","))
    fields = dict(p.split("==" if "==" in p else "=") for p in pairs)
    assert "/dev/" + fields["KERNEL"] == DEVICE
    assert fields["MODE"] == "0660"
    unit = Path("deploy/systemd/ugv-node@.service").read_text()
    assert f"User={fields['GROUP']}" in unit
