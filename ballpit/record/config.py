"""Config sections of the simulated world, its cameras, the episode runner and the demonstrator."""

from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import Field, field_validator

from ballpit.configbase import Section
from ballpit.pipeline.robot import READY

Vec3 = tuple[float, float, float]
Vec7 = tuple[float, float, float, float, float, float, float]


class WorldConfig(Section):
    """The PyBullet scene: robot at the origin, a container, balls and a ball pit.

    The container (`ballpit.record.scene.container_for`) is instance number `object_instance` of
    `object_class` in `object_split` (None: the episode seed is the number), its dimensions drawn
    from the `object_sizes` ranges ("compact", the default: mugs up to 11.5 cm tall, bowls up to
    17 cm, baskets up to 18 cm, what every log recorded before the key existed was made with;
    "real": the sizes of real containers, mugs up to 15 cm tall, bowls up to 25 cm, baskets up to
    33 cm; `ballpit.datasets.containers.SIZE_RANGES`), or, when set, the
    external mesh `object_mesh` (OBJ, STL or URDF; `ballpit.datasets.external`), turned by
    `object_upright_rpy_deg`, scaled by `object_scale`, then turned so that `object_up_axis` of the
    turned mesh points up ("auto": the axis that gives it the largest cavity, recorded in the
    episode card), with an optional handle grasp frame `object_handle_frame` (x, y, z, qx, qy, qz,
    qw of the EE frame in the object frame). Its collision pieces come from `decomposition`:
    CoACD (concavity `coacd_threshold`: smaller is finer and slower) or PyBullet's VHACD (voxel
    `vhacd_resolution`); both are computed once per mesh and setting, and cached.

    Friction: PyBullet has one lateral coefficient per body and multiplies the two bodies'
    coefficients at a contact. The container gets `friction_dynamic` (or `friction_static` when
    `lateral_friction` = "static"); the floor, ball pit, robot and balls get 1.0, so every contact
    with the container has exactly that coefficient. The default is the dynamic one because
    PyBullet's solver bounds sticking and sliding friction by the same coefficient: the lower one
    never overstates how well a grasp holds.
    """

    gui: bool = False
    time_step_hz: int = Field(240, ge=60, le=2000)
    solver_iterations: int = Field(50, ge=1, le=1000)
    object_class: Literal["mug", "basket", "bowl", "cup", "bottle", "box"] = "mug"
    object_instance: int | None = Field(None, ge=0)
    object_split: Literal["demo", "train", "eval"] = "eval"
    object_sizes: Literal["real", "compact"] = "compact"
    object_mesh: str | None = None
    object_scale: float = Field(1.0, gt=0.0)
    object_upright_rpy_deg: Vec3 = (0.0, 0.0, 0.0)
    object_up_axis: Literal["auto", "+x", "-x", "+y", "-y", "+z", "-z", "x", "y", "z"] = "auto"
    decomposition: Literal["coacd", "vhacd"] = "coacd"
    coacd_threshold: float = Field(0.05, ge=0.01, le=1.0)
    vhacd_resolution: int = Field(100_000, ge=10_000, le=64_000_000)
    object_handle_frame: Vec7 | None = None
    # The container's mass (kg), its centre of mass kept and its inertia scaled with it; None:
    # its collision pieces' volume at the class's density (procedural containers: 800 kg/m^3
    # for baskets, 1800 for mugs and bowls) or, for an external mesh, at 1000 kg/m^3. The pieces
    # of an open shell are solids the decomposition made (their volume changes with
    # `coacd_threshold`), so such a mesh weighs what a solid of their volume would: the corpus's
    # 33 cm basket 1.08 kg. `ballpit datasets inspect` prints the mass; give the real one here.
    object_mass: float | None = Field(None, gt=0.0, le=50.0)
    container_position: Vec3 = (0.5, 0.0, 0.0)
    yaw_range_deg: tuple[float, float] = (-180.0, 180.0)
    num_balls: int = Field(1, ge=0, le=20)
    ball_radius: float = Field(0.012, gt=0.003, le=0.05)
    ball_mass: float = Field(0.01, gt=0.0)
    ball_rolling_friction: float = Field(0.0005, ge=0.0)
    ball_drop_height_range: tuple[float, float] = (0.05, 0.15)
    ball_pit_position: Vec3 = (0.0, 0.55, 0.0)
    ball_pit_size: Vec3 = (0.30, 0.30, 0.12)
    ball_pit_wall: float = Field(0.01, gt=0.0, le=0.05)
    friction_static: float = Field(1.2, ge=0.0)
    friction_dynamic: float = Field(0.8, ge=0.0)
    lateral_friction: Literal["dynamic", "static"] = "dynamic"
    robot_home: Vec7 = READY
    gripper_force: float = Field(40.0, gt=0.0, le=140.0)

    @field_validator("yaw_range_deg", "ball_drop_height_range")
    @classmethod
    def _range_ordered(cls, value: tuple[float, float]) -> tuple[float, float]:
        if value[0] > value[1]:
            raise ValueError(f"the range [{value[0]:g}, {value[1]:g}] runs backwards: give [low, high]")
        return value


@dataclass(frozen=True)
class PitFootprint:
    """The ball pit's interior seen from above (world metres): inside its walls."""

    centre: tuple[float, float]
    half_size: tuple[float, float]

    @staticmethod
    def of(config: WorldConfig) -> "PitFootprint":
        sx, sy, _ = config.ball_pit_size
        x, y, _ = config.ball_pit_position
        return PitFootprint((x, y), (sx / 2 - config.ball_pit_wall, sy / 2 - config.ball_pit_wall))

    def covers(self, positions: np.ndarray) -> np.ndarray:
        """For each of (N, 3) points, whether its horizontal position lies inside the footprint."""
        off = np.abs(np.asarray(positions).reshape(-1, 3)[:, :2] - np.array(self.centre))
        return (off[:, 0] < self.half_size[0]) & (off[:, 1] < self.half_size[1])

    def outside_m(self, position: np.ndarray) -> float:
        """How far (m) the point's horizontal position lies outside the footprint (0 over it)."""
        off = np.abs(np.asarray(position, dtype=np.float64)[:2] - self.centre) - self.half_size
        return float(np.linalg.norm(np.maximum(off, 0.0)))


def in_ball_pit(positions: np.ndarray, config: WorldConfig) -> np.ndarray:
    """For each of (N, 3) ball centres, whether it lies in the ball pit's interior (over its
    footprint, above the floor, below the walls' top): the world's success test, usable on
    logged positions."""
    height = np.asarray(positions).reshape(-1, 3)[:, 2] - config.ball_pit_position[2]
    return PitFootprint.of(config).covers(positions) & (height > config.ball_pit_wall) & (height < config.ball_pit_size[2])


def ball_pit_boxes(size: Vec3, wall: float) -> tuple[np.ndarray, np.ndarray]:
    """(centres, half sizes) (5, 3) of the ball pit's floor and four walls in the pit frame
    (origin at the floor's centre), for a pit of outer `size` with walls `wall` thick: what the
    world builds the pit from and the view draws."""
    sx, sy, sz = size
    t = wall
    centres = [(0.0, 0.0, t / 2), (sx / 2 - t / 2, 0.0, sz / 2), (-sx / 2 + t / 2, 0.0, sz / 2),
               (0.0, sy / 2 - t / 2, sz / 2), (0.0, -sy / 2 + t / 2, sz / 2)]
    halves = [(sx / 2, sy / 2, t / 2), (t / 2, sy / 2, sz / 2), (t / 2, sy / 2, sz / 2),
              (sx / 2 - t, t / 2, sz / 2), (sx / 2 - t, t / 2, sz / 2)]
    return np.array(centres, dtype=np.float64), np.array(halves, dtype=np.float64)


class CameraConfig(Section):
    """One RGB-D camera looking at `target` from `position`; `fov_deg` is the vertical one."""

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
    # At least one: with none every episode ended as `timeout_or_crash`, with nothing to perceive.
    cameras: tuple[CameraConfig, ...] = Field(default_factory=_default_cameras, min_length=1)


class EpisodeConfig(Section):
    """How long an episode runs and what the log keeps."""

    duration_s: float = Field(40.0, gt=0.0, le=600.0)
    # Where the grasp comes from: the L-NDF stage, or the container's ground-truth handle grasp
    # (an oracle that isolates kinematics and pouring from grasp prediction).
    grasp: Literal["lndf", "ground_truth"] = "lndf"
    joint_log_decimation: int = Field(1, ge=1, le=240)
    # Stop once the plan has ended and the arm, the balls and the container (at rest or held
    # in the gripper) have been still for `settled_window_s` (`runner._Settled`): nothing can
    # change the outcome after that. The moment is logged either way (a `settled` event).
    # Proven on 105 evaluation episodes (35 per class, seed 0) run to their duration: at the
    # settled instant every outcome was already the final one, no event came after it, no
    # ball moved more than 0.03 mm (`scripts/settle_check.py`); it saves about 10.7 s of 40.
    stop_when_settled: bool = True
    # Stop earlier still, once the pour is over: the plan has reached `return` (the container
    # level again over the pit, held there `unpour_hold_s`) and every ball has been still for
    # `settled_window_s`. What is left of the plan carries the container away from the pit and
    # the arm home: a ball in the pit, on the floor or in the level container stays where it is.
    # The moment is logged either way (a `poured` event). Checked before it was the default on
    # 300 episodes run with it off (a what-if of Table II at seed 1218, `grasping.num_inits=16`;
    # `scripts/settle_check.py RUN --event poured`): 298 reached it, and the balls in the pit there
    # were the final ones in every one; after it came only 3 joint-limit warnings during `return`,
    # all in successes (planned ones, session 17 found: the kinematics stage writes them when it
    # plans, so a stopped log has them too). It saves the return and home moves, about 6 s of
    # simulation (the settled stop came at about 29 s), with the container in the hand.
    stop_when_poured: bool = True
    # Stop earlier still, once the pour has begun and every ball has lain in the ball pit (out of
    # the container, by the world's own test) and still for `settled_window_s`: that is the
    # outcome the episode ends with, whatever the rest of the plan does above the pit. The moment
    # is logged either way (a `landed` event); an episode whose balls do not all land runs on to
    # the stops above. What the log then lacks is the tilt back and the return as simulated (the
    # plan's own events for them, written when it is made, stay). Checked before it was the
    # default on Table II at seed 2046 (300 episodes recorded with it off, at 12d9d2a;
    # `scripts/settle_check.py RUN --event landed`): all 300 reached it, at 16 s median against
    # the poured stop's 23.2 s, each with the outcome it ended with and no event after it.
    stop_when_landed: bool = True
    settled_window_s: float = Field(0.5, gt=0.0, le=10.0)


class DemonstrationConfig(Section):
    """The scripted demonstrator: which grasp target, on which instances, and its motion.

    `target` names the container's grasp frames to use ("handle", or "rim" for the paper's bowl
    rim demos); demos are recorded on the `demo` split of `object_class`, from `first_index` on,
    keeping only attempts whose lift holds, until `num_demos` are kept or `max_attempts` tried.
    """

    target: Literal["handle", "rim"] = "handle"
    object_class: Literal["mug", "basket", "bowl", "cup", "bottle", "box"] = "mug"  # every class has a rim
    num_demos: int = Field(10, ge=1, le=1000)
    max_attempts: int = Field(30, ge=1, le=10000)
    first_index: int = Field(0, ge=0)
    num_balls: int = Field(0, ge=0, le=20)
    settle_s: float = Field(1.0, ge=0.0)
    approach_distance: float = Field(0.10, gt=0.0, le=0.5)
    approach_s: float = Field(2.5, gt=0.0)
    descend_s: float = Field(1.5, gt=0.0)
    close_s: float = Field(0.8, gt=0.0)
    lift_height: float = Field(0.15, gt=0.0, le=0.5)
    lift_s: float = Field(2.0, gt=0.0)
    hold_s: float = Field(1.0, ge=0.0)
    min_lift_fraction: float = Field(0.8, gt=0.0, le=1.0)
    cloud_points: int = Field(2048, ge=16)
