"""Outputs the system refuses, and inputs damaged in ways no writer of ours makes: one line, exit
status 2, and no half-written or lost file. Found by an adversarial sweep of every command in
session 18; run against that session's starting code (d212441), 48 of these 50 fail or hang
(each was an internal error, a hang, a lost or half file, or a silent acceptance), and the two
that pass are marked.

Read-only folders are simulated by `os.access` answering no (root writes anywhere, so a real
chmod proves nothing on CI machines that run as root); a full disk by the writer raising the
system's ENOSPC; everything else is real: files under files, names too long for the file system,
YAML aliases that hold themselves, shards cut short, a checkpoint cut short.
"""

from __future__ import annotations

import errno
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import refused, snapshot, write_episode

BALLPIT = str(Path(sys.executable).with_name("ballpit"))

LONG = "a" * 300 + ".mcap"  # past every common file system's 255-byte name limit


@pytest.fixture(scope="module")
def episode(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("logs") / "ep.mcap"
    write_episode(path, np.random.default_rng(0)).close()
    return path


@pytest.fixture
def cut(episode, tmp_path) -> Path:
    """A copy of a real log cut short, as a killed writer leaves it."""
    data = episode.read_bytes()
    path = tmp_path / "cut.mcap"
    path.write_bytes(data[: len(data) * 2 // 3])
    return path


def _commands(episode: Path, out: str) -> list[list[str]]:
    return [
        ["replay", "recover", str(episode), out],
        ["replay", "view", str(episode), "--save", out],
        ["analysis", "table", str(episode.parent), "--out", out],
        ["replay", "rerun", "kinematics", str(episode), "--out", out],
    ]


@pytest.mark.parametrize("k", range(4))
def test_an_output_under_a_file_is_refused(cli, episode, tmp_path, k):
    blocker = tmp_path / "notes.txt"
    blocker.write_text("mine")
    out = str(blocker / ("x.parquet" if k == 2 else "x.rrd" if k == 1 else "x.mcap"))
    before = snapshot(tmp_path, episode)
    refused(cli(*_commands(episode, out)[k]), "notes.txt is a file, not a folder")
    assert snapshot(tmp_path, episode) == before


@pytest.mark.parametrize("k", [0, 1, 3])
def test_a_name_too_long_is_refused(cli, episode, tmp_path, k):
    before = snapshot(tmp_path)
    result = cli(*_commands(episode, str(tmp_path / LONG) + (".rrd" if k == 1 else ""))[k])
    refused(result)
    assert "longer than" in result.err or "too long" in result.err.lower()
    assert snapshot(tmp_path) == before


@pytest.mark.parametrize("command", [
    ["replay", "recover", "{ep}", "{ro}/x.mcap"],
    ["replay", "view", "{ep}", "--save", "{ro}/x.rrd"],
    ["analysis", "table", "{logs}", "--out", "{ro}/x.parquet"],
    ["analysis", "report", "{logs}", "--out", "{ro}/report"],
    ["record", "eval", "--object", "mug", "--out", "{ro}/run"],
    ["evaluate", "classes=mug", "episodes=1", "--out", "{ro}/run"],
    ["datasets", "shapes", "--out", "{ro}/shapes"],
    ["replay", "whatif", "{logs}", "--out", "{ro}/whatif"],
])
def test_an_output_in_a_folder_that_cannot_be_written_is_refused(cli, episode, tmp_path, monkeypatch, command):
    ro = tmp_path / "readonly"
    ro.mkdir()
    real_access = os.access
    monkeypatch.setattr(os, "access", lambda p, mode, **kw: False if Path(p) == ro else real_access(p, mode, **kw))
    before = snapshot(tmp_path)
    args = [a.format(ep=episode, ro=ro, logs=episode.parent) for a in command]
    refused(cli(*args), f"cannot write in {ro}")
    assert snapshot(tmp_path) == before


def test_a_full_disk_during_recover_leaves_no_half_file_and_names_it(cli, cut, tmp_path, monkeypatch):
    from mcap.writer import Writer

    def no_space(self):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(Writer, "finish", no_space)
    out = tmp_path / "fixed.mcap"
    refused(cli("replay", "recover", cut, out), f"{out}: No space left on device")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cut.mcap"]


def test_an_error_of_another_kind_inside_a_whole_file_is_not_blamed_on_the_output(tmp_path):
    """Session 34's audit: weights that could not be read while a re-run wrote its log said
    "n4.mcap: [Errno None] None: 'n4.mcap'" (safetensors' FileNotFoundError names no file, and
    every error without a file name was labelled with the output's). Only a write's are."""
    from ballpit.log.files import whole_file

    out = tmp_path / "out.mcap"
    with pytest.raises(FileNotFoundError) as err, whole_file(out):
        raise FileNotFoundError()  # as a reader raises it, with neither errno nor name
    assert err.value.filename is None
    with pytest.raises(OSError) as err, whole_file(out):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
    assert err.value.filename == str(out)
    assert not any(tmp_path.iterdir())


def test_any_oserror_is_one_line_naming_the_file(cli, episode, tmp_path, monkeypatch):
    """The top-level handler: the system's refusal is the user's to act on, not a bug."""
    import ballpit.log.recover as recover_module

    def refuse(broken, fixed):
        raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), str(fixed))

    monkeypatch.setattr(recover_module, "recover", refuse)
    refused(cli("replay", "recover", episode, tmp_path / "x.mcap"), "x.mcap: Permission denied")


def test_view_force_keeps_the_old_recording_when_the_new_one_cannot_be_made(cli, episode, tmp_path, monkeypatch):
    import ballpit.replay.view.recording as recording

    old = tmp_path / "view.rrd"
    old.write_bytes(b"an older recording")
    monkeypatch.setattr(recording, "RRD_BYTES_PER_LOG_BYTE", 1e12)  # no disk has room for it
    refused(cli("replay", "view", episode, "--save", old, "--force"), "MB free", "free some space")
    assert old.read_bytes() == b"an older recording"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["view.rrd"]


def test_view_writes_the_recording_whole_or_not_at_all(cli, episode, tmp_path):
    out = tmp_path / "deeper" / "view.rrd"  # folders are made, as for every other output
    result = cli("replay", "view", episode, "--save", out)
    assert result.code == 0, result.err
    assert out.stat().st_size > 0
    assert sorted(p.name for p in out.parent.iterdir()) == ["view.rrd"]  # no partial file beside it


def test_view_single_layout_with_two_logs_is_refused(cli, episode, tmp_path):
    refused(cli("replay", "view", episode, episode, "--layout", "single", "--save", tmp_path / "v.rrd"), "--layout single shows one episode")
    assert not any(tmp_path.iterdir())


def test_spawn_without_a_display_is_refused_at_once(cli, episode, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr("sys.platform", "linux")
    refused(cli("replay", "view", episode, "--spawn"), "needs a display", "--serve-web")


@pytest.mark.parametrize("text", ["a: &a [*a]\n", "world:\n  num_balls: " + "[" * 2000 + "]" * 2000 + "\n"])
def test_config_files_that_are_not_plain_data_are_refused(cli, tmp_path, text):
    path = tmp_path / "c.yaml"
    path.write_text(text)
    refused(cli("config", "show", "-c", path), "is not plain data")


def test_an_override_nested_too_deep_is_refused(cli):
    refused(cli("config", "show", "world.num_balls=" + "[" * 3000), "is not plain data")


def _alias_bomb(levels: int = 7) -> str:
    """A few hundred bytes of YAML that stand for 9**levels values once their aliases expand."""
    parts = ["&a0 [" + ",".join(["1"] * 9) + "]"]
    parts += [f"&a{i} [" + ",".join([f"*a{i - 1}"] * 9) + "]" for i in range(1, levels)]
    return "[" + ", ".join(parts) + "]"


def test_yaml_whose_aliases_expand_past_the_limit_is_refused_at_once(cli, tmp_path):
    """Before the count, a 9-level file took 110 s to refuse and an override printed a 157 MB line."""
    start = time.monotonic()
    refused(cli("config", "show", "world.num_balls=" + _alias_bomb()), "holds more than 100000 values")
    path = tmp_path / "bomb.yaml"
    path.write_text("world:\n  num_balls: " + _alias_bomb(9) + "\n")
    refused(cli("config", "show", "-c", path), str(path), "holds more than 100000 values")
    assert time.monotonic() - start < 30
    shared = tmp_path / "shared.yaml"  # aliases within the limit are plain YAML, read as such
    shared.write_text("world:\n  container_position: &p [0.5, 0.0, 0.0]\nkinematics:\n  pour_axis: *p\n")
    assert cli("config", "show", "-c", shared).code == 0


def test_a_long_bad_value_is_named_on_a_short_line(cli):
    result = cli("config", "show", "world.num_balls=[" + ",".join(["1"] * 5000) + "]")
    refused(result, "world.num_balls", "(15000 characters)")
    assert len(result.err) < 300


def test_a_config_file_that_is_not_a_regular_file_is_refused_without_waiting(cli, tmp_path):
    fifo = tmp_path / "c.yaml"
    os.mkfifo(fifo)  # reading it would wait for a writer forever
    refused(cli("config", "show", "-c", fifo), f"config file {fifo} is not a regular file")
    refused(cli("config", "show", "-c", tmp_path), "is not a regular file")
    big = tmp_path / "big.yaml"
    big.write_text("# padding\n" * 200_000)
    refused(cli("config", "show", "-c", big), "a config file is a few kB")


def test_a_key_given_twice_in_a_config_file_is_refused(cli, tmp_path):
    """PyYAML keeps the last of two settings of a key, silently."""
    twice = tmp_path / "twice.yaml"
    twice.write_text("world:\n  num_balls: 2\n  num_balls: 3\n")
    refused(cli("config", "show", "-c", twice), str(twice), "key 'num_balls' is given twice (line 3)")
    sections = tmp_path / "sections.yaml"
    sections.write_text("world:\n  num_balls: 2\nworld:\n  ball_radius: 0.01\n")
    refused(cli("config", "show", "-c", sections), "key 'world' is given twice")
    merged = tmp_path / "merged.yaml"  # a key beside a `<<` merge overrides the merged one, as YAML says
    merged.write_text("world:\n  <<: {num_balls: 2, ball_radius: 0.01}\n  num_balls: 3\n")
    result = cli("config", "show", "-c", merged)
    assert result.code == 0 and "num_balls: 3" in result.out, result.err
    # A mapping with its own merge, merged elsewhere before it is built (PyYAML flattens it in place then).
    nested = tmp_path / "nested.yaml"
    nested.write_text("base: &base {num_balls: 1}\nworld: {<<: {<<: *base, num_balls: 2}}\n"
                      "a: {inner: &x {<<: *base, num_balls: 4}}\nb: {<<: *x}\n")
    from ballpit.config import read_yaml

    assert read_yaml(nested)["world"] == {"num_balls": 2} and read_yaml(nested)["b"] == {"num_balls": 4}
    refused(cli("config", "show", "world.container_position={a: 1, a: 2}"), "key 'a' is given twice")


def test_a_config_piped_in_is_read(tmp_path):
    proc = subprocess.run([BALLPIT, "config", "show", "-c", "/dev/stdin"], input="world:\n  num_balls: 3\n",
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and "num_balls: 3" in proc.stdout, proc.stderr


def test_no_cameras_is_refused(cli):
    refused(cli("config", "show", "cameras.cameras=[]"), "cameras.cameras")


def test_a_date_override_is_read_as_text(cli):
    refused(cli("config", "show", "world.num_balls=2020-01-01"), "world.num_balls", "got '2020-01-01'")


@pytest.fixture(scope="module")
def shapes(tmp_path_factory) -> Path:
    from ballpit.training.shapes import build_shapes

    out = tmp_path_factory.mktemp("data") / "shapes"
    build_shapes(out, count=2, seed=0)
    return out


def test_damaged_training_data_is_named(cli, shapes, tmp_path):
    data = tmp_path / "data"
    shutil.copytree(shapes, data)
    shard = sorted(data.glob("shard-*.npz"))[0]
    shard.write_bytes(shard.read_bytes()[:100])
    refused(cli("train", "lndf", "--data", data, "--out", tmp_path / "t", "--steps", "1"), shard.name, "not a readable shard")
    (data / "manifest.json").write_text("{not json")
    refused(cli("train", "lndf", "--data", data, "--out", tmp_path / "t2", "--steps", "1"), "manifest.json: not valid JSON")
    (data / "manifest.json").write_text("[1, 2]")
    refused(cli("train", "lndf", "--data", data, "--out", tmp_path / "t2", "--steps", "1"), "manifest.json holds an array, not the JSON object of a data set's manifest")
    for s in data.glob("shard-*.npz"):
        s.unlink()
    (data / "manifest.json").write_text((shapes / "manifest.json").read_text())
    refused(cli("train", "lndf", "--data", data, "--out", tmp_path / "t3", "--steps", "1"), "no shards in")


def test_a_checkpoint_cut_short_is_named_and_kept(cli, shapes, tmp_path):
    out = tmp_path / "train"
    first = cli("train", "lndf", "--data", shapes, "--out", out, "--steps", "2", "--checkpoint-every", "1")
    assert first.code == 0, first.err
    checkpoint = out / "checkpoint.pt"
    checkpoint.write_bytes(checkpoint.read_bytes()[:1000])
    kept = checkpoint.read_bytes()
    refused(cli("train", "lndf", "--data", shapes, "--out", out, "--steps", "2", "--checkpoint-every", "1"),
            "checkpoint.pt: the checkpoint cannot be resumed from", "move it away")
    assert checkpoint.read_bytes() == kept


# The first was an internal error (IndexError inside trimesh); the other two were refused
# before too and stay here as guards of the broader catch.
@pytest.mark.parametrize("text", ["v 0 0 0\nf 1 2 99\n", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3 4 5 x\n", "\x00\xff garbage"])
def test_a_mesh_file_trimesh_cannot_read_is_named(cli, tmp_path, text):
    mesh = tmp_path / "m.obj"
    mesh.write_text(text)
    refused(cli("datasets", "inspect", mesh), "m.obj")


def test_view_save_naming_a_viewed_log_is_refused_even_with_force(cli, episode, tmp_path):
    log = tmp_path / "self.mcap"
    shutil.copy(episode, log)
    before = snapshot(tmp_path)
    refused(cli("replay", "view", log, "--save", log, "--force"), "use a .rrd file name")
    named = tmp_path / "self.rrd"  # a log named as a recording
    shutil.copy(episode, named)
    before = snapshot(tmp_path)
    refused(cli("replay", "view", named, "--save", named, "--force"), "is one of the logs viewed")
    assert snapshot(tmp_path) == before


def test_an_output_that_is_a_loop_of_links_is_refused(cli, episode, tmp_path):
    (tmp_path / "a.parquet").symlink_to(tmp_path / "b.parquet")
    (tmp_path / "b.parquet").symlink_to(tmp_path / "a.parquet")
    refused(cli("analysis", "table", episode, "--out", tmp_path / "a.parquet", "--force"), "a loop of symbolic links")


def test_a_failed_derived_log_leaves_nothing_under_its_name(tmp_path):
    from ballpit.log.files import whole_file

    out = tmp_path / "derived.mcap"
    with pytest.raises(OSError, match="derived.mcap"), whole_file(out) as partial:
        partial.write_bytes(b"half")
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
    assert not any(tmp_path.iterdir())
    with whole_file(out) as partial:
        partial.write_bytes(b"whole")
    assert out.read_bytes() == b"whole" and sorted(p.name for p in tmp_path.iterdir()) == ["derived.mcap"]


@pytest.mark.parametrize("command,message", [
    (["evaluate", "--classes", "", "--out", "{tmp}/run"], "--classes '': give a value"),
    (["evaluate", "classes=mug", "executor=", "--out", "{tmp}/run"], "executor=: give a value"),
    (["replay", "whatif", "{logs}", "--episodes", "", "--out", "{tmp}/w"], "--episodes: give episode ids"),
])
def test_empty_values_are_refused_not_taken_for_the_default(cli, episode, tmp_path, command, message):
    refused(cli(*(a.format(tmp=tmp_path, logs=episode.parent) for a in command)), message)
    assert not any(tmp_path.iterdir())


@pytest.mark.parametrize("override", ["world.container_position=[.nan,0,0]", "episode.duration_s=.inf", "world.object_scale=-.inf"])
def test_nan_and_infinity_are_no_settings(cli, override):
    refused(cli("config", "show", override), "finite number")


@pytest.mark.parametrize("command", [
    ["replay", "resim", "{ep}", "world.object_class=bowl", "--out", "{tmp}/r.mcap"],
    ["replay", "whatif", "{logs}", "world.object_instance=3", "--out", "{tmp}/w"],
])
def test_a_resimulation_refuses_keys_its_recorded_scene_fixes(cli, episode, tmp_path, command):
    """They were silently ignored: the scene comes from the log."""
    refused(cli(*(a.format(ep=episode, logs=episode.parent, tmp=tmp_path) for a in command)), "comes from")
    assert not any(tmp_path.iterdir())


def test_serve_web_on_a_port_another_program_holds_is_refused_before_anything(cli, episode, tmp_path):
    import socket

    with socket.socket() as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        port = holder.getsockname()[1]
        refused(cli("replay", "view", episode, "--serve-web", "--web-port", port, "--save", tmp_path / "v.rrd"),
                f"--web-port {port}: another program listens")
    assert not any(tmp_path.iterdir())


@pytest.mark.parametrize("port", ["0", "-1", "70000"])
def test_a_port_out_of_range_is_refused(cli, episode, port):
    refused(cli("replay", "view", episode, "--serve-web", "--web-port", port), "--web-port")


def test_a_log_renamed_obj_is_no_mesh(cli, episode, tmp_path):
    """trimesh found the OBJ text of the log's own attachment and reported a mug."""
    fake = tmp_path / "fake.obj"
    shutil.copy(episode, fake)
    refused(cli("datasets", "inspect", fake), "is not a text OBJ file")


@pytest.mark.parametrize("override", ["world.yaw_range_deg=[10,-10]", "world.ball_drop_height_range=[0.2,0.1]"])
def test_a_range_that_runs_backwards_is_refused(cli, override):
    refused(cli("config", "show", override), "runs backwards")


def test_a_table_over_a_runs_own_index_is_refused_even_with_force(cli, tmp_path, episode):
    run = tmp_path / "run"
    (run / "episodes").mkdir(parents=True)
    shutil.copy(episode, run / "episodes" / "ep.mcap")
    (run / "run.json").write_text("{}")
    (run / "index.parquet").write_bytes(b"the run's index")
    before = snapshot(run)
    refused(cli("analysis", "table", run, "--out", run / "index.parquet", "--force"), "is one of the run", "own files")
    assert snapshot(run) == before


def test_comparing_runs_with_no_episode_in_common_is_refused(cli, tmp_path, monkeypatch):
    import conftest

    original = conftest.make_card
    for name, episode_id in (("a", "ep-0000"), ("b", "ep-0001")):
        monkeypatch.setattr(conftest, "make_card", lambda *_, _id=episode_id: original(_id))
        (tmp_path / name / "episodes").mkdir(parents=True)
        write_episode(tmp_path / name / "episodes" / f"{episode_id}.mcap", np.random.default_rng(0)).close()
    refused(cli("analysis", "compare", tmp_path / "a", tmp_path / "b", "--out", tmp_path / "cmp"), "pairs with one of")
    assert not (tmp_path / "cmp").exists()


def test_outputs_inside_a_source_run_are_refused(cli, tmp_path, episode):
    run = tmp_path / "run"
    (run / "episodes").mkdir(parents=True)
    shutil.copy(episode, run / "episodes" / "ep.mcap")
    (run / "run.json").write_text("{}")
    before = snapshot(run)
    refused(cli("replay", "whatif", run, "--out", run / "episodes" / "w"), "own logs")  # as every output in a run's files
    refused(cli("replay", "whatif", run, "--out", run / "w"), "lies inside the source run")
    refused(cli("record", "demos", "--n", "1", "--out", run), "is a run directory: choose another folder for the demos")
    assert snapshot(run) == before
