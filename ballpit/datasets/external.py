"""External meshes as containers: any OBJ or STL file, or a URDF (e.g. `pybullet_data`'s
`objects/mug.urdf`), scaled, turned upright and convex-decomposed for collision.

The mesh is rotated by `upright_rpy_deg` (roll, pitch, yaw about the fixed x, y, z axes, in that
order), scaled, and moved so that the bottom centre of its bounding box is the object frame's
origin. PyBullet's VHACD splits it into convex pieces, which become its collision geometry and its
occupancy; the decomposition is cached under the cache directory (`ballpit.datasets.cache`),
keyed by the mesh and every parameter, so it is computed once. Without a procedural generator to
say where the cavity is, the cavity is taken to be the convex hull of the mesh above 10 % of its
height: a ball counts as inside when its centre is within the object's outline. A handle frame (a
4x4 EE pose in the object frame, see `ballpit.datasets.containers`) is optional.
"""

from __future__ import annotations

import contextlib
import os
import sys
import tempfile
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pybullet as p
import trimesh
from scipy.spatial.transform import Rotation

from ballpit.datasets import shapes
from ballpit.datasets.cache import default_cache_dir, digest, write_once
from ballpit.datasets.containers import Container, GraspFrame, mass_properties
from ballpit.errors import UserError

MESH_SUFFIXES = (".obj", ".stl")


class ExternalMeshError(UserError):
    """A mesh or URDF that cannot be used as a container."""


def _urdf_mesh(path: Path) -> tuple[Path, np.ndarray]:
    """The first visual mesh of a URDF and its `scale` attribute."""
    try:
        root = ET.parse(path).getroot()
    except (OSError, ET.ParseError) as err:
        raise ExternalMeshError(f"cannot read URDF {path}: {err}") from None
    mesh = root.find(".//visual/geometry/mesh")
    if mesh is None or "filename" not in mesh.attrib:
        raise ExternalMeshError(f"URDF {path} has no visual mesh")
    filename = mesh.attrib["filename"].removeprefix("package://")
    scale = np.array([float(v) for v in mesh.attrib.get("scale", "1 1 1").split()])
    return path.parent / filename, scale


def _read_mesh(path: Path) -> trimesh.Trimesh:
    try:
        mesh = trimesh.load(path, force="mesh")
    except (OSError, ValueError) as err:
        raise ExternalMeshError(f"cannot read mesh {path}: {err}") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ExternalMeshError(f"{path} holds no triangles")
    return mesh


def upright_mesh(path: str | Path, scale: float = 1.0, upright_rpy_deg=(0.0, 0.0, 0.0)) -> trimesh.Trimesh:
    """The mesh of an OBJ, STL or URDF file in the object frame (see the module docstring)."""
    path = Path(path)
    file_scale = np.ones(3)
    if path.suffix.lower() == ".urdf":
        path, file_scale = _urdf_mesh(path)
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise ExternalMeshError(f"{path}: expected an OBJ, STL or URDF file")
    mesh = _read_mesh(path)
    vertices = np.asarray(mesh.vertices) * file_scale
    vertices = Rotation.from_euler("xyz", upright_rpy_deg, degrees=True).apply(vertices) * scale
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    vertices = vertices - [(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]]
    return trimesh.Trimesh(vertices, np.asarray(mesh.faces), process=False)


@contextlib.contextmanager
def _quiet_stdout():
    """Silence C-level writes to stdout (VHACD prints its usage and progress there)."""
    sys.stdout.flush()
    saved = os.dup(1)
    with open(os.devnull, "wb") as null:
        os.dup2(null.fileno(), 1)
        try:
            yield
        finally:
            os.dup2(saved, 1)
            os.close(saved)


def convex_decomposition(mesh: trimesh.Trimesh, resolution: int, cache_dir: Path) -> list[shapes.ConvexPiece]:
    """VHACD's convex pieces of `mesh`, computed once and cached."""
    text = shapes.obj_text([mesh])
    out = cache_dir / "vhacd" / f"{digest(text, str(resolution))}.obj"
    if not out.exists():
        with tempfile.TemporaryDirectory() as tmp:
            source, result = Path(tmp, "in.obj"), Path(tmp, "out.obj")
            source.write_text(text)
            with _quiet_stdout():
                p.vhacd(str(source), str(result), str(Path(tmp, "vhacd.log")), resolution=resolution)
            write_once(out, result.read_bytes())
    return [shapes.ConvexPiece.from_points(v) for v in shapes.obj_groups(out.read_text())]


def load_external(
    path: str | Path,
    scale: float = 1.0,
    upright_rpy_deg=(0.0, 0.0, 0.0),
    object_class: str = "external",
    handle_frame: np.ndarray | None = None,
    density: float = 1000.0,
    vhacd_resolution: int = 100_000,
    cache_dir: Path | None = None,
) -> Container:
    """A container from an external mesh (see the module docstring)."""
    mesh = upright_mesh(path, scale, upright_rpy_deg)
    pieces = convex_decomposition(mesh, vhacd_resolution, Path(cache_dir) if cache_dir else default_cache_dir())
    height = float(mesh.vertices[:, 2].max())
    # Cut the hull, not the vertex set: long wall triangles have no vertices in between.
    cavity = shapes.clip_below(shapes.ConvexPiece.from_points(mesh.vertices), 0.1 * height)
    grasps = {}
    if handle_frame is not None:
        grasps["handle"] = (GraspFrame("handle", np.asarray(handle_frame, dtype=np.float64)),)
    key = digest(shapes.obj_text([mesh]))[:8]
    return Container(
        object_class=object_class,
        seed=-1,
        name=f"{object_class}-{Path(path).stem}-{key}",
        pieces=tuple(pieces),
        cavity=cavity,
        mass_properties=mass_properties(pieces, density),
        grasps=grasps,
        params={"scale": float(scale), "height": height},
        visual=mesh,
    )
