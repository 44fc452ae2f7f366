"""What a black-box audit found in `datasets inspect`, `datasets shapes`, the external mesh check
and a run's index: a recording that could not be made only once the inspection was done, data
set directories whose manifest or shards were not what they seemed, meshes that passed the check
and failed every episode, and an index write that left its temporary file.

The commands run in this process (`cli`) unless what is checked is a fresh interpreter's own
output (numpy's warnings on stderr)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import trimesh
from test_external import open_cup

from conftest import refused, snapshot


@pytest.fixture(scope="module")
def cup(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("meshes") / "cup.obj"
    path.write_text(trimesh.exchange.obj.export_obj(open_cup(0.04, 0.08, segments=16), include_normals=False, include_texture=False))
    return path


VHACD = "world.decomposition=vhacd"  # seconds where CoACD takes tens of them


# -- datasets inspect --save ----------------------------------------------------------------------


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="/proc and /sys are Linux's")
@pytest.mark.parametrize("save", ["/proc/x.rrd", "/sys/x.rrd", "/proc/deeper/x.rrd"])
def test_inspect_save_where_no_file_can_be_made_is_refused_before_the_inspection(cli, cup, save):
    """Root may write in /proc and /sys by their permissions, but no file can be made there: the
    refusal came as an internal error once the whole inspection was done."""
    result = cli("datasets", "inspect", cup, VHACD, "--save", save)
    refused(result, f"--save {save}: no file can be made in")
    assert result.out == ""  # nothing inspected


def test_inspect_recording_that_cannot_be_written_leaves_no_file(cli, cup, tmp_path, monkeypatch):
    """The recording is written beside its place and renamed once whole: a file sink that fails
    (a full disk) leaves nothing under the name, so the corrected command is not refused for a
    file that exists."""
    import rerun as rr

    import ballpit.record.inspect as inspect_module

    out = tmp_path / "out"
    out.mkdir()
    save = out / "cup.rrd"

    def no_space(self, *args, **kwargs):
        raise RuntimeError("No space left on device (os error 28)")

    with monkeypatch.context() as patch:
        patch.setattr(rr.RecordingStream, "flush", no_space)
        result = cli("datasets", "inspect", cup, VHACD, "--save", save)
    refused(result, f"cannot write the recording {save}", "No space left on device")
    assert "verdict     usable" in result.out and list(out.iterdir()) == []
    with monkeypatch.context() as patch:
        patch.setattr(inspect_module, "RRD_BYTES_PER_ARRAY_BYTE", 1e12)  # no disk has room for it
        refused(cli("datasets", "inspect", cup, VHACD, "--save", save), "MB free", "free some space")
    assert list(out.iterdir()) == []
    result = cli("datasets", "inspect", cup, VHACD, "--save", save)
    assert result.code == 0, result.err
    assert [p.name for p in out.iterdir()] == ["cup.rrd"] and save.stat().st_size > 10_000


def test_inspect_keeps_a_file_made_at_save_while_it_inspected(cli, cup, tmp_path, monkeypatch):
    """`datasets inspect` has no --force: a file at --save is never replaced, not even one made
    there after the command checked the path."""
    import ballpit.record.inspect as inspect_module

    save = tmp_path / "cup.rrd"
    real = inspect_module.inspect_mesh

    def meanwhile(config):
        report = real(config)
        save.write_bytes(b"someone else's recording")
        return report

    monkeypatch.setattr(inspect_module, "inspect_mesh", meanwhile)
    refused(cli("datasets", "inspect", cup, VHACD, "--save", save), f"{save} exists already")
    assert save.read_bytes() == b"someone else's recording"
    assert [p.name for p in tmp_path.iterdir()] == ["cup.rrd"]


# -- datasets shapes: the manifest --------------------------------------------------------------


@pytest.mark.parametrize("text,why", [
    (b"[1]", "holds an array, not the JSON object of a data set's manifest"),
    (b'"str"', "holds a string, not the JSON object"),
    (b"null", "holds null, not the JSON object"),
    (b"{bad", "not valid JSON"),
    (b"\xff\xfe{}", "not valid JSON ('utf-8' codec can't decode"),
])
def test_a_manifest_that_is_no_data_sets_is_refused_naming_it(cli, tmp_path, text, why):
    """JSON that is not an object was an internal error (AttributeError); invalid JSON was
    refused without saying which file."""
    data = tmp_path / "shapes"
    data.mkdir()
    (data / "manifest.json").write_bytes(text)
    before = snapshot(data)
    refused(cli("datasets", "shapes", "--out", data, "--count", "2"), f"{data / 'manifest.json'}", why,
            "use another directory")
    assert snapshot(data) == before


# -- datasets shapes: resumed over damaged shards ------------------------------------------------


def _random_bytes(path: Path) -> None:
    path.write_bytes(np.random.default_rng(0).bytes(300_000))


def _cut(path: Path) -> None:
    path.write_bytes(path.read_bytes()[:5000])


@pytest.mark.parametrize("damage,why", [(_cut, "BadZipFile"), (_random_bytes, "not an .npz archive")])
def test_a_resumed_build_builds_a_damaged_shard_again_the_same_bytes(cli, tmp_path, damage, why):
    """A shard counted as done because its file existed: a cut or overwritten one was kept, the
    data set's hash changed, and training refused the shard and sent the user back here."""
    from ballpit.training.shapes import load_shapes

    data = tmp_path / "shapes"
    first = cli("datasets", "shapes", "--out", data, "--count", "2")
    assert first.code == 0, first.err
    shard = data / "shard-00000.npz"
    whole = shard.read_bytes()
    damage(shard)
    again = cli("datasets", "shapes", "--out", data, "--count", "2")
    assert again.code == 0, again.err
    assert f"{shard}: not a readable shard ({why}" in again.err and "building it again" in again.err
    assert again.out == first.out  # the same samples, the same sha256
    assert shard.read_bytes() == whole
    assert len(load_shapes(data)) == 2  # read as training reads it


def test_a_resumed_parallel_build_gives_the_hash_of_an_uninterrupted_one(tmp_path):
    """Damage the zip checksums catch (a flipped byte inside an array) and a shard of the wrong
    size (another shard's file) are both built again, by any number of workers."""
    from ballpit.training.shapes import ShapesSettings, build_shapes, shapes_sha256

    small = ShapesSettings(cloud_points=300, query_points=400, shard_size=2)
    build_shapes(tmp_path / "whole", count=5, seed=1, workers=1, settings=small)
    paths = build_shapes(tmp_path / "resumed", count=5, seed=1, workers=1, settings=small)
    flipped = bytearray(paths[1].read_bytes())
    flipped[len(flipped) // 2] ^= 0xFF
    paths[1].write_bytes(bytes(flipped))
    paths[2].write_bytes(paths[0].read_bytes())  # two samples where one belongs
    assert build_shapes(tmp_path / "resumed", count=5, seed=1, workers=2, settings=small) == paths
    for path in paths:
        assert path.read_bytes() == (tmp_path / "whole" / path.name).read_bytes()
    assert shapes_sha256(tmp_path / "resumed") == shapes_sha256(tmp_path / "whole")


# -- the external mesh check --------------------------------------------------------------------


BALLPIT = str(Path(sys.executable).with_name("ballpit"))


@pytest.fixture(scope="module")
def tiny_run_overrides() -> list[str]:
    """Short episodes, for the runs the mesh refusals and the index are tried on."""
    return ["episode.duration_s=2", "grasping.iterations=10", "grasping.num_query_points=100"]


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


TETRAHEDRON_FACES = "f 1 2 3\nf 1 2 4\nf 1 3 4\nf 2 3 4\n"


@pytest.mark.parametrize("value", ["nan", "inf", "-inf"])
def test_a_mesh_with_non_finite_vertices_is_refused_on_one_line(tmp_path, value):
    """It was refused as 'nan m across ... set world.object_scale', after two lines of numpy's
    warnings: a fresh process, so that its stderr is all the user sees."""
    mesh = _write(tmp_path / "bad.obj", f"v 0 0 0\nv 0.1 0 0\nv 0 0.1 {value}\nv 0 0 0.1\n{TETRAHEDRON_FACES}")
    proc = subprocess.run([BALLPIT, "datasets", "inspect", str(mesh)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.strip() and not line.startswith("pybullet build time")]
    message = (f"ballpit: error: {mesh}: 1 of its 4 vertices has non-finite coordinates (nan or inf; vertex 3 is the "
               "first): fix the mesh or export it again")
    assert lines == [message]


def test_a_urdf_scale_that_is_not_finite_is_refused_naming_it(cli, cup, tmp_path):
    urdf = _write(tmp_path / "cup.urdf", f'<robot name="cup"><link name="base"><visual><geometry>'
                  f'<mesh filename="{cup}" scale="nan 1 1"/></geometry></visual></link></robot>')
    refused(cli("datasets", "inspect", urdf), f"URDF {urdf}: its mesh's scale 'nan 1 1' is not one or three finite numbers")


def test_a_urdf_scale_of_one_number_scales_every_axis(cup, tmp_path):
    """As numpy broadcast it before the check: a URDF with scale="0.5" still loads, at half size."""
    from ballpit.datasets.external import read_turned

    urdf = _write(tmp_path / "cup.urdf", f'<robot name="cup"><link name="base"><visual><geometry>'
                  f'<mesh filename="{cup}" scale="0.5"/></geometry></visual></link></robot>')
    full, half = read_turned(cup), read_turned(urdf)
    assert np.allclose(half.vertices, 0.5 * full.vertices)


@pytest.mark.parametrize("text,why", [
    ("v 0 0 0\nv 0.1 0 0\nv 0 0.1 0\nf 1 2 3\n", "has 1 face: too few to enclose anything"),
    ("v 0 0 0\nv 0.1 0 0\nv 0 0.1 0\nv 0 0 0.1\nf 1 2 3\nf 1 2 4\nf 1 3 4\n", "has 3 faces: too few"),
    # four faces in one plane, turned off the axes (its bounding box has a volume)
    ("v 0 0 0\nv 0.1 0 0.1\nv 0 0.1 0\nv 0.1 0.1 0.1\nv 0.05 0.05 0.05\nf 1 2 5\nf 2 4 5\nf 4 3 5\nf 3 1 5\n",
     "is flat (its faces all lie in one plane)"),
])
def test_a_mesh_that_can_enclose_nothing_is_refused_before_any_episode(cli, tmp_path, tiny_run_overrides, text, why):
    """A one-triangle mesh passed the check, and every episode then failed as scene_invalid,
    although `datasets inspect` said it was not usable: now both refuse it up front."""
    mesh = _write(tmp_path / "sheet.obj", text)
    refused(cli("datasets", "inspect", mesh), f"{mesh} {why}")
    out = tmp_path / "run"
    refused(cli("record", "eval", "--object", "mug", "--episodes", "2", "--out", out, f"world.object_mesh={mesh}",
                *tiny_run_overrides), f"{mesh} {why}")
    assert not out.exists()


# -- a run's index --------------------------------------------------------------------------------


def test_a_failed_index_write_leaves_no_temporary_file(cli, tmp_path, tiny_run_overrides):
    """Resuming a run whose index.parquet is a folder is refused; it left index.parquet.tmp."""
    out = tmp_path / "run"
    args = ["record", "eval", "--object", "mug", "--episodes", "1", "--out", out, *tiny_run_overrides]
    first = cli(*args)
    assert first.code == 0, first.err
    index = out / "index.parquet"
    rows = pd.read_parquet(index)
    index.unlink()
    index.mkdir()
    before = sorted(p.name for p in out.iterdir())
    resumed = cli(*args)
    # refused on one line, after the (empty) progress bar of a run with nothing left to record
    assert resumed.code == 2 and "Traceback" not in resumed.err, resumed.err
    (line,) = [line for line in resumed.err.splitlines() if line.startswith("ballpit")]
    assert line.startswith("ballpit: error: ") and line.endswith(f" -> {index}: Is a directory"), line
    assert sorted(p.name for p in out.iterdir()) == before == ["episodes", "index.parquet", "run.json"]
    index.rmdir()
    assert cli(*args).code == 0
    assert pd.read_parquet(index).equals(rows) and sorted(p.name for p in out.iterdir()) == before


def test_inspect_refuses_another_mesh_in_the_overrides(cli, cup, tmp_path):
    """MESH is what inspect reads: a world.object_mesh override was taken in its place, silently."""
    other = tmp_path / "other.obj"
    refused(cli("datasets", "inspect", cup, f"world.object_mesh={other}"), "names another mesh than MESH", "give one")
    same = cli("datasets", "inspect", cup, f"world.object_mesh={Path(cup).resolve()}", VHACD)  # the same file: fine
    assert same.code == 0, same.err


def test_a_cache_directory_that_cannot_be_made_is_named_with_its_variable(cup, tmp_path):
    """The path came from BALLPIT_CACHE_DIR, not the command line: the refusal says so."""
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    env = {**os.environ, "BALLPIT_CACHE_DIR": str(blocker / "cache")}
    proc = subprocess.run([BALLPIT, "datasets", "inspect", str(cup), VHACD],
                          capture_output=True,
                          text=True, timeout=300, env=env)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert f"(the cache directory BALLPIT_CACHE_DIR={blocker / 'cache'})" in proc.stderr, proc.stderr
