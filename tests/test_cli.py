"""The `ballpit` command: help texts, one-line errors with status 2, info and recover."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

BALLPIT = str(Path(sys.executable).with_name("ballpit"))


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([BALLPIT, *args], capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize(
    "args",
    [
        [], ["main"], ["evaluate"], ["record"], ["record", "eval"], ["record", "demos"],
        ["replay"], ["replay", "info"], ["replay", "recover"], ["replay", "view"], ["replay", "rerun"], ["replay", "resim"],
        ["analysis", "table"], ["analysis", "report"], ["datasets", "shapes"], ["datasets", "inspect"], ["train", "lndf"], ["config", "show"],
    ],
)
def test_help(args):
    proc = run(*args, "--help")
    assert proc.returncode == 0, proc.stderr
    assert "Usage" in proc.stdout


def test_info_complete(episode_file):
    proc = run("replay", "info", str(episode_file))
    assert proc.returncode == 0, proc.stderr
    assert "status    complete" in proc.stdout
    assert "ep-0000" in proc.stdout
    line = next(row for row in proc.stdout.splitlines() if row.startswith("/robot/joint_state"))
    assert line.split()[1] == "4"  # 200 samples in blocks of 60


def test_info_and_recover_truncated(episode_file, tmp_path):
    broken = tmp_path / "broken.mcap"
    broken.write_bytes(episode_file.read_bytes()[: episode_file.stat().st_size - 100])
    proc = run("replay", "info", str(broken))
    assert proc.returncode == 0 and "TRUNCATED" in proc.stdout
    fixed = tmp_path / "fixed.mcap"
    proc = run("replay", "recover", str(broken), str(fixed))
    assert proc.returncode == 0, proc.stderr
    assert "status    complete" in run("replay", "info", str(fixed)).stdout
    before = fixed.read_bytes()
    proc = run("replay", "recover", str(broken), str(fixed))
    assert proc.returncode == 2 and "exists already" in proc.stderr
    assert fixed.read_bytes() == before


@pytest.mark.parametrize(
    "args,message",
    [
        (["replay", "info", "/nonexistent/x.mcap"], "no such file"),
        (["config", "show", "world.num_balls=-1"], "world.num_balls"),
        (["config", "show", "world.bogus=1"], "unknown config key"),
        (["record", "eval", "--object", "teapot", "--out", "/tmp/ballpit-never"], "unknown object class"),
        (["evaluate", "bogus=1"], "unknown evaluation setting"),
        (["replay", "view", "/nonexistent/x.mcap", "--save", "/tmp/x.rrd"], "no such file"),
        (["analysis", "table", "/nonexistent/run"], "no such run"),
        (["train", "lndf", "--data", "/nonexistent/shapes"], "no training shapes"),
    ],
)
def test_user_errors_are_one_line_status_2(args, message):
    proc = run(*args)
    assert proc.returncode == 2
    assert message in proc.stderr
    assert "Traceback" not in proc.stderr and len(proc.stderr.strip().splitlines()) == 1


def test_not_mcap(tmp_path):
    junk = tmp_path / "junk.mcap"
    junk.write_text("not an mcap")
    proc = run("replay", "info", str(junk))
    assert proc.returncode == 2 and "not an MCAP file" in proc.stderr and "Traceback" not in proc.stderr


def test_config_show_prints_resolved_yaml():
    proc = run("config", "show", "world.num_balls=4")
    assert proc.returncode == 0
    assert "num_balls: 4" in proc.stdout


def test_record_demos_writes_logs_and_a_loadable_demo_set(tmp_path):
    from ballpit.datasets.demos import DemoSet
    from ballpit.log import topics
    from ballpit.log.reader import EpisodeReader

    proc = run("record", "demos", "--n", "1", "--out", str(tmp_path / "demos"))
    assert proc.returncode == 0, proc.stderr
    demo_set = DemoSet.load(tmp_path / "demos" / "mug_handle.npz")
    assert len(demo_set) == 1
    (log_path,) = (tmp_path / "demos" / "episodes").glob("*.mcap")
    log = EpisodeReader(log_path)
    assert log.card.kind == "demo" and log.last(topics.OUTCOME).success
    assert {topics.GRASP_POSE, topics.DEMO_GRASP_OBJECT, topics.PERCEPTION_CLOUD, topics.GRASP_QUERY_POINTS} <= set(log.topic_names())
    again = run("record", "demos", "--n", "1", "--out", str(tmp_path / "demos"))
    assert again.returncode == 2 and "exists already" in again.stderr


def test_evaluate_on_ray_without_ray_installed_names_the_fix(tmp_path):
    """As if Ray were not installed (its import fails): one line naming the extra, status 2, nothing made."""
    out = tmp_path / "run"
    hide_ray = "import sys; sys.modules['ray'] = None; from ballpit.cli import main; main()"
    proc = subprocess.run([sys.executable, "-c", hide_ray, "evaluate", "executor=ray", "episodes=1", "--out", str(out)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert "pip install 'ballpit[ray]'" in proc.stderr
    assert "Traceback" not in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    assert not out.exists()


@pytest.mark.parametrize(
    "args,message",
    [
        (["executor=ray", "ray_address=127.0.0.1:1"], "ray_address=127.0.0.1:1: no Ray cluster reachable there"),
        (["executor=ray", "ray_address=nowhere"], "expected auto, HOST:PORT or ray://HOST:PORT"),
        (["executor=ray", "workers=0"], "workers=0: at least 1"),
        (["executor=process", "ray_address=127.0.0.1:1"], "ray_address is for executor=ray"),
    ],
)
def test_evaluate_ray_settings_errors_are_one_line_status_2(tmp_path, args, message):
    if "ray_address=" in args[1] and args[0] == "executor=ray" and os.environ.get("BALLPIT_ALLOW_NO_RAY") == "1":
        pytest.importorskip("ray")  # without Ray these stop at 'needs Ray' (tests/test_executors.py says when that may be)
    out = tmp_path / "run"
    proc = run("evaluate", *args, "episodes=1", "--out", str(out))
    assert proc.returncode == 2, proc.stderr
    assert message in proc.stderr
    assert "Traceback" not in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    assert not out.exists()
