"""Command-line overrides of a config file (`--set`, `--scenario-set`): parsing, applying, errors."""

from __future__ import annotations

import pytest

from runtime.config import apply_overrides, parse_assignments
from runtime.errors import ConfigError
from runtime.tracker_config import load_tracker


def test_values_are_read_as_toml_and_bare_words_as_strings() -> None:
    got = parse_assignments(
        [
            "predictor.atp.omega_max=0.25",
            "predictor.atp.n_l = 12",
            "a.flag=true",
            "a.list=[1, 2.5]",
            'a.quoted="x y"',
            "controller.mpc.model=dynamic",
        ]
    )
    assert got == {
        "predictor.atp.omega_max": 0.25,
        "predictor.atp.n_l": 12,
        "a.flag": True,
        "a.list": [1, 2.5],
        "a.quoted": "x y",
        "controller.mpc.model": "dynamic",
    }


@pytest.mark.parametrize("item", ["omega_max", "=1", "a..b=1", ".a=1", "a.=1"])
def test_a_malformed_assignment_is_an_error_that_quotes_it(item: str) -> None:
    with pytest.raises(ConfigError, match="--set") as err:
        parse_assignments([item])
    assert repr(item) in str(err.value)


def test_overrides_create_tables_and_refuse_to_descend_into_a_value() -> None:
    data = {"a": {"b": 1}, "v": 2}
    apply_overrides(data, {"a.c": 3, "new.deep.key": 4}, "f.toml")
    assert data == {"a": {"b": 1, "c": 3}, "v": 2, "new": {"deep": {"key": 4}}}
    with pytest.raises(ConfigError, match=r"f.toml: cannot set v.x: v is a value"):
        apply_overrides(data, {"v.x": 1}, "f.toml")


def test_tracker_overrides_reach_the_sections_and_bad_ones_are_named() -> None:
    base = load_tracker()
    tr = load_tracker(None, {"predictor.atp.omega_max": 0.25, "controller.pp.lookahead_time": 1.0})
    assert tr.predictor["atp"]["omega_max"] == 0.25 and base.predictor["atp"]["omega_max"] != 0.25
    assert tr.controller["pp"]["lookahead_time"] == 1.0
    assert tr.source == base.source  # the file's directory still anchors its relative paths
    with pytest.raises(ConfigError) as err:
        load_tracker(None, {"predictor.atp.omega_max": -1})
    text = str(err.value)
    assert "tracker.toml" in text and "omega_max" in text and "overridden: predictor.atp.omega_max" in text
    with pytest.raises(ConfigError, match="source: set by the loader"):
        load_tracker(None, {"source": 3})


def test_scenario_overrides_reach_the_scenario_and_bad_ones_are_named() -> None:
    from runtime.scenario.model import load_scenario

    base = load_scenario()
    sc = load_scenario(None, {"stage_blend": "glide", "lidar.rate_hz": 20.0})
    assert (sc.stage_blend, sc.lidar.rate_hz) == ("glide", 20.0) and base.stage_blend == "crossfade"
    assert sc.source_dir == base.source_dir  # relative paths still resolve beside the file
    with pytest.raises(ConfigError) as err:
        load_scenario(None, {"stage_blend": "blend"})
    text = str(err.value)
    assert "paper.toml" in text and "stage_blend" in text and "overridden: stage_blend" in text
    with pytest.raises(ConfigError, match="source_dir: set by the loader"):
        load_scenario(None, {"source_dir": "/"})
