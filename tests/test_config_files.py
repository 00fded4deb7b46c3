"""Config files as a vehicle's operator writes them: every mistake is a ConfigError that names the
file and the field, at load, before a node starts."""

from __future__ import annotations

import os
import re
import shutil
from pathlib import Path

import pytest

from runtime.errors import ConfigError
from runtime.nodes.settings import load_deployment
from runtime.tracker_config import DEFAULT_TRACKER, load_tracker


def _deployment(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "d.toml"
    path.write_text(text)
    return path


@pytest.mark.parametrize(
    ("text", "field", "says"),
    [
        # NaN and infinity, which TOML spells: a timeout of inf would disable its stop.
        ("[control]\nprediction_timeout_s = inf\n", "control.prediction_timeout_s", "finite number"),
        ("[control]\npose_timeout_s = nan\n", "control.pose_timeout_s", "finite number"),
        ("[can]\ncommand_timeout_s = inf\n", "can.command_timeout_s", "finite number"),
        ("[perception]\nmount_x = nan\n", "perception.mount_x", "finite number"),
        ("[perception]\nmount_yaw_deg = -inf\n", "perception.mount_yaw_deg", "finite number"),
        ("[safety.governor]\nstop_after_s = inf\n", "safety.governor.stop_after_s", "finite number"),
        # The wrong type, which lax validation would convert.
        ("[perception]\nmount_x = true\n", "perception.mount_x", "valid number"),  # to 1.0
        ('[mavlink]\nsystem_id = "1"\n', "mavlink.system_id", "valid integer"),  # to 1
        ("[sim]\nseed = 1.0\n", "sim.seed", "valid integer"),  # to 1
        ('[cpu_latency]\nhold = "yes"\n', "cpu_latency.hold", "valid boolean"),  # to True
        ("[cpu_latency]\nhold = 1\n", "cpu_latency.hold", "valid boolean"),
    ],
)
def test_a_bad_value_is_refused_with_file_and_field(tmp_path: Path, text: str, field: str, says: str) -> None:
    path = _deployment(tmp_path, text)
    with pytest.raises(ConfigError) as err:
        load_deployment(path)
    assert str(path) in str(err.value) and f"{field}: Input should be a {says}" in str(err.value)


@pytest.mark.parametrize(
    ("text", "field"),
    [
        ("[control]\nprediction_timeout_s = 1979-05-27\n", "control.prediction_timeout_s"),
        ("[perception]\nmount_x = 07:32:00\n", "perception.mount_x"),
        ('[sim]\nstart_when_up = ["tracker", 1979-05-27T07:32:00Z]\n', "sim.start_when_up[1]"),
    ],
)
def test_a_toml_date_or_time_is_refused_with_file_and_field(tmp_path: Path, text: str, field: str) -> None:
    path = _deployment(tmp_path, text)
    with pytest.raises(ConfigError, match=re.escape(f"{path}: {field}: ") + r"\w+ is not a config value$"):
        load_deployment(path)


@pytest.mark.parametrize(
    "text",
    [
        '[perception]\nros_topic = "**"\n',  # every sample on the bus into the detector's mailbox
        '[perception]\nros_topic = "rt/*"\n',
        '[perception]\nros_topic = "rt//points"\n',
        '[vehicle]\nvehicle_id = "ugv/1"\n',
    ],
)
def test_a_key_that_is_not_one_topic_is_refused(tmp_path: Path, text: str) -> None:
    path = _deployment(tmp_path, text.replace("[vehicle]\n", ""))
    with pytest.raises(ConfigError) as err:
        load_deployment(path)
    assert str(path) in str(err.value)
    assert ("perception.ros_topic" in str(err.value)) or ("vehicle_id" in str(err.value))


def test_typed_values_still_load_an_int_as_a_float_and_an_array_as_a_tuple(tmp_path: Path) -> None:
    path = _deployment(
        tmp_path,
        "[perception]\nmount_x = 1\n[sim]\nstart_when_up = ['tracker']\n[cpu_latency]\nhold = false\n",
    )
    dep = load_deployment(path)
    assert dep.perception.mount_x == 1.0 and isinstance(dep.perception.mount_x, float)
    assert dep.sim.start_when_up == ("tracker",)
    assert dep.cpu_latency.hold is False


@pytest.mark.parametrize("field", ["prediction_timeout_s", "pose_timeout_s", "command_timeout_s"])
def test_a_stop_timeout_longer_than_two_seconds_is_refused(tmp_path: Path, field: str) -> None:
    path = _deployment(tmp_path, f"[control]\n{field} = 300\n")  # ms for s
    with pytest.raises(ConfigError, match=f"control.{field}: Input should be less than or equal to 2"):
        load_deployment(path)


def test_a_file_that_is_not_utf8_is_a_config_error(tmp_path: Path) -> None:
    path = tmp_path / "d.toml"
    path.write_bytes(b'vehicle_id = "ugv1"\n# \xff\xfe\n')
    with pytest.raises(ConfigError, match=f"{path}: not valid TOML"):
        load_deployment(path)


def test_a_directory_is_a_config_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=f"{tmp_path}: cannot read"):
        load_deployment(tmp_path)


@pytest.mark.skipif(os.geteuid() == 0, reason="root reads any file")
def test_an_unreadable_file_is_a_config_error(tmp_path: Path) -> None:
    path = _deployment(tmp_path, 'vehicle_id = "ugv1"\n')
    path.chmod(0)
    with pytest.raises(ConfigError, match=f"{path}: cannot read: Permission denied"):
        load_deployment(path)


def _tracker_with(tmp_path: Path, old: str, new: str) -> Path:
    text = DEFAULT_TRACKER.read_text()
    assert old in text
    path = tmp_path / "tracker.toml"
    path.write_text(text.replace(old, new, 1))
    shutil.copytree(DEFAULT_TRACKER.parent / "vehicle", tmp_path / "vehicle")
    return path


@pytest.mark.parametrize(
    ("old", "new", "field"),
    [
        ('predictor = "bt_blend"', 'predictor = "bt_blendd"', "tracking.pipelines.mpc.predictor"),
        ('controller = "pp"', 'controller = "ppp"', "tracking.pipelines.pp.controller"),
        ('estimator = "imm"', 'estimator = "imn"', "tracking.pipelines.mpc.estimator"),
        ("[estimator.imm]", "[estimator.imn]", "estimator.imn"),
        ("[predictor.atp]", "[predictor.atpp]", "predictor.atpp"),
    ],
)
def test_an_unknown_method_name_is_named_by_file_and_field(
    tmp_path: Path, old: str, new: str, field: str
) -> None:
    path = _tracker_with(tmp_path, old, new)
    with pytest.raises(ConfigError) as err:
        load_tracker(path)
    assert str(err.value).startswith(f"{path}: {field}")
    assert "known:" in str(err.value)


def test_a_deployment_pipeline_the_tracker_file_lacks_is_a_config_error() -> None:
    tracker = load_tracker()
    with pytest.raises(ConfigError) as err:
        tracker.pipeline("mcp")
    assert str(err.value).startswith(f"{DEFAULT_TRACKER}: tracking.pipelines has no 'mcp'")
    assert "control.pipeline" in str(err.value) and "known: mpc" in str(err.value)
    assert tracker.pipeline("mpc").controller == "mpc"
