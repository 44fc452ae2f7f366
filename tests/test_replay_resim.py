"""Re-simulation from a log reproduces the episode; with another log's grasp it runs that one."""

from __future__ import annotations

import pytest

from ballpit.config import Config
from ballpit.log import topics
from ballpit.log.reader import EpisodeReader
from ballpit.record.run import eval_specs
from ballpit.record.runner import run_episode
from ballpit.replay.rerun import rerun_stage
from ballpit.replay.resim import resim

from conftest import tiny_resources

SHORT = ["episode.duration_s=7", "grasping.iterations=15", "grasping.num_query_points=100"]
CASES = [("mug", 0), ("mug", 1), ("basket", 0), ("bowl", 0), ("bowl", 1)]


@pytest.fixture(scope="module")
def resources():
    return tiny_resources(2, SHORT)


@pytest.mark.slow
@pytest.mark.parametrize("cls,index", CASES)
def test_resim_reproduces_outcome_and_trajectory(tmp_path, resources, cls, index):
    spec = eval_specs(cls, index + 1, seed=21)[index]
    original = tmp_path / "original.mcap"
    run_episode(spec, Config().override(SHORT), resources, original)
    report = resim(original, [], tmp_path / "resim.mcap", resources=resources)
    assert report.same_trajectory and report.joint_max_abs_diff == 0.0
    assert (report.success, report.balls_in_pit) == (report.original_success, report.original_balls_in_pit)
    assert EpisodeReader(tmp_path / "resim.mcap").metadata["provenance"]["kind"] == "resim"


def test_resim_with_the_grasp_of_another_log(tmp_path, resources):
    spec = eval_specs("mug", 1, seed=22)[0]
    original = tmp_path / "original.mcap"
    run_episode(spec, Config().override(SHORT), resources, original)
    rerun = tmp_path / "rerun.mcap"
    rerun_stage(original, "grasping", ["iterations=3", "num_inits=2", "init_samples=0"], rerun, resources=resources)
    report = resim(original, [], tmp_path / "fixed.mcap", grasp_from=rerun, resources=resources)
    fixed = EpisodeReader(tmp_path / "fixed.mcap")
    assert fixed.last(topics.GRASP_POSE) == EpisodeReader(rerun).last(topics.GRASP_POSE)
    assert fixed.last(topics.GRASP_POSE) != EpisodeReader(original).last(topics.GRASP_POSE)
    assert not report.same_trajectory
    assert fixed.metadata["provenance"]["grasp_from"] == str(rerun)


def test_a_resim_that_runs_shorter_says_how_many_samples_each_has(tmp_path, resources):
    """A re-simulation that ends earlier (here a shorter duration; in use, one that stops once
    settled against one that ran on) compares the samples both have, and says the counts."""
    spec = eval_specs("mug", 1, seed=21)[0]
    original = tmp_path / "original.mcap"
    run_episode(spec, Config().override(SHORT), resources, original)
    report = resim(original, ["episode.duration_s=5"], tmp_path / "short.mcap", resources=resources)
    old, new = report.joint_samples
    assert old > new > 0 and not report.same_trajectory
    assert report.joint_max_abs_diff == 0.0  # the same steps up to the earlier end
    assert f"differs: {old} samples against {new}, max 0 rad over the first {new}" in report.lines()[-1]
