"""Config sections of the simulated world, its cameras and the episode runner."""

from typing import Literal

from pydantic import Field

from ballpit.configbase import Section

Vec3 = tuple[float, float, float]


class WorldConfig(Section):
    """The PyBullet scene: robot at the origin, a container, balls and a ball pit."""

    gui: bool = False
    time_step_hz: int = Field(240, ge=60, le=2000)
    object_class: Literal["mug", "basket", "bowl"] = "mug"
    container_position: Vec3 = (0.5, 0.0, 0.0)
    yaw_range_deg: tuple[float, float] = (-180.0, 180.0)
    num_balls: int = Field(1, ge=0, le=20)
    ball_radius: float = Field(0.012, gt=0.003, le=0.05)
    ball_drop_height_range: tuple[float, float] = (0.05, 0.15)
    ball_pit_position: Vec3 = (0.0, 0.55, 0.0)
    ball_pit_size: Vec3 = (0.30, 0.30, 0.12)
    friction_static: float = Field(1.2, ge=0.0)
    friction_dynamic: float = Field(0.8, ge=0.0)


class CameraConfig(Section):
    """One RGB-D camera looking at `target` from `position`."""

    name: str
    position: Vec3
    target: Vec3 = (0.5, 0.0, 0.05)
    width: int = Field(640, ge=16, le=4096)
    height: int = Field(480, ge=16, le=4096)
    fov_deg: float = Field(45.0, gt=1.0, lt=179.0)
    near: float = Field(0.1, gt=0.0)
    far: float = Field(10.0, gt=0.0)


def _default_cameras() -> tuple[CameraConfig, ...]:
    # The paper's three cameras, around and above the container (none below it).
    return (
        CameraConfig(name="left", position=(0.5, -0.6, 0.8)),
        CameraConfig(name="front", position=(1.0, 0.0, 0.8)),
        CameraConfig(name="right", position=(0.5, 0.7, 0.8)),
    )


class CamerasConfig(Section):
    cameras: tuple[CameraConfig, ...] = Field(default_factory=_default_cameras)


class EpisodeConfig(Section):
    """How long an episode runs and what the log keeps."""

    duration_s: float = Field(40.0, gt=0.0, le=600.0)
    seed: int = Field(0, ge=0)
    joint_log_decimation: int = Field(1, ge=1, le=240)
