"""The stage table and its wrapper: resources computed once, records of failures, missing inputs."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from ballpit.config import Config
from ballpit.errors import UserError
from ballpit.log import topics
from ballpit.log.reader import EpisodeReader
from ballpit.log.writer import EpisodeWriter
from ballpit.pipeline.grasping.stage import demo_targets
from ballpit.record.run import eval_specs, record_run
from ballpit.stages.call import call_stage, recorded_scalars, recorded_world_inputs
from ballpit.stages.table import KINEMATICS, PIPELINE, SECOND_LOOK, STAGES, MissingInput, stage_for

from conftest import make_card, tiny_resources

SHORT = ["episode.duration_s=4", "grasping.iterations=5", "grasping.num_query_points=60", "grasping.init_samples=50"]


def test_demo_targets_are_computed_once_per_setting_for_a_whole_run(tmp_path):
    config = Config().override(SHORT)
    resources = tiny_resources(0, SHORT)
    grasp = resources.grasping
    assert grasp.encodings == 0
    record_run(tmp_path / "run", config, eval_specs("mug", 2, seed=5), progress=False, resources=resources)
    assert grasp.encodings == 1  # two episodes, one encoding of the demos
    again = grasp.targets(config.grasping)
    assert grasp.encodings == 1
    expected = demo_targets(grasp.model, grasp.demos, grasp.query_points(config.grasping), config.grasping)
    assert np.array_equal(again, expected)
    other = config.override(["grasping.num_query_points=80"]).grasping
    assert grasp.targets(other).shape[0] != again.shape[0] and grasp.encodings == 2


def test_the_grasping_stage_is_the_oracle_when_configured():
    assert stage_for("grasping", Config()) is STAGES["grasping"]
    oracle = stage_for("grasping", Config().override(["episode.grasp=ground_truth"]))
    assert oracle is not STAGES["grasping"] and oracle.name == "grasping"
    assert tuple(STAGES) == (*PIPELINE, *SECOND_LOOK)


def _log(tmp_path, name: str) -> EpisodeWriter:
    return EpisodeWriter(tmp_path / f"{name}.mcap", make_card(), Config().to_json())


def test_a_stage_that_raises_is_recorded_as_an_error_with_its_message(tmp_path):
    config = Config()
    log = _log(tmp_path, "raises")
    log.write(topics.GRASP_POSE, _pose())
    log.write(topics.PERCEPTION_CLOUD, _cloud())

    def boom(**_):
        raise RuntimeError("boom")

    run = call_stage(log, KINEMATICS, config, tiny_resources(0, []), {"initial_joints": np.zeros(7)}, stamp=1.5, function=boom)
    log.close()
    assert run.output is None and run.record.status == "error" and run.reason == "RuntimeError: boom"
    record = EpisodeReader(tmp_path / "raises.mcap").last(topics.stage("kinematics"))
    assert record.status == "error" and record.stamp == 1.5 and "Traceback" in record.error
    assert recorded_scalars(record)["initial_joints"].tolist() == [0.0] * 7
    assert list(recorded_world_inputs(record, KINEMATICS, "raises.mcap")) == ["initial_joints"]


def test_a_record_without_the_simulators_input_cannot_be_called_again(tmp_path):
    log = _log(tmp_path, "no-input")
    log.write(topics.GRASP_POSE, _pose())
    log.write(topics.PERCEPTION_CLOUD, _cloud())
    call_stage(log, KINEMATICS, Config(), tiny_resources(0, []), {"initial_joints": np.zeros(7)}, stamp=1.0,
               function=lambda **_: None)
    log.close()
    record = EpisodeReader(tmp_path / "no-input.mcap").last(topics.stage("kinematics"))
    kept = json.loads(record.config_json)
    del kept["inputs"]["initial_joints"]  # as a record written before the input existed
    stripped = dataclasses.replace(record, config_json=json.dumps(kept))
    with pytest.raises(UserError, match=r"^old\.mcap: its kinematics record lacks the input 'initial_joints'"):
        recorded_world_inputs(stripped, KINEMATICS, "old.mcap")


def test_a_result_that_says_it_failed_is_failed_with_the_reason(tmp_path):
    from ballpit.pipeline.kinematics.stage import plan_pour

    config = Config()
    log = _log(tmp_path, "failed")
    far = _pose(position=(2.5, 0.0, 0.2))  # out of the arm's reach: IK errors
    log.write(topics.GRASP_POSE, far)
    log.write(topics.PERCEPTION_CLOUD, _cloud())
    resources = tiny_resources(0, [])
    start = np.array(config.world.robot_home)
    run = call_stage(log, KINEMATICS, config, resources, {"initial_joints": start}, stamp=2.0)
    log.close()
    plan = plan_pour(far, start, np.asarray(config.world.ball_pit_position), config.kinematics, arm=resources.kinematics.arm,
                     container_position=np.array([0.5, 0.0, 0.08]))
    assert not plan.ok
    assert run.record.status == "failed" and "IK did not reach" in run.reason


def test_a_missing_input_is_named(tmp_path):
    log = _log(tmp_path, "empty")
    with pytest.raises(MissingInput, match="/grasp/pose"):
        call_stage(log, KINEMATICS, Config(), tiny_resources(0, []), {"initial_joints": np.zeros(7)}, stamp=0.0)
    with pytest.raises(MissingInput, match="camera frames"):
        call_stage(log, STAGES["perception"], Config(), tiny_resources(0, []), {"target_body_id": 1}, stamp=0.0)
    log.close()


def _pose(position=(0.5, 0.0, 0.12)):
    from ballpit.log.types import Pose

    return Pose(np.array(position), np.array([1.0, 0.0, 0.0, 0.0]))


def _cloud():
    from ballpit.log.types import PointCloud

    rng = np.random.default_rng(0)
    xyz = rng.uniform([0.45, -0.05, 0.0], [0.55, 0.05, 0.1], size=(500, 3)).astype(np.float32)
    return PointCloud(xyz)
