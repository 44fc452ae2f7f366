"""The robot's link meshes as the Rerun view draws them, read from the URDF's visuals.

The model (joints, forward kinematics) is `ballpit.pipeline.robot`'s; this module reads its
visual meshes with trimesh, each baked into its link frame with the colours of its texture or
material, and caches them on disk.
"""

from __future__ import annotations

import functools
import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ballpit.datasets.cache import default_cache_dir, digest, write_once
from ballpit.pipeline.robot import RobotModel, Visual

# Bump when the cached arrays change meaning: the cache key includes it.
_MESH_CACHE_FORMAT = "link-meshes-1"
_MESH_FIELDS = ("vertices", "triangles", "normals", "colors")

@dataclass(frozen=True, eq=False)
class LinkMesh:
    """A triangle mesh in its link's frame: vertices (V, 3), triangles (F, 3), normals (V, 3),
    colours (V, 4) uint8."""

    vertices: np.ndarray
    triangles: np.ndarray
    normals: np.ndarray
    colors: np.ndarray


def link_meshes(urdf_path: Path, cache_dir: Path | None = None) -> dict[str, LinkMesh]:
    """Every link's visual meshes merged into one coloured mesh in the link frame.

    Reading and colouring the meshes costs a couple of seconds (mostly importing trimesh), a
    large part of the view's budget, so the result is cached on disk, keyed by the content of the
    URDF and of every mesh file it names, and in memory for the next episode of a recording.
    """
    model = RobotModel.load(urdf_path)
    key = digest(_MESH_CACHE_FORMAT, urdf_path.read_bytes(), *(v.mesh_path.read_bytes() for v in model.visuals))
    return _cached_meshes(urdf_path, (cache_dir or default_cache_dir()) / "robot" / f"links-{key}.npz")


@functools.lru_cache(maxsize=4)
def _cached_meshes(urdf_path: Path, path: Path) -> dict[str, LinkMesh]:
    if path.exists():
        with np.load(path) as data:
            links = sorted({name.rsplit("/", 1)[0] for name in data.files})
            return {link: LinkMesh(*(data[f"{link}/{f}"] for f in _MESH_FIELDS)) for link in links}
    meshes = _load_link_meshes(RobotModel.load(urdf_path))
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
