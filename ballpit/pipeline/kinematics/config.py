"""Config of the kinematics stage (differential IK and the pour state machine)."""

from pydantic import Field

from ballpit.configbase import Section


class KinematicsConfig(Section):
    damping: float = Field(0.05, gt=0.0)
    max_joint_velocity: float = Field(1.5, gt=0.0)
    hand_offset: tuple[float, float, float] = (0.0, 0.0, -0.1)
    pour_angle_deg: float = Field(120.0, ge=0.0, le=180.0)
    pour_axis: tuple[float, float, float] = (1.0, 0.0, 0.0)
    manipulability_threshold: float = Field(0.01, ge=0.0)
