"""The cavity of a container: where a ball's centre must lie to count as inside it.

A procedural container knows its cavity exactly (a convex piece, `ballpit.datasets.shapes`). A
mesh someone brings does not, and its walls may be single surfaces with no thickness, open at the
top, with the normals any way round: no inside/outside test of the mesh itself can be trusted.
`cavity_from_mesh` finds the cavity by casting rays against the mesh instead. A point is in the
cavity when

- a ray straight down from it meets the mesh (there is a floor under it),
- every one of `HORIZONTAL_RAYS` horizontal rays meets it (walls all round), and
- at least one of the `UP_RAYS` rays up, straight or tilted, does not (it is open to the sky:
  this leaves out the inside of a closed handle or of a thick closed wall, but keeps the part of
  a basket under its arch),

and it lies clear of the mesh surface and of the collision pieces. The test is made on a voxel
grid, and a voxel counts only when all of it is inside: its centre is at least half its diagonal
from the surface and from every piece (so no wall or piece cuts it), and its centre and the four
corners of its top face pass the ray test (so the opening above does not cut it either). A point
counted inside is then inside. The largest connected region of such voxels is the cavity
(`VoxelCavity`); its top is the rim, and its top layer the opening.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import Protocol

import numpy as np
import open3d as o3d
import trimesh
from scipy import ndimage

from ballpit.datasets.shapes import ConvexPiece

HORIZONTAL_RAYS = 12
UP_TILT_DEG = 25.0  # the tilted rays up lean this far from the vertical
UP_RAYS = 9  # straight up, and eight tilted ones around it
HALF_DIAGONAL = np.sqrt(3.0) / 2.0


class Cavity(Protocol):
    """What the world and the scene ask of a cavity (object frame, metres)."""

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """The corners (lowest, highest) of the cavity's axis-aligned box."""
        ...

    def contains(self, points: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """True where a point (N, 3) lies in the cavity; with `margin` < 0, at least -margin
        inside it (a ball of that radius fits)."""
        ...


@dataclass(frozen=True, eq=False)
class VoxelCavity:
    """A cavity as voxels: `inside` (nx, ny, nz) marks the voxels of side `voxel` (m) wholly in
    the cavity, voxel (i, j, k) spanning `origin + voxel * [i, j, k]` to one voxel more."""

    origin: np.ndarray
    voxel: float
    inside: np.ndarray

    @property
    def volume(self) -> float:
        """m^3."""
        return float(self.inside.sum()) * self.voxel**3

    @cached_property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        index = np.argwhere(self.inside)
        if len(index) == 0:
            return self.origin.copy(), self.origin.copy()
        return self.origin + self.voxel * index.min(axis=0), self.origin + self.voxel * (index.max(axis=0) + 1)

    @cached_property
    def _depth(self) -> np.ndarray:
        # From each voxel's centre to the nearest centre outside the cavity (the grid's border
        # counts as outside).
        padded = np.pad(self.inside, 1)
        return ndimage.distance_transform_edt(padded)[1:-1, 1:-1, 1:-1] * self.voxel

    def _index(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        index = np.floor((points - self.origin) / self.voxel).astype(np.int64)
        valid = np.all((index >= 0) & (index < self.inside.shape), axis=1)
        return np.where(valid[:, None], index, 0), valid

    def contains(self, points: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """True where a point lies in a cavity voxel (so it is inside: see the module docstring).
        With `margin` < 0 its voxel's centre must also lie at least -margin from every voxel
        centre outside the cavity: exact to within one voxel, enough to place a ball that the
        physics then settles. A grown cavity (`margin` > 0) is not defined."""
        if margin > 0:
            raise ValueError("a voxel cavity cannot be grown: margin must be <= 0")
        index, valid = self._index(points)
        i, j, k = index.T
        inside = valid & self.inside[i, j, k]
        if margin < 0:
            inside &= self._depth[i, j, k] >= -margin
        return inside

    def centres(self) -> np.ndarray:
        """(K, 3) the centres of the cavity's voxels."""
        return self.origin + self.voxel * (np.argwhere(self.inside) + 0.5)

    def opening(self) -> np.ndarray:
        """(K, 2) the xy of the voxel centres of the cavity's top layer."""
        index = np.argwhere(self.inside)
        if len(index) == 0:
            return np.zeros((0, 2))
        top = index[index[:, 2] == index[:, 2].max()]
        return self.origin[:2] + self.voxel * (top[:, :2] + 0.5)

    def arrays(self) -> dict[str, np.ndarray]:
        """What `from_arrays` rebuilds it from (for a cache file)."""
        return {"cavity_origin": self.origin, "cavity_voxel": np.array(self.voxel),
                "cavity_shape": np.array(self.inside.shape), "cavity_bits": np.packbits(self.inside.ravel())}

    @staticmethod
    def from_arrays(arrays) -> VoxelCavity:
        shape = tuple(int(n) for n in arrays["cavity_shape"])
        bits = np.unpackbits(arrays["cavity_bits"], count=int(np.prod(shape))).astype(bool)
        return VoxelCavity(np.asarray(arrays["cavity_origin"], dtype=np.float64), float(arrays["cavity_voxel"]),
                           bits.reshape(shape))


class RayCaster:
    """Rays and distances against one triangle mesh (open3d's ray-casting scene)."""

    def __init__(self, mesh: trimesh.Trimesh) -> None:
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, dtype=np.float32)),
                                 o3d.core.Tensor(np.asarray(mesh.faces, dtype=np.uint32)))

    def hits(self, origins: np.ndarray, direction: np.ndarray) -> np.ndarray:
        """Whether a ray from each of `origins` (N, 3) along `direction` (3,) meets the mesh."""
        rays = np.hstack([origins, np.broadcast_to(direction, origins.shape)]).astype(np.float32)
        return np.isfinite(self.scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy())

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Unsigned distance (N,) from each point to the mesh surface."""
        return self.scene.compute_distance(o3d.core.Tensor(np.asarray(points, dtype=np.float32))).numpy()


def _up_directions() -> list[np.ndarray]:
    tilt = np.deg2rad(UP_TILT_DEG)
    around = np.arange(UP_RAYS - 1) * 2 * np.pi / (UP_RAYS - 1)
    return [np.array([0.0, 0.0, 1.0])] + [
        np.array([np.sin(tilt) * np.cos(a), np.sin(tilt) * np.sin(a), np.cos(tilt)]) for a in around
    ]


def enclosed(caster: RayCaster, points: np.ndarray) -> np.ndarray:
    """The ray test of the module docstring at each point (N, 3)."""
    ok = caster.hits(points, np.array([0.0, 0.0, -1.0]))
    for angle in np.arange(HORIZONTAL_RAYS) * 2 * np.pi / HORIZONTAL_RAYS:
        index = np.flatnonzero(ok)
        ok[index] = caster.hits(points[index], np.array([np.cos(angle), np.sin(angle), 0.0]))
    index = np.flatnonzero(ok)
    open_above = np.zeros(len(index), dtype=bool)
    for direction in _up_directions():
        open_above |= ~caster.hits(points[index], direction)
    ok[index] = open_above
    return ok


def cavity_from_mesh(mesh: trimesh.Trimesh, voxel: float, pieces: Sequence[ConvexPiece] = (),
                     caster: RayCaster | None = None) -> VoxelCavity:
    """The cavity of `mesh` (object frame, z up) on a grid of `voxel` (m) over its bounding box,
    leaving out what the collision `pieces` fill (see the module docstring)."""
    lo, hi = np.asarray(mesh.bounds[0], dtype=np.float64), np.asarray(mesh.bounds[1], dtype=np.float64)
    shape = np.maximum(np.ceil((hi - lo) / voxel).astype(np.int64), 1)
    axes = [lo[d] + voxel * (np.arange(shape[d]) + 0.5) for d in range(3)]
    centres = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    caster = caster or RayCaster(mesh)
    clear = caster.distance(centres) >= HALF_DIAGONAL * voxel
    for piece in pieces:
        clear &= ~_near(piece, centres, HALF_DIAGONAL * voxel)
    inside = clear
    for offset in ((0.0, 0.0, 0.0), *((sx, sy, 0.5) for sx in (-0.5, 0.5) for sy in (-0.5, 0.5))):
        index = np.flatnonzero(inside)
        inside[index] = enclosed(caster, centres[index] + voxel * np.array(offset))
    return VoxelCavity(lo, float(voxel), largest_region(inside.reshape(tuple(shape))))


def _near(piece: ConvexPiece, points: np.ndarray, margin: float, chunk: int = 1 << 21) -> np.ndarray:
    """Whether each point (N, 3) lies inside `piece` grown by `margin`: only points in the
    piece's box grown by `margin` can, and those are tested in chunks (a CoACD piece can have
    a thousand faces)."""
    lo, hi = piece.bounds
    near = np.flatnonzero(np.all((points >= lo - margin) & (points <= hi + margin), axis=1))
    out = np.zeros(len(points), dtype=bool)
    step = max(1, chunk // len(piece.halfspaces))
    for start in range(0, len(near), step):
        index = near[start:start + step]
        out[index] = piece.contains(points[index], margin)
    return out


def largest_region(mask: np.ndarray) -> np.ndarray:
    """The largest face-connected region of a boolean grid (all False when it has none)."""
    labels, count = ndimage.label(mask)
    if count == 0:
        return mask.copy()
    sizes = np.bincount(labels.ravel())[1:]
    return labels == 1 + int(np.argmax(sizes))
