"""Containers from meshes a user brings: the cavity from ray casts, the up axis, units, the
decomposition (CoACD and VHACD, cached), the real-style corpus, and `ballpit datasets inspect`."""

from __future__ import annotations

import dataclasses
import hashlib
import io
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from ballpit.datasets import external
from ballpit.datasets.cavity import RayCaster, cavity_from_mesh
from ballpit.datasets.containers import make_container
from ballpit.datasets.corpus import SPECS, make_mesh, write_corpus
from ballpit.datasets.external import ExternalMeshError, decompose, detect_up_axis, load_external, upright_mesh
from ballpit.errors import SceneError
from ballpit.record.cameras import capture
from ballpit.record.config import CamerasConfig, WorldConfig
from ballpit.record.world import World

BALLPIT = str(Path(sys.executable).with_name("ballpit"))


def open_cup(radius: float, height: float, segments: int = 24, handle: bool = False) -> trimesh.Trimesh:
    """A single-surface cup: a wall with no thickness and a floor, open at the top; optionally a
    closed box handle beside it (its inside is enclosed all round, but closed above)."""
    theta = np.arange(segments) * 2 * np.pi / segments
    ring = np.column_stack([radius * np.cos(theta), radius * np.sin(theta)])
    vertices = np.vstack([np.column_stack([ring, np.zeros(segments)]), np.column_stack([ring, np.full(segments, height)]),
                          [[0.0, 0.0, 0.0]]])
    faces = []
    for j in range(segments):
        k = (j + 1) % segments
        faces += [[j, k, segments + k], [j, segments + k, segments + j], [2 * segments, k, j]]
    cup = trimesh.Trimesh(vertices, np.array(faces), process=False)
    if not handle:
        return cup
    box = trimesh.creation.box(extents=(0.03, 0.02, 0.05))
    box.apply_translation((radius + 0.02, 0.0, height / 2))
    return trimesh.util.concatenate([cup, box])


def save(mesh: trimesh.Trimesh, path: Path) -> Path:
    path.write_text(trimesh.exchange.obj.export_obj(mesh, include_normals=False, include_texture=False))
    return path


@settings(max_examples=6, deadline=None)
@given(st.floats(0.03, 0.07), st.floats(0.05, 0.12))
def test_a_point_counted_in_the_cavity_of_an_open_shell_is_inside_it(radius, height):
    cup = open_cup(radius, height, segments=64, handle=True)
    voxel = 0.003
    cavity = cavity_from_mesh(cup, voxel)
    # Every point of every cavity voxel (corners included) lies inside the cup: within its
    # inscribed radius (the 64-gon's chords), above the floor, below the rim.
    corners = cavity.centres()[:, None, :] + voxel / 2 * np.array(
        [[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    corners = corners.reshape(-1, 3)
    assert (np.hypot(corners[:, 0], corners[:, 1]) <= radius * np.cos(np.pi / 64) + 1e-9).all()
    assert (corners[:, 2] >= 0).all() and (corners[:, 2] <= height + 1e-9).all()
    # and most of it is found: the inside less a voxel and a half all round
    assert cavity.volume > np.pi * (radius - 1.5 * voxel) ** 2 * (height - 3 * voxel) * 0.85
    # Nothing of the closed handle's inside counts, nor anything above the rim.
    assert not cavity.contains(np.array([[radius + 0.02, 0.0, height / 2], [0.0, 0.0, height + 0.01]])).any()
    assert np.isclose(cavity.bounds[1][2], height, atol=voxel + 1e-9)


@pytest.mark.parametrize("object_class,seed", [("mug", 3), ("basket", 5), ("bowl", 8)])
def test_the_ray_cast_cavity_of_a_procedural_container_lies_in_its_exact_cavity(object_class, seed):
    k = make_container(object_class, seed)
    cavity = cavity_from_mesh(k.visual_mesh(), 0.003, k.pieces)
    inside = cavity.centres()
    # a voxel's centre inside means its whole cube is: check the centres against the exact
    # cavity grown by half a voxel's diagonal
    assert k.cavity.contains(inside, margin=0.003 * np.sqrt(3) / 2 + 1e-9).all()
    assert cavity.volume > 0.6 * k.cavity.mesh().volume
    # a ball that fits by the voxel cavity (margin: its radius) fits by the exact one, to a voxel
    fits = cavity.contains(inside, margin=-0.012)
    assert fits.any() and k.cavity.contains(inside[fits], margin=-0.012 + 0.003).all()


def test_the_up_axis_is_detected_and_can_be_given(tmp_path):
    mesh, _, _, _ = make_mesh("mug-tall")  # y up, as ShapeNet stores meshes
    assert detect_up_axis(mesh, tmp_path)[0] == "+y"
    turned = trimesh.Trimesh(-np.asarray(mesh.vertices)[:, [1, 0, 2]], mesh.faces, process=False)  # now -x up
    assert detect_up_axis(turned, tmp_path)[0] == "-x"
    path = save(mesh, tmp_path / "mug.obj")
    upright, axis, detected = upright_mesh(path, cache_dir=tmp_path)
    assert (axis, detected) == ("+y", True)
    assert np.ptp(upright.vertices[:, 2]) == pytest.approx(0.12 + 0.0009, abs=0.002)  # its height, lip included
    given_axis = upright_mesh(path, up_axis="z", cache_dir=tmp_path)
    assert given_axis[1:] == ("z", False) and np.ptp(given_axis[0].vertices[:, 2]) < 0.11
    # The old way of turning a y-up mesh still works: the turned mesh is then detected z up.
    assert upright_mesh(path, upright_rpy_deg=(90.0, 0.0, 0.0), cache_dir=tmp_path)[1] == "+z"


def test_a_mesh_in_millimetres_is_refused_in_one_line(tmp_path):
    big = save(open_cup(40.0, 90.0), tmp_path / "cup-mm.obj")
    with pytest.raises(ExternalMeshError, match=r"millimetres: try world.object_scale=0.001"):
        load_external(big, cache_dir=tmp_path)
    proc = subprocess.run([BALLPIT, "datasets", "inspect", str(big)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "millimetres" in proc.stderr
    assert "Traceback" not in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    assert load_external(big, scale=0.001, decomposition="vhacd", cache_dir=tmp_path).height == pytest.approx(0.09, abs=0.002)


def test_a_decomposition_is_computed_once_and_its_cavity_lies_in_the_meshs(tmp_path):
    path = save(open_cup(0.04, 0.08, segments=16), tmp_path / "cup.obj")
    k = load_external(path, decomposition="vhacd", cache_dir=tmp_path)
    mesh = k.visual_mesh()
    alone = cavity_from_mesh(mesh, external.cavity_voxel(mesh))
    assert alone.inside.shape == k.cavity.inside.shape and not (k.cavity.inside & ~alone.inside).any()
    assert np.isclose(k.rim_height, 0.08, atol=external.cavity_voxel(mesh))
    again = decompose(mesh, "vhacd", cache_dir=tmp_path)
    assert again.cached and len(list((tmp_path / "external").glob("*.npz"))) == 3  # the mesh as read, the pieces, the up axis
    assert all(np.array_equal(a.vertices, b.vertices) and np.array_equal(a.faces, b.faces)
               for a, b in zip(k.pieces, again.pieces))
    assert np.array_equal(again.cavity.inside, k.cavity.inside)
    assert np.array_equal(again.mass_properties(1000.0).inertia, k.mass_properties.inertia)


@pytest.mark.slow
def test_coacd_keeps_the_cavity_of_an_open_shell_and_it_holds_a_ball(tmp_path):
    path = save(open_cup(0.04, 0.08, segments=16), tmp_path / "cup.obj")
    k = load_external(path, coacd_threshold=0.2, cache_dir=tmp_path)
    mesh = k.visual_mesh()
    assert k.cavity.volume > 0.6 * cavity_from_mesh(mesh, external.cavity_voxel(mesh)).volume
    assert dict(k.info)["decomposition"].startswith("coacd")
    with World.build(WorldConfig(num_balls=1), k, 3, cache_dir=tmp_path) as world:
        world.settle(max_s=3.0)
        assert world.balls_in_container().all() and world.container_tilt() < 0.05


@pytest.mark.slow
def test_a_single_surface_mesh_renders_the_same_whichever_way_its_faces_point(tmp_path):
    # PyBullet's renderer culls back faces: drawn one side only, a wall with no thickness would
    # show the cameras a different set of triangles (and holes) with its faces turned round.
    path = save(open_cup(0.04, 0.08, segments=16), tmp_path / "cup.obj")
    k = load_external(path, coacd_threshold=0.2, cache_dir=tmp_path)
    mesh = k.visual_mesh()
    turned = dataclasses.replace(k, visual=trimesh.Trimesh(mesh.vertices, np.asarray(mesh.faces)[:, ::-1], process=False))
    masks = []
    for container in (k, turned):
        with World.build(WorldConfig(num_balls=1), container, 3, cache_dir=tmp_path) as world:
            masks.append([frame.gt_mask == world.container_body for frame in capture(world, CamerasConfig())])
    for as_given, turned_round in zip(*masks):
        assert as_given.sum() > 500
        assert (as_given & turned_round).sum() / (as_given | turned_round).sum() > 0.98


def test_a_solid_mesh_has_no_cavity_and_is_a_scene_error(tmp_path):
    box = save(trimesh.creation.box(extents=(0.08, 0.08, 0.06)), tmp_path / "brick.obj")
    with pytest.raises(SceneError, match="no cavity"):
        load_external(box, decomposition="vhacd", cache_dir=tmp_path)


def test_the_corpus_is_real_style(tmp_path):
    entries = write_corpus(tmp_path)
    assert len(entries) == len(SPECS) + 1 and entries[-1].path.endswith("mug.urdf")
    sizes = [e.size_m for e in entries[:-1]]
    assert min(sizes) < 0.12 and max(sizes) >= 0.33 - 1e-9
    assert {e.object_class for e in entries} == {"mug", "basket", "bowl"}
    for entry in entries[:-1]:
        raw = trimesh.load(entry.path, force="mesh", process=False)
        merged = trimesh.Trimesh(raw.vertices, raw.faces)  # what a tool that repairs would see
        assert not merged.is_watertight and not merged.is_winding_consistent
        assert len(raw.vertices) == 3 * len(raw.faces)  # a triangle soup
        # The handle frame is where the world's object frame puts the handle: on the mesh
        # (the origin between the fingers, within the handle's half thickness of its surface).
        mesh, axis, _ = upright_mesh(entry.path, cache_dir=tmp_path)
        assert axis == "+y"
        origin = np.array(entry.handle_frame[:3])
        assert RayCaster(mesh).distance(origin[None])[0] < 0.008


def test_inspect_reports_a_usable_mesh_and_writes_a_recording(tmp_path):
    rrd = tmp_path / "mug.rrd"
    proc = subprocess.run([BALLPIT, "datasets", "inspect", str(external_mug()), "world.decomposition=vhacd", "--save",
                           str(rrd)], capture_output=True, text=True, timeout=300,
                          env={**_env(), "BALLPIT_CACHE_DIR": str(tmp_path)})
    assert proc.returncode == 0, proc.stderr
    out = proc.stdout
    assert "up axis     +z (detected)" in out and "pieces      " in out and "vhacd" in out
    assert "ball        stays inside" in out and "settled     upright" in out and "verdict     usable" in out
    assert "handle      beside the body" in out
    assert "mass        " in out and " kg (its pieces at 1000 kg/m^3" in out
    assert rrd.stat().st_size > 10_000


def test_inspect_reports_the_mass_a_user_gives(tmp_path, monkeypatch):
    from ballpit.config import load_config
    from ballpit.record.inspect import inspect_mesh

    monkeypatch.setenv("BALLPIT_CACHE_DIR", str(tmp_path))
    overrides = [f"world.object_mesh={external_mug()}", "world.decomposition=vhacd"]
    solid = inspect_mesh(load_config([], overrides))
    # One decomposition in the cache: the report's and the container's are the same pieces.
    assert len([f for f in (tmp_path / "external").glob("*.npz") if not f.name.startswith(("up-", "read-"))]) == 1
    given = inspect_mesh(load_config([], [*overrides, "world.object_mass=0.25"]))
    assert not solid.mass_given and solid.mass_kg == pytest.approx(solid.container.mass_properties.mass)
    assert solid.mass_kg != pytest.approx(0.25)
    assert given.mass_given and "mass        0.250 kg (world.object_mass)" in given.lines()
    # The mass changes nothing the report judges by geometry.
    assert given.cavity_ml == solid.cavity_ml and given.pieces == solid.pieces
    # The first inspection in an empty cache computed the pieces; the second found them there.
    assert not solid.cached and given.cached
    assert "computed now" in "\n".join(solid.lines()) and "cached" in "\n".join(given.lines())


def external_mug() -> Path:
    import pybullet_data

    return Path(pybullet_data.getDataPath()) / "objects" / "mug.urdf"


def _env() -> dict[str, str]:
    import os

    return dict(os.environ)


def test_a_run_on_a_mesh_with_no_cavity_goes_on_and_counts_its_invalid_scenes(tmp_path):
    brick = save(trimesh.creation.box(extents=(0.08, 0.08, 0.06)), tmp_path / "brick.obj")
    out = tmp_path / "run"
    proc = subprocess.run([BALLPIT, "record", "eval", "--object", "mug", "--episodes", "2", "--out", str(out),
                           f"world.object_mesh={brick}", "world.decomposition=vhacd"], capture_output=True, text=True,
                          timeout=300, env={**_env(), "BALLPIT_CACHE_DIR": str(tmp_path / "cache")})
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr + proc.stdout
    assert proc.stdout.count("FAILED (scene_invalid)") == 2
    assert "0/2 succeeded (2 failed as scene_invalid: the scene could not be made)" in proc.stdout


@pytest.mark.slow
def test_a_replay_refuses_a_mesh_file_that_changed_since_the_recording(tmp_path):
    """A replay rebuilds the scene from the file `world.object_mesh` names: replaced by another
    mesh, it was re-simulated as the episode without a word (a box for a mug, "outcome
    unchanged"). Now the container it makes must be the one the card names."""
    mesh = save(open_cup(0.04, 0.09, handle=True), tmp_path / "cup.obj")
    original = mesh.read_bytes()
    env = {**_env(), "BALLPIT_CACHE_DIR": str(tmp_path / "cache")}
    run = tmp_path / "run"
    proc = subprocess.run([BALLPIT, "record", "eval", "--object", "mug", "--episodes", "1", "--out", str(run),
                           f"world.object_mesh={mesh}", "world.decomposition=vhacd"], capture_output=True, text=True,
                          timeout=600, env=env)
    assert proc.returncode == 0, proc.stderr
    (episode,) = (run / "episodes").glob("*.mcap")
    save(open_cup(0.05, 0.07, handle=True), mesh)  # another cup under the same name
    for args, made in ((["replay", "resim", str(episode), "--out", str(tmp_path / "re.mcap")], tmp_path / "re.mcap"),
                       (["replay", "whatif", str(run), "--out", str(tmp_path / "wi"), "executor=serial"], tmp_path / "wi")):
        proc = subprocess.run([BALLPIT, *args], capture_output=True, text=True, timeout=600, env=env)
        assert proc.returncode == 2, proc.stdout + proc.stderr
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1 and "the mesh file changed since" in lines[0] and str(mesh) in lines[0], proc.stderr
        assert not made.exists()
    mesh.write_bytes(original)  # put back: the episode re-simulates as it was
    proc = subprocess.run([BALLPIT, "replay", "resim", str(episode), "--out", str(tmp_path / "re.mcap")],
                          capture_output=True, text=True, timeout=600, env=env)
    assert proc.returncode == 0 and "identical" in proc.stdout, proc.stdout + proc.stderr


def test_inspect_of_a_mesh_with_no_cavity_says_why_without_sending_the_user_back_to_inspect(tmp_path):
    brick = save(trimesh.creation.box(extents=(0.08, 0.08, 0.06)), tmp_path / "brick.obj")
    proc = subprocess.run([BALLPIT, "datasets", "inspect", str(brick), "world.decomposition=vhacd"], capture_output=True,
                          text=True, timeout=300, env={**_env(), "BALLPIT_CACHE_DIR": str(tmp_path / "cache")})
    assert proc.returncode == 0, proc.stderr
    (verdict,) = [line for line in proc.stdout.splitlines() if line.startswith("verdict")]
    assert "NOT USABLE" in verdict and "no cavity that holds a ball" in verdict
    assert "datasets inspect" not in verdict  # the advice of a run's refusal, circular here


def test_a_mesh_read_once_is_read_from_the_cache_until_its_bytes_change(tmp_path, monkeypatch):
    """The mesh as read and checked is cached by the file's bytes, scale and turn: a second load
    parses nothing (the parser is made to fail, and the load still works), the same file with
    other bytes is read again, and another scale or turn is its own entry."""
    path = save(open_cup(0.04, 0.09), tmp_path / "cup.obj")
    cache = tmp_path / "cache"
    first, sha = external.read_turned_cached(path, cache_dir=cache)
    assert sha == hashlib.sha256(path.read_bytes()).hexdigest() and len(list((cache / "external").glob("read-*.npz"))) == 1
    real_read = external._read_mesh

    def no_parse(_path):
        raise AssertionError("parsed again")

    monkeypatch.setattr(external, "_read_mesh", no_parse)
    again, _ = external.read_turned_cached(path, cache_dir=cache)
    assert np.array_equal(again.vertices, first.vertices) and np.array_equal(again.faces, first.faces)
    assert np.array_equal(upright_mesh(path, up_axis="+z", cache_dir=cache)[0].faces, first.faces)  # a load's read, no parse
    monkeypatch.setattr(external, "_read_mesh", real_read)
    save(open_cup(0.05, 0.09), path)  # other bytes at the same path
    changed, _ = external.read_turned_cached(path, cache_dir=cache)
    assert np.ptp(changed.vertices[:, 0]) == pytest.approx(np.ptp(first.vertices[:, 0]) * 1.25)
    external.read_turned_cached(path, scale=0.5, cache_dir=cache)
    external.read_turned_cached(path, upright_rpy_deg=(90.0, 0.0, 0.0), cache_dir=cache)
    assert len(list((cache / "external").glob("read-*.npz"))) == 4


def test_a_refused_mesh_is_not_cached_and_is_refused_again(tmp_path):
    """Only a mesh that passed every check is cached: one whose size says millimetres is refused
    at every load, with its message, and leaves nothing in the cache; so does a missing file."""
    path = save(open_cup(40.0, 90.0), tmp_path / "mm.obj")
    cache = tmp_path / "cache"
    for _ in range(2):
        with pytest.raises(ExternalMeshError, match="units look like millimetres"):
            external.read_turned_cached(path, cache_dir=cache)
    with pytest.raises(ExternalMeshError, match="no such mesh file"):
        external.read_turned_cached(tmp_path / "gone.obj", cache_dir=cache)
    assert not list(cache.rglob("read-*.npz"))


def test_a_cached_read_is_refused_under_a_name_the_reader_refuses(tmp_path):
    """The suffix is part of the key: the same bytes as a cached OBJ, named .txt, are refused as
    `read_turned` refuses them, not served from the cache."""
    path = save(open_cup(0.04, 0.09), tmp_path / "cup.obj")
    cache = tmp_path / "cache"
    external.read_turned_cached(path, cache_dir=cache)
    renamed = tmp_path / "cup.txt"
    renamed.write_bytes(path.read_bytes())
    with pytest.raises(ExternalMeshError, match="expected an OBJ, STL or URDF file"):
        external.read_turned_cached(renamed, cache_dir=cache)


def test_a_damaged_cache_file_is_computed_again_not_a_crash(tmp_path):
    """A cache file cut short or damaged on disk (or holding other arrays) is a miss: removed,
    computed again and written anew; the mesh loads as from a sound cache."""
    path = save(open_cup(0.04, 0.09, handle=True), tmp_path / "cup.obj")
    cache = tmp_path / "cache"
    first = load_external(path, decomposition="vhacd", cache_dir=cache)
    read, up, pieces = (next((cache / "external").glob(pattern)) for pattern in ("read-*.npz", "up-*.npz", "[!ru]*.npz"))
    sound = {f: f.read_bytes() for f in (read, up, pieces)}
    # each file damaged one way, then the read again another way (the others sound by then)
    rounds = [{read: sound[read][: len(sound[read]) // 2], up: b"not a zip file at all", pieces: external._npz(nothing=np.zeros(1))},
              {read: b""}]
    for damaged in rounds:
        for f, data in damaged.items():
            f.write_bytes(data)
        again = load_external(path, decomposition="vhacd", cache_dir=cache)
        assert len(again.pieces) == len(first.pieces) and again.cavity.volume == pytest.approx(first.cavity.volume)
        assert np.array_equal(again.visual_mesh().vertices, first.visual_mesh().vertices)
        assert all(f.read_bytes() == sound[f] for f in (read, up))  # written anew, whole
        assert np.load(pieces)["vertices"].shape == np.load(io.BytesIO(sound[pieces]))["vertices"].shape
