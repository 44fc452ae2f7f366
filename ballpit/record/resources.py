"""What the stages need that is loaded once per process: weights, demos, query points, models.

Each is named in every episode log by its content hash (`metadata()` and the stage records'
references), so a log says exactly which weights and demos made it.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ballpit.config import Config
from ballpit.datasets.demos import DemoSet, default_demo_path
from ballpit.errors import UserError
from ballpit.pipeline.grasping.model import LNDF, load_model
from ballpit.pipeline.grasping.query_points import query_points_from_config
from ballpit.pipeline.grasping.stage import GraspDemo
from ballpit.pipeline.robot import PandaArm
from ballpit.pipeline.perception.backends.grounded_sam import GroundedSamModels, load_models

WEIGHTS_DIR = Path(__file__).resolve().parent.parent / "assets" / "weights"
DEFAULT_WEIGHTS = WEIGHTS_DIR / "lndf.safetensors"


def weights_path(name: str) -> Path:
    path = DEFAULT_WEIGHTS if name == "default" else Path(name)
    if not path.is_file():
        hint = " (the package ships none yet: train them with `ballpit train lndf`)" if name == "default" else ""
        raise UserError(f"grasping.weights: no weights file at {path}{hint}")
    return path


def demos_path(name: str) -> Path:
    path = default_demo_path() if name == "default" else Path(name)
    if not path.is_file():
        raise UserError(f"grasping.demos: no demo set at {path}")
    return path


def grasp_demos(demo_set: DemoSet) -> list[GraspDemo]:
    """The demo set as the grasp stage takes it: clouds and world_from_grasp frames."""
    return [GraspDemo(cloud, pose) for cloud, pose in zip(demo_set.clouds, demo_set.grasp_world)]


@dataclass
class Resources:
    model: LNDF
    weights_sha256: str
    demos: list[GraspDemo]
    demos_sha256: str
    query_points: np.ndarray
    arm: PandaArm
    gsam: GroundedSamModels | None = None
    gsam_names: tuple[str, str] = ("", "")

    @staticmethod
    def load(config: Config) -> Resources:
        model, weights_hash = load_model(weights_path(config.grasping.weights))
        demos_file = demos_path(config.grasping.demos)
        demo_set = DemoSet.load(demos_file)
        gsam = load_models(config.perception) if config.perception.backend == "grounded_sam" else None
        return Resources(
            model=model,
            weights_sha256=weights_hash,
            demos=grasp_demos(demo_set),
            demos_sha256=hashlib.sha256(demos_file.read_bytes()).hexdigest(),
            query_points=query_points_from_config(config.grasping),
            arm=PandaArm.load(),
            gsam=gsam,
            gsam_names=(config.perception.detector, config.perception.segmenter) if gsam else ("", ""),
        )

    def grasp_references(self) -> dict[str, str]:
        return {"lndf_weights_sha256": self.weights_sha256, "demos_sha256": self.demos_sha256}

    def perception_references(self) -> dict[str, str]:
        detector, segmenter = self.gsam_names
        return {"detector": detector, "segmenter": segmenter} if self.gsam else {}

    def metadata(self) -> dict[str, str]:
        return {**self.grasp_references(), **self.perception_references()}
