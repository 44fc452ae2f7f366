"""Config of the perception stage: backend, prompts, the paper's crop, and the geometric prior.

The flat keys are shared by every backend (the paper's thresholds and outlier removal, the size of
the cloud handed to grasping); `geometric` holds the depth-only segmenter's workspace prior.
"""

import re
from typing import Literal

from pydantic import Field, field_validator

from ballpit.configbase import Section
from ballpit.errors import ConfigError

DEFAULT_PROMPTS = {
    "mug": "a coffee mug with a handle",
    "basket": "a basket with a handle",
    "bowl": "a bowl with a handle",
}

Vec3 = tuple[float, float, float]

# The form of a device string torch takes for the grounded_sam models: a kind (cpu, cuda, mps,
# xpu, hpu, npu, ...), and an index after a colon; whether this machine has it is checked up front.
_DEVICE = re.compile(r"[a-z][a-z_]*(:\d+)?")


class GeometricConfig(Section):
    """Segmentation from depth alone: floor plane, connected clusters, a workspace prior.

    The floor is the dominant plane whose normal is within `floor_max_tilt_deg` of world z (RANSAC
    over `floor_sample_points` points, `floor_iterations` hypotheses, inliers within
    `floor_inlier_distance`); points less than `floor_margin` above it are floor. What remains
    within `workspace_radius` (horizontally) of `expected_position` and below
    `workspace_max_height` above the floor is clustered by connected occupied voxels of
    `cluster_voxel_size`. The container is the cluster nearest to `expected_position` among those
    with at least `min_cluster_points` points that reach down to within `max_base_height` of the
    floor (an upright container stands on it; the hand or a ball in flight does not).

    Balls of `ball_radius` (keep it equal to `world.ball_radius`; 0 turns this off) resting in the
    container join its cluster; a ball is found where at least `ball_min_votes` surface points
    agree on its centre (normals from depth differences, not across jumps above
    `normal_max_step`) while facing many ways (their mean normal shorter than
    `ball_max_mean_normal`: about 0.6-0.75 on a ball seen from above, over 0.85 on the
    containers' walls and handle strips), and points within `ball_radius + ball_margin` of it
    are dropped.
    """

    expected_position: Vec3 = (0.5, 0.0, 0.0)
    workspace_radius: float = Field(0.3, gt=0.0)
    workspace_max_height: float = Field(0.5, gt=0.0)
    floor_sample_points: int = Field(5000, ge=100)
    floor_iterations: int = Field(200, ge=1)
    floor_inlier_distance: float = Field(0.002, gt=0.0)
    floor_max_tilt_deg: float = Field(10.0, ge=0.0, le=90.0)
    floor_margin: float = Field(0.003, ge=0.0)
    cluster_voxel_size: float = Field(0.01, gt=0.0)
    min_cluster_points: int = Field(200, ge=1)
    max_base_height: float = Field(0.03, ge=0.0)
    ball_radius: float = Field(0.012, ge=0.0)
    ball_min_votes: int = Field(60, ge=3)
    ball_max_mean_normal: float = Field(0.82, gt=0.0, le=1.0)
    ball_margin: float = Field(0.003, ge=0.0)
    normal_max_step: float = Field(0.01, gt=0.0)


class PerceptionConfig(Section):
    """The perception stage.

    `backend`: `geometric` (depth only, no weights), `grounded_sam` (Grounding DINO boxes from the
    prompt, then SAM; weights from `detector` / `segmenter`, a local directory or a model id in the
    local Hugging Face cache, downloaded only when `allow_download`), or `oracle` (the simulator's
    mask: ground truth, an upper bound). `device` runs the grounded_sam models ("cpu", "cuda").

    The crop (all backends): statistical outlier removal over each mask's points
    (`outlier_neighbors`, `outlier_std_ratio`; on at most `outlier_max_points` of them, drawn from
    the seed, 0 for all) bounds the depth range of the mask's 3-D box; `voxel_size` > 0 thins the
    merged cloud; a cloud of fewer than `min_points` is a failure; grasping gets `num_points`.
    """

    backend: Literal["geometric", "grounded_sam", "oracle"] = "geometric"
    prompts: dict[str, str] = Field(default_factory=lambda: dict(DEFAULT_PROMPTS))
    box_threshold: float = Field(0.3, ge=0.0, le=1.0)
    text_threshold: float = Field(0.3, ge=0.0, le=1.0)
    detector: str = "IDEA-Research/grounding-dino-tiny"
    segmenter: str = "facebook/sam-vit-base"
    allow_download: bool = False
    device: str = "cpu"
    outlier_neighbors: int = Field(20, ge=1)
    outlier_std_ratio: float = Field(1.5, gt=0.0)
    outlier_max_points: int = Field(4000, ge=0)
    voxel_size: float = Field(0.0, ge=0.0)
    min_points: int = Field(100, ge=1)
    num_points: int = Field(2048, ge=16)
    geometric: GeometricConfig = Field(default_factory=GeometricConfig)

    @field_validator("device")
    @classmethod
    def _a_torch_device(cls, device: str) -> str:
        if not _DEVICE.fullmatch(device):
            raise ValueError("not a device string: a kind (cpu, cuda, mps, xpu, ...) and an index after a colon (cuda:1)")
        return device

    @field_validator("prompts")
    @classmethod
    def _prompts_say_something(cls, prompts: dict[str, str]) -> dict[str, str]:
        empty = [name for name, text in prompts.items() if not text.strip()]
        if empty:
            raise ValueError(f"the prompt of {', '.join(map(repr, empty))} is empty: the detector would find nothing to look for")
        return prompts

    def prompt(self, object_class: str) -> str:
        """The text prompt of `object_class`."""
        if object_class not in self.prompts:
            raise ConfigError(f"no prompt for class '{object_class}' in perception.prompts (have: {', '.join(self.prompts)})")
        return self.prompts[object_class]
