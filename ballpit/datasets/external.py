"""External meshes as containers: any OBJ or STL file, or a URDF (e.g. `pybullet_data`'s
`objects/mug.urdf`), turned upright, scaled, convex-decomposed for collision, its cavity found.

Meshes as scanned and modelled data sets store them are rarely what a simulator wants: walls that
are single surfaces with no thickness, open tops, normals any way round, duplicate and internal
faces, y up, sometimes millimetres. `load_external`:

1. reads the mesh (a URDF's visual mesh, with its scale and its origin's turn; a URDF of several
   visual meshes is refused), turns it by `upright_rpy_deg`
   (roll, pitch, yaw about the fixed x, y, z axes, in that order) and scales it by `scale`;
2. refuses, in one line, a mesh with non-finite coordinates, one whose size says it is not in
   metres (`check_size`), one that can enclose nothing (`check_solid`: a few faces, or flat) and
   one of several separate objects (`check_one_object`: two cups side by side);
3. turns its `up_axis` (of the turned mesh) to +z; "auto" takes the axis that gives the largest
   cavity (`detect_up_axis`: upside down or on its side, a container holds nothing), and says so
   in `Container.info`;
4. moves it so that the bottom centre of its bounding box is the object frame's origin;
5. splits it into convex pieces, its collision geometry and occupancy: CoACD by default (the
   collision-aware decomposition ManiSkill and SAPIEN use; it repairs non-manifold input first, so
   an open shell keeps its cavity), or PyBullet's VHACD (`decomposition="vhacd"`), which fills
   the cavity of many open shells;
6. finds the cavity from the mesh itself by ray casts, less what the pieces fill
   (`ballpit.datasets.cavity`).

The mesh as read and checked (steps 1-2, keyed by the file's bytes, the scale and the turn), the
pieces and the cavity of step 5-6 and the up axis of step 3 are cached under the cache directory
(`ballpit.datasets.cache`), keyed by the mesh and every parameter, so they are computed once and
a second load only reads them. A handle frame (a 4x4 EE pose in the object frame, see
`ballpit.datasets.containers`) is optional.

A mesh that cannot be read, or whose size is wrong, is the user's to fix (`ExternalMeshError`,
one line). A mesh that reads but makes no usable container (it does not decompose, it has no
cavity) is a `ballpit.errors.SceneError`: an evaluation logs it as each episode's failure.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import os
import sys
import tempfile
import time
import urllib.parse
import xml.etree.ElementTree as ET
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pybullet as p
import trimesh
from scipy.spatial.transform import Rotation

from ballpit.datasets import shapes
from ballpit.datasets.cache import default_cache_dir, digest, write_once
from ballpit.datasets.cavity import VoxelCavity, cavity_from_mesh
from ballpit.datasets.containers import Container, GraspFrame, MassProperties, mass_properties
from ballpit.errors import SceneError, UserError

MESH_SUFFIXES = (".obj", ".stl")
DECOMPOSITIONS = ("coacd", "vhacd")
# Bumped whenever what the cache holds is computed differently: the pieces, the cavity, the up axis.
CACHE_VERSION = "2"
# Bumped whenever `read_turned` reads or checks a file differently (a new refusal too: a file read
# and cached before would skip it); its own, so that bumping it keeps every decomposition.
READ_CACHE_VERSION = "1"
# Accepted sizes (m) of a mesh's largest extent once scaled: a container a robot can grasp.
MIN_SIZE, MAX_SIZE = 0.02, 1.0
# The cavity's voxels: the largest extent over this many, within these bounds (m); a mesh
# bigger than CAVITY_VOXELS times the upper bound (36 cm) gets CAVITY_VOXELS along its largest
# extent, coarser voxels: at 3 mm a 99 cm bucket's grid held 36 million cells and its ray casts
# ran for minutes (session 25's mesh audit).
CAVITY_VOXELS, CAVITY_VOXEL_RANGE = 120, (0.0015, 0.003)
# Up-axis detection compares cavities on a coarser grid.
DETECT_VOXELS = 40
# The smallest cavity that holds anything: a ball of 1 cm radius (m^3).
MIN_CAVITY = 4.0 / 3.0 * np.pi * 0.01**3
# CoACD's search, smaller than its defaults (mcts_iterations 150, nodes 20, depth 3, resolution
# 2000): about 3x faster on the corpus of `ballpit.datasets.corpus` (benchmarks/external_meshes.py)
# for the same cavities.
COACD_SEARCH = {"mcts_iterations": 60, "mcts_nodes": 10, "mcts_max_depth": 2, "resolution": 1000}

# The rotation taking each axis to +z ("x" is "+x").
_UP = {
    "+z": Rotation.identity(),
    "-z": Rotation.from_euler("x", 180, degrees=True),
    "+y": Rotation.from_euler("x", 90, degrees=True),
    "-y": Rotation.from_euler("x", -90, degrees=True),
    "+x": Rotation.from_euler("y", -90, degrees=True),
    "-x": Rotation.from_euler("y", 90, degrees=True),
}
UP_AXES = (*_UP, "x", "y", "z")


class ExternalMeshError(UserError):
    """A mesh or URDF that cannot be used as a container."""


@dataclass(frozen=True)
class UrdfMesh:
    """The visual mesh a URDF names: its file, its `scale` and the rotation of its `<origin>`
    (rpy; the origin's xyz moves it, which the centring of step 4 undoes)."""

    path: Path
    scale: np.ndarray
    rotation: Rotation


def _urdf_mesh(path: Path) -> UrdfMesh:
    """The visual mesh of a URDF whose one visual shape is a mesh (its links may be many); a URDF
    of more visual shapes is refused (ballpit makes one rigid container of one mesh: reading
    the first mesh alone built another container without a word)."""
    try:
        root = ET.parse(path).getroot()
    except (OSError, ET.ParseError) as err:
        raise ExternalMeshError(f"cannot read URDF {path}: {err}") from None
    visuals = [(link.get("name", "?"), visual) for link in root.iter("link") for visual in link.findall("visual")
               if (geometry := visual.find("geometry")) is not None and len(geometry) > 0]
    found = [(name, visual) for name, visual in visuals if visual.find("geometry/mesh") is not None]
    if not found:
        raise ExternalMeshError(f"URDF {path} has no visual mesh")
    if len(visuals) > 1:
        links = list(dict.fromkeys(name for name, _ in visuals))
        kinds = "visual meshes" if len(found) == len(visuals) else "visual shapes (meshes and primitives)"
        where = f"in {len(links)} links ({', '.join(links[:4])})" if len(links) > 1 else f"in link {links[0]!r}"
        raise ExternalMeshError(f"URDF {path} has {len(visuals)} {kinds} {where}: a container is one rigid mesh; "
                                "merge them into one OBJ or STL file and give that (or a URDF naming it)")
    visual = found[0][1]
    mesh = visual.find("geometry/mesh")
    assert mesh is not None
    filename = mesh.attrib.get("filename", "").strip()
    if not filename:
        raise ExternalMeshError(f"URDF {path}: its visual mesh has no filename")
    try:
        scale = np.array([float(v) for v in mesh.attrib.get("scale", "1 1 1").split()])
    except ValueError:
        scale = np.zeros(0)
    if len(scale) == 1:  # one number scales every axis, as numpy broadcast it before the check
        scale = np.repeat(scale, 3)
    if scale.shape != (3,) or not np.isfinite(scale).all():
        raise ExternalMeshError(f"URDF {path}: its mesh's scale {mesh.attrib.get('scale')!r} is not one or three "
                                "finite numbers")
    origin = visual.find("origin")
    try:
        rpy = [float(v) for v in (origin.get("rpy", "0 0 0") if origin is not None else "0 0 0").split()]
    except ValueError:
        rpy = []
    if len(rpy) != 3 or not np.isfinite(rpy).all():
        raise ExternalMeshError(f"URDF {path}: its visual origin's rpy {origin.get('rpy') if origin is not None else ''!r} "
                                "is not three finite numbers")
    return UrdfMesh(_urdf_file(path, filename), scale, Rotation.from_euler("xyz", rpy))


def _urdf_file(urdf: Path, filename: str) -> Path:
    """Where a URDF's mesh `filename` is: relative to the URDF's folder, a `file://` URI, or a
    `package://NAME/...` URI, looked for in the URDF's folder (as before), in the folder named
    NAME above it (a ROS package: NAME/urdf/x.urdf naming package://NAME/meshes/x.obj) and
    beside the URDF without NAME. The first that exists; else the first, for the message."""
    if filename.startswith("file://"):
        uri = urllib.parse.urlparse(filename)
        return Path(urllib.parse.unquote(uri.path))  # file:///a%20b/x.obj, file://localhost/x.obj
    if not filename.startswith("package://"):
        return urdf.parent / filename
    rest = filename.removeprefix("package://")
    package, _, inside = rest.partition("/")
    candidates = [urdf.parent / rest]
    here = urdf.resolve().parent
    candidates += [folder / inside for folder in (here, *here.parents) if folder.name == package]
    candidates.append(urdf.parent / inside)
    return next((c for c in candidates if c.is_file()), candidates[0])


# The version of what turns a mesh file into a container's mesh and cavity, in the episode card
# (`mesh_reader`): "2" since session 25 (an OBJ's byte-order mark and relative indices read as OBJ
# means them, a URDF visual's origin applied, at most CAVITY_VOXELS voxels along a mesh over 36 cm).
# A card without it was read by "1".
MESH_READER = "2"


def read_differently_before(path: str | Path, scale: float = 1.0, upright_rpy_deg=(0.0, 0.0, 0.0)) -> str | None:
    """Why MESH_READER "1" made another container of the file `path` than this version does (in
    words), or None when it made the same: for a replay of an episode recorded by it."""
    path = Path(path)
    mesh_path = path
    if path.suffix.lower() == ".urdf":
        urdf = _urdf_mesh(path)
        if not np.allclose(urdf.rotation.as_matrix(), np.eye(3), rtol=0.0, atol=0.0):
            return "it ignored the URDF visual's origin rpy"
        mesh_path = urdf.path
    if mesh_path.suffix.lower() == ".obj" and mesh_path.is_file() and _obj_rewritten(mesh_path) is not None:
        return "it misread the OBJ's byte-order mark or relative (negative) indices"
    size = float(np.ptp(read_turned(path, scale, upright_rpy_deg).vertices, axis=0).max())
    if size > CAVITY_VOXELS * CAVITY_VOXEL_RANGE[1]:
        return f"it found the cavity of a mesh over {CAVITY_VOXELS * CAVITY_VOXEL_RANGE[1] * 100:.0f} cm on a finer grid"
    return None


def mesh_file_sha256(path: str | Path) -> str:
    """sha256 of what a container is read from: the file's bytes, and for a URDF those of the mesh
    it names too. Episode cards record it (`Container.info`), so a replay can tell a mesh file
    changed since the recording from the code reading it differently."""
    path = Path(path)
    h = hashlib.sha256(path.read_bytes())
    if path.suffix.lower() == ".urdf":
        h.update(_urdf_mesh(path).path.read_bytes())
    return h.hexdigest()


def _read_mesh(path: Path) -> trimesh.Trimesh:
    text = None
    if path.suffix.lower() == ".obj" and path.is_file():
        try:
            data = path.read_bytes()
        except OSError as err:
            raise ExternalMeshError(f"cannot read mesh {path}: {err.strerror or err}") from None
        if b"\x00" in data[:4096]:  # trimesh reads any OBJ lines it finds, e.g. inside a renamed MCAP's attachment
            raise ExternalMeshError(f"{path} is not a text OBJ file (it holds binary data)")
        text = _obj_rewritten(path, data)
    try:
        if text is None:
            mesh = trimesh.load(path, force="mesh", process=False)
        else:
            mesh = trimesh.load(io.BytesIO(text.encode()), file_type="obj", force="mesh", process=False)
        faces = np.asarray(mesh.faces) if isinstance(mesh, trimesh.Trimesh) else np.zeros((0, 3), dtype=np.int64)
        count = len(mesh.vertices) if isinstance(mesh, trimesh.Trimesh) else 0
    # A damaged or hand-edited file can fail anywhere in trimesh's parsers (a face naming a
    # vertex that is not there raised IndexError): every such failure is this file's.
    except Exception as err:  # noqa: BLE001
        raise ExternalMeshError(f"cannot read mesh {path}: {type(err).__name__}: {err}") from None
    if len(faces) == 0:
        raise ExternalMeshError(f"{path} holds no triangles that can be read (an empty, cut or damaged file, or one "
                                "of vertices or lines only)")
    width = np.asarray(mesh.vertices).shape[1] if np.asarray(mesh.vertices).ndim == 2 else 0
    if width != 3:
        raise ExternalMeshError(f"{path}: its vertices are read with {width} coordinates, not 3 (x, y, z): "
                                "a vertex line with too few numbers?")
    if faces.min() < 0 or faces.max() >= count:
        raise ExternalMeshError(f"{path}: a face names vertex {int(faces.max()) + 1} of a file with {count} vertices")
    # Before anything computes with them: NaN sizes, and numpy's warnings, would follow.
    bad = ~np.isfinite(np.asarray(mesh.vertices, dtype=np.float64)).all(axis=1)
    if bad.any():
        n = int(bad.sum())
        raise ExternalMeshError(f"{path}: {n} of its {count} vertices {'has' if n == 1 else 'have'} non-finite coordinates "
                                f"(nan or inf; vertex {int(np.argmax(bad)) + 1} is the first): fix the mesh or export it again")
    return mesh


_BOM = b"\xef\xbb\xbf"


def _obj_rewritten(path: Path, data: bytes | None = None) -> str | None:
    """The text of an OBJ file (`data`: its bytes, read from `path` when not given) that trimesh
    would misread as it is, put right; None for one it reads as the file says (most: it is then
    read from the file, as before).

    Two things it misreads: a UTF-8 byte-order mark before the first line (the line is lost,
    and a face then names a vertex that is not there), and relative (negative) indices, which
    OBJ resolves against the vertices defined so far and trimesh against the file's end (two
    objects' faces then both name the last object's vertices, silently). Indices are made
    absolute; nothing else changes."""
    data = path.read_bytes() if data is None else data
    bom = data.startswith(_BOM)
    text = data[len(_BOM):].decode("utf-8", errors="replace") if bom else data.decode("utf-8", errors="replace")
    # Lines as trimesh's parser takes them: CR LF and CR are line ends, a backslash at a line's
    # end continues it on the next.
    lines = text.replace("\r\n", "\n").replace("\r", "\n").replace("\\\n", " ").split("\n")
    relative = any(line.split()[:1] == ["f"] and "-" in line for line in lines)
    if _may_name_zero(data):  # rare: the exact check's loop is 0.15 s of a 330k-face file, each episode
        for i, line in enumerate(lines):
            words = line.split("#", 1)[0].split()
            if words[:1] == ["f"] and any((index := word.split("/")[0]) and index.lstrip("+-0") == ""
                                          for word in words[1:]):
                raise ExternalMeshError(f"{path}: line {i + 1}'s face names vertex 0, and OBJ counts vertices from 1")
    if not bom and not relative:
        return None
    if relative:
        counts = {"v": 0, "vt": 0, "vn": 0}
        for i, line in enumerate(lines):
            words = line.split()
            if not words:
                continue
            if words[0] in counts:
                counts[words[0]] += 1
            elif words[0] == "f":
                lines[i] = " ".join(["f", *(_absolute(path, i + 1, word, counts) for word in words[1:])])
    return "\n".join(lines) + "\n"


_TOKEN_END = np.frombuffer(b"/ \t\r\n\x0b\x0c#", dtype=np.uint8)
_TOKEN_START = np.frombuffer(b" \t\r\n\x0b\x0c+-", dtype=np.uint8)


def _may_name_zero(data: bytes) -> bool:
    """Whether an OBJ file's bytes hold a token of zeros alone (after a space or a sign, before a
    slash, a space, a comment or the end: "0", "00", "-0", not a float's "0.000"): False rules a
    face naming vertex 0 out in a few ms, where a loop over the lines took 0.15 s for a 330k-face
    file, on every episode of it."""
    b = np.frombuffer(data + b" ", dtype=np.uint8)  # a space past the end: a token may end there
    zeros = np.flatnonzero(b == ord("0"))
    before = b[np.maximum(zeros - 1, 0)]
    at = zeros[np.isin(before, _TOKEN_START) | (zeros == 0)]  # tokens that begin with a zero
    while len(at):  # along each one's zeros: "0." (a float) drops out at once
        after = b[at + 1]
        if np.isin(after, _TOKEN_END).any():
            return True
        at = at[after == ord("0")] + 1
    return False


def _absolute(path: Path, line: int, corner: str, counts: dict[str, int]) -> str:
    """One face corner `v[/vt[/vn]]` of `line` with its negative indices made absolute (1-based);
    one that names no element defined before it is refused (trimesh would take it as another)."""
    parts = corner.split("/")
    for k, (part, kind) in enumerate(zip(parts, ("v", "vt", "vn"))):
        if part.startswith("-") and part[1:].isdigit():
            index = counts[kind] + int(part) + 1
            if index < 1:
                raise ExternalMeshError(f"{path}: line {line}'s face names {kind} {part}, and only {counts[kind]} are "
                                        "defined before it")
            parts[k] = str(index)
    return "/".join(parts)


def read_turned(path: str | Path, scale: float = 1.0, upright_rpy_deg=(0.0, 0.0, 0.0)) -> trimesh.Trimesh:
    """The mesh of an OBJ, STL or URDF file turned by `upright_rpy_deg` and scaled (steps 1-2 of
    the module docstring), its faces as the file has them."""
    path = Path(path)
    if not path.is_file():  # trimesh said "ValueError: string is not a file"
        raise ExternalMeshError(f"{path}: no such mesh file" if not path.exists() else f"{path} is not a file")
    urdf = None
    if path.suffix.lower() == ".urdf":
        urdf = _urdf_mesh(path)
        if urdf.path.suffix.lower() not in MESH_SUFFIXES:
            raise ExternalMeshError(f"URDF {path}: its mesh {urdf.path} is not an OBJ or STL file")
        if not urdf.path.is_file():
            raise ExternalMeshError(f"URDF {path}: its mesh {urdf.path} is not a file")
        path = urdf.path
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise ExternalMeshError(f"{path}: expected an OBJ, STL or URDF file")
    mesh = _read_mesh(path)
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    if urdf is not None:
        vertices = urdf.rotation.apply(vertices * urdf.scale)
    vertices = Rotation.from_euler("xyz", upright_rpy_deg, degrees=True).apply(vertices) * scale
    check_size(path, vertices, scale, urdf.scale if urdf is not None else None)
    check_solid(path, vertices, np.asarray(mesh.faces))
    check_one_object(path, vertices, np.asarray(mesh.faces))
    return trimesh.Trimesh(vertices, np.asarray(mesh.faces), process=False)


def read_turned_cached(path: str | Path, scale: float = 1.0, upright_rpy_deg=(0.0, 0.0, 0.0),
                       cache_dir: Path | None = None) -> tuple[trimesh.Trimesh, str]:
    """`read_turned`'s mesh and the sha256 of the bytes it was read from (`mesh_file_sha256`),
    the mesh read from the cache when these bytes, under this name's suffix, were read with this
    scale and turn by this reader before: a 27 MB scan of 626 k faces took 3.5 s to parse and
    check at every episode (`benchmarks/mesh_load.py`). Only a mesh that passed every check is
    cached, so a file refused once is refused again, a file that changed has another key, and
    one that changed while it was read is not cached."""
    path = Path(path)
    try:
        sha = mesh_file_sha256(path)
    except (OSError, UserError):  # no file, a directory, unreadable, a URDF that names no mesh: its message
        return read_turned(path, scale, upright_rpy_deg), ""
    turn = ",".join(repr(float(v)) for v in upright_rpy_deg)
    key = digest(sha, path.suffix.lower(), repr(float(scale)), turn, READ_CACHE_VERSION, MESH_READER, trimesh.__version__)
    out = (Path(cache_dir) if cache_dir else default_cache_dir()) / "external" / f"read-{key}.npz"
    cached = _cached_arrays(out, ("vertices", "faces"))
    if cached is not None:
        return trimesh.Trimesh(cached["vertices"], cached["faces"], process=False), sha
    mesh = read_turned(path, scale, upright_rpy_deg)
    if mesh_file_sha256(path) == sha:
        write_once(out, _npz(vertices=np.asarray(mesh.vertices, dtype=np.float64), faces=np.asarray(mesh.faces, dtype=np.int64)))
    return mesh, sha


def _cached_arrays(out: Path, names: tuple[str, ...]) -> dict[str, np.ndarray] | None:
    """The arrays `names` of a cache file, or None when there is none or it cannot be read whole
    (cut or damaged on disk, or without one of them): that one is removed, to be computed again
    and written anew."""
    if not out.exists():
        return None
    try:
        with np.load(out) as data:
            return {name: data[name] for name in names}
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile):
        with contextlib.suppress(OSError):  # a cache one may not write to: computed again each time
            out.unlink(missing_ok=True)
        return None


_DECOMPOSITION_ARRAYS = ("vertices", "vertex_counts", "halfspaces", "halfspace_counts", "faces", "face_counts", "mass",
                         "com", "inertia", "seconds", "cavity_shape", "cavity_bits", "cavity_origin", "cavity_voxel")


def check_size(path: Path, vertices: np.ndarray, scale: float, urdf_scale: np.ndarray | None = None) -> None:
    """Refuse a mesh whose largest extent is not that of a graspable container (MIN_SIZE to
    MAX_SIZE metres), naming the scale that would make it one (and the URDF's, when it has one
    that is not 1)."""
    size = float(np.ptp(vertices, axis=0).max())
    if MIN_SIZE <= size <= MAX_SIZE:
        return
    units = {"millimetres": 1e-3, "centimetres": 1e-2, "inches": 0.0254, "decimetres": 0.1}
    fits = [(name, factor) for name, factor in units.items() if 0.05 <= size * factor <= 0.5]
    hint = f"its units look like {fits[0][0]}: try world.object_scale={scale * fits[0][1]:g}" if fits else \
        "set world.object_scale so that it is a few centimetres to a metre across"
    also = ""
    if urdf_scale is not None and not np.allclose(urdf_scale, 1.0):
        also = f" and the URDF's scale {' '.join(f'{v:g}' for v in urdf_scale)}"
    raise ExternalMeshError(f"{path} is {size:.4g} m across at world.object_scale={scale:g}{also}; {hint}")


def check_solid(path: Path, vertices: np.ndarray, faces: np.ndarray) -> None:
    """Refuse a mesh that can enclose nothing, whatever its decomposition: fewer faces than the
    fewest a solid has (4), or its faces all in one plane. Either would otherwise pass here and
    fail every episode as an invalid scene; a mesh with volume but no cavity (a brick) is the
    decomposition's to judge (`SceneError`, as `ballpit datasets inspect` reports it)."""
    if len(faces) < 4:
        raise ExternalMeshError(f"{path} has {len(faces)} face{'s' if len(faces) != 1 else ''}: too few to enclose "
                                "anything (a container needs a floor and walls)")
    used = vertices[np.unique(faces)]
    spread = np.linalg.svd(used - used.mean(axis=0), compute_uv=False)  # along its three principal axes
    if spread[2] <= 1e-9 * spread[0]:
        raise ExternalMeshError(f"{path} is flat (its faces all lie in one plane): a container needs a floor and walls")


def up_rotation(axis: str) -> Rotation:
    """The rotation that turns `axis` ("+x", "-y", "z", ...) to +z."""
    key = axis if axis[0] in "+-" else "+" + axis
    if key not in _UP:
        raise ExternalMeshError(f"world.object_up_axis: {axis!r} is none of {', '.join(UP_AXES)}, auto")
    return _UP[key]


def _turned(mesh: trimesh.Trimesh, rotation: Rotation) -> trimesh.Trimesh:
    return trimesh.Trimesh(rotation.apply(np.asarray(mesh.vertices)), np.asarray(mesh.faces), process=False)


def _centred(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    lo, hi = mesh.bounds
    vertices = np.asarray(mesh.vertices) - [(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]]
    return trimesh.Trimesh(vertices, np.asarray(mesh.faces), process=False)


def _mesh_key(mesh: trimesh.Trimesh, *parts: str) -> str:
    return digest(np.ascontiguousarray(mesh.vertices, dtype=np.float64).tobytes(),
                  np.ascontiguousarray(mesh.faces, dtype=np.int64).tobytes(), CACHE_VERSION, *parts)


def detect_up_axis(mesh: trimesh.Trimesh, cache_dir: Path | None = None) -> tuple[str, dict[str, float]]:
    """The axis of `mesh` that points up, and the cavity volume (m^3) it has with each axis up:
    the axis with the largest cavity ("+z" when none holds a ball). Cached."""
    out = (Path(cache_dir) if cache_dir else default_cache_dir()) / "external" / f"up-{_mesh_key(mesh)}.npz"
    axes = tuple(_UP)
    cached = _cached_arrays(out, ("volumes",))
    if cached is not None:
        volumes = dict(zip(axes, cached["volumes"].tolist()))
    else:
        voxel = float(np.ptp(mesh.vertices, axis=0).max()) / DETECT_VOXELS
        volumes = {axis: cavity_from_mesh(_turned(mesh, _UP[axis]), voxel).volume for axis in axes}
        write_once(out, _npz(volumes=np.array([volumes[a] for a in axes])))
    best = max(axes, key=lambda axis: volumes[axis])  # ties: the first, +z
    return (best if volumes[best] >= MIN_CAVITY else "+z"), volumes


def _npz(**arrays: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return buffer.getvalue()


@contextlib.contextmanager
def _quiet_stdout():
    """Silence C-level writes to stdout (VHACD and CoACD print their progress there)."""
    sys.stdout.flush()
    saved = os.dup(1)
    with open(os.devnull, "wb") as null:
        os.dup2(null.fileno(), 1)
        try:
            yield
        finally:
            os.dup2(saved, 1)
            os.close(saved)


def _vhacd(mesh: trimesh.Trimesh, resolution: int) -> list[np.ndarray]:
    with tempfile.TemporaryDirectory() as tmp:
        source, result = Path(tmp, "in.obj"), Path(tmp, "out.obj")
        source.write_text(shapes.obj_text([mesh]))
        with _quiet_stdout():
            p.vhacd(str(source), str(result), str(Path(tmp, "vhacd.log")), resolution=resolution)
        return shapes.obj_groups(result.read_text()) if result.exists() else []


def _coacd(mesh: trimesh.Trimesh, threshold: float) -> list[np.ndarray]:
    import coacd  # a compiled extension: loaded only when a mesh is decomposed

    coacd.set_log_level("error")
    with _quiet_stdout():
        parts = coacd.run_coacd(coacd.Mesh(np.asarray(mesh.vertices), np.asarray(mesh.faces)), threshold=threshold,
                                seed=0, **COACD_SEARCH)
    return [np.asarray(vertices, dtype=np.float64) for vertices, _ in parts]


# kg/m^3 over the volume of a mesh's collision pieces, unless `world.object_mass` gives its mass.
DENSITY = 1000.0


@dataclass(frozen=True, eq=False)
class Decomposition:
    """The derived geometry of a mesh: convex pieces, their mass properties at unit density, the
    cavity, how long the decomposition took (s) and whether it was read from the cache."""

    pieces: list[shapes.ConvexPiece]
    unit_mass: MassProperties
    cavity: VoxelCavity
    seconds: float
    cached: bool

    def mass_properties(self, density: float) -> MassProperties:
        m = self.unit_mass
        return MassProperties(m.mass * density, m.com, m.inertia * density)


def _concatenated(arrays: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    return np.concatenate(arrays), np.array([len(a) for a in arrays])


def _split(values: np.ndarray, sizes: np.ndarray) -> list[np.ndarray]:
    return np.split(values, np.cumsum(sizes)[:-1])


def cavity_voxel(mesh: trimesh.Trimesh) -> float:
    """The cavity grid's voxel (m) for `mesh`: `CAVITY_VOXEL_RANGE` bounds it, but never more
    than `CAVITY_VOXELS` cells along the largest extent."""
    lo, hi = CAVITY_VOXEL_RANGE
    size = float(np.ptp(mesh.vertices, axis=0).max())
    return float(max(np.clip(size / CAVITY_VOXELS, lo, hi), size / CAVITY_VOXELS))


def _voxel_setting(mesh: trimesh.Trimesh) -> tuple[str, ...]:
    """The cache key's part for a voxel above `CAVITY_VOXEL_RANGE`'s bound (none below it, so
    that what was cached before the bound was lifted keeps its key)."""
    voxel = cavity_voxel(mesh)
    return (f"cavity voxel={voxel:.9g}",) if voxel > CAVITY_VOXEL_RANGE[1] else ()


def decompose(mesh: trimesh.Trimesh, method: str = "coacd", *, coacd_threshold: float = 0.05,
              vhacd_resolution: int = 100_000, cache_dir: Path | None = None) -> Decomposition:
    """Convex pieces of `mesh` (object frame) by `method` and its cavity, computed once and
    cached; raises `SceneError` when the method gives no pieces."""
    if method not in DECOMPOSITIONS:
        raise ExternalMeshError(f"world.decomposition: {method!r} is none of {', '.join(DECOMPOSITIONS)}")
    setting = (f"coacd threshold={coacd_threshold:g} {sorted(COACD_SEARCH.items())}" if method == "coacd"
               else f"vhacd resolution={vhacd_resolution}")
    out = (Path(cache_dir) if cache_dir else default_cache_dir()) / "external" / f"{_mesh_key(mesh, setting, *_voxel_setting(mesh))}.npz"
    data = _cached_arrays(out, _DECOMPOSITION_ARRAYS)
    if data is not None:
        pieces = [shapes.ConvexPiece(v, h, f) for v, h, f in zip(
            _split(data["vertices"], data["vertex_counts"]), _split(data["halfspaces"], data["halfspace_counts"]),
            _split(data["faces"], data["face_counts"]))]
        unit = MassProperties(float(data["mass"]), data["com"], data["inertia"])
        return Decomposition(pieces, unit, VoxelCavity.from_arrays(data), float(data["seconds"]), True)
    start = time.perf_counter()
    groups = _coacd(mesh, coacd_threshold) if method == "coacd" else _vhacd(mesh, vhacd_resolution)
    # With the hulls' faces kept, a load from the cache builds no hull (`ConvexPiece.with_faces`).
    pieces = [shapes.ConvexPiece.from_points(g).with_faces() for g in groups if len(g) >= 4]
    if not pieces:
        raise SceneError(f"{method} made no convex pieces of the mesh")
    seconds = time.perf_counter() - start
    cavity = cavity_from_mesh(mesh, cavity_voxel(mesh), pieces)
    unit = mass_properties(pieces, 1.0)
    vertices, vertex_counts = _concatenated([piece.vertices for piece in pieces])
    halfspaces, halfspace_counts = _concatenated([piece.halfspaces for piece in pieces])
    faces, face_counts = _concatenated([piece.faces for piece in pieces])
    write_once(out, _npz(vertices=vertices, vertex_counts=vertex_counts, halfspaces=halfspaces,
                         halfspace_counts=halfspace_counts, faces=faces, face_counts=face_counts, mass=np.array(unit.mass),
                         com=unit.com, inertia=unit.inertia, seconds=np.array(seconds), **cavity.arrays()))
    return Decomposition(pieces, unit, cavity, seconds, False)


# Parts of a mesh whose bounding boxes, grown by this much (m), overlap are taken as one object;
# one whose box holds at least OBJECT_SHARE of the largest's box volume is an object of its own
# (less: a crumb, or a handle modelled apart from its body, which the world welds to it).
OBJECT_GAP, OBJECT_SHARE = 0.002, 0.25


@dataclass(frozen=True)
class Parts:
    """A mesh's connected parts (faces linked through shared vertex positions, so that a
    triangle soup or duplicated faces do not split it) and its separate objects: parts whose
    bounding boxes, grown by `OBJECT_GAP`, overlap, directly or through others, make one object
    (a handle pushed into a body, the overlapping pieces a modeller exported)."""

    components: int
    boxes: np.ndarray  # (K, 2, 3): each object's bounding box, the largest first (`volumes`)

    @property
    def volumes(self) -> np.ndarray:
        """(K,) each object's bounding-box volume (m^3), grown by `OBJECT_GAP` (a flat one has some)."""
        return (np.ptp(self.boxes, axis=1) + OBJECT_GAP).prod(axis=1)

    @property
    def objects(self) -> int:
        """Objects whose box holds at least `OBJECT_SHARE` of the largest one's."""
        volumes = self.volumes
        return int((volumes >= OBJECT_SHARE * volumes[0]).sum()) if len(volumes) else 0


def mesh_parts(vertices: np.ndarray, faces: np.ndarray) -> Parts:
    """The connected parts and separate objects of a mesh (`Parts`)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    used = np.unique(faces)
    # Vertices at one position (to 0.1 um) are one: a triangle soup's corners are joined again.
    _, merged = np.unique(np.round(vertices[used] * 1e7), axis=0, return_inverse=True)
    index = np.zeros(len(vertices), dtype=np.int64)
    index[used] = merged.reshape(-1)
    f = index[faces]
    n = int(merged.max()) + 1
    rows, cols = np.concatenate([f[:, 0], f[:, 1]]), np.concatenate([f[:, 1], f[:, 2]])
    count, labels = connected_components(coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n)), directed=False)
    position = np.zeros((n, 3))
    position[merged.reshape(-1)] = vertices[used]
    lo = np.full((count, 3), np.inf)
    hi = np.full((count, 3), -np.inf)
    np.minimum.at(lo, labels, position)
    np.maximum.at(hi, labels, position)
    # Parts whose grown boxes overlap are one object, directly or through others: a sweep along
    # x finds the overlapping pairs (a scan's thousands of crumbs cost little), and the objects
    # are the pairs' connected components.
    grown_lo, grown_hi = lo - OBJECT_GAP, hi + OBJECT_GAP
    first, second, active = [], [], []
    for k in np.argsort(grown_lo[:, 0], kind="stable"):
        active = [a for a in active if grown_hi[a, 0] >= grown_lo[k, 0]]
        for a in active:
            if (grown_lo[a, 1:] <= grown_hi[k, 1:]).all() and (grown_lo[k, 1:] <= grown_hi[a, 1:]).all():
                first.append(a)
                second.append(k)
        active.append(k)
    overlaps = coo_matrix((np.ones(len(first)), (first, second)), shape=(count, count))
    objects, group = connected_components(overlaps, directed=False)
    out = np.stack([np.full((objects, 3), np.inf), np.full((objects, 3), -np.inf)], axis=1)
    np.minimum.at(out[:, 0], group, lo)
    np.maximum.at(out[:, 1], group, hi)
    unsorted = Parts(count, out)
    return Parts(count, out[np.argsort(-unsorted.volumes, kind="stable")])


def check_one_object(path: Path, vertices: np.ndarray, faces: np.ndarray) -> None:
    """Refuse a file of several separate objects (two cups side by side, a cup and its saucer
    apart): the world would weld them into one rigid container and take one for the other's
    handle. Crumbs and a handle modelled apart (`OBJECT_SHARE`) do not count."""
    parts = mesh_parts(vertices, faces)
    if parts.objects < 2:
        return
    centres = parts.boxes.mean(axis=1)
    sizes = np.ptp(parts.boxes, axis=1).max(axis=1)
    raise ExternalMeshError(
        f"{path} holds {parts.objects} separate objects (the two largest {sizes[0] * 100:.3g} and "
        f"{sizes[1] * 100:.3g} cm across, their centres {np.linalg.norm(centres[1] - centres[0]) * 100:.3g} cm apart, "
        "not touching): a container is one object; export it alone")


def upright_mesh(path: str | Path, scale: float = 1.0, upright_rpy_deg=(0.0, 0.0, 0.0), up_axis: str = "auto",
                 cache_dir: Path | None = None) -> tuple[trimesh.Trimesh, str, bool]:
    """The mesh in the object frame (steps 1-4 of the module docstring), the axis of the turned
    file that was taken as up, and whether it was detected."""
    return _upright(path, scale, upright_rpy_deg, up_axis, cache_dir)[:3]


def _upright(path: str | Path, scale: float, upright_rpy_deg, up_axis: str,
             cache_dir: Path | None) -> tuple[trimesh.Trimesh, str, bool, str]:
    """`upright_mesh`'s, and the sha256 of the bytes the mesh was read from."""
    turned, sha = read_turned_cached(path, scale, upright_rpy_deg, cache_dir)
    detected = up_axis == "auto"
    axis = detect_up_axis(turned, cache_dir)[0] if detected else up_axis
    return stood_up(turned, axis), axis, detected, sha


def stood_up(turned: trimesh.Trimesh, axis: str) -> trimesh.Trimesh:
    """A turned mesh (`read_turned`) with `axis` up, centred on its footprint, bottom at z = 0:
    the object frame (steps 3-4 of the module docstring)."""
    return _centred(_turned(turned, up_rotation(axis)))


def load_external(
    path: str | Path,
    scale: float = 1.0,
    upright_rpy_deg=(0.0, 0.0, 0.0),
    object_class: str = "external",
    handle_frame: np.ndarray | None = None,
    density: float = DENSITY,
    up_axis: str = "auto",
    decomposition: str = "coacd",
    coacd_threshold: float = 0.05,
    vhacd_resolution: int = 100_000,
    cache_dir: Path | None = None,
) -> Container:
    """A container from an external mesh (see the module docstring)."""
    mesh, axis, detected, sha = _upright(path, scale, upright_rpy_deg, up_axis, cache_dir)
    parts = decompose(mesh, decomposition, coacd_threshold=coacd_threshold, vhacd_resolution=vhacd_resolution,
                      cache_dir=cache_dir)
    if parts.cavity.volume < MIN_CAVITY:
        raise SceneError(f"{Path(path).name}: no cavity that holds a ball once decomposed by {decomposition} "
                         f"({parts.cavity.volume * 1e6:.1f} ml): try `ballpit datasets inspect {path}`")
    grasps = {}
    if handle_frame is not None:
        grasps["handle"] = (GraspFrame("handle", np.asarray(handle_frame, dtype=np.float64)),)
    height = float(mesh.vertices[:, 2].max())
    key = _mesh_key(mesh)[:8]
    info = (("mesh", str(path)), ("mesh_sha256", sha), ("mesh_reader", MESH_READER),
            ("up_axis", f"{axis} ({'detected' if detected else 'given'})"),
            ("decomposition", f"{decomposition}, {len(parts.pieces)} pieces"),
            ("cavity_ml", f"{parts.cavity.volume * 1e6:.0f}"))
    return Container(
        object_class=object_class,
        seed=-1,
        name=f"{object_class}-{Path(path).stem}-{key}",
        pieces=tuple(parts.pieces),
        cavity=parts.cavity,
        mass_properties=parts.mass_properties(density),
        grasps=grasps,
        params={"scale": float(scale), "height": height},
        visual=mesh,
        info=info,
    )
