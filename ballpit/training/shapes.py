"""The occupancy network's training set: container-library TRAIN instances as the world's cameras
see them, with occupancy labels from the containers' own convex pieces.

    paths = build_shapes(Path("data/shapes"), count=3000, seed=0, workers=1)
    samples = load_shapes(Path("data/shapes"))          # list of OccupancySample

Sample `i` of a seed is a deterministic function of `(seed, i)` only, so shards can be built by
any number of workers, in any order, and a rebuild gives the same bytes. Each sample is one
instance of the train split (classes in turn, every one of `CLASSES`, extras included), posed like
an episode's container (at the world's container position, random yaw, a small tilt), and:

- `cloud` (N, 3): the partial cloud the world's three cameras would give, made by casting one ray
  per camera pixel (the cameras' resolution and field of view, positions jittered around the
  defaults) at the container's mesh, merged and randomly thinned to N points as perception does;
- `points` (M, 3), `occupancy` (M,): half near the true surface (Gaussian offsets of two scales,
  because the walls are a few millimetres thin), half uniform in the box around the container,
  labelled by `Container.occupancy`.

All arrays are in the world frame. Shards are `.npz` files of `shard_size` samples each, written
with fixed zip metadata, so that a build's bytes, and `shapes_sha256` of them, name the data set.
"""

from __future__ import annotations

import hashlib
import json
import sys
import zipfile
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import open3d as o3d
from tqdm import tqdm

from ballpit.datasets.containers import CLASSES, Container
from ballpit.datasets.npz import write_npz
from ballpit.datasets.splits import split_container
from ballpit.errors import UserError
from ballpit.record.cameras import extrinsics, intrinsics
from ballpit.record.config import CameraConfig, CamerasConfig, WorldConfig
from ballpit.training.synthetic import OccupancySample


@dataclass(frozen=True)
class ShapesSettings:
    """What one sample looks like; stored with the shards so that a data set describes itself."""

    cloud_points: int = 2048  # what perception hands the grasp stage (`num_points`)
    query_points: int = 2048
    views_per_instance: int = 2  # samples share an instance in runs of this length
    shard_size: int = 250
    max_tilt_deg: float = 5.0
    camera_jitter: float = 0.05  # metres, uniform per axis, of positions and targets
    depth_noise: float = 0.0005  # metres, Gaussian, along each ray
    near_sigmas: tuple[float, float] = (0.003, 0.012)
    box_padding: float = 0.03  # metres around the container's bounds for the uniform samples
    # the train split's size ranges (`ballpit.datasets.containers.SIZES`): the shipped weights
    # were trained on "compact" ones, before the library was widened to real sizes
    object_sizes: str = "compact"


def sample_instance(seed: int, i: int, settings: ShapesSettings) -> tuple[str, int]:
    """(class, train-split index) of sample i: classes in turn, a new instance every
    `views_per_instance` runs of the classes."""
    return CLASSES[i % len(CLASSES)], i // len(CLASSES) // settings.views_per_instance


def make_sample(seed: int, i: int, settings: ShapesSettings = ShapesSettings()) -> OccupancySample:
    """Sample i of data set `seed`."""
    object_class, index = sample_instance(seed, i, settings)
    container = split_container("train", object_class, index, settings.object_sizes)
    rng = np.random.default_rng([seed, i])
    world_from_object = random_pose(container, rng, settings.max_tilt_deg)
    cloud = perceived_cloud(container, world_from_object, jittered_cameras(rng, settings.camera_jitter), rng, settings)
    points = occupancy_queries(container, rng, settings)
    occupancy = container.occupancy(points)
    return OccupancySample(
        cloud.astype(np.float32), transform(world_from_object, points).astype(np.float32), occupancy
    )


def random_pose(container: Container, rng: np.random.Generator, max_tilt_deg: float) -> np.ndarray:
    """world_from_object: at the world's container position, any yaw, tilted by at most
    `max_tilt_deg` about a random horizontal axis, lowest point on the floor."""
    yaw = rng.uniform(-np.pi, np.pi)
    axis_angle, tilt = rng.uniform(0, 2 * np.pi), np.deg2rad(rng.uniform(0, max_tilt_deg))
    rotation = _axis_rotation([np.cos(axis_angle), np.sin(axis_angle), 0.0], tilt) @ _axis_rotation([0, 0, 1], yaw)
    pose = np.eye(4)
    pose[:3, :3] = rotation
    vertices = np.concatenate([piece.vertices for piece in container.pieces]) @ rotation.T
    pose[:3, 3] = np.asarray(WorldConfig().container_position) - [0.0, 0.0, vertices[:, 2].min()]
    return pose


def _axis_rotation(axis: Sequence[float], angle: float) -> np.ndarray:
    k = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    skew = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * skew + (1 - np.cos(angle)) * skew @ skew


def transform(matrix: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ matrix[:3, :3].T + matrix[:3, 3]


def jittered_cameras(rng: np.random.Generator, jitter: float) -> list[CameraConfig]:
    """The default cameras with positions and targets moved by up to `jitter` per axis."""
    return [
        camera.model_copy(update={
            "position": tuple(np.add(camera.position, rng.uniform(-jitter, jitter, 3)).tolist()),
            "target": tuple(np.add(camera.target, rng.uniform(-jitter, jitter, 3)).tolist()),
        })
        for camera in CamerasConfig().cameras
    ]


def perceived_cloud(
    container: Container,
    world_from_object: np.ndarray,
    cameras: Sequence[CameraConfig],
    rng: np.random.Generator,
    settings: ShapesSettings,
) -> np.ndarray:
    """The merged points where the cameras' pixel rays first hit the container, thinned at random
    to `cloud_points` (drawn with repeats only if the cameras saw fewer)."""
    mesh = container.visual_mesh()
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(transform(world_from_object, mesh.vertices).astype(np.float32)),
        o3d.core.Tensor(np.asarray(mesh.faces, dtype=np.uint32)),
    )
    corners = transform(world_from_object, np.concatenate([p.vertices for p in container.pieces]))
    hits = [_camera_hits(scene, camera, corners, rng, settings.depth_noise) for camera in cameras]
    merged = np.concatenate(hits)
    if len(merged) == 0:
        raise ValueError(f"no camera sees {container.name}")
    pick = rng.choice(len(merged), settings.cloud_points, replace=len(merged) < settings.cloud_points)
    return merged[pick]


def _camera_hits(scene, camera: CameraConfig, corners: np.ndarray, rng: np.random.Generator, noise: float) -> np.ndarray:
    """Ray-cast the pixels of the container's image-space bounding box (only they can see it)."""
    k = intrinsics(camera)
    world_from_optical = extrinsics(camera).matrix()
    local = transform(np.linalg.inv(world_from_optical), corners)
    u = local[:, 0] / local[:, 2] * k.fx + k.cx
    v = local[:, 1] / local[:, 2] * k.fy + k.cy
    us = np.arange(max(0, int(u.min())), min(camera.width, int(np.ceil(u.max())) + 1))
    vs = np.arange(max(0, int(v.min())), min(camera.height, int(np.ceil(v.max())) + 1))
    uu, vv = np.meshgrid(us, vs)
    directions = np.column_stack([(uu.ravel() - k.cx) / k.fx, (vv.ravel() - k.cy) / k.fy, np.ones(uu.size)])
    directions = directions @ world_from_optical[:3, :3].T
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    origins = np.broadcast_to(world_from_optical[:3, 3], directions.shape)
    rays = o3d.core.Tensor(np.concatenate([origins, directions], 1).astype(np.float32))
    distance = scene.cast_rays(rays)["t_hit"].numpy().astype(np.float64)
    seen = np.isfinite(distance)
    depth = distance[seen] + rng.normal(scale=noise, size=int(seen.sum()))
    return origins[seen] + directions[seen] * depth[:, None]


def occupancy_queries(container: Container, rng: np.random.Generator, settings: ShapesSettings) -> np.ndarray:
    """(M, 3) object-frame points: half near the surface (two noise scales), half in the box."""
    near_count = settings.query_points // 2
    surface = surface_samples(container, near_count, rng)
    sigmas = rng.choice(settings.near_sigmas, size=(near_count, 1))
    near = surface + rng.normal(size=surface.shape) * sigmas
    vertices = np.concatenate([piece.vertices for piece in container.pieces])
    lo, hi = vertices.min(0) - settings.box_padding, vertices.max(0) + settings.box_padding
    uniform = rng.uniform(lo, hi, size=(settings.query_points - near_count, 3))
    return np.concatenate([near, uniform])


def surface_samples(container: Container, count: int, rng: np.random.Generator) -> np.ndarray:
    """(count, 3) points uniform by area on the container's true surface (object frame).

    The pieces overlap, so their faces are sampled and those inside another piece dropped: a
    point is on the surface if a step off it along its face normal leaves the material.
    """
    mesh = container.visual_mesh()
    triangles = mesh.triangles
    area = mesh.area_faces / mesh.area_faces.sum()
    found, total = [], 0
    while total < count:
        faces = rng.choice(len(area), 2 * count, p=area)
        a, b = rng.random((2, 2 * count, 1))
        flip = a + b > 1.0
        a, b = np.where(flip, 1.0 - a, a), np.where(flip, 1.0 - b, b)
        t = triangles[faces]
        p = t[:, 0] + a * (t[:, 1] - t[:, 0]) + b * (t[:, 2] - t[:, 0])
        outside = ~container.occupancy(p + 1e-4 * mesh.face_normals[faces])
        found.append(p[outside])
        total += int(outside.sum())
    return np.concatenate(found)[:count]


def _build_shard(args: tuple[Path, int, int, int, ShapesSettings], on_sample: Callable[[], object] | None = None) -> Path:
    out_dir, seed, start, stop, settings = args
    path = shard_path(out_dir, start // settings.shard_size)
    samples = []
    for i in range(start, stop):
        samples.append(make_sample(seed, i, settings))
        if on_sample is not None:
            on_sample()
    write_npz(path, {
        "cloud": np.stack([s.cloud for s in samples]),
        "points": np.stack([s.points for s in samples]),
        "occupancy": np.stack([s.occupancy for s in samples]),
    })
    return path


def shard_problem(path: Path, samples: int, settings: ShapesSettings) -> str:
    """Why the shard at `path` is not one of `samples` samples made with `settings` ("" when it
    is): read as training reads it (`read_shard`), its arrays of the shapes the settings give."""
    try:
        cloud, points, occupancy = read_shard(path)
    except ValueError as err:
        return str(err)
    expected = {"cloud": ((samples, settings.cloud_points, 3), np.float32),
                "points": ((samples, settings.query_points, 3), np.float32),
                "occupancy": ((samples, settings.query_points), np.bool_)}
    for name, array in (("cloud", cloud), ("points", points), ("occupancy", occupancy)):
        shape, dtype = expected[name]
        if array.shape != shape or array.dtype != dtype:
            return f"its {name} is {array.dtype} {array.shape}, not {np.dtype(dtype)} {shape}"
    return ""


def read_shard(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(cloud, points, occupancy) of a shard, read whole (a damaged member fails its CRC);
    `ValueError` saying why when the file is cut, damaged or not a shard."""
    try:
        with open(path, "rb") as f:
            zipped = f.read(4) == b"PK\x03\x04"
        if zipped:
            with np.load(path) as shard:
                return shard["cloud"], shard["points"], shard["occupancy"]
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as err:  # cut, damaged, not a shard
        raise ValueError(f"not a readable shard ({type(err).__name__}: {err})") from None
    # numpy would take any other file for a pickle (and offer to load it unsafely) or an .npy array
    raise ValueError("not a readable shard (not an .npz archive)")


def shard_path(out_dir: Path, k: int) -> Path:
    return out_dir / f"shard-{k:05d}.npz"


def build_shapes(
    out_dir: Path,
    count: int,
    seed: int = 0,
    workers: int = 1,
    settings: ShapesSettings = ShapesSettings(),
    *,
    progress: bool = False,
) -> list[Path]:
    """Write samples [0, count) of data set `seed` as shards in `out_dir` (resumable: finished
    shards are kept, and one that does not read back whole is built again); return the shard
    paths in order. `progress` shows a bar of samples, and names each shard built again."""
    manifest = {"seed": seed, "count": count, "settings": asdict(settings)}
    manifest_path = out_dir / "manifest.json"
    if manifest_path.exists() and _with_sizes(read_manifest(manifest_path)) != json.loads(json.dumps(manifest)):
        raise ValueError(f"{out_dir} holds a different data set ({manifest_path}); use another directory")
    out_dir.mkdir(parents=True, exist_ok=True)
    manifest_path.write_text(json.dumps(manifest, indent=2))
    size = settings.shard_size
    jobs = [(out_dir, seed, s, min(s + size, count), settings) for s in range(0, count, size)]
    paths = [shard_path(out_dir, start // size) for _, _, start, _, _ in jobs]
    # A shard is done when it reads back whole, as training will read it: one cut short or
    # damaged is built again (its samples are a function of the seed, so the same bytes).
    todo = []
    for job, path in zip(jobs, paths):
        if not path.exists():
            todo.append(job)
        elif problem := shard_problem(path, job[3] - job[2], settings):
            if progress:
                tqdm.write(f"{path}: {problem}; building it again", file=sys.stderr)
            todo.append(job)
    done = count - sum(stop - start for _, _, start, stop, _ in todo)
    with tqdm(total=count, initial=done, desc=f"shapes {out_dir.name}", unit="sample", disable=not progress) as bar:
        if workers <= 1:
            for job in todo:
                _build_shard(job, lambda: bar.update(1))
            return paths
        with ProcessPoolExecutor(workers) as pool:
            futures = {pool.submit(_build_shard, job): job for job in todo}
            for future in as_completed(futures):
                _, _, start, stop, _ = futures[future]
                future.result()
                bar.update(stop - start)
        return paths


def read_manifest(path: Path, again: str | None = None) -> dict:
    """The manifest of an existing data set directory, refused on one line when it is not one,
    saying `again` (what to do; by default: use another directory or build it there again)."""
    again = again or f"use another directory, or remove {path.parent} to build the data set there again"
    try:
        manifest = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise UserError(f"{path}: not valid JSON ({err}), so not a data set's manifest: {again}") from None
    if not isinstance(manifest, dict):
        kind = {list: "an array", str: "a string", bool: "true or false", type(None): "null"}.get(type(manifest), "a number")
        raise UserError(f"{path} holds {kind}, not the JSON object of a data set's manifest: {again}")
    return manifest


def _with_sizes(manifest: dict) -> dict:
    """A manifest written before `ShapesSettings.object_sizes` existed: its data set was built
    from "compact" containers."""
    settings = manifest.get("settings")
    if isinstance(settings, dict) and "object_sizes" not in settings:
        return {**manifest, "settings": {**settings, "object_sizes": "compact"}}
    return manifest


def shapes_sha256(out_dir: Path) -> str:
    """The data set's hash: sha256 of its shard files concatenated in order (the shards are
    the same bytes whenever the same samples are built, `ballpit.datasets.npz`)."""
    h = hashlib.sha256()
    for path in sorted(out_dir.glob("shard-*[0-9].npz")):
        with open(path, "rb") as f:
            while block := f.read(1 << 20):
                h.update(block)
    return h.hexdigest()


def load_shapes(
    data_dir: Path, cloud_points: int | None = None, query_points: int | None = None, balanced: bool = False
) -> list[OccupancySample]:
    """Every sample of the shards in `data_dir`, in sample order, optionally cut to fewer cloud
    and query points: a cloud is in random order and each half of the queries (near, uniform)
    is i.i.d., so prefixes are fair subsamples.

    `balanced` (with `query_points`): up to half of each sample's queries occupied, as L-NDF
    samples its occupancy (750 occupied + 750 empty); the rest empty, drawn alternately from
    the near and uniform halves. About 18 % of the stored samples are occupied, so without it
    thin parts (handles) weigh little in the loss."""
    samples = []
    for path in sorted(data_dir.glob("shard-*[0-9].npz")):
        try:
            cloud, points, occupancy = read_shard(path)
        except ValueError as err:
            raise UserError(f"{path}: {err}; build the data set again with `ballpit datasets shapes --out {data_dir}`") from None
        if cloud_points is not None:
            cloud = cloud[:, :cloud_points]
        if query_points is not None and balanced:
            rows = [balanced_queries(o, query_points) for o in occupancy]
            points = np.stack([pts[r] for pts, r in zip(points, rows)])
            occupancy = np.stack([o[r] for o, r in zip(occupancy, rows)])
        elif query_points is not None:
            half = points.shape[1] // 2
            keep = np.r_[0 : query_points // 2, half : half + query_points - query_points // 2]
            points, occupancy = points[:, keep], occupancy[:, keep]
        samples += [OccupancySample(*row) for row in zip(cloud, points, occupancy)]
    if not samples:
        raise UserError(f"no shards in {data_dir} (build them with `ballpit datasets shapes --out {data_dir}`)")
    return samples


def balanced_queries(occupancy: np.ndarray, count: int) -> np.ndarray:
    """Indices (sorted) of `count` of a sample's queries: its first min(occupied, count // 2)
    occupied ones, then empty ones in the order near 0, uniform 0, near 1, uniform 1, ...
    (the stored order is i.i.d. within each half, so these are fair subsamples)."""
    m = len(occupancy)
    if count > m:
        raise ValueError(f"{count} queries asked of a sample with {m}")
    half = m // 2
    interleaved = np.stack([np.arange(half), np.arange(half, 2 * half)], 1).reshape(-1)
    interleaved = np.r_[interleaved, np.arange(2 * half, m)]
    occupied = interleaved[occupancy[interleaved] > 0.5]
    empty = interleaved[occupancy[interleaved] <= 0.5]
    take = min(len(occupied), count // 2)
    chosen = np.r_[occupied[:take], empty[: count - take]]
    if len(chosen) < count:  # fewer empties than needed: top up with more occupied ones
        chosen = np.r_[chosen, occupied[take : take + count - len(chosen)]]
    return np.sort(chosen)
