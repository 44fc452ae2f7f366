"""One mesh, checked as the world loads it: why a container mesh would fail, before any episode.

    report = inspect_mesh(config)            # config.world.object_mesh names the mesh
    print("\\n".join(report.lines()))
    write_recording(report, Path("mesh.rrd"))   # mesh, pieces, cavity, handle, the settled ball

The report says what the file is (size, faces, watertight, consistent normals, components), how
the world turns it (the up axis, given or detected, and the cavity each axis would give), what
the decomposition makes of it (pieces, and how much of the mesh's own cavity they leave), the
cavity (volume, rim height, opening), where a handle seems to be (mesh beside the cavity's
outline or above its rim), and what the simulator does with it: whether it stands upright once
settled and whether a ball dropped in as an episode drops it stays inside. `ballpit datasets
inspect` prints it.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from ballpit.config import Config
from ballpit.datasets.cavity import VoxelCavity, cavity_from_mesh
from ballpit.datasets.containers import Container
from ballpit.datasets.external import (
    DENSITY,
    cavity_voxel,
    decompose,
    detect_up_axis,
    mesh_parts,
    read_turned_cached,
    stood_up,
)
from ballpit.errors import SceneError, UserError, first_line
from ballpit.log.files import whole_file
from ballpit.record.scene import container_for, plan_scene
from ballpit.record.world import MAX_SETTLED_TILT_DEG, World

# Mesh this far (m) outside the cavity's outline, or this far above its rim, is taken for a handle.
HANDLE_OUTSIDE = 0.012
HANDLE_ABOVE = 0.01
SETTLE_S = 3.0
# Seconds the recording may take to reach its file once everything is logged.
FLUSH_TIMEOUT_S = 60.0
# A recording takes at most about this many bytes per byte of the arrays it logs, and a megabyte.
# Measured on two meshes (session 25, before the pieces' faces were counted too): the corpus's
# mug-small 0.39 (2.47 MB of arrays, a 0.96 MB recording), basket-large 0.23 (7.5 MB, 1.7 MB);
# Rerun keeps the float64 arrays as float32 and compresses.
RRD_BYTES_PER_ARRAY_BYTE = 1.0


@dataclass
class MeshReport:
    path: str
    extents_m: np.ndarray
    faces: int
    watertight: bool
    winding_consistent: bool
    components: int
    up_axis: str
    up_detected: bool
    cavity_by_axis_ml: dict[str, float]
    decomposition: str
    pieces: int = 0
    decomposition_s: float = float("nan")
    cached: bool = False
    cavity_ml: float = 0.0
    cavity_kept: float = float("nan")
    rim_height_m: float = float("nan")
    opening_m: tuple[float, float] = (float("nan"), float("nan"))
    handle: str = ""
    handle_points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    upright_tilt_deg: float = float("nan")
    ball_stays: bool | None = None
    ball_position: np.ndarray | None = None  # object frame, once settled
    ball_radius: float = 0.0
    mass_kg: float = float("nan")
    mass_given: bool = False  # world.object_mass, rather than the pieces at external.DENSITY
    problem: str = ""  # why no episode could run on it ("" when one can)
    container: Container | None = None

    @property
    def usable(self) -> bool:
        return not self.problem

    def lines(self) -> list[str]:
        ex = self.extents_m * 100
        lines = [
            f"mesh        {self.path}",
            f"size        {ex[0]:.1f} x {ex[1]:.1f} x {ex[2]:.1f} cm (x, y, z, upright)",
            (f"faces       {self.faces}; watertight: {_yes(self.watertight)}; consistent normals: "
            f"{_yes(self.winding_consistent)}; {self.components} connected component(s)"),
            f"up axis     {self.up_axis} ({'detected' if self.up_detected else 'given'}); cavity with each axis up: "
            + ", ".join(f"{a} {v:.0f} ml" for a, v in self.cavity_by_axis_ml.items()),
        ]
        if self.pieces:
            timing = "cached" if self.cached else "computed now"
            lines += [
                f"pieces      {self.pieces} ({self.decomposition}, {self.decomposition_s:.1f} s, {timing})",
                (f"cavity      {self.cavity_ml:.0f} ml, {100 * self.cavity_kept:.0f} % of the mesh's own cavity left "
                f"by the pieces; rim at {100 * self.rim_height_m:.1f} cm; opening "
                f"{100 * self.opening_m[0]:.1f} x {100 * self.opening_m[1]:.1f} cm"),
                f"handle      {self.handle}",
                f"mass        {self.mass_kg:.3f} kg ("
                + ("world.object_mass" if self.mass_given else
                   f"its pieces at {DENSITY:g} kg/m^3; an open shell's pieces are solids: give the real mass as "
                   "world.object_mass")
                + ")",
            ]
        if not np.isnan(self.upright_tilt_deg):
            upright = "upright" if self.upright_tilt_deg <= MAX_SETTLED_TILT_DEG else "FALLS OVER"
            lines.append(f"settled     {upright}: tilted {self.upright_tilt_deg:.1f} deg after {SETTLE_S:g} s")
        if self.ball_stays is not None:
            lines.append(f"ball        {'stays inside' if self.ball_stays else 'DOES NOT STAY INSIDE'} "
                         f"(dropped as an episode drops it, after {SETTLE_S:g} s)")
        lines.append(f"verdict     {'usable' if self.usable else 'NOT USABLE: ' + self.problem}")
        return lines


def _yes(flag: bool) -> str:
    return "yes" if flag else "no"


def _components(mesh: trimesh.Trimesh) -> tuple[trimesh.Trimesh, int]:
    """The mesh with duplicate vertices merged, and its connected parts (`mesh_parts`: through
    shared vertices, not edges, which duplicated faces make non-manifold)."""
    merged = trimesh.Trimesh(mesh.vertices, mesh.faces, process=True)
    return merged, mesh_parts(np.asarray(mesh.vertices), np.asarray(mesh.faces)).components


def handle_points(mesh: trimesh.Trimesh, cavity: VoxelCavity, count: int = 4000) -> np.ndarray:
    """Points of the mesh surface more than `HANDLE_OUTSIDE` outside the cavity's outline (seen
    from above) or more than `HANDLE_ABOVE` above its rim."""
    points = trimesh.sample.sample_surface(mesh, count, seed=0)[0]
    centres = cavity.centres()
    if len(centres) == 0:
        return np.zeros((0, 3))
    gap = cKDTree(centres[:, :2]).query(points[:, :2])[0]
    return points[(gap > HANDLE_OUTSIDE + cavity.voxel) | (points[:, 2] > cavity.bounds[1][2] + HANDLE_ABOVE)]


def describe_handle(points: np.ndarray, cavity: VoxelCavity) -> str:
    if len(points) < 20:
        return "none found (no part of the mesh beside the cavity's outline or above its rim)"
    lo, hi = points.min(axis=0) * 100, points.max(axis=0) * 100
    span = f"x {lo[0]:.1f} to {hi[0]:.1f}, y {lo[1]:.1f} to {hi[1]:.1f}, z {lo[2]:.1f} to {hi[2]:.1f} cm"
    rim = cavity.bounds[1][2]
    if np.median(points[:, 2]) > rim + HANDLE_ABOVE:
        return f"over the opening, up to {100 * (points[:, 2].max() - rim):.1f} cm above the rim (an arch): {span}"
    centre = np.median(points[:, :2], axis=0) - (cavity.bounds[0][:2] + cavity.bounds[1][:2]) / 2
    side = np.rad2deg(np.arctan2(centre[1], centre[0]))
    return f"beside the body, towards {side:+.0f} deg from +x: {span}"


def _settle(config: Config, container: Container, report: MeshReport) -> None:
    world_config = config.world.model_copy(update={"num_balls": 1})
    try:
        scene = plan_scene(world_config, container, 0)
    except SceneError as err:
        report.problem = str(err)
        return
    with World(world_config, container, scene) as world:
        world.settle(max_s=SETTLE_S, min_s=SETTLE_S)
        report.upright_tilt_deg = float(np.rad2deg(world.container_tilt()))
        report.ball_stays = bool(world.balls_in_container().all())
        pose = world.container_pose().matrix()
        report.ball_position = (world.ball_positions() - pose[:3, 3]) @ pose[:3, :3]
        report.ball_radius = world_config.ball_radius
    if report.upright_tilt_deg > MAX_SETTLED_TILT_DEG:
        report.problem = f"it falls over in the simulator (tilted {report.upright_tilt_deg:.0f} deg once settled)"
    elif not report.ball_stays:
        report.problem = "a ball dropped into it does not stay inside"


def inspect_mesh(config: Config) -> MeshReport:
    """The report of `config.world.object_mesh` loaded as `config` says (see the module docstring)."""
    w = config.world
    if not w.object_mesh:
        raise UserError("no mesh to inspect: give its path (world.object_mesh)")
    # Cached as it is read: the container built below reads it from the cache.
    turned, _ = read_turned_cached(w.object_mesh, w.object_scale, w.object_upright_rpy_deg)
    detected, volumes = detect_up_axis(turned)
    merged, components = _components(turned)
    axis = detected if w.object_up_axis == "auto" else w.object_up_axis
    upright = stood_up(turned, axis)
    report = MeshReport(
        # The upright mesh's size, also when no container can be made of it (it said 0.0 cm then).
        path=w.object_mesh, extents_m=np.ptp(np.asarray(upright.vertices), axis=0), faces=len(turned.faces),
        watertight=bool(merged.is_watertight),
        winding_consistent=bool(merged.is_winding_consistent), components=components, up_axis=axis,
        up_detected=w.object_up_axis == "auto", cavity_by_axis_ml={a: v * 1e6 for a, v in volumes.items()},
        decomposition=w.decomposition,
    )
    try:
        # Decomposed before the container is built, which caches the pieces: so the report says
        # whether this inspection computed them or found them cached.
        parts = decompose(upright, w.decomposition, coacd_threshold=w.coacd_threshold,
                          vhacd_resolution=w.vhacd_resolution)
        container = container_for(w, 0)
    except SceneError as err:
        # The scene's own advice is to run this very inspection: left out of its report.
        report.problem = str(err).split(": try `ballpit datasets inspect", 1)[0]
        return report
    report.container = container
    report.mass_kg, report.mass_given = container.mass_properties.mass, w.object_mass is not None
    mesh = container.visual_mesh()
    cavity = parts.cavity
    alone = cavity_from_mesh(mesh, cavity_voxel(mesh))
    opening = cavity.opening()
    report.pieces, report.decomposition_s, report.cached = len(parts.pieces), parts.seconds, parts.cached
    report.cavity_ml, report.cavity_kept = cavity.volume * 1e6, cavity.volume / max(alone.volume, 1e-12)
    report.rim_height_m = float(cavity.bounds[1][2])
    report.opening_m = tuple(float(v) for v in np.ptp(opening, axis=0) + cavity.voxel) if len(opening) else (0.0, 0.0)
    report.handle_points = handle_points(mesh, cavity)
    report.handle = describe_handle(report.handle_points, cavity)
    _settle(config, container, report)
    return report


def check_recording_path(path: Path, flag: str = "--save") -> None:
    """Refuse, before an inspection, a recording path where no file can be made. The command's
    output check goes by the folder's permissions, which root has even where the file system
    makes no files (/proc, /sys): there the recording would fail only once the inspection is
    done. So a file is made and removed in the folder (or the nearest one above that exists)."""
    folder = path.parent
    while not folder.exists() and folder.parent != folder:
        folder = folder.parent
    try:
        fd, probe = tempfile.mkstemp(dir=folder, prefix=".ballpit-probe-")
    except OSError as err:
        raise UserError(f"{flag} {path}: no file can be made in {folder} ({err.strerror or err})") from None
    os.close(fd)
    os.unlink(probe)


def write_recording(report: MeshReport, path: Path) -> Path:
    """A Rerun recording of the report: the mesh, each convex piece in its own colour, the
    cavity's voxels, the handle points and the settled ball (object frame). Written beside its
    place and renamed into it once complete (`whole_file`): a failure (a full disk) leaves no
    half recording, and a file at `path` stays as it was until the new one is whole."""
    import rerun as rr

    with whole_file(path) as partial:
        _check_space(report, partial.parent, path)
        rec = rr.RecordingStream("ballpit_inspect")
        try:
            rec.set_sinks(rr.FileSink(str(partial)))
        except RuntimeError as err:  # the SDK's file sink could not create its file
            raise UserError(f"cannot write the recording {path}: {first_line(err)}") from None
        _log_report(rec, report)
        try:
            # Bounded: the SDK's file sink, refused the space, stops answering rather than failing.
            rec.flush(timeout_sec=FLUSH_TIMEOUT_S)
        except RuntimeError as err:
            raise UserError(f"cannot write the recording {path}: {first_line(err)}") from None
        rec.disconnect()
    return path


def _check_space(report: MeshReport, folder: Path, path: Path) -> None:
    """Refuse a recording the disk has clearly no room for, rather than wait on a file sink
    that stopped writing."""
    arrays = [report.handle_points]
    container = report.container
    if container is not None:
        mesh = container.visual_mesh()
        arrays += [mesh.vertices, mesh.faces, *(piece.vertices for piece in container.pieces),
                   *(piece.faces for piece in container.pieces if piece.faces is not None)]
        if isinstance(container.cavity, VoxelCavity):
            arrays.append(container.cavity.centres())
    need = RRD_BYTES_PER_ARRAY_BYTE * sum(np.asarray(a).nbytes for a in arrays) + 1e6
    free = shutil.disk_usage(folder).free
    if free < need:
        raise UserError(f"{folder} has {free / 1e6:.1f} MB free; the recording {path} takes about "
                        f"{need / 1e6:.0f} MB: free some space or save it elsewhere")


def _log_report(rec, report: MeshReport) -> None:
    import rerun as rr

    rec.send_recording_name(f"inspect {Path(report.path).name}")
    rec.log("/", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    rec.log("/report", rr.TextDocument("\n".join(report.lines()), media_type="text/markdown"), static=True)
    container = report.container
    if container is not None:
        mesh = container.visual_mesh()
        rec.log("/mesh", rr.Mesh3D(vertex_positions=mesh.vertices, triangle_indices=mesh.faces,
                                   albedo_factor=[200, 200, 200, 90]), static=True)
        colours = (np.array([[(37 * k) % 255, (91 * k + 80) % 255, (53 * k + 160) % 255] for k in range(len(container.pieces))]))
        for k, piece in enumerate(container.pieces):
            hull = piece.mesh()
            rec.log(f"/pieces/{k}", rr.Mesh3D(vertex_positions=hull.vertices, triangle_indices=hull.faces,
                                              albedo_factor=[*colours[k].tolist(), 255]), static=True)
        if isinstance(container.cavity, VoxelCavity):
            centres = container.cavity.centres()
            rec.log("/cavity", rr.Points3D(centres, radii=container.cavity.voxel / 2, colors=[[60, 140, 250]]), static=True)
        if len(report.handle_points):
            rec.log("/handle", rr.Points3D(report.handle_points, radii=0.002, colors=[[240, 60, 60]]), static=True)
        if report.ball_position is not None:
            rec.log("/ball", rr.Points3D(report.ball_position, radii=report.ball_radius, colors=[[250, 200, 30]]),
                    static=True)
