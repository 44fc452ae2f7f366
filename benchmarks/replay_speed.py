"""Replay speed: the Rerun view of a 40 s episode (budget 5 s) and a grasp re-run (budget:
the stage's own time plus 1 s of reading and writing).

    .venv/bin/python benchmarks/replay_speed.py [--repeat 3] [--duration 40] [--rerun-only]

The episode is the view tests' synthetic one at full size: 3 cameras of 640x480 RGB, depth, ground
truth and predicted masks and detections, clouds, 20 grasp candidates over 500 optimiser
iterations, commanded (7) and measured (9) joints at 240 Hz, the container and 2 balls on
/sim/objects at 240 Hz (the most the recorder can log), planner, events and stage records.
The first repeat also fills the robot mesh cache when it is cold; the median is reported. A last
run in a fresh interpreter adds what a `ballpit replay view` command pays on top: the imports.

The re-run part records one real 40 s mug episode with the shipped weights and demos, then
re-runs its grasp stage offline `--repeat` times and compares the re-run's wall time with the
stage's own time as recorded in it: the difference is what reading and writing cost.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

# One episode generator serves the view's tests and this benchmark, so both measure the same shape.
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from ballpit.replay.view import build_view  # noqa: E402

from view_fixtures import write_view_episode  # noqa: E402

VIEW_BUDGET_S = 5.0


def bench_view(tmp: Path, duration_s: float, repeat: int) -> None:
    episode = write_view_episode(
        tmp / "episode.mcap", np.random.default_rng(0), duration_s=duration_s, rate_hz=240.0, objects_hz=240.0,
        image_size=(480, 640), candidates=20, iterations=500,
    )
    times = []
    for i in range(repeat):
        out = tmp / f"view{i}.rrd"
        start = time.perf_counter()
        build_view([episode.path], out)
        times.append(time.perf_counter() - start)
    median = statistics.median(times)
    print(f"episode: {duration_s:g} s, {episode.joint_samples} joint samples x 2 topics, {episode.object_messages} object poses, "
          f"3 x 640x480 cameras, {episode.candidates} candidates x {episode.iterations} iterations")
    print(f"log {episode.path.stat().st_size / 1e6:.1f} MB -> rrd {out.stat().st_size / 1e6:.1f} MB")
    print(f"view to .rrd       {median:8.3f} s  (runs {', '.join(f'{s:.3f}' for s in times)}; budget {VIEW_BUDGET_S:g} s: "
          f"{'ok' if median <= VIEW_BUDGET_S else 'OVER'})")
    print(f"fresh process      {fresh_process_seconds(episode.path, tmp / 'fresh.rrd'):8.3f} s  (imports included)")


def fresh_process_seconds(episode: Path, out: Path) -> float:
    code = f"from pathlib import Path; from ballpit.replay.view import build_view; build_view([Path({str(episode)!r})], Path({str(out)!r}))"
    start = time.perf_counter()
    subprocess.run([sys.executable, "-c", code], check=True)
    return time.perf_counter() - start


def bench_rerun(tmp: Path, repeat: int) -> None:
    from ballpit.config import Config
    from ballpit.log import topics
    from ballpit.log.reader import EpisodeReader
    from ballpit.record.run import eval_specs
    from ballpit.record.runner import run_episode
    from ballpit.replay.rerun import rerun_stage
    from ballpit.stages.resources import Resources

    config = Config()
    resources = Resources.load(config)
    source = tmp / "recorded.mcap"
    run_episode(eval_specs("mug", 1, 0)[0], config, resources, source)
    overheads, stage_times = [], []
    for i in range(repeat):
        out = tmp / f"rerun{i}.mcap"
        start = time.perf_counter()
        report = rerun_stage(source, "grasping", [], out, resources=resources)
        total = time.perf_counter() - start
        stage = EpisodeReader(out).last(topics.stage("grasping")).wall_time_s
        stage_times.append(stage)
        overheads.append(total - stage)
        assert report.identical, "a re-run without overrides must reproduce the recorded grasp"
    overhead, stage = statistics.median(overheads), statistics.median(stage_times)
    print(f"grasp re-run: stage {stage:.2f} s + reading/writing {overhead:.2f} s "
          f"(budget +1 s: {'ok' if overhead <= 1.0 else 'OVER'}), log {source.stat().st_size / 1e6:.1f} MB")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--duration", type=float, default=40.0, help="episode length in sim seconds")
    parser.add_argument("--rerun-only", action="store_true", help="skip the view part")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        if not args.rerun_only:
            bench_view(Path(tmp), args.duration, args.repeat)
        bench_rerun(Path(tmp), args.repeat)


if __name__ == "__main__":
    main()
