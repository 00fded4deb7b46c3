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
