"""Config: defaults, YAML files, dotted overrides, one-line validation errors."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from ballpit.config import Config, apply_overrides, load_config
from ballpit.errors import ConfigError


def test_defaults_follow_the_paper():
    cfg = Config()
    assert cfg.world.container_position == (0.5, 0.0, 0.0)
    assert cfg.world.time_step_hz == 240 and cfg.world.num_balls == 1
    assert cfg.perception.backend == "geometric" and cfg.perception.box_threshold == 0.3
    assert cfg.perception.prompts["basket"] == "a basket with a handle"
    assert cfg.kinematics.hand_offset == (0.0, 0.0, -0.1)
    assert [c.name for c in cfg.cameras.cameras] == ["left", "front", "right"]


def test_yaml_then_overrides(tmp_path):
    f = tmp_path / "run.yaml"
    f.write_text("world:\n  num_balls: 3\n  object_class: bowl\nperception:\n  backend: oracle\n")
    cfg = load_config([f], ["world.num_balls=7", "world.container_position=[0.45, 0.05, 0]"])
    assert cfg.world.num_balls == 7
    assert cfg.world.object_class == "bowl"
    assert cfg.perception.backend == "oracle"
    assert cfg.world.container_position == (0.45, 0.05, 0.0)


@pytest.mark.parametrize(
    "override,message",
    [
        ("world.nmu_balls=3", "unknown config key 'world.nmu_balls'"),
        ("world.num_balls=lots", "config key 'world.num_balls'"),
        ("world.num_balls=100", "less than or equal to 20"),
        ("perception.backend=magic", "config key 'perception.backend'"),
        ("world", "not of the form key=value"),
        ("nope.x=1", "unknown config key 'nope'"),
    ],
)
def test_bad_overrides_give_one_line_errors(override, message):
    with pytest.raises(ConfigError) as err:
        load_config([], [override])
    assert message in str(err.value)
    assert "\n" not in str(err.value)


def test_bad_files(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_config([tmp_path / "missing.yaml"])
    bad = tmp_path / "bad.yaml"
    bad.write_text("world: [unclosed\n")
    with pytest.raises(ConfigError, match="not valid YAML at line"):
        load_config([bad])
    scalar = tmp_path / "scalar.yaml"
    scalar.write_text("42\n")
    with pytest.raises(ConfigError, match="mapping"):
        load_config([scalar])


def test_json_round_trip_of_resolved_config():
    cfg = load_config([], ["world.num_balls=5", "grasping.iterations=50"])
    assert Config.from_json(cfg.to_json()) == cfg


@given(n=st.integers(0, 20), hz=st.integers(60, 2000))
def test_overrides_are_typed(n, hz):
    cfg = Config().override([f"world.num_balls={n}", f"world.time_step_hz={hz}"])
    assert (cfg.world.num_balls, cfg.world.time_step_hz) == (n, hz)


def test_a_word_key_takes_off_as_a_word_in_an_override_and_in_a_file(tmp_path):
    """YAML 1.1 reads `off` as False: `kinematics.exit_aim=off` ("off", "hanging" or "all") was refused."""
    assert load_config([], ["kinematics.exit_aim=off"]).kinematics.exit_aim == "off"
    f = tmp_path / "aim.yaml"
    f.write_text("kinematics:\n  exit_aim: off\n")
    assert load_config([f]).kinematics.exit_aim == "off"


@pytest.mark.parametrize("word,value", [("true", True), ("True", True), ("on", True), ("yes", True), ("y", True),
                                        ("false", False), ("FALSE", False), ("off", False), ("no", False), ("n", False)])
def test_a_true_false_key_still_takes_the_yaml_1_1_words(word, value, tmp_path):
    assert load_config([], [f"grasping.feasibility.enabled={word}"]).grasping.feasibility.enabled is value
    f = tmp_path / "c.yaml"
    f.write_text(f"grasping:\n  feasibility:\n    enabled: {word}\n")
    assert load_config([f]).grasping.feasibility.enabled is value


def test_a_number_key_still_refuses_a_word_and_a_boolean():
    for override in ("world.num_balls=yes", "world.num_balls=true", "world.container_position=[on,0,0]"):
        with pytest.raises(ConfigError, match="world.num_balls|world.container_position"):
            load_config([], [override])


def test_apply_overrides_does_not_mutate():
    base = {"world": {"num_balls": 1}}
    out = apply_overrides(base, ["world.num_balls=2"])
    assert base == {"world": {"num_balls": 1}} and out["world"]["num_balls"] == 2


def test_perception_prior_follows_the_world_unless_set():
    moved = load_config([], ["world.container_position=[0.45,0.1,0]", "world.ball_radius=0.015"])
    assert moved.perception.geometric.expected_position == (0.45, 0.1, 0.0)
    assert moved.perception.geometric.ball_radius == 0.015
    pinned = load_config([], ["world.container_position=[0.45,0.1,0]", "perception.geometric.expected_position=[0.5,0,0]"])
    assert pinned.perception.geometric.expected_position == (0.5, 0.0, 0.0)
    assert Config.from_json(pinned.to_json()) == pinned


def test_the_grasp_checks_way_in_follows_the_pre_grasp_distance_unless_set():
    assert Config().grasping.feasibility.approach_distance == Config().kinematics.pregrasp_distance
    longer = load_config([], ["kinematics.pregrasp_distance=0.15"])
    assert longer.grasping.feasibility.approach_distance == 0.15
    pinned = load_config([], ["kinematics.pregrasp_distance=0.15", "grasping.feasibility.approach_distance=0"])
    assert pinned.grasping.feasibility.approach_distance == 0.0
    assert Config.from_json(pinned.to_json()) == pinned  # a recorded config keeps both as recorded
    assert Config.from_json(longer.to_json()) == longer
