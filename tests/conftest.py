"""Shared fixtures: small but real episode values and logs."""

from __future__ import annotations

import atexit
import hashlib
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest

from ballpit import allocator
from ballpit.config import Config
from ballpit.log import topics
from ballpit.log import types as t
from ballpit.log.writer import EpisodeWriter

# Derived meshes are cached by content; keep the tests' cache out of the user's home. Made only
# where none is set (xdist's workers share their controller's) and removed when the process that
# made it ends: 590 of them had piled up in /tmp over two sessions.
if "BALLPIT_CACHE_DIR" not in os.environ:
    os.environ["BALLPIT_CACHE_DIR"] = _CACHE = tempfile.mkdtemp(prefix="ballpit-test-cache-")
    atexit.register(shutil.rmtree, _CACHE, ignore_errors=True)
# As the `ballpit` command does: the tests' stages run at the speed a user's do.
allocator.tune()


def make_card(episode_id: str = "ep-0000") -> t.EpisodeCard:
    return t.EpisodeCard(episode_id, "test", "mug", "mug-eval-3", 7, 0.25, 1, (("note", "fixture"),))


def make_frame(rng: np.random.Generator, name: str = "left", h: int = 48, w: int = 64, stamp: float = 0.5) -> t.CameraFrame:
    depth = rng.uniform(0.3, 2.0, (h, w)).astype(np.float32)
    depth[0, :5] = np.nan
    return t.CameraFrame(
        name=name,
        rgb=rng.integers(0, 256, (h, w, 3), dtype=np.uint8),
        depth=depth,
        intrinsics=t.CameraIntrinsics(w, h, 57.9, 57.9, w / 2, h / 2, 0.1, 10.0),
        extrinsics=t.Pose(rng.normal(size=3), _unit(rng.normal(size=4))),
        stamp=stamp,
        gt_mask=rng.integers(-1, 6, (h, w)).astype(np.int32),
    )


def _unit(q: np.ndarray) -> np.ndarray:
    return q / np.linalg.norm(q)


def write_episode(path, rng: np.random.Generator, *, steps: int = 200, chunk_size: int = 1 << 20) -> EpisodeWriter:
    """A small episode touching every stage, with a stage boundary after each."""
    w = EpisodeWriter(path, make_card(), Config().to_json(), chunk_size=chunk_size)
    for cam in ("left", "front", "right"):
        w.camera_frame(make_frame(rng, cam))
    w.stage_boundary()
    w.write(topics.PERCEPTION_CLOUD, t.PointCloud(rng.random((500, 3), dtype=np.float32), stamp=0.6))
    w.write(topics.stage("perception"), t.StageRecord("perception", "ok", "d1", "{}", 0.2, stamp=0.6))
    w.stage_boundary()
    n = 20
    w.write(topics.GRASP_CANDIDATES, t.PoseSet("grasp", rng.normal(size=(n, 3)), np.tile([0, 0, 0, 1.0], (n, 1)), {"energy": rng.random(n)}, stamp=0.7))
    w.write(topics.GRASP_POSE, t.Pose([0.5, 0.0, 0.1], [1, 0, 0, 0]), 0.7)
    w.stage_boundary()
    names = [f"panda_joint{i}" for i in range(1, 8)]
    for k in range(steps):
        q = rng.normal(size=7)
        w.joint_sample(topics.JOINT_COMMAND, names, 1 + k / 240, q)
        w.joint_sample(topics.JOINT_STATE, names, 1 + k / 240, q, q * 0.1, q * 0.01)
    w.stage_boundary()
    w.write(topics.OUTCOME, t.EpisodeOutcome(True, 1, 1, stamp=40.0))
    w.attach("object/mesh.obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", "model/obj")
    w.close()
    return w


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)


@pytest.fixture
def episode_file(tmp_path, rng):
    path = tmp_path / "episode.mcap"
    write_episode(path, rng)
    return path


def tiny_resources(seed: int, overrides: list[str]):
    """Resources for real episodes in tests: a small randomly initialised L-NDF (the tests check
    plumbing, not grasp accuracy) and the shipped demos, for the config of `overrides`."""
    import torch

    from ballpit.datasets.demos import DemoSet, default_demo_path
    from ballpit.pipeline.grasping.config import LNDFConfig
    from ballpit.pipeline.grasping.model import LNDF
    from ballpit.stages.resources import GraspResources, KinematicsResources, Resources, grasp_demos

    torch.manual_seed(seed)
    model = LNDF(LNDFConfig(resolution=16, unet_levels=2)).eval()
    demos = grasp_demos(DemoSet.load(default_demo_path()))
    grasping = GraspResources(model, "random-init", demos, "shipped")
    return Resources(Config().override(overrides), grasping=grasping, kinematics=KinematicsResources.load())


# -- the command line, in this process ------------------------------------------------------------


class Result:
    def __init__(self, code: int, out: str, err: str) -> None:
        self.code, self.out, self.err = code, out, err


@pytest.fixture
def cli(capsys):
    """Run `ballpit ARGS` in this process (all of the command line but a fresh interpreter):
    exit status, stdout, stderr."""
    from ballpit.cli import main

    def run(*args) -> Result:
        capsys.readouterr()
        try:
            main([str(a) for a in args])
            code = 0
        except SystemExit as stop:
            code = stop.code if isinstance(stop.code, int) else 1
        captured = capsys.readouterr()
        return Result(code, captured.out, captured.err)

    return run


def refused(result: Result, *needles: str) -> None:
    """One line on stderr naming the problem, status 2, no traceback."""
    assert result.code == 2, (result.out, result.err)
    lines = [line for line in result.err.strip().splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("ballpit: error: "), result.err
    for needle in needles:
        assert needle in result.err, result.err


def snapshot(*roots: Path) -> dict[str, str]:
    """Every file under `roots` (or the root itself) with the sha256 of its bytes."""
    out = {}
    for root in roots:
        if root.is_file():
            out[str(root)] = hashlib.sha256(root.read_bytes()).hexdigest()
        elif root.is_dir():
            out.update({str(p): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(root.rglob("*")) if p.is_file()})
            out.update({str(p): "dir" for p in root.rglob("*") if p.is_dir()})
        else:
            out[str(root)] = "absent"
    return out


@pytest.fixture(scope="session")
def failure_run(tmp_path_factory):
    """A run directory of real recorded failures, one or more per failure mode, and a success
    (`failure_episodes`): about a minute to record, once per test session."""
    from failure_episodes import record_failure_run

    return record_failure_run(tmp_path_factory.mktemp("failures") / "run", tiny_resources(0, []))
