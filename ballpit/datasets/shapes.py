"""Convex pieces: the building block of every container's collision geometry and occupancy.

A container is a union of convex pieces (wall sectors, floors, handle segments). A union of
convex pieces is exact for both uses we have: PyBullet simulates each piece as a convex hull (a
box as a primitive box), so a hollow container stays hollow, and inside/outside is a half-space
test per piece. The helpers
here build the pieces used by the procedural generators and answer point queries on them.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import trimesh
from scipy.optimize import linprog
from scipy.spatial import ConvexHull, HalfspaceIntersection

# Relative tolerance for recognising a piece as a box (see `ConvexPiece.as_box`).
BOX_TOLERANCE = 1e-9


@dataclass(frozen=True, eq=False)
class ConvexPiece:
    """A convex polytope given by its vertices (K, 3); `halfspaces` (F, 4) rows (n, d) with
    n . x + d <= 0 inside, n a unit outward normal; `faces` (T, 3), when known, the triangles of
    its hull over `vertices`, wound outwards (else `mesh` computes the hull)."""

    vertices: np.ndarray
    halfspaces: np.ndarray
    faces: np.ndarray | None = None

    @staticmethod
    def from_points(points: np.ndarray) -> ConvexPiece:
        points = np.asarray(points, dtype=np.float64)
        hull = ConvexHull(points)
        return ConvexPiece(points[hull.vertices].copy(), _unique_planes(hull.equations))

    def signed_distance_bound(self, points: np.ndarray) -> np.ndarray:
        """max_f (n_f . x + d_f) for each point: negative inside, and a lower bound of the true
        distance outside (exact along face normals). Used for inside tests with a margin."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        return (points @ self.halfspaces[:, :3].T + self.halfspaces[:, 3]).max(axis=1)

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """The corners (lowest, highest) of the piece's axis-aligned box."""
        return self.vertices.min(axis=0), self.vertices.max(axis=0)

    def contains(self, points: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """True where a point lies inside the piece grown by `margin` along every face normal."""
        return self.signed_distance_bound(points) <= margin

    def mesh(self) -> trimesh.Trimesh:
        """The hull as a closed mesh, built once (mass properties, OBJ files and the visual mesh
        all need it): shared, so do not modify it."""
        return self._mesh

    @cached_property
    def _mesh(self) -> trimesh.Trimesh:
        if self.faces is not None:
            return trimesh.Trimesh(self.vertices, self.faces, process=False)
        return trimesh.convex.convex_hull(self.vertices)

    def with_faces(self) -> ConvexPiece:
        """The same piece with its hull's vertices and faces stored, so that a copy rebuilt from
        its arrays (a cache file) gives its mesh without computing a hull."""
        hull = self.mesh()
        return ConvexPiece(np.asarray(hull.vertices, dtype=np.float64), self.halfspaces, np.asarray(hull.faces))

    def as_box(self) -> tuple[np.ndarray, np.ndarray] | None:
        """`(frame, half_extents)` when the piece is a rectangular box in any orientation (`frame`
        a 4x4 pose of its centre and axes), else None. The simulator collides primitive boxes
        faster than hulls, and exactly (a hull carries a collision margin outside it)."""
        return self._box

    @cached_property
    def _box(self) -> tuple[np.ndarray, np.ndarray] | None:
        if len(self.vertices) != 8 or len(self.halfspaces) != 6:
            return None
        normals = self.halfspaces[:, :3]
        second = np.flatnonzero(np.abs(normals @ normals[0]) < BOX_TOLERANCE)
        if len(second) == 0:
            return None
        axes = np.column_stack([normals[0], normals[second[0]], np.cross(normals[0], normals[second[0]])])
        # Every face normal must be one of the three axes, either way round.
        if not np.allclose(np.sort(np.abs(normals @ axes), axis=1), [0.0, 0.0, 1.0], atol=BOX_TOLERANCE):
            return None
        centre = self.vertices.mean(axis=0)
        local = np.abs((self.vertices - centre) @ axes)
        half = local.max(axis=0)
        if not np.allclose(local, half, atol=BOX_TOLERANCE * half.max()):
            return None
        frame = np.eye(4)
        frame[:3, :3], frame[:3, 3] = axes, centre
        return frame, half


def _unique_planes(equations: np.ndarray) -> np.ndarray:
    # Qhull triangulates faces, so coplanar triangles repeat a plane; keep one of each.
    rounded = np.round(equations, 9)
    _, index = np.unique(rounded, axis=0, return_index=True)
    return equations[np.sort(index)].copy()


def apply(matrix: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to (N, 3) points."""
    points = np.asarray(points, dtype=np.float64)
    return points @ matrix[:3, :3].T + matrix[:3, 3]


def union_contains(pieces: Sequence[ConvexPiece], points: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """True where a point lies inside at least one piece (grown by `margin`)."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    inside = np.zeros(len(points), dtype=bool)
    for piece in pieces:
        inside |= piece.contains(points, margin)
    return inside


def column_hits(pieces: Sequence[ConvexPiece], xy: np.ndarray, z_range: tuple[float, float],
                margin: float = 0.0) -> np.ndarray:
    """True where the vertical segment over a point of `xy` (N, 2), from height `z_range[0]` to
    `z_range[1]`, meets at least one piece grown by `margin` (exact, not sampled)."""
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    hits = np.zeros(len(xy), dtype=bool)
    for piece in pieces:
        n, d = piece.halfspaces[:, :3], piece.halfspaces[:, 3]
        # Face f holds the points with n_z z <= slack_f: an upper bound on z where n_z > 0, a lower
        # one where n_z < 0, and a condition on xy alone for vertical faces.
        slack = margin - d - xy @ n[:, :2].T
        up, down, flat = n[:, 2] > 1e-12, n[:, 2] < -1e-12, np.abs(n[:, 2]) <= 1e-12
        top = np.min(slack[:, up] / n[up, 2], axis=1, initial=z_range[1])
        bottom = np.max(slack[:, down] / n[down, 2], axis=1, initial=z_range[0])
        hits |= (bottom <= top) & (slack[:, flat] >= 0.0).all(axis=1)
    return hits


def box(center: Sequence[float], half_extents: Sequence[float]) -> ConvexPiece:
    """An axis-aligned box."""
    c = np.asarray(center, dtype=np.float64)
    h = np.asarray(half_extents, dtype=np.float64)
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
    return ConvexPiece.from_points(c + corners * h)


def ring_sector(
    r_in: tuple[float, float], r_out: tuple[float, float], z: tuple[float, float], theta: tuple[float, float]
) -> ConvexPiece:
    """A sector of a (possibly conical) shell: radii at the bottom and top heights `z`.

    The arcs become chords, so the piece is the exact convex hull of its 8 corners.
    """
    corners = []
    for t in theta:
        c, s = np.cos(t), np.sin(t)
        for radius, height in ((r_in[0], z[0]), (r_in[1], z[1]), (r_out[0], z[0]), (r_out[1], z[1])):
            corners.append((radius * c, radius * s, height))
    return ConvexPiece.from_points(np.array(corners))


def ring(
    r_in: tuple[float, float], r_out: tuple[float, float], z: tuple[float, float], segments: int
) -> list[ConvexPiece]:
    """A closed shell of `segments` sectors (a cylinder or frustum wall)."""
    edges = np.linspace(0.0, 2.0 * np.pi, segments + 1)
    return [ring_sector(r_in, r_out, z, (edges[i], edges[i + 1])) for i in range(segments)]


def frustum(radius: tuple[float, float], z: tuple[float, float], segments: int) -> ConvexPiece:
    """A solid polygonal frustum: the cavity or the floor of a round container."""
    angles = np.linspace(0.0, 2.0 * np.pi, segments, endpoint=False)
    points = [
        np.column_stack([r * np.cos(angles), r * np.sin(angles), np.full(segments, h)]) for r, h in zip(radius, z)
    ]
    return ConvexPiece.from_points(np.concatenate(points))


def strip_chain(path: np.ndarray, across: np.ndarray, thickness: float, width: float) -> list[ConvexPiece]:
    """A flat strip (a handle) along a polyline: one box per segment, each extended by half the
    thickness at both ends so that consecutive boxes overlap and the strip has no gaps.

    `path` (P, 3) points lying in a plane; `across` the unit normal of that plane, along which the
    strip is `width` wide (the direction a gripper closes across it).
    """
    across = np.asarray(across, dtype=np.float64)
    pieces = []
    for p0, p1 in zip(path[:-1], path[1:]):
        axis = p1 - p0
        length = float(np.linalg.norm(axis))
        axis /= length
        normal = np.cross(across, axis)
        ends = (p0 - axis * thickness / 2, p1 + axis * thickness / 2)
        corners = [
            end + normal * sn * thickness / 2 + across * sw * width / 2
            for end in ends
            for sn in (-1, 1)
            for sw in (-1, 1)
        ]
        pieces.append(ConvexPiece.from_points(np.array(corners)))
    return pieces


def obj_text(meshes: Sequence[trimesh.Trimesh]) -> str:
    """Wavefront OBJ with one object group per mesh: PyBullet makes one convex hull of each
    group of a collision file, and renders all groups of a visual one."""
    # One %-format per group's vertices and one per its faces: the same text as a line at a
    # time (f"{x:.9g}" is "%.9g"), 4.5x faster on a scan's mesh (626 k faces drawn both ways:
    # 0.60 against 2.72 s at every episode; benchmarks/mesh_load.py).
    parts, offset = [], 1
    for k, mesh in enumerate(meshes):
        vertices = np.asarray(mesh.vertices, dtype=np.float64)
        faces = np.asarray(mesh.faces, dtype=np.int64) + offset
        parts.append(f"o part{k}\n")
        parts.append(("v %.9g %.9g %.9g\n" * len(vertices)) % tuple(vertices.ravel().tolist()))
        parts.append(("f %d %d %d\n" * len(faces)) % tuple(faces.ravel().tolist()))
        offset += len(vertices)
    return "".join(parts) or "\n"  # no group: one empty line, as a line at a time wrote it


def obj_groups(text: str) -> list[np.ndarray]:
    """The vertices (K, 3) of each object group of an OBJ file (as VHACD writes them)."""
    groups: list[list[list[float]]] = []
    for line in text.splitlines():
        if line.startswith("o ") or (line.startswith("v ") and not groups):
            groups.append([])
        if line.startswith("v "):
            groups[-1].append([float(v) for v in line.split()[1:4]])
    return [np.array(g) for g in groups if len(g) >= 4]


def clip_below(piece: ConvexPiece, z: float) -> ConvexPiece:
    """The part of `piece` above the height `z`."""
    planes = np.vstack([piece.halfspaces, [0.0, 0.0, -1.0, z]])
    # The Chebyshev centre (deepest interior point) seeds the half-space intersection.
    norms = np.linalg.norm(planes[:, :3], axis=1)
    lp = linprog(c=[0, 0, 0, -1], A_ub=np.column_stack([planes[:, :3], norms]), b_ub=-planes[:, 3],
                 bounds=[(None, None)] * 3 + [(0, None)])
    if not lp.success or lp.x[3] <= 0:
        raise ValueError(f"nothing of the piece lies above z = {z}")
    return ConvexPiece.from_points(HalfspaceIntersection(planes, lp.x[:3]).intersections)
