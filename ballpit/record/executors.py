"""Where a run's episodes execute: in this process, in a pool of processes, or on a Ray cluster.

Every executor runs the same function on the same episode specs and each episode is a pure
function of (spec, config, weights, demos) — stage seeds come from the spec, torch runs one
thread — so the logs are bit-identical whichever executor made them. Workers load the
resources once (weights, demos, the kinematic model) and write each log where the run
directory says, which for Ray must be a path every worker can reach (a shared filesystem).
"""

from __future__ import annotations

import multiprocessing
from collections.abc import Iterator
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from pathlib import Path
from typing import Protocol

from ballpit.config import Config
from ballpit.errors import UserError
from ballpit.record.resources import Resources
from ballpit.record.runner import EpisodeSpec, EpisodeSummary, run_episode

Job = tuple[EpisodeSpec, Path]


class Executor(Protocol):
    def run(self, config: Config, jobs: list[Job]) -> Iterator[EpisodeSummary]:
        """Run every job; yield each summary as its episode finishes (in any order)."""


class SerialExecutor:
    def __init__(self, resources: Resources | None = None) -> None:
        self.resources = resources

    def run(self, config: Config, jobs: list[Job]) -> Iterator[EpisodeSummary]:
        if not jobs:
            return
        resources = self.resources or Resources.load(config)
        for spec, path in jobs:
            yield run_episode(spec, config, resources, path)


_WORKER: dict[str, object] = {}


def _init_worker(config_json: str) -> None:
    config = Config.from_json(config_json)
    _WORKER["config"], _WORKER["resources"] = config, Resources.load(config)


def _work(job: Job) -> EpisodeSummary:
    spec, path = job
    return run_episode(spec, _WORKER["config"], _WORKER["resources"], path)


class ProcessExecutor:
    """A pool of worker processes, one per core by default."""

    def __init__(self, workers: int) -> None:
        self.workers = workers

    def run(self, config: Config, jobs: list[Job]) -> Iterator[EpisodeSummary]:
        if not jobs:
            return
        # spawn, not fork: a forked child inherits torch's and PyBullet's threads mid-state and can hang
        context = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(self.workers, mp_context=context, initializer=_init_worker, initargs=(config.to_json(),)) as pool:
            pending = {pool.submit(_work, job) for job in jobs}
            while pending:
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for future in done:
                    yield future.result()


class RayExecutor:
    """Episodes as Ray tasks: a local instance by default, or the cluster at `address`."""

    def __init__(self, address: str | None = None, workers: int | None = None) -> None:
        try:
            import ray  # noqa: F401
        except ImportError:
            raise UserError("executor=ray needs Ray: pip install 'ballpit[ray]'") from None
        self.address, self.workers = address, workers

    def run(self, config: Config, jobs: list[Job]) -> Iterator[EpisodeSummary]:
        import ray

        if not jobs:
            return
        started = not ray.is_initialized()
        if started:
            ray.init(address=self.address, num_cpus=self.workers if self.address is None else None,
                     include_dashboard=False, log_to_driver=False)
        try:
            worker = _ray_worker_class()
            actors = [worker.remote(config.to_json()) for _ in range(self.workers or 1)]
            refs = [actors[i % len(actors)].run.remote(job) for i, job in enumerate(jobs)]
            while refs:
                done, refs = ray.wait(refs, num_returns=1)
                yield ray.get(done[0])
        finally:
            if started:
                ray.shutdown()


def _ray_worker_class():
    """The Ray actor class, made on first use so that importing this module needs no Ray."""
    import ray

    @ray.remote(num_cpus=1)
    class Worker:
        def __init__(self, config_json: str) -> None:
            _init_worker(config_json)

        def run(self, job: Job) -> EpisodeSummary:
            return _work(job)

    return Worker


def make_executor(kind: str, workers: int, ray_address: str | None = None, resources: Resources | None = None) -> Executor:
    if kind == "serial" or (kind == "process" and workers <= 1):
        return SerialExecutor(resources)
    if kind == "process":
        return ProcessExecutor(workers)
    if kind == "ray":
        return RayExecutor(ray_address, workers)
    raise UserError(f"unknown executor {kind!r}: serial, process or ray")
