"""What the stages need that is loaded once per process: weights, demos, the arm, detector models.

    resources = Resources.load(config)                    # every part, now (a run's workers)
    resources = Resources(config)                         # each part when first asked for (replay)
    resources.grasping.targets(config.grasping)           # demo descriptors, computed once

One part per stage, each named in every episode log by its content hash (`metadata()` and the
stage records' references), so a log says exactly which weights and demos made it. What the
stages reuse from episode to episode (the demos' target descriptors, the query points) is
computed here once, not cached inside a stage.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from ballpit.config import Config
from ballpit.datasets.demos import DemoSet
from ballpit.pipeline.grasping.config import GraspingConfig
from ballpit.pipeline.grasping.model import LNDF, load_model
from ballpit.pipeline.grasping.query_points import query_points_from_config, rerank_query_points
from ballpit.pipeline.grasping.stage import GraspDemo, demo_targets
from ballpit.pipeline.held.stage import robot_surface_points
from ballpit.pipeline.perception.config import PerceptionConfig
from ballpit.pipeline.robot import PandaArm, RobotModel, panda_model
from ballpit.stages.preflight import DEFAULT_WEIGHTS, demos_path, weights_path

if TYPE_CHECKING:  # transformers takes 7 s to import: only the grounded_sam backend loads it
    from ballpit.pipeline.perception.backends.grounded_sam import GroundedSamModels

__all__ = ["DEFAULT_WEIGHTS", "Resources", "demos_path", "grasp_demos", "weights_path"]

def grasp_demos(demo_set: DemoSet) -> list[GraspDemo]:
    """The demo set as the grasp stage takes it: clouds and world_from_grasp frames."""
    return [GraspDemo(cloud, pose) for cloud, pose in zip(demo_set.clouds, demo_set.grasp_world, strict=True)]


@dataclass(eq=False)
class PerceptionResources:
    """The grounded_sam backend's detector and segmenter (None for the other backends)."""

    models: GroundedSamModels | None = None
    detector: str = ""
    segmenter: str = ""

    @staticmethod
    def load(config: PerceptionConfig) -> PerceptionResources:
        if config.backend != "grounded_sam":
            return PerceptionResources()
        from ballpit.pipeline.perception.backends.grounded_sam import load_models

        return PerceptionResources(load_models(config), config.detector, config.segmenter)

    def references(self) -> dict[str, str]:
        return {"detector": self.detector, "segmenter": self.segmenter} if self.models is not None else {}


@dataclass(eq=False)
class GraspResources:
    """The occupancy network and the demos, named by their hashes. `targets` and `query_points`
    are computed once per setting and reused; `encodings` counts how often the demos were
    encoded (once per setting is the claim)."""

    model: LNDF
    weights_sha256: str
    demos: list[GraspDemo]
    demos_sha256: str
    encodings: int = 0
    _targets: dict[tuple[bytes, int], np.ndarray] = field(default_factory=dict, repr=False)
    _points: dict[str, np.ndarray] = field(default_factory=dict, repr=False)

    @staticmethod
    def load(config: GraspingConfig) -> GraspResources:
        model, weights_hash = load_model(weights_path(config.weights))
        demos_file = demos_path(config.demos)
        demo_set = DemoSet.load(demos_file)
        return GraspResources(model, weights_hash, grasp_demos(demo_set), hashlib.sha256(demos_file.read_bytes()).hexdigest())

    def query_points(self, config: GraspingConfig) -> np.ndarray:
        """(Q, 3) float32, the query points `config` asks for (`query_points_from_config`)."""
        key = config.model_dump_json(include={"query_shape", "num_query_points", "query_box_min", "query_box_max", "query_seed"})
        if key not in self._points:
            self._points[key] = query_points_from_config(config)
        return self._points[key]

    def rerank_points(self, config: GraspingConfig) -> np.ndarray:
        """(R, 3) float32, the final re-rank's lattice (`rerank_query_points`)."""
        key = "rerank:" + config.model_dump_json(include={"query_box_min", "query_box_max", "rerank"})
        if key not in self._points:
            self._points[key] = rerank_query_points(config)
        return self._points[key]

    def rerank_targets(self, config: GraspingConfig) -> np.ndarray:
        """(R, D) the demos' mean descriptors at the re-rank's lattice."""
        return self._targets_at(self.rerank_points(config), config)

    def targets(self, config: GraspingConfig) -> np.ndarray:
        """(Q, D) the demos' mean descriptors at `config`'s query points (`demo_targets`)."""
        return self._targets_at(self.query_points(config), config)

    def _targets_at(self, points: np.ndarray, config: GraspingConfig) -> np.ndarray:
        key = (points.tobytes(), config.num_threads)
        if key not in self._targets:
            self._targets[key] = demo_targets(self.model, self.demos, points, config)
            self.encodings += 1
        return self._targets[key]

    def references(self) -> dict[str, str]:
        return {"lndf_weights_sha256": self.weights_sha256, "demos_sha256": self.demos_sha256}


@dataclass(eq=False)
class KinematicsResources:
    arm: PandaArm

    @staticmethod
    def load() -> KinematicsResources:
        return KinematicsResources(PandaArm.load())


@dataclass(frozen=True, eq=False)
class HeldResources:
    """The second look's: the robot, and points on its links' surfaces (its self-filter)."""

    robot: RobotModel
    surface: dict[str, np.ndarray]

    @staticmethod
    def load() -> HeldResources:
        robot = panda_model()
        return HeldResources(robot, robot_surface_points(robot))


class Resources:
    """The parts of every stage. A part not given is loaded from `config` when first used."""

    def __init__(
        self,
        config: Config,
        *,
        perception: PerceptionResources | None = None,
        grasping: GraspResources | None = None,
        kinematics: KinematicsResources | None = None,
    ) -> None:
        self.config = config
        self._perception, self._grasping, self._kinematics = perception, grasping, kinematics
        self._held: HeldResources | None = None

    @staticmethod
    def load(config: Config) -> Resources:
        """Every part the config's stages use, loaded now: a bad path fails here, not mid-run."""
        resources = Resources(config)
        resources.perception, resources.grasping, resources.kinematics  # noqa: B018 (loads them)
        if config.held.enabled:
            resources.held  # noqa: B018
        return resources

    @property
    def perception(self) -> PerceptionResources:
        if self._perception is None:
            self._perception = PerceptionResources.load(self.config.perception)
        return self._perception

    @property
    def grasping(self) -> GraspResources:
        if self._grasping is None:
            self._grasping = GraspResources.load(self.config.grasping)
        return self._grasping

    @property
    def kinematics(self) -> KinematicsResources:
        if self._kinematics is None:
            self._kinematics = KinematicsResources.load()
        return self._kinematics

    @property
    def held(self) -> HeldResources:
        if self._held is None:
            self._held = HeldResources.load()
        return self._held

    def metadata(self) -> dict[str, str]:
        """The hashes and names of the weights, demos and models, for the log's `models` record."""
        return {**self.grasping.references(), **self.perception.references()}
