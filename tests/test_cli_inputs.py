"""Bad inputs at the command line: one line, exit status 2, and nothing written or overwritten.

The commands run in this process through `ballpit.cli.main` (argument parsing, the error line, the
exit status: all of the command line but a fresh interpreter), so that dozens of refusals cost
one import of the pipeline; the few claims about a fresh process (no models loaded before a
refusal) run the `ballpit` executable. Each refusal is checked to leave the directories it was
pointed at as they were (`snapshot`).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from ballpit.log.reader import EpisodeReader
from ballpit.pipeline.grasping.config import LNDFConfig
from ballpit.pipeline.grasping.model import LNDF, save_model
from ballpit.record.run import eval_specs

from conftest import refused, snapshot, write_episode

BALLPIT = str(Path(sys.executable).with_name("ballpit"))


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> list[str]:
    """Overrides for short real episodes with a small random-init L-NDF saved to a file."""
    torch.manual_seed(3)
    weights = tmp_path_factory.mktemp("weights") / "tiny.safetensors"
    save_model(LNDF(LNDFConfig(resolution=16, unet_levels=2)), weights)
    return ["episode.duration_s=2", "grasping.iterations=10", "grasping.num_query_points=100", f"grasping.weights={weights}"]


@pytest.fixture(scope="module")
def recorded(tmp_path_factory, tiny) -> Path:
    """A run of two mug episodes, recorded through the command line."""
    out = tmp_path_factory.mktemp("runs") / "mug2"
    proc = subprocess.run([BALLPIT, "record", "eval", "--object", "mug", "--episodes", "2", "--seed", "3", "--out", str(out), *tiny],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    (out.parent / "record.out").write_text(proc.stdout)
    return out


def test_the_recording_hint_record_prints_is_a_command_that_runs(cli, recorded, tmp_path, capsys):
    """It named a recording inside the run's episodes/ (which view refuses: a run's own logs)
    and was not quoted for the shell: a run folder with a space or a quote in its name broke it."""
    import shlex

    import pandas as pd

    from ballpit.cli.record import _print_outcomes

    run = tmp_path / "Bob's run"
    shutil.copytree(recorded, run)
    _print_outcomes(run, pd.read_parquet(run / "index.parquet"))
    line = next(line for line in capsys.readouterr().out.splitlines() if "inspect one in Rerun" in line)
    words = shlex.split(line.split(":", 1)[1])
    assert words[:3] == ["ballpit", "replay", "view"] and words[-2] == "--save"
    result = cli(*words[1:])
    assert result.code == 0, result.err
    assert Path(words[-1]).is_file() and Path(words[-1]).parent == run


@pytest.fixture
def run_copy(recorded, tmp_path) -> Path:
    out = tmp_path / "run"
    shutil.copytree(recorded, out)
    return out


# -- where the output goes ------------------------------------------------------------------


@pytest.mark.parametrize("command", [
    ["record", "eval", "--object", "mug", "--out"],
    ["evaluate", "classes=mug", "episodes=1", "--out"],
    ["main", "--out"],
])
def test_out_naming_a_file_is_refused(cli, tmp_path, command):
    existing = tmp_path / "notes.txt"
    existing.write_text("mine")
    before = snapshot(tmp_path)
    refused(cli(*command, existing), "is a file")
    assert snapshot(tmp_path) == before


@pytest.mark.parametrize("words,message", [
    (["episodes=0"], "episodes=0: a run has at least 1 episode"),
    (["episodes=-1"], "episodes=-1"),
    (["seed=-1"], "seed=-1: a seed is a whole number from 0 up"),
    (["--episodes", "0"], "episodes=0"),
    (["episodes=two"], "episodes=two: expected a whole number"),
    (["classes=cup"], "class 'cup' has no instances in the eval split"),
    (["classes=teapot"], "unknown object class 'teapot'"),
    (["world.num_balls=true"], "a boolean is not a number"),
    (["world.object_class=bowl"], "world.object_class is set per episode"),
    (["--episodes", "2", "episodes=3"], "--episodes 2 and episodes=3 disagree"),
    (["--seed", "1", "seed=2"], "--seed 1 and seed=2 disagree"),
    (["episodes=" + "1" * 31], "a run has at most 100000 episodes per class"),  # its plan was made for ever, in silence
    (["classes=mug,mug"], "classes=mug,mug names mug more than once"),  # each episode was planned and counted twice
    (["classes=mug,,bowl"], "has an empty name in it"),
    (["--executor", ""], "--executor '': give a value"),  # ran the default executor
    (["--executor", "ray", "--ray-address", ""], "--ray-address '': give a value"),  # started a local Ray
])
def test_evaluate_refuses_bad_settings_before_making_anything(cli, tmp_path, words, message):
    out = tmp_path / "run"
    classes = [] if words[0].startswith("classes") else ["classes=mug"]
    refused(cli("evaluate", *classes, *words, "--out", out), message)
    assert not out.exists()


def test_record_eval_refuses_a_training_class_at_once(cli, tmp_path):
    refused(cli("record", "eval", "--object", "cup", "--out", tmp_path / "run"), "no instances in the eval split", "world.object_split=train")
    assert not (tmp_path / "run").exists()


def test_record_eval_episodes_0_is_one_line(cli, tmp_path):
    refused(cli("record", "eval", "--object", "mug", "--episodes", "0", "--out", tmp_path / "run"), "--episodes", "record eval --help")
    refused(cli("record", "eval", "--object", "mug", "--episodes", "1" * 31, "--out", tmp_path / "run"), "at most 100000")
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("cls", ["box", "bottle", "cup"])
def test_record_demos_refuses_a_handle_target_on_a_class_without_handles(cli, tmp_path, cls):
    """It failed on the first instance as an internal error, leaving the demo folder behind."""
    refused(cli("record", "demos", "--n", "1", f"demo.object_class={cls}", "--out", tmp_path / "d"),
            f"a {cls} has no handle", "demo.target=rim")
    assert not (tmp_path / "d").exists()


def test_record_demos_says_when_the_set_is_smaller_than_asked(cli, tmp_path):
    result = cli("record", "demos", "--n", "2", "demo.max_attempts=1", "--out", tmp_path / "d")
    assert result.code == 0, result.err
    assert "1 of 1 attempts held" in result.out
    assert "warning: the set holds 1 of the 2 demonstrations asked for: demo.max_attempts=1 ran out" in result.err


def test_the_classes_handle_demos_take_are_the_containers_with_handles():
    from ballpit.datasets.containers import CLASSES, EVAL_CLASSES, make_container

    assert [c for c in CLASSES if "handle" in make_container(c, 1).grasps] == list(EVAL_CLASSES)


def test_a_recorded_config_with_a_handleless_demo_class_still_loads(cli):
    # `demo.*` is read back with every log's config: the refusal belongs to `record demos` alone.
    assert cli("config", "show", "demo.object_class=cup").code == 0


@pytest.mark.parametrize("content", ["{}", "[]", "null", "not json"])
def test_a_run_json_that_is_no_run_record_is_refused(cli, run_copy, content):
    (run_copy / "run.json").write_text(content)
    before = snapshot(run_copy)
    refused(cli("record", "eval", "--object", "mug", "--episodes", "2", "--seed", "3", "--out", run_copy), "run.json is ")
    assert snapshot(run_copy) == before


@pytest.mark.parametrize("command", [["analysis", "table", "{run}"], ["analysis", "report", "{run}", "--out", "{tmp}/report"],
                                     ["replay", "rerun", "grasping", "{run}", "--all"]])
def test_a_garbage_index_is_named(cli, run_copy, tmp_path, command):
    (run_copy / "index.parquet").write_bytes(np.random.default_rng(0).bytes(500))
    before = snapshot(run_copy)
    refused(cli(*(a.format(run=run_copy, tmp=tmp_path) for a in command)), "index.parquet is damaged")
    assert snapshot(run_copy) == before and not (tmp_path / "report").exists()


# -- nothing overwritten ----------------------------------------------------------------------


@pytest.mark.parametrize("suffix", [".parquet", ".csv"])
def test_analysis_table_out_refuses_an_existing_file_and_summarises(cli, recorded, tmp_path, suffix):
    out = tmp_path / f"table{suffix}"
    out.write_text("mine")
    refused(cli("analysis", "table", recorded, "--out", out), "exists already", "--force")
    assert out.read_text() == "mine"
    done = cli("analysis", "table", recorded, "--out", out, "--force")
    assert done.code == 0, done.err
    table = pd.read_parquet(out) if suffix == ".parquet" else pd.read_csv(out)
    assert len(table) == 2
    # a summary, not the rows
    assert done.out.splitlines()[0].startswith("2 episodes, ") and "mug " in done.out and f"table: {out}" in done.out
    assert not any(episode in done.out for episode in table["episode_id"])


def test_analysis_report_refuses_a_file_and_a_report_dir(cli, recorded, tmp_path):
    existing = tmp_path / "notes.md"
    existing.write_text("mine")
    refused(cli("analysis", "report", recorded, "--out", existing), "is a file")
    report = tmp_path / "report"
    assert cli("analysis", "report", recorded, "--out", report).code == 0
    before = snapshot(report)
    refused(cli("analysis", "report", recorded, "--out", report), "report.md exists already", "--force")
    assert snapshot(report) == before
    assert cli("analysis", "report", recorded, "--out", report, "--force").code == 0


def test_replay_view_save_refuses_an_existing_recording(cli, recorded, tmp_path):
    log = next((recorded / "episodes").glob("*.mcap"))
    rrd = tmp_path / "ep.rrd"
    rrd.write_bytes(b"an older recording")
    refused(cli("replay", "view", log, "--save", rrd), "exists already", "--force")
    assert rrd.read_bytes() == b"an older recording"
    refused(cli("replay", "view", log, tmp_path / "missing.mcap", "--save", rrd, "--force"), "no such file")
    assert rrd.read_bytes() == b"an older recording"  # --force, but a log was missing: nothing replaced
    assert cli("replay", "view", log, "--save", rrd, "--force").code == 0
    assert rrd.read_bytes() != b"an older recording"


def test_a_rerun_of_one_log_refuses_the_run_selections(cli, recorded, tmp_path):
    log = next((recorded / "episodes").glob("*.mcap"))
    for flag in ("--failed", "--all"):  # ignored before: one log is one episode
        refused(cli("replay", "rerun", "grasping", log, flag, "--out", tmp_path / "r.mcap"), f"{flag} chooses episodes",
                "is one episode's log")
    assert not any(tmp_path.iterdir())


def test_a_log_path_that_is_no_regular_file_is_named_as_such(cli, tmp_path):
    fifo = tmp_path / "ep.mcap"
    os.mkfifo(fifo)
    refused(cli("replay", "info", fifo), "is not a regular file")  # said "no such file"
    refused(cli("replay", "info", tmp_path / "gone.mcap"), "no such file")
    (tmp_path / "a.mcap").symlink_to(tmp_path / "b.mcap")
    (tmp_path / "b.mcap").symlink_to(tmp_path / "a.mcap")
    refused(cli("replay", "info", tmp_path / "a.mcap"), "is a link to nothing (its target was removed, or a loop")


def test_rerun_and_resim_refuse_an_existing_out(cli, recorded, tmp_path):
    log = next((recorded / "episodes").glob("*.mcap"))
    existing = tmp_path / "new.mcap"
    existing.write_bytes(b"mine")
    refused(cli("replay", "rerun", "grasping", log, "--out", existing), "exists already")
    refused(cli("replay", "resim", log, "--out", existing), "exists already")
    assert existing.read_bytes() == b"mine"


# -- a run's records ----------------------------------------------------------------------------


@pytest.mark.parametrize("args,message", [
    (["--object", "mug", "--episodes", "2", "--seed", "4"], "asks for other episodes (eval-mug-s4-0000, ...) than the 2 it holds"),
    (["--object", "mug", "--episodes", "1", "--seed", "3"], "asks for 1 of its 2 episodes"),
    (["--object", "bowl", "--episodes", "2", "--seed", "3"], "asks for other episodes (eval-bowl-s3-0000, ...)"),
    (["--object", "mug", "--episodes", "2", "--seed", "3", "world.num_balls=2"],
     "holds a run with another config (world.num_balls: 1 -> 2)"),  # the key it differs in, named
])
def test_a_resumed_run_must_be_the_same_run(cli, run_copy, tiny, args, message):
    before = snapshot(run_copy)
    refused(cli("record", "eval", *args, "--out", run_copy, *tiny), message)
    assert snapshot(run_copy) == before


def test_a_run_extended_with_more_episodes_says_so_and_indexes_every_log(cli, run_copy, tiny):
    result = cli("record", "eval", "--object", "mug", "--episodes", "3", "--seed", "3", "--out", run_copy, *tiny)
    assert result.code == 0, result.err
    assert "the run planned 2 episodes; it now plans 3" in result.err
    index = pd.read_parquet(run_copy / "index.parquet")
    planned = [s.episode_id for s in eval_specs("mug", 3, 3)]
    assert list(index["episode_id"]) == planned
    assert [e["episode_id"] for e in json.loads((run_copy / "run.json").read_text())["episodes"]] == planned
    assert sorted(p.stem for p in (run_copy / "episodes").glob("*.mcap")) == planned


def test_a_wrong_path_leaves_an_existing_run_as_it_was(cli, run_copy, tiny, tmp_path):
    """A corrected command is not locked out: the wrong one wrote nothing."""
    before = snapshot(run_copy)
    for wrong in ("grasping.demos=/nonexistent/demos.npz", f"grasping.weights={tmp_path / 'missing.safetensors'}",
                  f"grasping.weights={run_copy / 'run.json'}", "world.object_mesh=/nonexistent/cup.obj"):
        refused(cli("record", "eval", "--object", "mug", "--episodes", "2", "--seed", "3", "--out", run_copy, *tiny, wrong))
        assert snapshot(run_copy) == before, wrong


def test_a_batch_rerun_counts_errors_as_errors(cli, tmp_path, rng):
    """Logs the kinematics stage never ran on: every re-run fails, none is "changed", status 1."""
    run = tmp_path / "logs"
    run.mkdir()
    for name in ("a", "b"):
        write_episode(run / f"{name}.mcap", rng)
    (run / "rerun-kinematics").mkdir()
    (run / "rerun-kinematics" / "a.kinematics.mcap").write_bytes(b"mine")
    refused(cli("replay", "rerun", "kinematics", run, "--all"), "a.kinematics.mcap exists already")
    assert (run / "rerun-kinematics" / "a.kinematics.mcap").read_bytes() == b"mine"
    shutil.rmtree(run / "rerun-kinematics")
    result = cli("replay", "rerun", "kinematics", run, "--all")
    assert result.code == 1
    assert "0 of 0 re-runs changed their outputs; 2 of 2 could not be made" in result.out
    assert result.out.count("ERROR") == 2 and "CHANGED" not in result.out
    refused(cli("replay", "rerun", "nosuch", run, "--all"), "unknown stage 'nosuch'")


# -- messages that say what is wrong with what was typed -------------------------------------------


def test_messages_name_what_was_typed(cli, recorded, tmp_path):
    log = next((recorded / "episodes").glob("*.mcap"))
    refused(cli("replay", "rerun", "grasping", log, "world.num_balls=-1", "--out", tmp_path / "x.mcap"),
            "a grasping re-run changes only grasping.* settings; world.* is the episode's")
    # a key without its section is read as the stage's: the message names what was typed (it
    # said "unknown config key 'grasping.nosuch'" for nosuch.key=1)
    refused(cli("replay", "rerun", "grasping", log, "nosuch.key=1", "--out", tmp_path / "x.mcap"),
            "nosuch.key (read as grasping.nosuch.key, a grasping re-run's key): unknown config key 'grasping.nosuch'")
    from ballpit.replay.overrides import stage_overrides  # settings judged together, as the config judges them
    from ballpit.stages.table import STAGES

    assert stage_overrides("grasping", ["seat.max_surface_z=0.01", "seat.surface_z=0.005"]) == [
        "grasping.seat.max_surface_z=0.01", "grasping.seat.surface_z=0.005"]
    from ballpit.stages.names import SECTIONS

    assert all(s.section == SECTIONS[name] for name, s in STAGES.items())  # what stage_overrides takes for each stage's section
    assert stage_overrides("repour", ["pour_angle_deg=100"]) == ["kinematics.pour_angle_deg=100"]
    refused(cli("replay", "rerun", "repour", log, "held.min_fitness=0.5", "--out", tmp_path / "x.mcap"),
            "a repour re-run changes only kinematics.* settings; held.* is the episode's")
    refused(cli("replay", "info", recorded), "is a directory: give an episode log")
    refused(cli("analysis", "report", log, "--out", tmp_path / "r"), "is a file, not a run directory")
    refused(cli("analysis", "report", recorded), "Missing option '--out'")
    refused(cli("analysis", "report", tmp_path / "gone", "--out", tmp_path / "r"), "gone: no such run directory")
    assert not (tmp_path / "x.mcap").exists() and not (tmp_path / "r").exists()


@pytest.mark.parametrize("command", [
    ["replay", "resim", "/nonexistent/ep.mcap", "--out", "{tmp}/x.mcap"],
    ["replay", "rerun", "grasping", "/nonexistent/ep.mcap", "--out", "{tmp}/x.mcap"],
])
def test_rerun_and_resim_refuse_a_missing_file_before_loading_models(tmp_path, command):
    code = ("import sys\nfrom ballpit.cli import main\ntry:\n    main(sys.argv[1:])\nexcept SystemExit as e:\n"
            "    print('torch' in sys.modules, e.code)")
    proc = subprocess.run([sys.executable, "-c", code, *(a.format(tmp=tmp_path) for a in command)], capture_output=True, text=True, timeout=120)
    assert proc.stdout.split() == ["False", "2"], (proc.stdout, proc.stderr)
    assert "no such file" in proc.stderr


# -- config and files ----------------------------------------------------------------------------


@pytest.mark.parametrize("override,message", [
    ("world=3", "config key 'world' is a section, not a value"),
    ("world.ball_pit_size.0=0.4", "config key 'world.ball_pit_size' is a list: its items cannot be set by index"),
    ("cameras.cameras.0.width=640", "give the whole list (cameras.cameras=[...])"),
    ("world.num_balls=true", "config key 'world.num_balls': value error, a boolean is not a number"),
    ("world.container_position=[true,0,0]", "a boolean is not a number"),
    ("grasping.weights=/nonexistent/w.safetensors", "grasping.weights: no weights file at"),
    ("grasping.demos=/nonexistent/d.npz", "grasping.demos: no demo set at"),
    ("world.object_mesh=/nonexistent/cup.obj", "world.object_mesh: no mesh file at"),
    ("perception.backend=grounded_sam perception.detector=./no-such-model-dir", "perception.detector: no-such-model-dir is not a model directory"),
])
def test_config_show_refuses_bad_values_and_missing_files(cli, override, message):
    refused(cli("config", "show", *override.split()), message)


@pytest.mark.parametrize("override,message", [
    ("perception.device=Quantum!", "config key 'perception.device': value error, not a device string"),
    ("perception.device=cuda:x", "not a device string"),
    ("perception.prompts={mug: ' ', bowl: a bowl}", "the prompt of 'mug' is empty"),
])
def test_perception_device_and_prompts_are_checked(cli, override, message):
    refused(cli("config", "show", override), message)


def test_a_device_this_machine_lacks_is_refused_before_anything_runs(cli, tmp_path):
    """cuda:999: no machine has a thousand accelerators, so this holds with or without a GPU.
    hpu: refused whether this torch lacks the module ("is not usable", it raised
    ModuleNotFoundError before) or has it with no device ("is not on this machine")."""
    model = tmp_path / "model"
    model.mkdir()
    (model / "config.json").write_text("{}")
    refused(cli("config", "show", "perception.backend=grounded_sam", f"perception.detector={model}", f"perception.segmenter={model}",
                "perception.device=cuda:999"), "perception.device: cuda:999 is not on this machine (it has ", "perception.device=cpu")
    refused(cli("config", "show", "perception.backend=grounded_sam", f"perception.detector={model}", f"perception.segmenter={model}",
                "perception.device=hpu"), "perception.device: hpu is not ", "perception.device=cpu")


def test_files_of_the_wrong_kind_are_named(cli, recorded, tmp_path):
    log = next((recorded / "episodes").glob("*.mcap"))
    refused(cli("config", "show", f"grasping.demos={log}"), "grasping.demos:", "is an MCAP file, an episode log",
            "a demo set is the .npz file `ballpit record demos --out DIR` writes")
    refused(cli("config", "show", f"grasping.weights={log}"), "grasping.weights:", "not a safetensors file")
    mesh = tmp_path / "cup.ply"
    mesh.write_text("ply")
    refused(cli("config", "show", f"world.object_mesh={mesh}"), "not a mesh of a kind we read")


def test_a_flag_and_an_override_that_disagree_are_refused(cli, tmp_path):
    refused(cli("record", "demos", "--n", "2", "demo.num_demos=3", "--out", tmp_path / "demos"), "--n 2 and demo.num_demos=3 disagree")
    yaml_file = tmp_path / "demos.yaml"
    yaml_file.write_text("demo:\n  num_demos: 3\n")
    refused(cli("record", "demos", "--n", "2", "-c", yaml_file, "--out", tmp_path / "demos"), f"--n 2 and {yaml_file} disagree")
    assert not (tmp_path / "demos").exists()
    # agreeing ones are fine: this one is refused for its --out, a file, not for the flags
    existing = tmp_path / "notes.txt"
    existing.write_text("mine")
    refused(cli("record", "demos", "--n", "3", "demo.num_demos=3", "--out", existing), "is a file")
    refused(cli("evaluate", "--workers", "2", "workers=2", "--episodes", "1", "--out", existing), "is a file")


def test_record_demos_refuses_the_logs_of_an_earlier_recording(cli, tmp_path, rng):
    out = tmp_path / "demos"
    (out / "episodes").mkdir(parents=True)
    write_episode(out / "episodes" / "demo-0000-mug-demo-0.mcap", rng)
    before = snapshot(out)
    refused(cli("record", "demos", "--n", "1", "--out", out), "holds the logs of an earlier recording")
    assert snapshot(out) == before


def test_evaluate_takes_config_files_and_flags(cli, tmp_path, tiny):
    """The documented style (flags, -c, overrides) and the bare words record the same run."""
    settings = tmp_path / "short.yaml"
    settings.write_text("world:\n  num_balls: 2\n")
    flags = cli("evaluate", "--classes", "mug", "--episodes", "1", "--seed", "5", "--executor", "serial",
                "-c", settings, *tiny, "--out", tmp_path / "flags")
    assert flags.code == 0, flags.err
    words = cli("evaluate", "classes=mug", "episodes=1", "seed=5", "executor=serial", "world.num_balls=2", *tiny, "--out", tmp_path / "words")
    assert words.code == 0, words.err
    a, b = (json.loads((tmp_path / d / "run.json").read_text()) for d in ("flags", "words"))
    assert a == b and a["config"]["world"]["num_balls"] == 2
    assert (tmp_path / "flags" / "report" / "report.md").exists()


def test_reader_refuses_a_misspelt_topic(episode_file):
    log = EpisodeReader(episode_file)
    with pytest.raises(ValueError, match=r"unknown topic '/grasp/poses' \(did you mean /grasp/pose\?\)"):
        log.values("/grasp/poses")
    assert log.values("/kinematics/plan") == []  # a topic this log does not hold: nothing, quietly
    assert log.last("/grasp/pose") is not None


@pytest.mark.parametrize("args,message", [
    (["workers=2", "--workers", "3"], "--workers 3 and workers=2 disagree"),
    (["workers=two"], "workers=two: expected a whole number"),
    (["--executor", "nosuch"], "nosuch"),
    (["executor=ray", "--executor", "serial"], "--executor serial and executor=ray disagree"),
    (["threads=2"], "unknown what-if setting 'threads'"),
    (["--executor", ""], "--executor '': give a value"),
])
def test_whatif_takes_the_run_settings_as_evaluate_does(cli, tmp_path, args, message):
    """`replay whatif` takes --workers, --executor and --ray-address as flags or as words, like
    `evaluate`; they are checked before anything is read or written."""
    before = snapshot(tmp_path)
    refused(cli("replay", "whatif", tmp_path, *args, "--out", tmp_path / "new"), message)
    assert snapshot(tmp_path) == before


def test_a_bug_is_one_line_naming_a_file_with_its_traceback_never_a_traceback(cli, monkeypatch, tmp_path):
    from ballpit.cli import record as record_cli

    def broken(*args, **kwargs):
        raise RuntimeError("something the code did not expect\nsecond line")

    monkeypatch.setattr(record_cli, "_run_config", broken)
    monkeypatch.setenv("BALLPIT_CRASH_DIR", str(tmp_path / "crashes"))
    monkeypatch.delenv("BALLPIT_TRACEBACK", raising=False)
    result = cli("record", "eval", "--object", "mug", "--out", tmp_path / "run")
    assert result.code == 1
    lines = [line for line in result.err.strip().splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in result.err, result.err
    assert lines[0].startswith("ballpit: internal error: RuntimeError: something the code did not expect (")
    (report,) = (tmp_path / "crashes").iterdir()
    assert str(report) in lines[0]
    text = report.read_text()
    assert text.startswith("ballpit record eval") and "Traceback" in text and "second line" in text
    assert not (tmp_path / "run").exists()
    monkeypatch.setenv("BALLPIT_TRACEBACK", "1")
    with pytest.raises(RuntimeError):
        from ballpit.cli import main

        main(["record", "eval", "--object", "mug", "--out", str(tmp_path / "run")])


# -- session 34's audit: what still reached "internal error", or was accepted ---------------------


@pytest.fixture(scope="module")
def bad_weights(tmp_path_factory) -> dict[str, Path]:
    from safetensors.torch import save_file

    folder = tmp_path_factory.mktemp("bad")
    files = {"random": folder / "random.safetensors", "empty": folder / "empty.safetensors",
             "foreign": folder / "foreign.safetensors"}
    files["random"].write_bytes(np.random.default_rng(1).bytes(5000))
    files["empty"].write_bytes(b"")
    save_file({"x": torch.zeros(3)}, str(files["foreign"]))  # a safetensors file, not an L-NDF's
    return files


@pytest.mark.parametrize("kind, message", [("random", "it is not a safetensors file"), ("empty", "it is not a safetensors file"),
                                           ("foreign", "without an L-NDF architecture")])
def test_replay_rerun_checks_the_weights_its_stage_loads(cli, run_copy, tmp_path, bad_weights, kind, message):
    """They reached the grasp stage's loader: SafetensorError and TypeError, as internal errors."""
    log = sorted((run_copy / "episodes").glob("*.mcap"))[0]
    weights = f"grasping.weights={bad_weights[kind]}"
    refused(cli("replay", "rerun", "grasping", log, weights, "--out", tmp_path / "n.mcap"), "grasping.weights: ", message)
    before = snapshot(run_copy)
    refused(cli("replay", "rerun", "grasping", run_copy, "--all", weights, "--out", tmp_path / "n"), "grasping.weights: ", message)
    assert snapshot(run_copy) == before and not (tmp_path / "n.mcap").exists() and not (tmp_path / "n").exists()


def test_replay_rerun_checks_the_detector_its_stage_loads(cli, run_copy, tmp_path):
    log = sorted((run_copy / "episodes").glob("*.mcap"))[0]
    (tmp_path / "det").mkdir()
    (tmp_path / "det" / "config.json").write_text("{not json")
    (tmp_path / "rand.bin").write_bytes(np.random.default_rng(2).bytes(300))
    for detector, message in ((tmp_path / "det", "config.json is not a model's config"), (tmp_path / "rand.bin", "is not a model directory")):
        refused(cli("replay", "rerun", "perception", log, "perception.backend=grounded_sam", f"perception.detector={detector}",
                    "--out", tmp_path / "n.mcap"), "perception.detector: ", message)
    assert not (tmp_path / "n.mcap").exists()


@pytest.mark.parametrize("first", ["99999999", "990"])
def test_record_demos_refuses_attempts_past_the_demo_split(cli, tmp_path, first):
    """first_index 99999999 was a ValueError from the split (an internal error, and an empty
    episodes/ left behind); 990 with the default 30 attempts ran off the split's end part-way."""
    refused(cli("record", "demos", "--n", "1", f"demo.first_index={first}", "--out", tmp_path / "d"),
            f"demo.first_index={first} with demo.max_attempts=30 runs past the demo split's 1000 mug instances")
    assert not (tmp_path / "d").exists()


def test_datasets_shapes_refuses_a_count_it_cannot_make(cli, tmp_path):
    """A count of 10^20 planned its shards for ever, in silence, until memory ran out."""
    refused(cli("datasets", "shapes", "--count", "99999999999999999999", "--out", tmp_path / "s"), "--count")
    refused(cli("datasets", "shapes", "--count", "1000001", "--out", tmp_path / "s"), "--count")
    assert not (tmp_path / "s").exists()


def test_a_what_if_refuses_a_source_log_that_holds_another_episode(cli, run_copy, tmp_path):
    """A run whose log of one episode was replaced by another's (a copy under its name) was a
    KeyError, after the what-if's run.json was written."""
    first, second = sorted((run_copy / "episodes").glob("*.mcap"))
    shutil.copyfile(second, first)
    before = snapshot(run_copy)
    refused(cli("replay", "whatif", run_copy, "grasping.num_inits=5", "--out", tmp_path / "wi"),
            f"holds episode {second.stem}, not {first.stem}")
    assert snapshot(run_copy) == before and not (tmp_path / "wi").exists()


@pytest.mark.parametrize("command", [
    ["record", "eval", "--object", "mug", "--out", "{run}/episodes"],
    ["evaluate", "classes=mug", "episodes=1", "--out", "{run}/episodes/zz"],
    ["main", "--out", "{run}/episodes/mm"],
    ["replay", "whatif", "{other}", "--out", "{run}/episodes/wz"],
    ["replay", "recover", "{log}", "{run}/episodes/new.mcap"],
    ["analysis", "table", "{other}", "--out", "{run}/index.parquet", "--force"],
])
def test_no_command_writes_into_a_runs_own_files(cli, run_copy, recorded, tmp_path, command):
    """Four commands wrote a run (or a log) into another run's episodes/, whose logs `evaluate`,
    `replay` and `analysis` read as its episodes: every output is now checked so."""
    other = tmp_path / "other"
    shutil.copytree(recorded, other)
    log = sorted((other / "episodes").glob("*.mcap"))[0]
    words = [w.format(run=run_copy, other=other, log=log) for w in command]
    before = snapshot(run_copy, other)
    refused(cli(*words), "own ", "choose a path outside them")
    assert snapshot(run_copy, other) == before


def test_main_does_not_replace_a_main_rrd_it_did_not_make(cli, tmp_path):
    """It unlinked any main.rrd in --out, a folder of the user's that was no run."""
    folder = tmp_path / "mine"
    folder.mkdir()
    (folder / "main.rrd").write_text("user data")
    before = snapshot(folder)
    refused(cli("main", "--out", folder), "holds a main.rrd but no run")
    assert snapshot(folder) == before


def test_a_file_given_for_a_run_directory_is_named_a_file(cli, run_copy, tmp_path):
    """"ep.mcap: no such run directory" was said of a log that exists."""
    log = sorted((run_copy / "episodes").glob("*.mcap"))[0]
    refused(cli("analysis", "compare", run_copy, log, "--out", tmp_path / "cmp"), f"{log} is a file, not a run directory")
    refused(cli("replay", "whatif", run_copy, "--grasp-from", log, "--out", tmp_path / "wi"),
            f"--grasp-from {log} is a file, not a run directory")
    assert not (tmp_path / "cmp").exists() and not (tmp_path / "wi").exists()


def test_an_index_that_cannot_be_read_is_not_called_damaged(cli, run_copy, monkeypatch):
    """A run's index.parquet without read permission was "damaged" (root reads any file, so the
    refusal is the reader's, raised here)."""
    def refuse(*args, **kwargs):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(pd, "read_parquet", refuse)
    refused(cli("analysis", "table", run_copy), "index.parquet: cannot read it (Permission denied)")


def test_a_recording_refuses_a_folder_of_logs_that_is_no_run(cli, recorded, tmp_path):
    """`record eval --out DEMOS` wrote a run beside a demo set's logs (`record demos` refuses an
    evaluation run the other way round)."""
    demos = tmp_path / "demos"
    (demos / "episodes").mkdir(parents=True)
    shutil.copyfile(sorted((recorded / "episodes").glob("*.mcap"))[0], demos / "episodes" / "demo-0000-mug-1.mcap")
    before = snapshot(demos)
    refused(cli("record", "eval", "--object", "mug", "--out", demos), "holds episode logs but no run.json")
    refused(cli("evaluate", "classes=mug", "episodes=1", "--out", demos), "holds episode logs but no run.json")
    assert snapshot(demos) == before


def test_shapes_and_training_refuse_a_run_directory_or_their_own_data(cli, run_copy, tmp_path):
    data = tmp_path / "shapes"
    data.mkdir()
    (data / "manifest.json").write_text("{}")
    before = snapshot(run_copy, data)
    refused(cli("datasets", "shapes", "--count", "2", "--out", run_copy), "is a run directory: choose another folder for the shapes")
    refused(cli("train", "lndf", "--data", data, "--out", run_copy), "is a run directory")
    refused(cli("train", "lndf", "--data", data, "--out", data), "is the --data folder")
    assert snapshot(run_copy, data) == before


# -- session 35: what session 34's audit left ------------------------------------------------------


@pytest.mark.parametrize("args, message", [
    (["config", "show", "world.num_balls=3", "world.num_balls=5"], "world.num_balls is set twice"),
    (["config", "show", "world.num_balls=3", " world.num_balls =5"], "world.num_balls is set twice"),
    (["config", "show", "world.ball_radius=0.02", "world={ball_radius: 0.03}"], "one sets a key inside the other"),
    (["evaluate", "--episodes", "1", "world.num_balls=1", "world.num_balls=2", "--out", "{out}"], "world.num_balls is set twice"),
    (["evaluate", "workers=1", "workers=2", "--out", "{out}"], "workers is given twice"),
    (["replay", "whatif", "{run}", "kinematics.pour_s=1", "kinematics.pour_s=2", "--out", "{out}"], "kinematics.pour_s is set twice"),
    (["replay", "rerun", "kinematics", "{log}", "kinematics.damping=0.1", "kinematics.damping=0.2", "--out", "{out}.mcap"],
     "kinematics.damping is set twice"),
])
def test_a_key_set_twice_on_the_command_line_is_refused(cli, run_copy, tmp_path, args, message):
    """The last setting used to win silently over the first the user typed."""
    log = sorted((run_copy / "episodes").glob("*.mcap"))[0]
    out = tmp_path / "out"
    args = [a.replace("{run}", str(run_copy)).replace("{log}", str(log)).replace("{out}", str(out)) for a in args]
    before = snapshot(run_copy, tmp_path)
    refused(cli(*args), message)
    assert snapshot(run_copy, tmp_path) == before


def test_a_key_repeated_with_the_same_value_is_taken(cli):
    result = cli("config", "show", "world.num_balls=3", "world.num_balls=3.0", "world.num_balls=3")
    assert result.code == 0, result.err
    assert "num_balls: 3" in result.out


def test_a_config_file_and_an_override_are_layers_not_repeats(cli, tmp_path):
    layer = tmp_path / "layer.yaml"
    layer.write_text("world:\n  num_balls: 2\n")
    result = cli("config", "show", "-c", layer, "world.num_balls=4")
    assert result.code == 0, result.err
    assert "num_balls: 4" in result.out


@pytest.mark.parametrize("form", ["slash", "existing"])
def test_recover_into_a_folder_writes_the_log_there_under_its_name(cli, run_copy, tmp_path, form):
    """`replay recover cut.mcap dir/` wrote a file named `dir` (Path drops the slash)."""
    log = sorted((run_copy / "episodes").glob("*.mcap"))[0]
    cut = tmp_path / log.name
    data = log.read_bytes()
    cut.write_bytes(data[: len(data) * 2 // 3])
    folder = tmp_path / "fixed"
    if form == "existing":
        folder.mkdir()
        arg = str(folder)
    else:
        arg = str(folder) + "/"
    result = cli("replay", "recover", cut, arg)  # "slash": a folder not there yet, made as other outputs' are
    assert result.code == 0, result.err
    assert sorted(p.name for p in folder.iterdir()) == [log.name]
    assert EpisodeReader(folder / log.name).card.episode_id == EpisodeReader(log).card.episode_id
    refused(cli("replay", "recover", cut, arg), f"{folder / log.name} exists already")
