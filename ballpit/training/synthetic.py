"""Procedural smooth shapes with exact occupancy: the occupancy network's test and benchmark data.

Each shape is a signed distance function (numpy, metres, negative inside): spheres, boxes and a
mug-like cup with a torus handle. From an SDF we draw what training needs: a partial cloud as a
camera from one side sees it, and occupancy samples near the surface and uniform around it. The
container library's training split replaces these shapes for the shipped weights; the sample
format (`OccupancySample`) is the same.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

Sdf = Callable[[np.ndarray], np.ndarray]  # (N, 3) points -> (N,) signed distances


@dataclass(frozen=True)
class OccupancySample:
    """One training example: a partial cloud (N, 3), query points (M, 3) and their occupancy (M,)."""

    cloud: np.ndarray
    points: np.ndarray
    occupancy: np.ndarray


def sphere(radius: float) -> Sdf:
    return lambda p: np.linalg.norm(p, axis=1) - radius


def box(half_extents: tuple[float, float, float]) -> Sdf:
    h = np.asarray(half_extents)

    def sdf(p: np.ndarray) -> np.ndarray:
        q = np.abs(p) - h
        return np.linalg.norm(np.maximum(q, 0.0), axis=1) + np.minimum(q.max(axis=1), 0.0)

    return sdf


def cylinder(radius: float, half_height: float, z0: float = 0.0) -> Sdf:
    """A solid cylinder along z, centred at height z0."""

    def sdf(p: np.ndarray) -> np.ndarray:
        d = np.stack([np.linalg.norm(p[:, :2], axis=1) - radius, np.abs(p[:, 2] - z0) - half_height], 1)
        return np.linalg.norm(np.maximum(d, 0.0), axis=1) + np.minimum(d.max(axis=1), 0.0)

    return sdf


def torus_xz(centre: tuple[float, float, float], major: float, minor: float) -> Sdf:
    """A torus in the x-z plane (a handle sticking out along x)."""
    c = np.asarray(centre)

    def sdf(p: np.ndarray) -> np.ndarray:
        q = p - c
        ring = np.linalg.norm(q[:, [0, 2]], axis=1) - major
        return np.sqrt(ring**2 + q[:, 1] ** 2) - minor

    return sdf


def mug(radius: float = 0.04, height: float = 0.09, wall: float = 0.006, handle: float = 0.025) -> Sdf:
    """An open cup on z = 0 with a torus handle on its +x side."""
    outer = cylinder(radius, height / 2, height / 2)
    inner = cylinder(radius - wall, height / 2, height / 2 + wall)
    ring = torus_xz((radius, 0.0, height / 2), handle, wall)

    def sdf(p: np.ndarray) -> np.ndarray:
        cup = np.maximum(outer(p), -inner(p))
        handle_outside = np.maximum(ring(p), -outer(p))  # the part of the ring outside the cup
        return np.minimum(cup, handle_outside)

    return sdf


def random_shape(rng: np.random.Generator) -> Sdf:
    """A sphere, a box or a mug with random proportions (a few centimetres)."""
    kind = rng.integers(3)
    if kind == 0:
        return sphere(rng.uniform(0.03, 0.07))
    if kind == 1:
        return box(tuple(rng.uniform(0.02, 0.06, size=3)))
    return mug(rng.uniform(0.03, 0.05), rng.uniform(0.07, 0.11), rng.uniform(0.005, 0.008), rng.uniform(0.02, 0.03))


def surface_points(sdf: Sdf, count: int, rng: np.random.Generator, bound: float = 0.15) -> tuple[np.ndarray, np.ndarray]:
    """(count, 3) points on the zero level set and their unit normals, roughly uniform in area:
    uniform samples in a thin band around the surface, projected onto it along the gradient."""
    found = []
    while sum(len(f) for f in found) < count:
        p = rng.uniform(-bound, bound, size=(200_000, 3))
        found.append(p[np.abs(sdf(p)) < 0.004])
    p = np.concatenate(found)[:count]
    for _ in range(3):
        normals = _gradient(sdf, p)
        p = p - sdf(p)[:, None] * normals
    return p, _gradient(sdf, p)


def _gradient(sdf: Sdf, p: np.ndarray, h: float = 1e-4) -> np.ndarray:
    grad = np.stack([sdf(p + e) - sdf(p - e) for e in np.eye(3) * h], axis=1)
    return grad / np.maximum(np.linalg.norm(grad, axis=1, keepdims=True), 1e-12)


def partial_cloud(points: np.ndarray, normals: np.ndarray, view: np.ndarray) -> np.ndarray:
    """The surface points facing a camera looking along `view` (back faces culled)."""
    return points[normals @ view < 0.0]


def occupancy_sample(
    sdf: Sdf, rng: np.random.Generator, cloud_points: int = 1000, query_points: int = 1500
) -> OccupancySample:
    """A randomly rotated shape seen from a random side: partial cloud plus occupancy samples,
    half near the surface (5 mm noise) and half uniform in a box around it (L-NDF's recipe)."""
    surface, normals = surface_points(sdf, 4 * cloud_points, rng)
    view = rng.normal(size=3)
    view /= np.linalg.norm(view)
    visible = partial_cloud(surface, normals, view)
    cloud = visible[rng.choice(len(visible), cloud_points, replace=len(visible) < cloud_points)]
    near = surface[rng.choice(len(surface), query_points // 2)] + rng.normal(scale=0.005, size=(query_points // 2, 3))
    far = rng.uniform(-0.15, 0.15, size=(query_points - query_points // 2, 3))
    points = np.concatenate([near, far])
    occupancy = sdf(points) < 0.0
    rotation = Rotation.random(random_state=rng).as_matrix()
    return OccupancySample(
        (cloud @ rotation.T).astype(np.float32), (points @ rotation.T).astype(np.float32), occupancy
    )


def make_dataset(count: int, seed: int, cloud_points: int = 1000, query_points: int = 1500) -> list[OccupancySample]:
    """`count` samples of random shapes; sample i depends only on (seed, i)."""
    return [
        occupancy_sample(random_shape(rng), rng, cloud_points, query_points)
        for rng in (np.random.default_rng([seed, i]) for i in range(count))
    ]
