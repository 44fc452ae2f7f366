"""Config of the L-NDF grasping stage."""

from typing import Literal

from pydantic import Field

from ballpit.configbase import Section


class GraspingConfig(Section):
    num_inits: int = Field(20, ge=1, le=1024)
    iterations: int = Field(500, ge=1, le=10000)
    learning_rate: float = Field(1e-2, gt=0.0)
    energy: Literal["l1", "cosine"] = "l1"
    num_query_points: int = Field(1000, ge=3)
    query_box_min: tuple[float, float, float] = (-0.04, -0.02, -0.05)
    query_box_max: tuple[float, float, float] = (0.04, 0.02, 0.02)
    weights: str = "default"
    demos: str = "default"
