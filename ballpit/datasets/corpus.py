"""A corpus of real-style container meshes, made here: the kind of files users bring.

Scanned and modelled data sets (ShapeNet, Objaverse, photogrammetry) store containers very unlike
the procedural library's union of solid convex pieces: a wall is a single surface with no
thickness, the top is open, normals point any way, faces repeat or hide inside, a handle is a
separate component pushed into the body, y is up, and the sizes are those of real objects. Each
corpus mesh is built that way from smooth profiles of its own (lathed walls with a rounded lip,
swept tube handles), not from the procedural generators, and from its own seeds: nothing of it is
in the training data (`ballpit.training.shapes` draws the train split of the library only).

    entries = write_corpus(Path("runs/corpus"))      # OBJ files + corpus.json
    for e in entries: e.path, e.object_class, e.handle_frame   # frame: as the world loads it

`corpus.json` lists each mesh with its class and its handle grasp frame in the object frame the
world gives it (up axis detected, bottom centre at the origin; `world.object_handle_frame`), so
that analysis can measure grasps against it. pybullet_data's `objects/mug.urdf` is the corpus's
last entry (its handle frame measured from its mesh).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pybullet_data
import trimesh
from scipy.spatial.transform import Rotation

from ballpit.datasets.containers import FINGER_CLEARANCE, top_down_frame

SEGMENTS = 48
# The y-up convention of ShapeNet and most modelling tools: file y is the world's up.
Y_UP = Rotation.from_euler("x", -90, degrees=True)  # object (z up) -> file (y up)
PYBULLET_MUG = Path(pybullet_data.getDataPath()) / "objects" / "mug.urdf"


@dataclass(frozen=True)
class CorpusEntry:
    name: str
    object_class: str
    path: str
    size_m: float  # largest extent
    handle_frame: tuple[float, ...] | None  # x, y, z, qx, qy, qz, qw (world.object_handle_frame)
    defects: str

    def overrides(self) -> list[str]:
        """The config overrides that load it as an evaluation container."""
        out = [f"world.object_mesh={self.path}", f"world.object_class={self.object_class}"]
        if self.handle_frame is not None:
            out.append("world.object_handle_frame=[" + ",".join(f"{v:.6g}" for v in self.handle_frame) + "]")
        return out


def lathe(profile: np.ndarray, segments: int = SEGMENTS) -> trimesh.Trimesh:
    """The open surface swept by a (radius, z) polyline (P, 2) about the z axis: no caps."""
    theta = np.arange(segments) * 2 * np.pi / segments
    r, z = profile[:, 0], profile[:, 1]
    vertices = np.stack([np.outer(r, np.cos(theta)), np.outer(r, np.sin(theta)), np.repeat(z[:, None], segments, 1)],
                        axis=-1).reshape(-1, 3)
    faces = []
    for i in range(len(profile) - 1):
        for j in range(segments):
            a, b = i * segments + j, i * segments + (j + 1) % segments
            faces += [[a, b, b + segments], [a, b + segments, a + segments]]
    return trimesh.Trimesh(vertices, np.array(faces), process=False)


def disk(radius: float, z: float, segments: int = SEGMENTS) -> trimesh.Trimesh:
    theta = np.arange(segments) * 2 * np.pi / segments
    vertices = np.vstack([[0.0, 0.0, z], np.column_stack([radius * np.cos(theta), radius * np.sin(theta),
                                                          np.full(segments, z)])])
    faces = [[0, 1 + (j + 1) % segments, 1 + j] for j in range(segments)]
    return trimesh.Trimesh(vertices, np.array(faces), process=False)


def tube(path: np.ndarray, across: np.ndarray, width: float, thickness: float, sides: int = 12) -> trimesh.Trimesh:
    """A closed tube of elliptic section (`width` along `across`, `thickness` in the plane of the
    path) swept along the polyline `path` (P, 3), its ends capped."""
    across = np.asarray(across, dtype=np.float64) / np.linalg.norm(across)
    tangents = np.gradient(path, axis=0)
    tangents /= np.linalg.norm(tangents, axis=1, keepdims=True)
    normals = np.cross(across, tangents)
    phi = np.arange(sides) * 2 * np.pi / sides
    rings = [p + np.outer(np.cos(phi), across) * width / 2 + np.outer(np.sin(phi), n) * thickness / 2
             for p, n in zip(path, normals)]
    vertices = np.vstack([*rings, path[0], path[-1]])
    faces = []
    for i in range(len(path) - 1):
        for j in range(sides):
            a, b = i * sides + j, i * sides + (j + 1) % sides
            faces += [[a, b + sides, b], [a, a + sides, b + sides]]
    start, end = len(vertices) - 2, len(vertices) - 1
    last = (len(path) - 1) * sides
    faces += [[start, j, (j + 1) % sides] for j in range(sides)]
    faces += [[end, last + (j + 1) % sides, last + j] for j in range(sides)]
    return trimesh.Trimesh(vertices, np.array(faces), process=False)


def slab(center, half_extents) -> trimesh.Trimesh:
    box = trimesh.creation.box(extents=2 * np.asarray(half_extents, dtype=np.float64))
    box.apply_translation(center)
    return box


def _round_wall(r_bottom: float, r_top: float, height: float, bulge: float, lip: float) -> np.ndarray:
    """A wall profile (radius, z) from the floor's edge to a rounded lip."""
    s = np.linspace(0.0, 1.0, 16)
    r = r_bottom + (r_top - r_bottom) * s + bulge * np.sin(np.pi * s)
    z = s * height
    lip_profile = np.array([[r[-1] + lip * 0.5, height + lip * 0.3], [r[-1] + lip, height]])
    return np.vstack([np.column_stack([r, z]), lip_profile])


def _mug(rng: np.random.Generator, height: float, radius: float) -> tuple[trimesh.Trimesh, list, np.ndarray]:
    taper = rng.uniform(0.85, 1.0)
    wall = lathe(_round_wall(radius * taper, radius, height, rng.uniform(0.0, 0.004), 0.003))
    floor = disk(radius * taper, 0.0)
    inner_floor = disk(radius * taper * 0.95, 0.006)  # a second, internal floor: internal faces
    depth = rng.uniform(0.3, 0.45) * radius + 0.02
    z_top, z_bottom = height * rng.uniform(0.78, 0.88), height * rng.uniform(0.25, 0.4)
    t = np.linspace(-np.pi / 2, np.pi / 2, 25)
    mid, half = (z_top + z_bottom) / 2, (z_top - z_bottom) / 2
    # A squarish D (a superellipse) whose ends sink 4 mm into the wall.
    x = radius - 0.004 + (depth + 0.004) * np.cos(t) ** (2 / 3)
    z = mid - half * np.sign(np.sin(t)) * np.abs(np.sin(t)) ** (2 / 3)
    path = np.column_stack([x, np.zeros_like(t), z])
    thickness, width = rng.uniform(0.008, 0.012), rng.uniform(0.012, 0.02)
    handle = tube(path, np.array([0.0, 1.0, 0.0]), width, thickness)
    # The grasp: on the upper bar, the fingers 5 mm clear of the body.
    upper = path[t <= 0]
    x_grasp = radius + max(FINGER_CLEARANCE, 0.5 * depth)
    z_grasp = float(np.interp(x_grasp, upper[:, 0], upper[:, 2]))
    grasp = top_down_frame(np.array([x_grasp, 0.0, z_grasp]), np.array([0.0, 1.0, 0.0]), "handle").object_from_grasp
    return trimesh.util.concatenate([wall, floor, inner_floor, handle]), ["internal floor", "handle a separate tube"], grasp


def _bowl(rng: np.random.Generator, diameter: float) -> tuple[trimesh.Trimesh, list, np.ndarray]:
    r_top = diameter / 2 - 0.02
    height = rng.uniform(0.3, 0.4) * r_top + 0.01
    r_bottom = r_top * rng.uniform(0.5, 0.6)
    s = np.linspace(0.0, 1.0, 18)
    profile = np.column_stack([r_bottom + (r_top - r_bottom) * np.sqrt(s), s * height])
    wall = lathe(np.vstack([profile, [[r_top + 0.004, height + 0.002]]]))
    floor = disk(r_bottom, 0.0)
    length, width, thickness = 0.05, rng.uniform(0.022, 0.03), rng.uniform(0.008, 0.011)
    z = height - thickness / 2
    tab = slab([r_top + length / 2 - 0.005, 0.0, z], [length / 2 + 0.005, width / 2, thickness / 2])
    grasp = top_down_frame(np.array([r_top + max(FINGER_CLEARANCE, 0.6 * length), 0.0, z]), np.array([0.0, 1.0, 0.0]),
                           "handle").object_from_grasp
    return trimesh.util.concatenate([wall, floor, tab]), ["handle a separate slab"], grasp


def _basket(rng: np.random.Generator, length: float, round_body: bool) -> tuple[trimesh.Trimesh, list, np.ndarray]:
    height = rng.uniform(0.07, 0.11)
    if round_body:
        radius = length / 2
        wall, floor, half_y = lathe(_round_wall(radius * 0.9, radius, height, 0.0, 0.004)), disk(radius * 0.9, 0.0), radius
    else:
        half_x, half_y = length / 2, length / 2 * rng.uniform(0.65, 0.8)
        corners = np.array([[half_x, half_y], [-half_x, half_y], [-half_x, -half_y], [half_x, -half_y]])
        v = np.vstack([np.column_stack([corners, np.zeros(4)]), np.column_stack([corners, np.full(4, height)])])
        faces = [[i, (i + 1) % 4, 4 + (i + 1) % 4] for i in range(4)] + [[i, 4 + (i + 1) % 4, 4 + i] for i in range(4)]
        wall = trimesh.Trimesh(v, np.array(faces), process=False)
        floor = trimesh.Trimesh(v[:4], np.array([[0, 2, 1], [0, 3, 2]]), process=False)
    rise = rng.uniform(0.08, 0.12)
    theta = np.linspace(np.pi, 0.0, 21)
    path = np.column_stack([np.zeros_like(theta), half_y * np.cos(theta), height - 0.01 + (rise + 0.01) * np.sin(theta)])
    handle = tube(path, np.array([1.0, 0.0, 0.0]), rng.uniform(0.016, 0.028), rng.uniform(0.008, 0.012))
    grasp = top_down_frame(np.array([0.0, 0.0, height + rise]), np.array([1.0, 0.0, 0.0]), "handle").object_from_grasp
    return trimesh.util.concatenate([wall, floor, handle]), ["handle a separate tube"], grasp


def _realistic(mesh: trimesh.Trimesh, rng: np.random.Generator) -> tuple[trimesh.Trimesh, list[str]]:
    """Defects of real files: a triangle soup (no shared vertices), a third of the faces turned
    the wrong way, 5 % of them twice."""
    faces = np.asarray(mesh.faces).copy()
    flip = rng.uniform(size=len(faces)) < 1 / 3
    faces[flip] = faces[flip][:, ::-1]
    faces = np.vstack([faces, faces[rng.uniform(size=len(faces)) < 0.05]])
    vertices = np.asarray(mesh.vertices)[faces.reshape(-1)]
    soup = trimesh.Trimesh(vertices, np.arange(len(vertices)).reshape(-1, 3), process=False)
    return soup, ["triangle soup", "a third of the normals flipped", "5 % duplicate faces"]


# name, class, maker, its arguments (sizes in metres), seed
SPECS = (
    ("mug-small", "mug", _mug, {"height": 0.085, "radius": 0.036}, 0),
    ("mug-tall", "mug", _mug, {"height": 0.12, "radius": 0.04}, 1),
    ("mug-wide", "mug", _mug, {"height": 0.095, "radius": 0.05}, 2),
    ("mug-large", "mug", _mug, {"height": 0.15, "radius": 0.066}, 3),
    ("mug-stein", "mug", _mug, {"height": 0.145, "radius": 0.052}, 4),
    ("bowl-small", "bowl", _bowl, {"diameter": 0.14}, 5),
    ("bowl-large", "bowl", _bowl, {"diameter": 0.25}, 6),
    ("basket-box", "basket", _basket, {"length": 0.2, "round_body": False}, 7),
    ("basket-round", "basket", _basket, {"length": 0.16, "round_body": True}, 8),
    ("basket-large", "basket", _basket, {"length": 0.33, "round_body": False}, 9),
)


def _handle_tuple(frame: np.ndarray) -> tuple[float, ...]:
    return (*frame[:3, 3].tolist(), *Rotation.from_matrix(frame[:3, :3]).as_quat().tolist())


def make_mesh(name: str) -> tuple[trimesh.Trimesh, str, np.ndarray, list[str]]:
    """Corpus mesh `name` in its file frame (y up, metres), its class, its handle grasp frame in
    the object frame, and its defects."""
    spec = next((s for s in SPECS if s[0] == name), None)
    if spec is None:
        raise ValueError(f"no corpus mesh {name!r} (known: {', '.join(s[0] for s in SPECS)})")
    _, object_class, maker, kwargs, seed = spec
    rng = np.random.default_rng([seed, 2024])
    mesh, defects, grasp = maker(rng, **kwargs)
    # The object frame of the world: the bounding box's bottom centre at the origin.
    lo, hi = mesh.bounds
    shift = -np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]])
    mesh.apply_translation(shift)
    grasp = grasp.copy()
    grasp[:3, 3] += shift
    soup, more = _realistic(mesh, rng)
    soup = trimesh.Trimesh(Y_UP.apply(soup.vertices), soup.faces, process=False)
    return soup, object_class, grasp, ["y up", *defects, *more]


def write_corpus(out: Path) -> list[CorpusEntry]:
    """Write every corpus mesh as an OBJ into `out` (kept when already there) and `corpus.json`."""
    out.mkdir(parents=True, exist_ok=True)
    entries = []
    for name, *_ in SPECS:
        mesh, object_class, grasp, defects = make_mesh(name)
        path = out / f"{name}.obj"
        if not path.exists():
            path.write_text(trimesh.exchange.obj.export_obj(mesh, include_normals=False, include_texture=False))
        entries.append(CorpusEntry(name, object_class, str(path.resolve()), float(np.ptp(mesh.vertices, axis=0).max()),
                                   _handle_tuple(grasp), ", ".join(defects)))
    entries.append(CorpusEntry("pybullet-mug", "mug", str(PYBULLET_MUG), 0.1, None, "pybullet_data's objects/mug.urdf"))
    (out / "corpus.json").write_text(json.dumps([asdict(e) for e in entries], indent=1))
    return entries
