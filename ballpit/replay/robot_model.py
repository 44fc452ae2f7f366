"""The robot as the Rerun view draws it: link meshes and batched forward kinematics from a URDF.

The view animates the Panda from thousands of logged joint samples, so FK runs in numpy over the
whole series at once (a chain of batched 4x4 products) instead of per sample through a physics
client, and without torch, whose import alone (about 5 s here) would exceed the view's budget.
The model is read from the same `pybullet_data` URDF the simulator loads; its visual meshes are
read with trimesh, each baked into its link frame with the colours of its texture or material.
"""

from __future__ import annotations

import functools
import io
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pybullet_data

from ballpit.datasets.cache import default_cache_dir, digest, write_once

# Bump when the cached arrays change meaning: the cache key includes it.
_MESH_CACHE_FORMAT = "link-meshes-1"
_MESH_FIELDS = ("vertices", "triangles", "normals", "colors")


def panda_urdf_path() -> Path:
    """The Panda URDF of `pybullet_data`: the robot every episode is recorded with."""
    return Path(pybullet_data.getDataPath()) / "franka_panda" / "panda.urdf"


def rpy_matrix(rpy: Sequence[float]) -> np.ndarray:
    """URDF roll-pitch-yaw (fixed axes x, y, z) as a 3x3 rotation: Rz(yaw) Ry(pitch) Rx(roll)."""
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])


def matrix_to_quaternion(matrices: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotations -> (..., 4) unit quaternions (x, y, z, w).

    Shepperd's method: each rotation is read off through its largest of (w, x, y, z), which keeps
    the division well away from zero for every rotation. (numpy rather than scipy here: importing
    scipy.spatial costs the view most of a second.)
    """
    m = np.asarray(matrices, dtype=np.float64)
    m00, m01, m02 = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    m10, m11, m12 = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    m20, m21, m22 = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    diagonal = np.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], axis=-1)
    candidates = np.stack([  # one row per largest component: w, x, y, z; columns x, y, z, w
        np.stack([m21 - m12, m02 - m20, m10 - m01, diagonal[..., 0]], axis=-1),
        np.stack([diagonal[..., 1], m01 + m10, m02 + m20, m21 - m12], axis=-1),
        np.stack([m01 + m10, diagonal[..., 2], m12 + m21, m02 - m20], axis=-1),
        np.stack([m02 + m20, m12 + m21, diagonal[..., 3], m10 - m01], axis=-1),
    ], axis=-2)
    best = np.argmax(diagonal, axis=-1)[..., None, None]
    q = np.take_along_axis(candidates, best, axis=-2)[..., 0, :]
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def quaternion_to_matrix(quaternions: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions (x, y, z, w), not necessarily unit -> (..., 3, 3) rotations."""
    q = np.asarray(quaternions, dtype=np.float64)
    x, y, z, w = np.moveaxis(q / np.linalg.norm(q, axis=-1, keepdims=True), -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], axis=-1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], axis=-1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], axis=-1),
    ], axis=-2)


def _origin(element: ET.Element | None) -> np.ndarray:
    """The 4x4 transform of a URDF `<origin xyz rpy>` (identity where absent)."""
    out = np.eye(4)
    if element is not None:
        out[:3, :3] = rpy_matrix([float(v) for v in element.get("rpy", "0 0 0").split()])
        out[:3, 3] = [float(v) for v in element.get("xyz", "0 0 0").split()]
    return out


@dataclass(frozen=True, eq=False)
class Joint:
    """A URDF joint: `origin` is parent_from_joint at zero, `axis` the unit motion axis."""

    name: str
    kind: str  # "revolute" | "continuous" | "prismatic" | "fixed"
    parent: str
    child: str
    origin: np.ndarray
    axis: np.ndarray


@dataclass(frozen=True, eq=False)
class Visual:
    """A link's visual mesh file, its pose in the link frame and its scale."""

    link: str
    mesh_path: Path
    origin: np.ndarray
    scale: np.ndarray


@dataclass(frozen=True, eq=False)
class LinkMesh:
    """A triangle mesh in its link's frame: vertices (V, 3), triangles (F, 3), normals (V, 3),
    colours (V, 4) uint8."""

    vertices: np.ndarray
    triangles: np.ndarray
    normals: np.ndarray
    colors: np.ndarray


@dataclass(frozen=True, eq=False)
class RobotModel:
    """A kinematic tree: `joints` in topological order (every parent before its children)."""

    root: str
    joints: tuple[Joint, ...]
    visuals: tuple[Visual, ...]

    @staticmethod
    def from_urdf(path: Path) -> RobotModel:
        tree = ET.parse(path).getroot()
        joints = [_joint(j) for j in tree.findall("joint")]
        children = {j.child for j in joints}
        root = next(link.get("name") for link in tree.findall("link") if link.get("name") not in children)
        visuals = tuple(v for link in tree.findall("link") for v in _visuals(link, path.parent))
        return RobotModel(root, _topological(root, joints), visuals)

    @property
    def links(self) -> list[str]:
        """Every link, the root first, then in the joints' order."""
        return [self.root] + [j.child for j in self.joints]

    def parent_link(self, link: str) -> str | None:
        return next((j.parent for j in self.joints if j.child == link), None)

    def link_poses(self, names: Sequence[str], positions: np.ndarray) -> dict[str, np.ndarray]:
        """root_from_link (T, 4, 4) of every non-root link for joint `positions` (T, J) named
        `names`. Movable joints that are not named stay at zero."""
        positions = np.asarray(positions, dtype=np.float64)
        if positions.ndim != 2 or positions.shape[1] != len(names):
            raise ValueError(f"joint positions must be (T, {len(names)}), got {positions.shape}")
        column = {n: i for i, n in enumerate(names)}
        count = positions.shape[0]
        poses = {self.root: np.broadcast_to(np.eye(4), (count, 4, 4))}
        for joint in self.joints:
            q = positions[:, column[joint.name]] if joint.name in column else np.zeros(count)
            poses[joint.child] = poses[joint.parent] @ joint.origin @ _motion(joint, q)
        del poses[self.root]
        return poses


def _joint(element: ET.Element) -> Joint:
    # URDF's default axis is x; fixed joints carry "0 0 0", which is kept as it is.
    axis_element = element.find("axis")
    axis = np.array([float(v) for v in (axis_element.get("xyz") if axis_element is not None else "1 0 0").split()])
    norm = np.linalg.norm(axis)
    return Joint(
        name=element.get("name"),
        kind=element.get("type"),
        parent=element.find("parent").get("link"),
        child=element.find("child").get("link"),
        origin=_origin(element.find("origin")),
        axis=axis / norm if norm > 0 else axis,
    )


def _visuals(link: ET.Element, base: Path) -> list[Visual]:
    out = []
    for visual in link.findall("visual"):
        mesh = visual.find("geometry/mesh")
        if mesh is None:
            continue
        # pybullet resolves "package://" against the URDF's own folder, and so does the view.
        relative = mesh.get("filename").removeprefix("package://")
        scale = np.array([float(v) for v in mesh.get("scale", "1 1 1").split()])
        out.append(Visual(link.get("name"), base / relative, _origin(visual.find("origin")), scale))
    return out


def _topological(root: str, joints: list[Joint]) -> tuple[Joint, ...]:
    ordered, frontier = [], [root]
    while frontier:
        link = frontier.pop(0)
        for joint in joints:
            if joint.parent == link:
                ordered.append(joint)
                frontier.append(joint.child)
    return tuple(ordered)


def _motion(joint: Joint, q: np.ndarray) -> np.ndarray:
    """joint_from_child (T, 4, 4) for joint values `q` (T,)."""
    out = np.tile(np.eye(4), (len(q), 1, 1))
    if joint.kind in ("revolute", "continuous"):
        # Rodrigues: R = I + sin(q) K + (1 - cos(q)) K^2, with K the axis' cross-product matrix.
        x, y, z = joint.axis
        k = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
        out[:, :3, :3] += np.sin(q)[:, None, None] * k + (1.0 - np.cos(q))[:, None, None] * (k @ k)
    elif joint.kind == "prismatic":
        out[:, :3, 3] = q[:, None] * joint.axis
    return out


@functools.cache
def panda_model() -> RobotModel:
    return RobotModel.from_urdf(panda_urdf_path())


def link_meshes(urdf_path: Path, cache_dir: Path | None = None) -> dict[str, LinkMesh]:
    """Every link's visual meshes merged into one coloured mesh in the link frame.

    Reading and colouring the meshes costs a couple of seconds (mostly importing trimesh), a
    large part of the view's budget, so the result is cached on disk, keyed by the content of the
    URDF and of every mesh file it names, and in memory for the next episode of a recording.
    """
    model = RobotModel.from_urdf(urdf_path)
    key = digest(_MESH_CACHE_FORMAT, urdf_path.read_bytes(), *(v.mesh_path.read_bytes() for v in model.visuals))
    return _cached_meshes(urdf_path, (cache_dir or default_cache_dir()) / "robot" / f"links-{key}.npz")


@functools.lru_cache(maxsize=4)
def _cached_meshes(urdf_path: Path, path: Path) -> dict[str, LinkMesh]:
    if path.exists():
        with np.load(path) as data:
            links = sorted({name.rsplit("/", 1)[0] for name in data.files})
            return {link: LinkMesh(*(data[f"{link}/{f}"] for f in _MESH_FIELDS)) for link in links}
    meshes = _load_link_meshes(RobotModel.from_urdf(urdf_path))
    buffer = io.BytesIO()
    np.savez(buffer, **{f"{link}/{f}": getattr(m, f) for link, m in meshes.items() for f in _MESH_FIELDS})
    write_once(path, buffer.getvalue())
    return meshes


def _load_link_meshes(model: RobotModel) -> dict[str, LinkMesh]:
    parts: dict[str, list[LinkMesh]] = {}
    for visual in model.visuals:
        parts.setdefault(visual.link, []).extend(_load_visual(visual))
    return {link: _merge(found) for link, found in parts.items()}


def _load_visual(visual: Visual) -> list[LinkMesh]:
    import trimesh

    scene = trimesh.load(visual.mesh_path, force="scene", process=False)
    out = []
    for geometry in scene.dump():
        geometry.apply_scale(visual.scale)
        geometry.apply_transform(visual.origin)
        out.append(LinkMesh(
            np.asarray(geometry.vertices, dtype=np.float32),
            np.asarray(geometry.faces, dtype=np.uint32),
            np.asarray(geometry.vertex_normals, dtype=np.float32),
            _vertex_colors(geometry),
        ))
    return out


def _vertex_colors(geometry) -> np.ndarray:
    """(V, 4) uint8: the texture sampled at each vertex, tinted by the material's colour, or the
    material's (or the mesh's own) colour where there is no texture."""
    from trimesh.visual.color import uv_to_color

    visual, count = geometry.visual, len(geometry.vertices)
    material = getattr(visual, "material", None)
    if material is None:
        return np.asarray(visual.vertex_colors, dtype=np.uint8).reshape(count, 4)
    main = getattr(material, "main_color", None)
    tint = np.asarray(main if main is not None else (255, 255, 255, 255), dtype=np.float64)
    image = getattr(material, "image", None)
    if getattr(visual, "uv", None) is None or image is None:
        return np.tile(tint.astype(np.uint8), (count, 1))
    sampled = uv_to_color(visual.uv, image).astype(np.float64)
    return (sampled * tint / 255.0).astype(np.uint8)


def _merge(meshes: list[LinkMesh]) -> LinkMesh:
    offsets = np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
    return LinkMesh(
        np.concatenate([m.vertices for m in meshes]),
        np.concatenate([m.triangles + np.uint32(o) for m, o in zip(meshes, offsets)]),
        np.concatenate([m.normals for m in meshes]),
        np.concatenate([m.colors for m in meshes]),
    )
