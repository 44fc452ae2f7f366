"""Analysis speed: the episode table of 300 logs (budget 30 s on this machine).

    .venv/bin/python benchmarks/analysis_speed.py [--episode PATH] [--count 300] [--workers 1 2]

The logs are copies, under new names, of one real recorded episode: PATH, or else one recorded
here first (the default config: 40 s, three 640x480 cameras, one ball; the tests' small randomly
initialised L-NDF, which changes what the grasp is, not what the log holds). Each worker count
is timed in-process twice: cold (every copy dropped from the page cache with posix_fadvise, as
after a reboot) and warm. Last, the `ballpit analysis table RUN --out table.parquet` command in
a fresh process, cold, imports included: what a user waits for.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from ballpit.analysis.table import episode_table

import _allocator

BUDGET_S = 30.0


def record_one(out: Path) -> Path:
    """Record one real episode with the default config and a small random-init grasp model."""
    import torch

    from ballpit.config import Config
    from ballpit.datasets.demos import DemoSet, default_demo_path
    from ballpit.pipeline.grasping.config import LNDFConfig
    from ballpit.pipeline.grasping.model import LNDF
    from ballpit.record.run import eval_specs
    from ballpit.record.runner import run_episode
    from ballpit.stages.resources import GraspResources, KinematicsResources, Resources, grasp_demos

    config = Config()
    torch.manual_seed(0)
    model = LNDF(LNDFConfig(resolution=16, unet_levels=2)).eval()
    demos = grasp_demos(DemoSet.load(default_demo_path()))
    resources = Resources(config, grasping=GraspResources(model, "random-init", demos, "shipped"),
                          kinematics=KinematicsResources.load())
    start = time.perf_counter()
    run_episode(eval_specs("mug", 1, seed=0)[0], config, resources, out)
    print(f"recorded one {config.episode.duration_s:g}-s episode in {time.perf_counter() - start:.0f} s")
    return out


def make_run(episode: Path, run: Path, count: int) -> list[Path]:
    """`count` copies of `episode` in `run/episodes/`, synced to disk (so they can be evicted)."""
    (run / "episodes").mkdir(parents=True)
    paths = []
    for i in range(count):
        path = run / "episodes" / f"eval-copy-{i:04d}.mcap"
        shutil.copyfile(episode, path)
        paths.append(path)
    os.sync()
    return paths


def evict(paths: list[Path]) -> None:
    """Drop the files' pages from the page cache (only these files: nothing else is touched)."""
    for path in paths:
        fd = os.open(path, os.O_RDONLY)
        try:
            os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
        finally:
            os.close(fd)


def timed(fn) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def verdict(seconds: float) -> str:
    return f"{seconds:6.2f} s  ({'ok' if seconds <= BUDGET_S else 'OVER'}: budget {BUDGET_S:g} s)"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episode", type=Path, help="a recorded episode log to copy (default: record one)")
    parser.add_argument("--count", type=int, default=300)
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    args = parser.parse_args()
    _allocator.tune()  # as the `ballpit` command does (BALLPIT_MALLOC=default: glibc's own settings)
    with tempfile.TemporaryDirectory(prefix="analysis-speed-") as tmp:
        run = Path(tmp) / "run"
        episode = args.episode or record_one(Path(tmp) / "recorded.mcap")
        paths = make_run(episode, run, args.count)
        print(f"{args.count} copies of {episode.name} ({episode.stat().st_size / 1e6:.1f} MB each, "
              f"{args.count * episode.stat().st_size / 1e9:.2f} GB), {os.cpu_count()} cores")
        for workers in args.workers:
            evict(paths)
            cold = timed(lambda workers=workers: episode_table(run, workers=workers))
            warm = timed(lambda workers=workers: episode_table(run, workers=workers))
            print(f"episode_table workers={workers}: cold {verdict(cold)}, warm {warm:6.2f} s")
        evict(paths)
        command = [str(Path(sys.executable).with_name("ballpit")), "analysis", "table", str(run), "--out", f"{tmp}/table.parquet"]
        cli = timed(lambda: subprocess.run(command, check=True, capture_output=True))
        print(f"`ballpit analysis table` (fresh process, cold): {verdict(cli)}")


if __name__ == "__main__":
    main()
