"""The scripted demonstrator: grasps made from ground-truth grasp frames, executed in the world.

For one container it picks a grasp frame of the configured target ("handle", or "rim"), moves the
hand above it, descends, closes, lifts and holds, all in closed loop in the simulator, and keeps
the demo only if the lift holds the object. What it returns is what the grasping stage learns
from: the partial cloud of the three cameras (deprojected through the ground-truth mask, until the
perception stage exists), the grasp pose in the world and object frames, and the query points.

    results = list(attempt_demos(config, DemonstrationConfig()))
    demo_set = make_demo_set(results, config, DemonstrationConfig())

`regenerate_default_demos()` rebuilds the shipped `assets/demos/mug_handle.npz`, bit for bit.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from ballpit.config import Config
from ballpit.datasets.containers import Container
from ballpit.datasets.demos import DemoSet, default_demo_path
from ballpit.datasets.splits import SPLIT_CLASSES, split_container
from ballpit.log.types import CameraFrame, PointCloud, Pose
from ballpit.pipeline.grasping.query_points import query_points_from_config
from ballpit.record.cameras import capture, deproject
from ballpit.record.config import CamerasConfig, DemonstrationConfig, WorldConfig
from ballpit.record.world import World

# After a motion, the hand is given this long to catch up with the last command.
SETTLE_AFTER_MOVE_S = 0.3


@dataclass(eq=False)
class DemoResult:
    """One attempt. `grasp_world` / `grasp_object` are the measured EE pose once the fingers
    closed (frame_id "world" / the instance name); `object_pose` is the object when the cameras
    fired; `rise` how far the object went up during the lift (m)."""

    container: Container
    seed: int
    success: bool
    reason: str
    grasp_world: Pose
    grasp_object: Pose
    object_pose: Pose
    cloud: PointCloud
    query_points: np.ndarray
    frames: list[CameraFrame]
    rise: float


def _translate(offset) -> np.ndarray:
    m = np.eye(4)
    m[:3, 3] = offset
    return m


def choose_grasp(container: Container, target: str, world_from_object: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """The world EE pose, among all frames of `target` and their symmetric equivalents, whose
    orientation is closest to `reference` (a 3x3 rotation: the hand's at home), so the wrist
    turns as little as possible."""
    if target not in container.grasps:
        raise ValueError(f"{container.name} has no '{target}' grasp frames (has: {', '.join(container.grasps)})")
    candidates = np.concatenate([world_from_object @ g.equivalents() for g in container.grasps[target]])
    angles = [Rotation.from_matrix(reference.T @ c[:3, :3]).magnitude() for c in candidates]
    return candidates[int(np.argmin(angles))]


def observe(world: World, cameras: CamerasConfig, num_points: int, seed: int) -> tuple[list[CameraFrame], PointCloud]:
    """Frames of every camera and the object's partial cloud: the ground-truth-masked points of
    all cameras, subsampled to `num_points` (without replacement when there are enough)."""
    frames = capture(world, cameras)
    points = np.concatenate([deproject(f, f.gt_mask == world.container_body) for f in frames])
    if len(points) == 0:
        raise RuntimeError(f"no camera sees {world.container.name}")
    rng = np.random.default_rng(seed)
    index = rng.choice(len(points), size=num_points, replace=len(points) < num_points)
    return frames, PointCloud(xyz=points[np.sort(index)].astype(np.float32), frame_id="world", stamp=world.time)


def move_hand(world: World, target: np.ndarray, duration: float) -> None:
    """Move `panda_hand` to `target` (4x4) along a straight line with a smooth time profile,
    re-solving IK from the measured joints at every step, then let it catch up."""
    start = world.hand_pose().matrix()
    steps = max(1, round(duration * world.config.time_step_hz))
    t = np.arange(1, steps + 1) / steps
    s = 3 * t**2 - 2 * t**3  # smoothstep: zero speed at both ends
    positions = (1 - s)[:, None] * start[:3, 3] + s[:, None] * target[:3, 3]
    quaternions = Slerp([0.0, 1.0], Rotation.from_matrix([start[:3, :3], target[:3, :3]]))(s).as_quat()
    for position, quaternion in zip(positions, quaternions):
        world.command_arm(world.inverse_kinematics(Pose(position, quaternion)))
        world.step()
    world.step(round(SETTLE_AFTER_MOVE_S * world.config.time_step_hz))


def _execute(world: World, hand_target: np.ndarray, demo: DemonstrationConfig) -> tuple[np.ndarray, np.ndarray, float]:
    """Approach, descend, close, lift, hold. Returns the measured hand and object poses once
    closed, and the object's rise."""
    hz = world.config.time_step_hz
    above = hand_target @ _translate((0.0, 0.0, -demo.approach_distance))  # back off along the approach
    world.open_gripper()
    move_hand(world, above, demo.approach_s)
    move_hand(world, hand_target, demo.descend_s)
    world.close_gripper()
    world.step(round(demo.close_s * hz))
    hand, obj = world.hand_pose().matrix(), world.container_pose().matrix()
    lifted = hand.copy()
    lifted[2, 3] += demo.lift_height
    move_hand(world, lifted, demo.lift_s)
    world.step(round(demo.hold_s * hz))
    return hand, obj, float(world.container_pose().position[2] - obj[2, 3])


def grasp_and_lift(world: World, demo: DemonstrationConfig, hand_offset) -> tuple[np.ndarray, np.ndarray, float]:
    """Grasp the world's container by the `demo.target` frame that turns the wrist least, then
    lift and hold it. Returns the measured EE pose and object pose (4x4, world) once the fingers
    closed, and how far the object rose."""
    ee_target = choose_grasp(world.container, demo.target, world.container_pose().matrix(),
                             world.hand_pose().matrix()[:3, :3])
    hand, obj, rise = _execute(world, ee_target @ _translate(hand_offset), demo)
    return hand @ np.linalg.inv(_translate(hand_offset)), obj, rise


def record_demo(
    container: Container,
    world_config: WorldConfig,
    cameras: CamerasConfig,
    demo: DemonstrationConfig,
    seed: int,
    hand_offset,
    query_points: np.ndarray,
    cache_dir: Path | None = None,
) -> DemoResult:
    """One demonstration on `container`, the scene drawn from `seed`."""
    world_config = world_config.model_copy(update={"num_balls": demo.num_balls})
    with World.build(world_config, container, seed, cache_dir) as world:
        world.step(round(demo.settle_s * world_config.time_step_hz))
        object_pose = world.container_pose()
        frames, cloud = observe(world, cameras, demo.cloud_points, seed)
        ee, obj, rise = grasp_and_lift(world, demo, hand_offset)
        held = world.fingers_touching()
    success = held and rise >= demo.min_lift_fraction * demo.lift_height
    reason = "held" if success else ("dropped" if not held else f"rose only {rise:.3f} m")
    return DemoResult(
        container=container,
        seed=seed,
        success=success,
        reason=reason,
        grasp_world=Pose.from_matrix(ee),
        grasp_object=Pose.from_matrix(np.linalg.inv(obj) @ ee, frame_id=container.name),
        object_pose=object_pose,
        cloud=cloud,
        query_points=query_points,
        frames=frames,
        rise=rise,
    )


def demo_split(object_class: str) -> str:
    """The split demos of `object_class` are recorded on: mugs the demo split's, other classes
    (e.g. bowls for rim demos) the training split's, so that demos never touch evaluation
    instances."""
    return "demo" if object_class in SPLIT_CLASSES["demo"] else "train"


def attempt_demos(config: Config, demo: DemonstrationConfig, cache_dir: Path | None = None) -> Iterator[DemoResult]:
    """Attempts on instances of `demo.object_class`, from `demo.first_index` on, until
    `demo.num_demos` have held or `demo.max_attempts` were made, on the instances of
    `demo_split`. The scene of each attempt is drawn from the instance's seed."""
    query_points = query_points_from_config(config.grasping)
    split = demo_split(demo.object_class)
    kept = 0
    for index in range(demo.first_index, demo.first_index + demo.max_attempts):
        if kept == demo.num_demos:
            return
        container = split_container(split, demo.object_class, index, config.world.object_sizes)
        result = record_demo(container, config.world, config.cameras, demo, container.seed,
                             config.kinematics.hand_offset, query_points, cache_dir)
        kept += result.success
        yield result


def make_demo_set(results: list[DemoResult], config: Config, demo: DemonstrationConfig) -> DemoSet:
    """The demo set of the attempts that held."""
    kept = [r for r in results if r.success]
    if not kept:
        raise RuntimeError("no demonstration held")
    return DemoSet(
        target=demo.target,
        clouds=np.stack([r.cloud.xyz for r in kept]),
        grasp_world=np.stack([r.grasp_world.matrix() for r in kept]),
        grasp_object=np.stack([r.grasp_object.matrix() for r in kept]),
        object_poses=np.stack([r.object_pose.matrix() for r in kept]),
        query_points=kept[0].query_points,
        hand_offset=tuple(config.kinematics.hand_offset),
        instances=[r.container.name for r in kept],
        seeds=[r.seed for r in kept],
        meta={
            "attempts": len(results),
            "held": len(kept),
            "demonstration": demo.model_dump(mode="json"),
            "world": config.world.model_dump(mode="json"),
            "cameras": config.cameras.model_dump(mode="json"),
            "grasping": config.grasping.model_dump(mode="json"),
        },
    )


def regenerate_default_demos(path: Path | None = None, config: Config | None = None,
                             demo: DemonstrationConfig | None = None) -> tuple[DemoSet, list[DemoResult]]:
    """Rebuild the shipped demo set (default config: 10 mug-handle demos) and write it to `path`
    (default: the shipped file). Deterministic: the same inputs give the same file bytes."""
    config = config or Config()
    demo = demo or DemonstrationConfig()
    results = list(attempt_demos(config, demo))
    demo_set = make_demo_set(results, config, demo)
    demo_set.save(path or default_demo_path(demo.target, demo.object_class))
    return demo_set, results
