"""The names of the pipeline's stages, in the order an episode runs them: light to import (the
stage table itself imports the pipeline and torch), so a command can check a stage name at once."""

from typing import Literal

StageName = Literal["perception", "grasping", "kinematics"]
PIPELINE: tuple[StageName, ...] = ("perception", "grasping", "kinematics")
