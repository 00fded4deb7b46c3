import textwrap

import numpy as np
import pytest

from runtime.errors import ConfigError
from runtime.scenario.model import load_scenario
from runtime.scenario.tracks import build_track
from runtime.sim.lidar import make_schedule
from runtime.sim.world import drifted_track, make_world

MINIMAL = """
name = "t"
duration_s = 10.0
[track]
kind = "straight"
"""


def write(tmp_path, text, name="s.toml"):
    p = tmp_path / name
    p.write_text(textwrap.dedent(text))
    return p


def test_paper_scenario_loads(paper_scenario):
    assert paper_scenario.track.speed_mps == 1.0
    assert {s.kind for s in paper_scenario.stages} == {"disturbed", "smooth"}
    assert paper_scenario.stage_kind(10.0) == "disturbed"
    assert paper_scenario.stage_kind(25.0) == "smooth"


@pytest.mark.parametrize(
    ("patch", "field"),
    [
        ("duration_s = -1.0", "duration_s"),
        ('[track]\nkind = "spiral"', "track.kind"),
        ("[lidar]\ndropout_probability = 1.5", "lidar.dropout_probability"),
        ("[lidar]\nrate_hz = nan", "lidar.rate_hz"),
        ("[lidar]\nrate_hz = 10\nratehz = 5", "lidar.ratehz"),
        ("[lidar]\nreacquire_shift_m = -0.15", "lidar.reacquire_shift_m: Input should be greater"),
        (
            "[lidar]\nreacquire_shift_probability = 2.0",
            "lidar.reacquire_shift_probability: Input should be less",
        ),
    ],
)
def test_bad_field_names_file_and_field(tmp_path, patch, field):
    base = MINIMAL
    if patch.startswith("duration_s"):
        base = base.replace("duration_s = 10.0", patch)
    elif patch.startswith("[track]"):
        base = base.replace('[track]\nkind = "straight"', patch)
    else:
        base = base + patch
    path = write(tmp_path, base)
    with pytest.raises(ConfigError) as err:
        load_scenario(path)
    assert str(path) in str(err.value)
    assert field in str(err.value)


def test_overlapping_stages_rejected(tmp_path):
    text = MINIMAL + textwrap.dedent(
        """
        [[stages]]
        kind = "disturbed"
        start_s = 0
        end_s = 5
        [[stages]]
        kind = "smooth"
        start_s = 4
        end_s = 10
        """
    )
    with pytest.raises(ConfigError, match="overlap"):
        load_scenario(write(tmp_path, text))


def test_stage_end_before_start(tmp_path):
    text = MINIMAL + '[[stages]]\nkind = "smooth"\nstart_s = 5\nend_s = 2\n'
    with pytest.raises(ConfigError, match=r"stages\.0"):
        load_scenario(write(tmp_path, text))


def test_not_toml_and_missing(tmp_path):
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_scenario(write(tmp_path, "name = = 1"))
    with pytest.raises(ConfigError, match="no such file"):
        load_scenario(tmp_path / "absent.toml")


@pytest.mark.parametrize("kind", ["straight", "arc", "sine", "figure_eight", "waypoints"])
def test_builtin_shapes_run_at_speed(tmp_path, kind):
    extra = "points = [[0, 0], [5, 0], [5, 5]]\n" if kind == "waypoints" else ""
    text = MINIMAL.replace('kind = "straight"', f'kind = "{kind}"\nspeed_mps = 1.5\nradius_m = 4\n{extra}')
    track = build_track(load_scenario(write(tmp_path, text)))
    speed = np.hypot(*np.diff(track.xy, axis=0).T) / np.diff(track.t)
    moving = speed[track.t[1:] < 6.0]  # waypoints run out at 10 m
    assert np.all(np.isfinite(track.xy))
    # Chords cut a polyline's corners, so one sample per corner is slower: check the bulk.
    assert np.percentile(moving, 2) == pytest.approx(1.5, rel=0.02)
    assert moving.max() == pytest.approx(1.5, rel=0.02)


def test_csv_track_in_scenario(tmp_path):
    (tmp_path / "track.csv").write_text("t,x,y\n0,0,0\n10,10,0\n20,10,10\n")
    text = MINIMAL.replace('kind = "straight"', 'kind = "csv"\npath = "track.csv"')
    track = build_track(load_scenario(write(tmp_path, text)))
    np.testing.assert_allclose(track.position(5.0), [5.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(track.position(15.0), [10.0, 5.0], atol=1e-9)


def test_tlog_track_in_scenario(tmp_path, repo):
    log = repo.parent / "shared" / "data" / "dronekit-flight.tlog"
    if not log.exists():
        pytest.skip(f"{log} not present")
    text = MINIMAL.replace('kind = "straight"', f'kind = "tlog"\npath = "{log}"\nsegment = 1')
    scenario = load_scenario(write(tmp_path, text))
    world = make_world(scenario, seed=1)
    assert np.all(np.isfinite(world.xy))
    np.testing.assert_allclose(world.xy[0], [0.0, 0.0], atol=1e-6)
    assert np.hypot(*(world.xy[-1] - world.xy[0])) > 1.0  # the drone went somewhere


def test_same_seed_same_world_and_sensor(paper_scenario):
    a, b, c = (make_world(paper_scenario, s) for s in (3, 3, 4))
    np.testing.assert_array_equal(a.xy, b.xy)
    assert not np.allclose(a.xy, c.xy)
    sa, sb = make_schedule(paper_scenario, 3), make_schedule(paper_scenario, 3)
    np.testing.assert_array_equal(sa.t, sb.t)
    np.testing.assert_array_equal(sa.noise, sb.noise)


def test_disturbance_matches_stage_figures(paper_scenario):
    world = make_world(paper_scenario, 1)
    gust = (world.t >= 8.75) & (world.t < 16.05)
    # The peak lateral drift in the strongest window is the paper's 0.33 m (cross-fades only
    # lower it near the window's edges).
    assert abs(np.abs(world.drift[gust]).max() - 0.33) < 0.02
    smooth = world.t > 22.0
    assert np.abs(world.drift[smooth]).max() < 0.05


# Bernstein's inequality bounds a band-limited drift's speed, |d'| <= 2 pi f_max max|d|: 0.31 m/s for
# the strongest window's 0.33 m within 0.15 Hz. A stage's scale may change over the 1 s cross-fade
# as well, from 0.15 to 0.33 m: at most (0.33 - 0.15) pi / 2 = 0.28 m/s more.
_GUST_SPEED_BOUND = 2 * np.pi * 0.15 * 0.33 + (0.33 - 0.15) * np.pi / 2
_SEEDS = (1, 2, 3, 4, 5, 1001, 1002, 1003, 1004, 1005, 1006, 1007, 1008)


def _drift_speed(world) -> float:
    return float(np.max(np.abs(np.gradient(world.drift, world.t))))


def test_the_glided_drift_moves_no_faster_than_its_band_and_scale_allow(paper_scenario):
    glide = paper_scenario.model_copy(update={"stage_blend": "glide"})
    speeds = [_drift_speed(make_world(glide, s)) for s in _SEEDS]
    assert max(speeds) < _GUST_SPEED_BOUND, speeds
    # The cross-fade of independent signals sweeps the drone sideways faster than that at a stage
    # boundary (0.75 m/s on seed 1004): why "glide" exists (docs/decisions.md D8).
    assert max(_drift_speed(make_world(paper_scenario, s)) for s in _SEEDS) > _GUST_SPEED_BOUND


def test_the_glided_disturbance_keeps_each_stages_figures(paper_scenario):
    world = make_world(paper_scenario.model_copy(update={"stage_blend": "glide"}), 1)
    gust = (world.t >= 8.75) & (world.t < 16.05)
    assert abs(np.abs(world.drift[gust]).max() - 0.33) < 0.02
    assert np.abs(world.drift[world.t > 22.0]).max() < 0.05
    # The jitter: 5 mm std per axis inside a window, where no neighbour's scale bleeds in.
    jitter = world.xy - drifted_track(world.nominal, world.drift)
    inner = (world.t >= 9.5) & (world.t < 15.5)
    assert np.std(jitter[inner], axis=0) == pytest.approx([0.005, 0.005], rel=0.15)
    # One process: the drift and its speed are continuous across the boundaries.
    assert np.max(np.abs(np.diff(world.drift))) < 0.01 and np.max(np.abs(np.diff(world.drift, 2))) < 1e-3


def test_the_stage_blend_is_named_in_the_scenario_file(tmp_path):
    assert load_scenario(write(tmp_path, MINIMAL)).stage_blend == "crossfade"  # sessions 1-14's truth
    with pytest.raises(ConfigError, match="stage_blend"):
        load_scenario(write(tmp_path, 'stage_blend = "blend"\n' + MINIMAL))


def test_lidar_schedule_is_irregular_with_dropouts(paper_scenario):
    sch = make_schedule(paper_scenario, 1)
    dt = np.diff(sch.t)
    assert 0.09 < dt.mean() < 0.11
    assert dt.std() > 0.005  # frame-rate fluctuation
    assert 0.03 < (~sch.detected).mean() < 0.25
    assert np.all(dt > 0)


def test_a_hover_at_the_start_has_the_tracks_heading(tmp_path):
    # Before the first moving sample the heading is the first moving sample's, not atan2(0, 0) = 0.
    text = MINIMAL + "heading_deg = 90.0\nhold_s = 2.0\n"
    track = build_track(load_scenario(write(tmp_path, text)))
    assert np.degrees(track.heading(np.array([0.0, 1.0, 1.99, 2.5, 5.0]))) == pytest.approx([90.0] * 5)


def test_a_time_outside_every_stage_counts_in_overall_only(tmp_path, paper_scenario):
    text = (
        MINIMAL
        + """
[[stages]]
kind = "disturbed"
start_s = 0.0
end_s = 4.0
[[stages]]
kind = "smooth"
start_s = 6.0
end_s = 10.0
"""
    )
    sc = load_scenario(write(tmp_path, text))
    assert [sc.stage_kind(t) for t in (3.9, 4.0, 5.9, 6.0, 10.0)] == [
        "disturbed", "unstaged", "unstaged", "smooth", "unstaged"
    ]  # fmt: skip
    assert paper_scenario.stage_kind(paper_scenario.duration_s) == "unstaged"
    assert load_scenario(write(tmp_path, MINIMAL, "plain.toml")).stage_kind(5.0) == "overall"


@pytest.mark.parametrize(
    ("overrides", "says"),
    [
        # Files that validated, then asked the track for more samples than the machine holds:
        # a MemoryError (1.9 TiB, 782 GiB) and, for a radius of 5e-324, an OverflowError.
        (
            {"track.kind": "sine", "track.wavelength_m": 1e-3},
            r"path points .*track.amplitude_m / track.wavelength_m",
        ),
        ({"duration_s": 1e9}, r"1e\+11 time samples \(at most 2e\+07\): see duration_s"),
        (
            {"track.kind": "figure_eight", "track.radius_m": 5e-324},
            r"track.radius_m: Input should be greater",
        ),
    ],
)
def test_a_track_beyond_what_a_machine_holds_is_a_config_error(overrides: dict, says: str) -> None:
    with pytest.raises(ConfigError, match=says):
        build_track(load_scenario(None, overrides))
    assert build_track(load_scenario(None, {"track.kind": "figure_eight", "track.radius_m": 0.1})).t.size > 0


def test_a_negative_seed_is_refused_naming_the_field() -> None:
    # numpy's generator refused it only when a bench or the world drew from it
    with pytest.raises(ConfigError, match=r"(?s)paper\.toml.*seed: Input should be greater"):
        load_scenario(None, {"seed": -1})
