"""Where a run's episodes execute: in this process, in a pool of processes, or on a Ray cluster.

Every executor runs the same function on the same episode specs and each episode is a pure
function of (spec, config, weights, demos) — stage seeds come from the spec, torch runs one
thread — so the logs are bit-identical whichever executor made them. Workers load the
resources once (weights, demos, the kinematic model) and write each log where the run
directory says, which for Ray must be a path every worker can reach (a shared filesystem).
"""

from __future__ import annotations

import ctypes
import logging
import multiprocessing
import os
import signal
import socket
import sys
from collections.abc import Callable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

from ballpit import allocator
from ballpit.config import Config
from ballpit.errors import UserError, first_line
from ballpit.record.aside import set_aside
from ballpit.record.quiet import import_pybullet_quietly

if TYPE_CHECKING:  # the runner and the resources import torch and the models: only where episodes run
    from ballpit.record.runner import EpisodeSpec, EpisodeSummary
    from ballpit.stages.resources import Resources

Job = tuple["EpisodeSpec", Path]
# What a worker does with a job: record the episode (`record_episode`), or another function of
# the same signature at a module's top level (so that it pickles by name), e.g. a what-if.
Task = Callable[["EpisodeSpec", Config, "Resources", Path], "EpisodeSummary"]


def record_episode(spec: EpisodeSpec, config: Config, resources: Resources, path: Path) -> EpisodeSummary:
    from ballpit.record.runner import run_episode

    return run_episode(spec, config, resources, path)


class Executor(Protocol):
    def run(self, config: Config, jobs: list[Job], task: Task = record_episode) -> Iterator[EpisodeSummary]:
        """Run `task` on every job; yield each summary as its episode finishes (in any order)."""


class SerialExecutor:
    def __init__(self, resources: Resources | None = None) -> None:
        self.resources = resources

    def run(self, config: Config, jobs: list[Job], task: Task = record_episode) -> Iterator[EpisodeSummary]:
        if not jobs:
            return
        from ballpit.stages.resources import Resources

        resources = self.resources or Resources.load(config)
        for spec, path in jobs:
            yield task(spec, config, resources, path)


_WORKER: dict[str, object] = {}


def _die_with_parent() -> None:
    """A pool worker whose parent is killed (SIGKILL: no clean-up runs) must not live on and
    finish its episode into a run directory that a resumed run is writing: on Linux the kernel
    kills it with its parent (PR_SET_PDEATHSIG; the pool's workers are started by the thread
    that submits, the main one, whose end is the process's). A worker whose parent is gone
    already exits. Not for Ray's workers: their parent is Ray's, not the run's."""
    if not sys.platform.startswith("linux"):
        return
    parent = os.getppid()
    libc = ctypes.CDLL(None, use_errno=True)
    libc.prctl(1, signal.SIGKILL, 0, 0, 0)  # 1 = PR_SET_PDEATHSIG
    if os.getppid() != parent:  # the parent died before the call took effect
        os._exit(1)


class WorkerDied(UserError):
    """Episodes whose worker process died while recording them (killed, e.g. for memory, or a
    crash in native code): every other episode of the run was recorded; running the same
    command again records these (a resumed run sets a cut-short log aside)."""

    exit_code = 1


def _init_pool_worker(config_json: str) -> None:
    _die_with_parent()
    try:
        _init_worker(config_json)
    except BaseException as err:  # noqa: BLE001 (the pool would print the traceback; one line instead)
        print(f"ballpit: error: a worker process could not start: {type(err).__name__}: {first_line(err)}",
              file=sys.stderr, flush=True)
        os._exit(3)


def _init_worker(config_json: str) -> None:
    import_pybullet_quietly()  # before anything imports it loudly
    allocator.tune()  # a spawned worker (or a Ray actor) starts with glibc's own settings
    import torch

    from ballpit.stages.resources import Resources

    # One intra-op thread per worker: the pool already has a worker per core, and torch's
    # default (a thread per core in every worker) oversubscribed the cores (measured: 6 episodes
    # on 2 workers took 125 s against 89-95 s serial). Stages that need a fixed thread count for
    # bit-exact results (the grasp stage) set their own.
    torch.set_num_threads(1)

    config = Config.from_json(config_json)
    _WORKER["config"], _WORKER["resources"] = config, Resources.load(config)


def _work(job: Job, task: Task = record_episode) -> EpisodeSummary:
    spec, path = job
    return task(spec, _WORKER["config"], _WORKER["resources"], path)  # type: ignore[arg-type]


class ProcessExecutor:
    """A pool of worker processes, one per core by default.

    A worker that dies (killed for memory, a crash in native code) loses only the episode it
    was recording: the pool is started again, the episodes that were in flight are recorded
    again one at a time, each alone in a fresh worker, to tell which one it was (what one had
    written already is set aside first, as a resumed run does with a cut log), and the run
    goes on; at its end `WorkerDied` names the episodes whose worker died even alone. Workers
    that die alone on two episodes before any is recorded (they cannot start) stop the run."""

    def __init__(self, workers: int) -> None:
        self.workers = workers

    def run(self, config: Config, jobs: list[Job], task: Task = record_episode) -> Iterator[EpisodeSummary]:
        queue, suspects, died, recorded = list(jobs), [], [], False
        while queue or suspects:
            alone = bool(suspects)
            batch = [suspects.pop(0)] if alone else queue
            if alone and batch[0][1].exists():  # what it wrote before the pool broke: kept, not in the way
                set_aside(batch[0][1])
            finished: list[Job] = []
            for item in self._pool(config, batch, task, 1 if alone else self.workers):
                if isinstance(item, list):  # the pool broke: these were in flight
                    (died if alone else suspects).extend(item)
                    continue  # the pool's last item: the loop ends with it
                finished.append(item[0])
                recorded = True
                yield item[1]
            if len(died) >= 2 and not recorded:  # not one episode's death: the workers cannot work
                raise WorkerDied(f"the worker processes die before recording any episode (alone on "
                                 f"{died[0][0].episode_id} and {died[1][0].episode_id}); nothing was recorded")
            if not alone:
                done = {id(job) for job in [*finished, *suspects]}
                queue = [job for job in queue if id(job) not in done]
        if died:
            names = ", ".join(spec.episode_id for spec, _ in died)
            raise WorkerDied(f"{len(died)} episode(s) not recorded: the worker process recording {names} died, "
                             "alone too (killed, e.g. for memory, or a crash in native code); every other episode "
                             "was recorded, and the same command again records these")

    def _pool(self, config: Config, jobs: list[Job], task: Task,
              workers: int) -> Iterator[tuple[Job, EpisodeSummary] | list[Job]]:
        """(job, summary) as each of `jobs` finishes, at most `workers` in flight, so that a
        worker's death names the jobs it can have been running: then that list, last."""
        # spawn, not fork: a forked child inherits torch's and PyBullet's threads mid-state and can hang
        context = multiprocessing.get_context("spawn")
        waiting = iter(jobs)
        with ProcessPoolExecutor(workers, mp_context=context, initializer=_init_pool_worker,
                                 initargs=(config.to_json(),)) as pool:
            pending: dict[Future, Job] = {}

            def top_up() -> None:
                while len(pending) < workers and (job := next(waiting, None)) is not None:
                    pending[pool.submit(_work, job, task)] = job

            top_up()
            while pending:
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                finished, lost = [], []
                for future in done:
                    job = pending.pop(future)
                    try:
                        finished.append((job, future.result()))
                    except BrokenProcessPool:
                        lost.append(job)
                if not lost:
                    top_up()  # before the caller's work on these results: the workers do not wait for it
                yield from finished
                if lost:
                    yield [*lost, *pending.values()]
                    return


class RayExecutor:
    """Episodes as tasks on Ray actors, each of which loads the resources once (as a pool worker does).

    `address` None (and no RAY_ADDRESS): a local Ray instance is started for the run (no
    dashboard, quiet logs, `workers` CPUs) and shut down after it. Otherwise the cluster there
    ('auto', HOST:PORT or ray://HOST:PORT) is joined at once, so that a wrong address is refused
    before anything is recorded, and let go of (left running) after the run. A Ray session this
    process already had is used as it is and left open. The workers write each log at the run
    directory's absolute path: on a cluster, a filesystem every node mounts at the same path.

    A worker that dies (its process killed, e.g. for memory, or a crash in native code) loses
    only the episode it was recording, as in the process pool: an actor records one episode at a
    time, so that episode is known; it is recorded again on a fresh actor (what the dead one
    wrote set aside first), and at the run's end `WorkerDied` names those whose worker died there
    too. Two episodes lost so before any is recorded (workers that cannot start) stop the run.

    Speed against the process pool (issue 20 saw the grasp stage take 2.5 s here against 0.9 s
    there, on 2 cores): an actor does the same work on the same threads. Its tasks run on the
    actor's main thread, with one torch intra-op thread (Ray sets OMP_NUM_THREADS=1 for a 1-CPU
    actor, and `_init_worker` pins torch to one thread); the grasp stage's CPU time per call was
    1.39 s in an actor against 1.17 s in a plain process, and Ray's own processes (raylet, GCS,
    dashboard and runtime-env agents, 23 threads per actor) used 2.4 % of one core while idle
    (measured on the shared 2-core machine at load 13-15, so both inflated). Threads are not
    oversubscribed: a gap of 2.5x in wall time comes from what else the machine ran then.
    """

    def __init__(self, address: str | None = None, workers: int | None = None) -> None:
        ray = _import_ray()
        if workers is not None and workers < 1:
            raise UserError(f"workers={workers}: at least 1")
        self.address = address or os.environ.get("RAY_ADDRESS") or None  # Ray's own variable, as ray.init reads it
        self.workers = workers
        self._owned = False  # whether the Ray session open in this process is ours to close
        if self.address is not None:
            self._connect(ray)

    def run(self, config: Config, jobs: list[Job], task: Task = record_episode) -> Iterator[EpisodeSummary]:
        ray = _import_ray()
        self._connect(ray)
        actors: list = []
        try:
            if not jobs:
                return
            count = min(len(jobs), self.workers or max(1, int(ray.cluster_resources().get("CPU", 1))))
            worker = _ray_worker_class()
            actors = [worker.remote(config.to_json()) for _ in range(count)]
            todo = list(reversed(jobs))
            running: dict = {}  # ObjectRef -> (actor, job)

            def submit(actor) -> None:
                spec, path = job = todo.pop()
                running[actor.run.remote((spec, Path(path).absolute()), task)] = (actor, job)

            for actor in actors:
                if todo:
                    submit(actor)
            tried, died, recorded = set(), [], False  # ids of jobs whose actor died once; those that died again
            while running:
                (ref,), _ = ray.wait(list(running), num_returns=1)
                actor, job = running.pop(ref)
                spec, path = job
                try:
                    summary = _ray_result(ray, ref)
                except ray.exceptions.RayActorError:  # its process died: killed (e.g. for memory), a native crash
                    actors.remove(actor)
                    if id(job) in tried:
                        died.append(job)
                    else:  # again on a fresh actor, after what it wrote is set aside (as a resumed run does)
                        tried.add(id(job))
                        if Path(path).exists():
                            set_aside(Path(path))
                        todo.append(job)
                    if len(died) >= 2 and not recorded:  # not one episode's death: the workers cannot work
                        raise WorkerDied(f"the Ray workers die before recording any episode (twice on "
                                         f"{died[0][0].episode_id} and on {died[1][0].episode_id}); nothing was recorded") from None
                    if todo:
                        actors.append(worker.remote(config.to_json()))
                        submit(actors[-1])
                    continue
                recorded = True
                if todo:
                    submit(actor)  # one episode at a time per actor: the fast ones take more
                else:
                    ray.kill(actor)  # its CPU may be what a pending actor waits for
                    actors.remove(actor)
                summary.path = path  # as the job named it (the worker got it absolute)
                yield summary
            if died:
                names = ", ".join(spec.episode_id for spec, _ in died)
                raise WorkerDied(f"{len(died)} episode(s) not recorded: the Ray worker recording {names} died, on a "
                                 "fresh worker too (killed, e.g. for memory, or a crash in native code); every other "
                                 "episode was recorded, and the same command again records these")
        finally:
            for actor in actors:
                ray.kill(actor)
            if self._owned:
                ray.shutdown()
                self._owned = False

    def close(self) -> None:
        """Let go of the Ray session this executor opened (its constructor joins a cluster at
        once), for a run refused before `run`; `run` closes it itself."""
        if self._owned:
            _import_ray().shutdown()
            self._owned = False

    def _connect(self, ray) -> None:
        """Join the cluster at the address, or start a local instance, unless a session is open."""
        if ray.is_initialized():
            return
        quiet = {"log_to_driver": False, "logging_level": logging.ERROR}
        if self.address is None:
            ray.init(address="local", num_cpus=self.workers or os.cpu_count() or 1, include_dashboard=False, **quiet)
            self._owned = True
            return
        if self.address != "auto":
            _check_reachable(self.address)
        try:
            ray.init(address=self.address, **quiet)
        except (ConnectionError, RuntimeError, ValueError) as err:
            text = str(err).strip()
            if self.address == "auto" and text.startswith("Could not find any running Ray instance"):
                raise UserError("ray_address=auto: no Ray cluster started here (`ray start --head` starts one; or give HOST:PORT)") from None
            first = text.splitlines()[0] if text else type(err).__name__
            hint = "" if os.environ.get("RAY_AUTH_MODE") else " (a cluster with token authentication also needs RAY_AUTH_MODE=token and its token)"
            raise UserError(f"ray_address={self.address}: cannot join the Ray cluster: {first}{hint}") from None
        self._owned = True


def _import_ray():
    try:
        import ray
    except ImportError:
        raise UserError("executor=ray needs Ray, which is not installed: pip install 'ballpit[ray]'") from None
    return ray


def _check_reachable(address: str, timeout_s: float = 5.0) -> None:
    """Refuse an address nothing answers at, at once (ray.init would retry it for minutes)."""
    rest = address.split("://", 1)[1] if "://" in address else address
    host, sep, port = rest.rpartition(":")
    host = host.strip("[]")
    if not sep or not host or not port.isdigit():
        raise UserError(f"ray_address={address}: expected auto, HOST:PORT or ray://HOST:PORT")
    try:
        socket.create_connection((host, int(port)), timeout=timeout_s).close()
    except OSError as err:
        raise UserError(f"ray_address={address}: no Ray cluster reachable there ({err.strerror or err})") from None


def _ray_result(ray, ref) -> EpisodeSummary:
    """A task's summary; an error raised in the worker is raised here as itself (a UserError stays
    one line), with Ray's error, which holds the remote traceback, as its cause."""
    try:
        return ray.get(ref)
    except ray.exceptions.RayTaskError as err:
        if isinstance(err.cause, BaseException):
            raise err.cause from err
        raise


def _ray_work(job: Job, task: Task) -> EpisodeSummary:
    spec, path = job
    if not path.parent.is_dir():
        raise UserError(f"{path.parent} is not there on Ray node {socket.gethostname()}: "
                        "--out must be on a filesystem every node mounts at the same path")
    return _work(job, task)


def _ray_worker_class():
    """The Ray actor class, made on first use so that importing this module needs no Ray."""
    import ray

    @ray.remote(num_cpus=1)
    class Worker:
        def __init__(self, config_json: str) -> None:
            # An error here would kill the actor and reach the driver as a bare "actor died";
            # kept, it is raised by the first episode, as itself.
            self.error: BaseException | None = None
            try:
                _init_worker(config_json)
            except Exception as err:  # noqa: BLE001 - re-raised by run()
                self.error = err

        def run(self, job: Job, task: Task) -> EpisodeSummary:
            if self.error is not None:
                raise self.error
            return _ray_work(job, task)

    return Worker


def make_executor(kind: str, workers: int | None = None, ray_address: str | None = None, resources: Resources | None = None) -> Executor:
    """`workers` None: one per core here (process), one per CPU of the Ray cluster (ray)."""
    if kind not in ("serial", "process", "ray"):
        raise UserError(f"unknown executor {kind!r}: serial, process or ray")
    if workers is not None and workers < 1:
        raise UserError(f"workers={workers}: at least 1")
    if ray_address is not None and kind != "ray":
        raise UserError(f"ray_address is for executor=ray (executor is {kind})")
    if kind == "ray":
        return RayExecutor(ray_address, workers)
    workers = workers or os.cpu_count() or 1
    if kind == "serial" or workers == 1:
        return SerialExecutor(resources)
    return ProcessExecutor(workers)
