"""Depth-only segmentation: floor plane, connected clusters, a workspace prior. No weights.

All cameras are fused first, so that the clusters (and hence the masks) agree across views:
the floor is fitted by RANSAC on the pooled world points, what stands above it near the expected
container position is grouped into connected components of occupied voxels, the component the
prior picks is the container, and each camera's mask is the set of its pixels in that component.

Balls resting in the container touch it, so they fall into its component; they are found as
spheres of the known ball radius (each surface point votes for the centre one radius behind it,
along its normal; a ball's votes pile up at its centre, a surface's spread over a sheet) and
their points are taken out. It never reads `CameraFrame.gt_mask`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from ballpit.log.types import CameraFrame, Detection
from ballpit.pipeline.perception.config import GeometricConfig
from ballpit.pipeline.perception.crop import mask_box
from ballpit.pipeline.perception.geometry import surface_normals, world_image
from ballpit.pipeline.perception.segmentation import CameraSegmentation, PerceptionFailure

LABEL = "geometric cluster"
# 26-connectivity: voxels touching at an edge or a corner belong to one cluster.
_NEIGHBOURHOOD = np.ones((3, 3, 3), dtype=bool)


@dataclass(frozen=True, eq=False)
class PooledPoints:
    """World points of all cameras: xyz (N, 3), camera index (N,), flat pixel index (N,)."""

    xyz: np.ndarray
    camera: np.ndarray
    pixel: np.ndarray


@dataclass(frozen=True)
class Plane:
    """The plane n . x + d = 0 with unit normal n pointing up (away from below the floor)."""

    normal: np.ndarray
    offset: float

    def height(self, points: np.ndarray) -> np.ndarray:
        return np.einsum("ij,j->i", points, self.normal) + self.offset


def pool(frames: list[CameraFrame], config: GeometricConfig) -> PooledPoints:
    """World points of all cameras within `workspace_radius` (horizontally) of the expected position."""
    (cx, cy), parts = config.expected_position[:2], []
    for k, frame in enumerate(frames):
        xyz = world_image(frame).reshape(-1, 3)
        with np.errstate(invalid="ignore"):  # NaN (no depth) compares False: not in the workspace
            index = np.flatnonzero((xyz[:, 0] - cx) ** 2 + (xyz[:, 1] - cy) ** 2 < config.workspace_radius**2)
        parts.append((xyz[index], np.full(len(index), k, dtype=np.int32), index))
    return PooledPoints(*(np.concatenate(column) for column in zip(*parts)))


def _plane_hypotheses(sample: np.ndarray, rng: np.random.Generator, iterations: int) -> tuple[np.ndarray, np.ndarray]:
    triples = sample[rng.integers(0, len(sample), (iterations, 3))]
    normals = np.cross(triples[:, 1] - triples[:, 0], triples[:, 2] - triples[:, 0])
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    normals = np.divide(normals, length, out=np.zeros_like(normals), where=length > 1e-12)
    normals *= np.where(normals[:, 2:] < 0.0, -1.0, 1.0)
    return normals, -np.einsum("ij,ij->i", normals, triples[:, 0])


def _refine(points: np.ndarray) -> Plane:
    # Least squares over the inliers: the normal is the direction of least variance.
    centre = points.mean(axis=0)
    normal = np.linalg.svd(points - centre, full_matrices=False)[2][-1]
    normal = normal if normal[2] >= 0.0 else -normal
    return Plane(normal, float(-normal @ centre))


def fit_floor(points: np.ndarray, config: GeometricConfig, rng: np.random.Generator) -> Plane:
    """The dominant near-horizontal plane of `points` (RANSAC on a seeded subsample)."""
    sample = points[rng.choice(len(points), min(len(points), config.floor_sample_points), replace=False)]
    normals, offsets = _plane_hypotheses(sample, rng, config.floor_iterations)
    level = normals[:, 2] >= np.cos(np.radians(config.floor_max_tilt_deg))
    if not level.any():
        raise PerceptionFailure("no floor plane: no near-horizontal plane in the depth data")
    inliers = np.abs(sample @ normals[level].T + offsets[level]) < config.floor_inlier_distance
    best = int(np.argmax(inliers.sum(axis=0)))
    return _refine(sample[inliers[:, best]])


def voxel_components(xyz: np.ndarray, voxel: float) -> np.ndarray:
    """(N,) component label of each point: points in 26-connected occupied voxels share one."""
    keys = np.floor(xyz / voxel).astype(np.int64)
    keys -= keys.min(axis=0)
    grid = np.zeros(keys.max(axis=0) + 1, dtype=bool)
    grid[tuple(keys.T)] = True
    labels, _ = ndimage.label(grid, structure=_NEIGHBOURHOOD)
    return labels[tuple(keys.T)]


def choose_component(xyz: np.ndarray, height: np.ndarray, labels: np.ndarray, config: GeometricConfig) -> int:
    """The label of the component the workspace prior calls the container."""
    return int(rank_components(xyz, height, labels, config)[0])


def rank_components(xyz: np.ndarray, height: np.ndarray, labels: np.ndarray, config: GeometricConfig) -> np.ndarray:
    """The labels of the components that may be the container (at least `min_cluster_points`,
    standing on the floor), the one nearest the workspace prior first."""
    count = np.bincount(labels)
    centre = np.stack([np.bincount(labels, xyz[:, i]) for i in range(2)], axis=1) / np.maximum(count, 1)[:, None]
    base = np.full(len(count), np.inf)
    np.minimum.at(base, labels, height)
    eligible = (count >= config.min_cluster_points) & (base <= config.max_base_height)
    eligible[0] = False  # label 0 is the empty background of the voxel grid
    if not eligible.any():
        raise PerceptionFailure(
            f"no cluster of at least {config.min_cluster_points} points stands on the floor "
            f"within {config.workspace_radius} m of {config.expected_position}"
        )
    distance = np.linalg.norm(centre - np.asarray(config.expected_position[:2]), axis=1)
    order = np.argsort(np.where(eligible, distance, np.inf), kind="stable")  # ties: the lower label, as argmin
    return order[eligible[order]]


def segment(frames: list[CameraFrame], config: GeometricConfig, rng: np.random.Generator) -> list[CameraSegmentation]:
    """One container mask per camera, from depth and geometry alone."""
    pooled = pool(frames, config)
    where = f"within {config.workspace_radius} m of {config.expected_position}"
    if len(pooled.xyz) < 3:
        raise PerceptionFailure(f"no depth {where}")
    height = fit_floor(pooled.xyz, config, rng).height(pooled.xyz)
    chosen = np.flatnonzero((height > config.floor_margin) & (height < config.workspace_max_height))
    if len(chosen) == 0:
        raise PerceptionFailure(f"nothing above the floor {where}")
    labels = voxel_components(pooled.xyz[chosen], config.cluster_voxel_size)
    # The nearest component, less the balls in it; one that is nothing but a ball (a ball alone
    # on a container's floor that lies flush with the table, as a scanned mesh's does) is passed
    # over for the next. None left with points: the nearest one's remains, as they are.
    container = np.zeros(0, dtype=np.int64)
    for k, target in enumerate(rank_components(pooled.xyz[chosen], height[chosen], labels, config)):
        members = chosen[labels == target]
        if config.ball_radius > 0.0:
            members = members[~_in_balls(frames, pooled, members, config)]
        if k == 0:
            container = members
        if len(members) >= config.min_cluster_points:
            container = members
            break
    return [_camera_mask(frame, pooled.pixel[container[pooled.camera[container] == k]]) for k, frame in enumerate(frames)]


def ball_centres(points: np.ndarray, normals: np.ndarray, config: GeometricConfig) -> np.ndarray:
    """(K, 3) centres of balls of `ball_radius` on the surface sampled by points with outward normals.

    Greedy: the densest pile of votes (within a third of the radius) is a candidate when it holds
    at least `ball_min_votes`. A ball's pile comes from points facing many ways, a strip's or a
    wall's from a patch facing one way, so a candidate is a ball only when the mean of its
    voters' normals is shorter than `ball_max_mean_normal`. Piles are looked for around every 8th
    vote only: a ball's pile holds hundreds, so none is missed.
    """
    finite = np.isfinite(normals).all(axis=1)
    normals = normals[finite]
    votes = points[finite] - config.ball_radius * normals
    if len(votes) < config.ball_min_votes:
        return np.zeros((0, 3))
    tree, spread, seeds = cKDTree(votes), config.ball_radius / 3.0, votes[::8]
    density = tree.query_ball_point(seeds, spread, return_length=True)
    centres = []
    while density.max() >= config.ball_min_votes:
        voters = tree.query_ball_point(seeds[int(np.argmax(density))], spread)
        centre = votes[voters].mean(axis=0)
        is_ball = np.linalg.norm(normals[voters].mean(axis=0)) < config.ball_max_mean_normal
        if is_ball:
            centres.append(centre)
        # Another ball's centre is at least 2 radii away; a rejected pile spoils only its own votes.
        density[np.linalg.norm(seeds - centre, axis=1) < (1.5 * config.ball_radius if is_ball else spread)] = 0
    return np.array(centres).reshape(-1, 3)


def _in_balls(frames: list[CameraFrame], pooled: PooledPoints, members: np.ndarray, config: GeometricConfig) -> np.ndarray:
    """(len(members),) bool: which of the pooled points `members` lie on a detected ball."""
    cameras = pooled.camera[members]
    normals = np.full((len(members), 3), np.nan)
    for k, frame in enumerate(frames):
        here = cameras == k
        normals[here] = surface_normals(frame, pooled.pixel[members[here]], config.normal_max_step)
    points = pooled.xyz[members]
    centres = ball_centres(points, normals, config)
    if len(centres) == 0:
        return np.zeros(len(members), dtype=bool)
    distance = cKDTree(centres).query(points)[0]
    return distance < config.ball_radius + config.ball_margin


def _camera_mask(frame: CameraFrame, pixels: np.ndarray) -> CameraSegmentation:
    mask = np.zeros(frame.depth.shape, dtype=bool)
    mask.ravel()[pixels] = True
    if not mask.any():
        return CameraSegmentation(mask)
    return CameraSegmentation(mask, [Detection(mask_box(mask), LABEL, 1.0)])
