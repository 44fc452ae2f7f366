"""Config of the perception stage."""

from typing import Literal

from pydantic import Field

from ballpit.configbase import Section

DEFAULT_PROMPTS = {
    "mug": "a coffee mug with a handle",
    "basket": "a basket with a handle",
    "bowl": "a bowl with a handle",
}


class PerceptionConfig(Section):
    backend: Literal["geometric", "grounded_sam", "oracle"] = "geometric"
    prompts: dict[str, str] = Field(default_factory=lambda: dict(DEFAULT_PROMPTS))
    box_threshold: float = Field(0.3, ge=0.0, le=1.0)
    text_threshold: float = Field(0.3, ge=0.0, le=1.0)
    detector: str = "IDEA-Research/grounding-dino-tiny"
    segmenter: str = "facebook/sam-vit-base"
    allow_download: bool = False
    outlier_neighbors: int = Field(20, ge=1)
    outlier_std_ratio: float = Field(1.5, gt=0.0)
    voxel_size: float = Field(0.0, ge=0.0)
    num_points: int = Field(2048, ge=16)
