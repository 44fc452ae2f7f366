"""Executors: a pool of processes records the same logs as one process, bit for bit."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ballpit.config import Config
from ballpit.log import topics
from ballpit.log.reader import EpisodeReader
from ballpit.pipeline.grasping.config import LNDFConfig
from ballpit.pipeline.grasping.model import LNDF, save_model
from ballpit.record.executors import ProcessExecutor, SerialExecutor, make_executor
from ballpit.record.run import eval_specs, episode_path, record_run


@pytest.fixture(scope="module")
def config(tmp_path_factory) -> Config:
    torch.manual_seed(3)
    weights = tmp_path_factory.mktemp("weights") / "tiny.safetensors"
    save_model(LNDF(LNDFConfig(resolution=16, unet_levels=2)), weights)
    return Config().override(["episode.duration_s=6", "grasping.iterations=10", "grasping.num_query_points=100", f"grasping.weights={weights}"])


def _signature(path):
    log = EpisodeReader(path)
    joints = np.concatenate([b.positions for b in log.values(topics.JOINT_STATE)])
    return joints.tobytes(), log.last(topics.GRASP_POSE), log.last(topics.OUTCOME).balls_in_pit


@pytest.mark.slow
def test_process_pool_matches_serial(tmp_path, config):
    specs = eval_specs("mug", 1, seed=5) + eval_specs("bowl", 1, seed=5)
    serial = record_run(tmp_path / "serial", config, specs, progress=False, executor=SerialExecutor())
    pooled = record_run(tmp_path / "pooled", config, specs, progress=False, executor=ProcessExecutor(2))
    assert list(serial["episode_id"]) == list(pooled["episode_id"])
    for spec in specs:
        assert _signature(episode_path(tmp_path / "serial", spec)) == _signature(episode_path(tmp_path / "pooled", spec))


def test_make_executor():
    from ballpit.errors import UserError

    assert isinstance(make_executor("process", 1), SerialExecutor)
    assert isinstance(make_executor("process", 2), ProcessExecutor)
    with pytest.raises(UserError, match="unknown executor"):
        make_executor("threads", 2)
