"""The `held` stage: the container's motion since the first look, measured once it is lifted.

    estimate = measure_held(frames, cloud, closed_joints, joints, config=cfg, robot=panda_model())

Closing the fingers turns what they pinch into line with their pads, and a lifted container
turns and slides in the hand by as much as 50 degrees (`ballpit.pipeline.kinematics.pinch`); a
pour planned for the container as it stood on the table then tips it beside the pit. At the end
of the lift the cameras capture again (`frames`, the "held" look). Of their points, those of the
held container are what lies above the floor (`min_height`), within `reach` of the hand and
farther than `self_margin` from the robot's own surface (its links' meshes at the measured
`joints`, the robot's self-filter). The first look's cloud (`cloud`, the perception stage's),
carried rigidly with the hand from where it was when the fingers closed (`closed_joints`) to
where it is now, starts a point-to-plane ICP onto them (coarse to fine; `register`); the result is the
container's measured motion (world, from the first look to now), trusted when at least
`min_fitness` of the first cloud lies within the last ICP distance of the second look.

Pure: a function of the frames, the cloud and the joints (the simulator gives the joints, which
the stage record keeps), so that a replay re-runs it exactly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from ballpit.log.types import CameraFrame, PointCloud
from ballpit.pipeline.held.config import HeldConfig
from ballpit.pipeline.perception.geometry import deproject
from ballpit.pipeline.robot import HAND_LINK, JOINTS, RobotModel


@dataclass(frozen=True, eq=False)
class HeldEstimate:
    """The held container's motion since the first look, as the second look measured it.

    `motion` (4, 4): world transform taking the first look's cloud to where the container is
    now; `rigid` (4, 4): the same for a container carried rigidly with the hand since the fingers
    closed; `hand`, `closed_hand` (4, 4): world_from_hand (`panda_hand`) now and when the fingers
    had closed. `turn_deg` and `moved_m`: the container's move in the hand beyond the rigid carry,
    its turn about the hand's approach axis and how far its centre (the first cloud's) lies from
    where the rigid carry puts it. `fitness`, `rmse`: the registration's
    (share of the first cloud within the last ICP distance, and their RMS distance, m). `cloud`:
    the second look's points of the container. `ok` False (with `reason`) when it was not
    measured or not trusted; `motion` is then the rigid carry."""

    ok: bool
    reason: str
    motion: np.ndarray
    rigid: np.ndarray
    hand: np.ndarray
    closed_hand: np.ndarray
    fitness: float
    rmse: float
    points: int
    turn_deg: float
    moved_m: float
    cloud: PointCloud


def measure_held(
    frames: list[CameraFrame],
    cloud: PointCloud,
    closed_joints: np.ndarray,
    joints: np.ndarray,
    config: HeldConfig,
    *,
    robot: RobotModel,
    surface: dict[str, np.ndarray],
) -> HeldEstimate:
    """The stage (see the module docstring). `closed_joints`, `joints` (9,): every joint of the
    Panda (`robot.JOINTS`) measured when the fingers had closed and now; `surface`: points on
    each of `robot`'s links in its frame (`robot_surface_points`)."""
    if not frames:
        raise ValueError("no frames of the second look")
    poses = robot.link_poses(JOINTS, np.stack([np.asarray(closed_joints, np.float64), np.asarray(joints, np.float64)]))
    closed, hand = poses[HAND_LINK][0], poses[HAND_LINK][1]
    rigid = hand @ np.linalg.inv(closed)
    # The robot's root link stands at the world's origin (as the world loads it).
    links = {robot.root: np.eye(4), **{link: pose[1] for link, pose in poses.items()}}
    points = held_points(frames, links, hand, config, surface)
    stamp = max(f.stamp for f in frames)
    seen = PointCloud(points.astype(np.float32), frame_id="world", stamp=stamp)
    first = np.asarray(cloud.xyz, dtype=np.float64).reshape(-1, 3)

    def estimate(ok: bool, reason: str, motion: np.ndarray, fitness: float = float("nan"),
                 rmse: float = float("nan")) -> HeldEstimate:
        turn, moved = in_hand_move(motion, rigid, closed, first.mean(axis=0) if len(first) else np.zeros(3))
        return HeldEstimate(ok, reason, motion, rigid, hand, closed, fitness, rmse, len(points), turn, moved, seen)

    if len(points) < config.min_points:
        return estimate(False, f"the second look saw {len(points)} points of the held container "
                               f"(at least {config.min_points} needed)", rigid)
    if len(first) < config.min_points:
        return estimate(False, f"the first look's cloud has {len(first)} points (at least {config.min_points} needed)", rigid)
    # The first cloud thinned too (`source_voxel`): tens of thousands of points register no
    # better than a few thousand, and cost seconds.
    source = _thinned(first, config.source_voxel) if config.source_voxel > 0 else first
    motion, fitness, rmse = register(source, points, rigid, config)
    if fitness < config.min_fitness:
        return estimate(False, f"the registration is not trusted: fitness {fitness:.2f} (at least "
                               f"{config.min_fitness:g} needed)", rigid, fitness, rmse)
    return estimate(True, "", motion, fitness, rmse)


def held_points(frames: list[CameraFrame], links: dict[str, np.ndarray], hand: np.ndarray, config: HeldConfig,
                surface: dict[str, np.ndarray]) -> np.ndarray:
    """(N, 3) world points of the frames that may be the held container: above the floor,
    within reach of the hand, off the robot's surface (`surface`, link-frame points, with the
    links at `links`: world_from_link), thinned to one per `config.voxel`."""
    points = np.concatenate([deproject(f)[0] for f in frames]) if frames else np.zeros((0, 3))
    near = (points[:, 2] > config.min_height) & (np.linalg.norm(points - hand[:3, 3], axis=1) < config.reach)
    points = points[near]
    if len(points) and config.self_margin > 0:
        distance, _ = cKDTree(robot_surface(surface, links)).query(points, distance_upper_bound=config.self_margin)
        points = points[~np.isfinite(distance)]
    if len(points) and config.voxel > 0:
        points = _thinned(points, config.voxel)
    return points


def robot_surface(surface: dict[str, np.ndarray], links: dict[str, np.ndarray]) -> np.ndarray:
    """(M, 3) world points on the robot with each link at `links[link]` (`surface`: link-frame
    points, `robot_surface_points`)."""
    parts = [pts @ links[link][:3, :3].T + links[link][:3, 3] for link, pts in surface.items() if link in links]
    return np.concatenate(parts) if parts else np.zeros((0, 3))


def robot_surface_points(robot: RobotModel) -> dict[str, np.ndarray]:
    """Points on each link's visual meshes in the link frame, about `_SURFACE_SPACING` apart
    (about a second: loaded once, with the stage's resources)."""
    out: dict[str, list[np.ndarray]] = {}
    for visual in robot.visuals:
        scene = trimesh.load(visual.mesh_path, force="scene", process=False)
        for geometry in scene.dump():  # type: ignore[attr-defined]
            geometry.apply_scale(visual.scale)
            geometry.apply_transform(visual.origin)
            # Points over the whole surface (some meshes have faces many centimetres across), fixed
            # by the seed: the same surface in every process.
            count = int(np.ceil(2 * geometry.area / _SURFACE_SPACING**2))
            samples, _ = trimesh.sample.sample_surface(geometry, count, seed=0)
            out.setdefault(visual.link, []).extend([np.asarray(geometry.vertices), np.asarray(samples)])
    return {link: _thinned(np.concatenate(parts), _SURFACE_SPACING) for link, parts in out.items()}


_SURFACE_SPACING = 0.004  # m: the robot's surface points, one per voxel (well under `self_margin`)


def _thinned(points: np.ndarray, voxel: float) -> np.ndarray:
    """One point per `voxel`-sized cube (the first in order), in the order given."""
    _, first = np.unique(np.floor(points / voxel).astype(np.int64), axis=0, return_index=True)
    return points[np.sort(first)]


def register(source: np.ndarray, target: np.ndarray, initial: np.ndarray, config: HeldConfig) -> tuple[np.ndarray, float, float]:
    """Point-to-plane ICP of `source` onto `target` (both (N, 3) world points) from `initial`,
    coarse to fine (`config.icp_distances`, each pairing a source point with its nearest target
    point within it): the transform (4, 4), and the last scale's fitness (share of the source
    paired) and RMS paired distance (m).

    Written out rather than open3d's: its threads sum in a varying order, so that the same call
    differs in the last bits from one run to the next, and a replay could not re-run it exactly.
    Here every sum is in a fixed order (einsum, one-thread KD-tree queries)."""
    source = np.asarray(source, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    tree = cKDTree(target)
    normals = _normals(target, tree, config.normal_radius)
    transform = np.asarray(initial, dtype=np.float64).copy()
    fitness = rmse = float("nan")
    for distance in config.icp_distances:
        for _ in range(_ICP_ITERATIONS):
            moved = source @ transform[:3, :3].T + transform[:3, 3]
            found, index = tree.query(moved, distance_upper_bound=distance)
            paired = np.isfinite(found)
            if paired.sum() < 6:
                break
            p, q, n = moved[paired], target[index[paired]], normals[index[paired]]
            residual = np.einsum("ij,ij->i", p - q, n)
            jacobian = np.concatenate([np.cross(p, n), n], axis=1)  # d residual / d (rotation vector, translation)
            step = np.linalg.solve(np.einsum("ni,nj->ij", jacobian, jacobian) + 1e-12 * np.eye(6),
                                   -np.einsum("ni,n->i", jacobian, residual))
            update = np.eye(4)
            update[:3, :3] = Rotation.from_rotvec(step[:3]).as_matrix()
            update[:3, 3] = step[3:]
            transform = update @ transform
            if np.linalg.norm(step) < _ICP_CONVERGED:
                break
        moved = source @ transform[:3, :3].T + transform[:3, 3]
        found, _ = tree.query(moved, distance_upper_bound=distance)
        paired = np.isfinite(found)
        fitness = float(paired.mean()) if len(source) else 0.0
        rmse = float(np.sqrt(np.mean(found[paired] ** 2))) if paired.any() else float("nan")
    return transform, fitness, rmse


_ICP_ITERATIONS = 30  # per scale, at most
_ICP_CONVERGED = 1e-7  # a step (rad and m together) this small ends a scale


def _normals(points: np.ndarray, tree: cKDTree, radius: float, neighbours: int = 30) -> np.ndarray:
    """(N, 3) unit normals: the least principal direction of each point's neighbours within
    `radius` (at most `neighbours`); a point with fewer than 3 has the z axis."""
    _, index = tree.query(points, k=min(neighbours, len(points)), distance_upper_bound=radius)
    index = index.reshape(len(points), -1)
    valid = index < len(points)
    safe = np.where(valid, index, 0)
    near = points[safe] * valid[..., None]
    count = valid.sum(axis=1)
    centre = near.sum(axis=1) / np.maximum(count, 1)[:, None]
    offsets = (points[safe] - centre[:, None]) * valid[..., None]
    covariance = np.einsum("nki,nkj->nij", offsets, offsets)
    _, vectors = np.linalg.eigh(covariance)
    normals = vectors[:, :, 0]
    normals[count < 3] = (0.0, 0.0, 1.0)
    return normals


def in_hand_move(motion: np.ndarray, rigid: np.ndarray, closed_hand: np.ndarray, centre: np.ndarray) -> tuple[float, float]:
    """How far `motion` moved the container in the hand beyond the rigid carry: its turn about
    the hand's approach axis (deg, in the frame of the hand when the fingers closed: the z of its
    rotation vector, as the monitor's `held_turn` reads it) and how far its point `centre` (3,)
    lies from where the rigid carry puts it (m)."""
    extra = np.linalg.inv(rigid) @ motion  # world: the container at the close, moved in the hand
    local = np.linalg.inv(closed_hand) @ extra @ closed_hand
    turn = float(np.degrees(Rotation.from_matrix(local[:3, :3]).as_rotvec()[2]))
    centre = np.asarray(centre, dtype=np.float64)
    return turn, float(np.linalg.norm(extra[:3, :3] @ centre + extra[:3, 3] - centre))
