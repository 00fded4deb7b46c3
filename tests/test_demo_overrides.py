"""The bench's deployment knobs (runtime/demo.py Overrides): each lands in its section of the
shipped sim deployment, which still loads; a section the file lacks is added."""

from __future__ import annotations

import tomllib

from runtime.demo import SIM_DEPLOYMENT, Overrides, Ports, write_deployment
from runtime.nodes.settings import load_deployment


def test_each_override_reaches_its_field(tmp_path):
    o = Overrides(tick_schedule="fixed", rehearse=("tracker", "controller"), cpu_latency_hold=False)
    dep = load_deployment(write_deployment(tmp_path, Ports.pick(), overrides=o))
    assert dep.control.tick_schedule == "fixed"
    assert dep.control.rehearse == ("tracker", "controller")
    assert dep.cpu_latency.hold is False
    # What the file says besides stays (the header's comment did not hide the section).
    assert dep.cpu_latency.max_us == 0


def test_no_override_keeps_the_file(tmp_path):
    plain = load_deployment(write_deployment(tmp_path, Ports.pick()))
    assert plain.cpu_latency.hold is True and plain.control.rehearse == ("controller",)
    assert Overrides().apply(SIM_DEPLOYMENT.read_text()) == SIM_DEPLOYMENT.read_text()


def test_a_missing_section_is_added():
    text = Overrides(cpu_latency_hold=True, rehearse=()).apply('vehicle_id = "x"\n')
    expected = {"vehicle_id": "x", "cpu_latency": {"hold": True}, "control": {"rehearse": []}}
    assert tomllib.loads(text) == expected


def test_the_demos_ports_reach_the_deployment_and_a_moved_value_is_an_error(tmp_path, monkeypatch):
    """The demo rewrites the shipped sim deployment by its text (the simulated CAN bus's and the
    MAVLink ports it picked free): each lands; a file edited so that a rewritten text is gone is a
    clear error naming the file, where the replace did nothing and two runs shared the port."""
    import pytest

    import runtime.demo as demo

    ports = Ports.pick()
    dep = load_deployment(write_deployment(tmp_path, ports))
    assert dep.can.bus.options["port"] == ports.simbus
    assert dep.mavlink.connection == f"udpin:127.0.0.1:{ports.mavlink}"
    edited = tmp_path / "sim.toml"
    edited.write_text(SIM_DEPLOYMENT.read_text().replace("port = 29536", "port = 29999"))
    monkeypatch.setattr(demo, "SIM_DEPLOYMENT", edited)
    (tmp_path / "out").mkdir()
    with pytest.raises(RuntimeError, match="no longer contains 'port = 29536'") as error:
        write_deployment(tmp_path / "out", ports)
    assert str(edited) in str(error.value)
