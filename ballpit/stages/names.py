"""The names of the pipeline's stages, in the order an episode runs them: light to import (the
stage table itself imports the pipeline and torch), so a command can check a stage name at once."""

from typing import Literal

StageName = Literal["perception", "grasping", "kinematics", "held", "repour"]
PIPELINE: tuple[StageName, ...] = ("perception", "grasping", "kinematics")
# The second look's stages (`held.enabled`), run during execution at the end of the lift.
SECOND_LOOK: tuple[StageName, ...] = ("held", "repour")
# The config section each stage is passed (and a re-run's overrides may leave out): its own name,
# but the re-planned pour's, which is planned with the kinematics settings.
SECTIONS: dict[str, str] = {"perception": "perception", "grasping": "grasping", "kinematics": "kinematics",
                            "held": "held", "repour": "kinematics"}
