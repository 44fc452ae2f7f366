"""Executors: a pool of processes, and Ray (a cluster joined by address, or a local instance it
starts), record the same logs as one process, bit for bit.

The Ray tests need the `ray` extra, which `./bp test` installs: without Ray they fail (CI must not
pass a Ray test it skipped) unless BALLPIT_ALLOW_NO_RAY=1 says to skip them.
"""

from __future__ import annotations

import dataclasses
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from ballpit.config import Config
from ballpit.errors import UserError
from ballpit.log import types as t
from ballpit.log.digest import digest
from ballpit.log.reader import EpisodeReader
from ballpit.pipeline.grasping.config import LNDFConfig
from ballpit.pipeline.grasping.model import LNDF, save_model
from ballpit.record.executors import ProcessExecutor, RayExecutor, SerialExecutor, WorkerDied, make_executor, record_episode
from ballpit.record.run import episode_path, eval_specs, finished, record_run

BALLPIT = str(Path(sys.executable).with_name("ballpit"))
SPECS = eval_specs("mug", 1, seed=5) + eval_specs("bowl", 1, seed=5)


def require_ray():
    if os.environ.get("BALLPIT_ALLOW_NO_RAY") == "1":
        return pytest.importorskip("ray")
    try:
        import ray
    except ImportError:
        pytest.fail("ray is not installed: ./bp test installs the extra (pip install -e '.[ray]'); BALLPIT_ALLOW_NO_RAY=1 skips the Ray tests")
    return ray


@pytest.fixture(scope="module")
def ray():
    """The ray module (first among a test's fixtures, so that a missing Ray stops it at once)."""
    return require_ray()


@pytest.fixture(scope="module")
def overrides(tmp_path_factory) -> list[str]:
    """Short episodes with a small random-init L-NDF (the same as tests/conftest.py's
    `tiny_resources`), saved to a file because worker processes load their own resources."""
    torch.manual_seed(3)
    weights = tmp_path_factory.mktemp("weights") / "tiny.safetensors"
    save_model(LNDF(LNDFConfig(resolution=16, unet_levels=2)), weights)
    return ["episode.duration_s=2", "grasping.iterations=10", "grasping.num_query_points=100", f"grasping.weights={weights}"]


@pytest.fixture(scope="module")
def config(overrides) -> Config:
    return Config().override(overrides)


@pytest.fixture(scope="module")
def serial(tmp_path_factory, config) -> Path:
    """The reference: the episodes recorded in this process."""
    out = tmp_path_factory.mktemp("runs") / "serial"
    record_run(out, config, SPECS, progress=False, executor=SerialExecutor())
    return out


def log_digest(path: Path) -> str:
    """Everything in a log (card, config, metadata, attachments, every message with its time and
    topic) but the stages' wall times, which no two runs share."""
    log = EpisodeReader(path)
    messages = []
    for m in log.messages():
        value = dataclasses.replace(m.value, wall_time_s=0.0) if isinstance(m.value, t.StageRecord) else m.value
        messages.append((m.topic, m.time, value))
    return digest([log.metadata, log.attachments, messages])


def assert_same_logs(a: Path, b: Path, specs=SPECS) -> None:
    for spec in specs:
        assert log_digest(episode_path(a, spec)) == log_digest(episode_path(b, spec)), spec.episode_id


@pytest.mark.slow
def test_process_pool_matches_serial(tmp_path, config, serial, capfd):
    capfd.readouterr()
    pooled = record_run(tmp_path / "pooled", config, SPECS, progress=False, executor=ProcessExecutor(2))
    assert list(pooled["episode_id"]) == [s.episode_id for s in SPECS]
    assert_same_logs(serial, tmp_path / "pooled")
    assert "build time" not in capfd.readouterr().err  # the workers import PyBullet without its banner


def _children(pid: int) -> list[int]:
    """The processes whose parent is `pid` (from /proc)."""
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            found.append(int(stat.parent.name))
    return found


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.slow
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="finds the workers in /proc")
def test_a_killed_multi_worker_evaluate_resumes_with_nothing_lost_or_doubled(tmp_path, overrides):
    """SIGKILL to `evaluate workers=2` mid-run (no clean-up of any kind runs): its workers die
    with it, and the same command then finishes the run: every episode once, the cut ones
    recorded again exactly as they would have been, what they had left kept aside."""
    import pandas as pd

    out = tmp_path / "run"
    specs = eval_specs("mug", 4, seed=5)
    # an episode outlasts the 5 s a killed worker is given below (the duration replaced: the command
    # line refuses a key set twice)
    longer = [*(o for o in overrides if not o.startswith("episode.duration_s=")), "episode.duration_s=20"]
    config = Config().override(longer)
    command = [BALLPIT, "evaluate", "classes=mug", "episodes=4", "seed=5", "workers=2", *longer, "--out", str(out)]
    proc = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 600
    while not ((out / "index.parquet").exists() and len(list((out / "episodes").glob("*.mcap"))) >= 3):
        assert proc.poll() is None and time.monotonic() < deadline, "the run ended before it could be killed"
        time.sleep(0.2)
    workers = _children(proc.pid)
    assert len(workers) >= 2
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    deadline = time.monotonic() + 5  # the kernel kills them with their parent; an orphan would finish its episode first
    while any(_alive(w) for w in workers):
        assert time.monotonic() < deadline, f"orphaned workers: {[w for w in workers if _alive(w)]}"
        time.sleep(0.2)
    cut = [s for s in specs if not finished(episode_path(out, s))]
    assert cut, "every episode had finished: the kill came too late to test anything"
    resumed = subprocess.run(command, capture_output=True, text=True, timeout=900)
    assert resumed.returncode == 0, resumed.stderr
    index = pd.read_parquet(out / "index.parquet")
    assert list(index["episode_id"]) == [s.episode_id for s in specs]  # all of them, once each
    logs = sorted(p.stem for p in (out / "episodes").glob("*.mcap") if ".broken-" not in p.name)
    assert logs == sorted(s.episode_id for s in specs) and all(finished(episode_path(out, s)) for s in specs)
    kept = {p.name.split(".broken-")[0] for p in (out / "episodes").glob("*.broken-*")}
    assert kept <= {s.episode_id for s in cut}
    reference = tmp_path / "reference"
    record_run(reference, config, cut[:1], progress=False, executor=SerialExecutor())
    assert_same_logs(reference, out, cut[:1])


DOOMED = eval_specs("basket", 1, seed=5)[0]


def _record_unless_doomed(spec, config, resources, path):
    """`record_episode`, but the worker recording DOOMED dies the way the kernel's OOM killer
    kills one (SIGKILL: no clean-up, no exception), leaving a cut-short log behind, every time;
    and the one recording SPECS[0] dies so on its first try only, its log begun: the pool breaks
    with an episode in flight whose log is cut short, as when a sibling's death ends a worker
    mid-log (CI caught the re-run alone refusing such a log: "exists already"). Nothing waits on
    another process, so nothing can race or stall."""
    first_try = path.with_name(f"{SPECS[0].episode_id}.first-try")
    doomed = spec.episode_id == DOOMED.episode_id
    if doomed or (spec.episode_id == SPECS[0].episode_id and not first_try.exists()):
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(b"\x89MCAP0\r\n")
        if not doomed:
            first_try.touch()
        os.kill(os.getpid(), signal.SIGKILL)
    return record_episode(spec, config, resources, path)


@pytest.mark.slow
def test_a_worker_that_dies_loses_only_its_episode_and_the_run_goes_on(tmp_path, config, serial):
    """A pool worker killed mid-episode: the other episodes are all recorded (bit for bit as in
    one process, one of them again after being in flight beside it), the run then names the one
    lost, and the same command again records it."""
    import pandas as pd

    out = tmp_path / "run"
    specs = [SPECS[0], DOOMED, SPECS[1]]
    with pytest.raises(WorkerDied, match=f"1 episode\\(s\\) not recorded: the worker process recording {DOOMED.episode_id} died"):
        record_run(out, config, specs, progress=False, executor=ProcessExecutor(2), task=_record_unless_doomed)
    assert sorted(pd.read_parquet(out / "index.parquet")["episode_id"]) == sorted(s.episode_id for s in SPECS)
    assert_same_logs(serial, out)
    assert not finished(episode_path(out, DOOMED))
    # SPECS[0]'s cut log from its first try was set aside, not in the way of its re-run, nor lost
    (kept,) = (out / "episodes").glob(f"{SPECS[0].episode_id}.broken-*")
    assert kept.read_bytes() == b"\x89MCAP0\r\n"
    resumed = record_run(out, config, specs, progress=False, executor=ProcessExecutor(2))
    assert list(resumed["episode_id"]) == [s.episode_id for s in specs] and finished(episode_path(out, DOOMED))
    assert_same_logs(serial, out)


def test_workers_that_cannot_start_stop_the_run_with_one_line(tmp_path, config, capfd):
    """Workers whose start fails (here: weights that went missing after the run's checks) do not
    retry every episode: the run stops after two tries alone, and each worker says why in one
    line, not with a traceback."""
    gone = config.override([f"grasping.weights={tmp_path / 'gone.safetensors'}"])
    jobs = [(spec, episode_path(tmp_path / "run", spec)) for spec in eval_specs("mug", 4, seed=5)]
    capfd.readouterr()
    with pytest.raises(WorkerDied, match="die before recording any episode"):
        list(ProcessExecutor(2).run(gone, jobs))
    err = capfd.readouterr().err
    assert "ballpit: error: a worker process could not start:" in err and "gone.safetensors" in err
    assert "Traceback" not in err


def test_log_digest_sees_a_difference(tmp_path, serial):
    """The comparison above can fail: another episode's log has another digest."""
    mug, bowl = (episode_path(serial, s) for s in SPECS)
    assert log_digest(mug) == log_digest(mug) and log_digest(mug) != log_digest(bowl)


@pytest.mark.slow
def test_cli_evaluate_on_a_local_ray_instance_matches_serial(ray, tmp_path, overrides, serial):
    """`ballpit evaluate executor=ray` with no address starts a Ray instance here, quietly; one
    worker records both episodes, one after the other."""
    out = tmp_path / "cli"
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    proc = subprocess.run(
        [BALLPIT, "evaluate", "executor=ray", "workers=1", "classes=mug,bowl", "episodes=1", "seed=5", *overrides, "--out", str(out)],
        capture_output=True, text=True, timeout=300, env=env,
    )
    assert proc.returncode == 0, proc.stderr
    assert "report:" in proc.stdout
    noisy = [line for line in proc.stderr.splitlines() if "INFO" in line or "WARNING" in line or " W " in line]
    assert not noisy, noisy
    assert_same_logs(serial, out)


HEAD = """
import logging, sys, ray
ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level=logging.ERROR)
print(ray.get_runtime_context().gcs_address, flush=True)
sys.stdin.read()  # until the test closes it
ray.shutdown()
"""


@pytest.fixture(scope="module")
def ray_cluster(ray):
    """A local Ray cluster of 2 CPUs in a process of its own (as a head node is), for a driver
    to join by address; stopped when the module's tests are done. Token authentication is off
    in it: a driver only uses a token when RAY_AUTH_MODE=token was set before it imported Ray."""
    env = {**os.environ, "RAY_AUTH_MODE": "disabled"}
    head = subprocess.Popen([sys.executable, "-c", HEAD], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env)
    address = head.stdout.readline().strip()
    if not address:
        head.kill()
        pytest.fail(f"the Ray head did not start (exit status {head.wait()})")
    yield address
    head.stdin.close()
    try:
        head.wait(timeout=60)
    except subprocess.TimeoutExpired:
        head.kill()


def _reachable(address: str) -> bool:
    host, _, port = address.rpartition(":")
    try:
        socket.create_connection((host, int(port)), timeout=5).close()
    except OSError:
        return False
    return True


@pytest.mark.slow
def test_ray_cluster_by_address_matches_serial(ray, tmp_path, config, serial, ray_cluster):
    # workers unset: one per CPU of the cluster (2), so both episodes run at once
    index = record_run(tmp_path / "ray", config, SPECS, progress=False, executor=RayExecutor(ray_cluster))
    assert list(index["episode_id"]) == [s.episode_id for s in SPECS]
    assert list(index["path"]) == [f"episodes/{s.episode_id}.mcap" for s in SPECS]
    assert_same_logs(serial, tmp_path / "ray")
    assert not ray.is_initialized()  # the driver let go of the cluster it joined...
    assert _reachable(ray_cluster)  # ...and left it running


@pytest.mark.slow
def test_ray_worker_errors_reach_the_driver_as_themselves(ray, tmp_path, config, overrides, ray_cluster):
    # in an episode: the log's directory is not there on the worker (no shared filesystem)
    executor = RayExecutor(ray_cluster, workers=1)
    with pytest.raises(UserError, match="is not there on Ray node .* every node mounts") as err:
        list(executor.run(config, [(SPECS[0], tmp_path / "elsewhere" / "episodes" / "x.mcap")]))
    assert "\n" not in str(err.value)
    assert not ray.is_initialized()
    # in a worker's set-up: resources it cannot load (a run checks the files first, so the
    # executor is driven directly here)
    broken = Config().override([*overrides, f"grasping.weights={tmp_path / 'missing.safetensors'}"])
    (tmp_path / "run").mkdir()
    with pytest.raises(UserError, match="no weights file at"):
        list(RayExecutor(ray_cluster, workers=1).run(broken, [(SPECS[0], tmp_path / "run" / "x.mcap")]))
    assert not ray.is_initialized() and _reachable(ray_cluster)
    # a run refused by those checks lets go of the cluster its executor joined, and writes nothing
    with pytest.raises(UserError, match="no weights file at"):
        record_run(tmp_path / "refused", broken, SPECS[:1], progress=False, executor=RayExecutor(ray_cluster, workers=1))
    assert not ray.is_initialized() and not (tmp_path / "refused").exists()


@pytest.fixture(scope="module")
def ray_tasks(ray):
    """Ray, with this module's functions sent to the workers by value (they cannot import the
    tests), so that a test can run its own task there."""
    import test_executors

    ray.cloudpickle.register_pickle_by_value(test_executors)
    return ray


@pytest.mark.slow
def test_a_ray_worker_that_dies_loses_only_its_episode_and_the_run_goes_on(ray_tasks, tmp_path, config, serial, ray_cluster):
    """As in the pool (above): a Ray actor killed mid-episode (SIGKILL) was the whole run's
    traceback (ActorDiedError). Now SPECS[0], whose actor dies on its first try, is recorded on a
    fresh one (its cut log set aside), DOOMED, whose actors die every time, is named at the end,
    and the rest are recorded bit for bit as in one process."""
    import pandas as pd

    out = tmp_path / "run"
    specs = [SPECS[0], DOOMED, SPECS[1]]
    with pytest.raises(WorkerDied, match=f"1 episode\\(s\\) not recorded: the Ray worker recording {DOOMED.episode_id} died"):
        record_run(out, config, specs, progress=False, executor=RayExecutor(ray_cluster, workers=2), task=_record_unless_doomed)
    assert sorted(pd.read_parquet(out / "index.parquet")["episode_id"]) == sorted(s.episode_id for s in SPECS)
    assert_same_logs(serial, out)
    assert not finished(episode_path(out, DOOMED))
    (kept,) = (out / "episodes").glob(f"{SPECS[0].episode_id}.broken-*")
    assert kept.read_bytes() == b"\x89MCAP0\r\n"
    assert not ray_tasks.is_initialized() and _reachable(ray_cluster)


@pytest.mark.slow
def test_ray_workers_that_cannot_work_stop_the_run(ray_tasks, tmp_path, config, ray_cluster):
    jobs = [(spec, episode_path(tmp_path / "run", spec)) for spec in eval_specs("basket", 3, seed=5)]
    jobs[0][1].parent.mkdir(parents=True)
    with pytest.raises(WorkerDied, match="the Ray workers die before recording any episode") as err:
        list(RayExecutor(ray_cluster, workers=1).run(config, jobs, task=_die))
    assert jobs[2][0].episode_id not in str(err.value)  # stopped after two, each tried twice
    assert not ray_tasks.is_initialized() and _reachable(ray_cluster)


def _die(spec, config, resources, path):
    os.kill(os.getpid(), signal.SIGKILL)


def test_make_executor():
    assert isinstance(make_executor("process", 1), SerialExecutor)
    assert isinstance(make_executor("process", 2), ProcessExecutor)
    assert isinstance(make_executor("serial", None), SerialExecutor)
    with pytest.raises(UserError, match="unknown executor"):
        make_executor("threads", 2)
    with pytest.raises(UserError, match="workers=0"):
        make_executor("process", 0)
    with pytest.raises(UserError, match="ray_address is for executor=ray"):
        make_executor("process", 2, "auto")
