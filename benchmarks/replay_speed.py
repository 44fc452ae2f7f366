"""Replay speed: the Rerun view of a 40 s episode (budget 5 s), the failures of a 300-episode run in
one recording (budget 10 s), and a grasp re-run (budget: the stage's own time plus 1 s).

    .venv/bin/python benchmarks/replay_speed.py [--repeat 3] [--only view,failed,rerun] [--keep DIR]
    .venv/bin/python -m cProfile -s cumtime benchmarks/replay_speed.py --only failed --repeat 1   # where it goes

view: one real 40 s mug episode recorded with the full default pipeline (shipped weights and demos:
3 cameras of 640x480 RGB, depth, masks, clouds, every grasp candidate and its energies, joints at
240 Hz, objects and contacts at 30 Hz), viewed to an .rrd `--repeat` times; the median is
reported. The first view also fills the robot mesh cache when it is cold. A last run in a fresh
interpreter adds what a `ballpit replay view` command pays on top: the imports.

failed: `ballpit replay view RUN --failed --save OUT.rrd` on a run of 300 episodes of which 12
failed, as a fresh command (imports, choosing the failures from the run's index, classifying
them, building the recording). The 12 failures are real recorded ones, each its own way
(`tests/failure_episodes.make_failed_run`: every failure mode, and a second pour that missed);
the 288 successes are copies of one recorded success under their own ids: choosing the failures
reads the index and never opens a success's log, so their content does not enter the figure
(the selection from the index is timed apart).

rerun: records one real 40 s mug episode, re-runs its grasp stage offline `--repeat` times and
compares the re-run's wall time with the stage's own time as recorded in it: the difference is
what reading and writing cost.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

# The tests' episode recorders serve this benchmark, so both measure the same episodes.
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

VIEW_BUDGET_S = 5.0
FAILED_BUDGET_S = 10.0
RUN_SIZE = 300
BALLPIT = str(Path(sys.executable).with_name("ballpit"))


def _resources():
    from ballpit.config import Config
    from ballpit.stages.resources import Resources

    return Resources.load(Config())


def bench_view(tmp: Path, repeat: int, resources) -> None:
    from ballpit.replay.view import build_view

    from view_fixtures import record_view_episode

    episode = record_view_episode(tmp / "episode.mcap", resources, overrides=())
    times = []
    for i in range(repeat):
        out = tmp / f"view{i}.rrd"
        start = time.perf_counter()
        build_view([episode.path], out)
        times.append(time.perf_counter() - start)
    median = statistics.median(times)
    print(f"episode: 40 s, {episode.joint_samples} joint samples x 2 topics, {episode.object_messages} object poses, "
          f"3 x 640x480 cameras, {episode.candidates} candidates x {max(episode.finite_energies, default=0)} iterations")
    print(f"log {episode.path.stat().st_size / 1e6:.1f} MB -> rrd {out.stat().st_size / 1e6:.1f} MB")
    print(f"view to .rrd       {median:8.3f} s  (runs {', '.join(f'{s:.3f}' for s in times)}; budget {VIEW_BUDGET_S:g} s: "
          f"{'ok' if median <= VIEW_BUDGET_S else 'OVER'})")
    fresh = _timed([BALLPIT, "replay", "view", str(episode.path), "--save", str(tmp / "fresh.rrd")])
    print(f"fresh process      {fresh:8.3f} s  (imports included)")


def _timed(command: list[str]) -> float:
    start = time.perf_counter()
    subprocess.run(command, check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - start


def bench_failed(tmp: Path, repeat: int, resources, keep: Path | None) -> None:
    from ballpit.analysis.select import Selection, select_episodes

    from failure_episodes import make_failed_run

    run = (keep or tmp) / "run300"
    if not (run / "index.parquet").exists():
        start = time.perf_counter()
        failures = make_failed_run(run, resources, RUN_SIZE)
        print(f"recorded the run's {failures} failures and one success in {time.perf_counter() - start:.0f} s")
    start = time.perf_counter()
    chosen = select_episodes(run, Selection("failed"))
    selection = time.perf_counter() - start
    # the mesh cache is warm after one view: a user's second and later views
    times = [_timed([BALLPIT, "replay", "view", str(run), "--failed", "--save", str(tmp / f"failed{i}.rrd")]) for i in range(repeat)]
    median = statistics.median(times)
    print(f"run: {RUN_SIZE} episodes, {len(chosen)} failed; choosing them from the index {selection * 1000:.0f} ms in process")
    print(f"replay view RUN --failed  {median:8.3f} s  (fresh commands: {', '.join(f'{s:.2f}' for s in times)}; "
          f"rrd {(tmp / 'failed0.rrd').stat().st_size / 1e6:.0f} MB; budget {FAILED_BUDGET_S:g} s: "
          f"{'ok' if median <= FAILED_BUDGET_S else 'OVER'})")


def bench_rerun(tmp: Path, repeat: int, resources) -> None:
    from ballpit.config import Config
    from ballpit.log import topics
    from ballpit.log.reader import EpisodeReader
    from ballpit.record.run import eval_specs
    from ballpit.record.runner import run_episode
    from ballpit.replay.rerun import rerun_stage

    source = tmp / "recorded.mcap"
    run_episode(eval_specs("mug", 1, 0)[0], Config(), resources, source)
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
    parser.add_argument("--only", default="view,failed,rerun", help="comma-separated parts: view, failed, rerun")
    parser.add_argument("--keep", type=Path, help="keep (and reuse) the 300-episode run here")
    args = parser.parse_args()
    parts = set(args.only.split(","))
    resources = _resources()
    with tempfile.TemporaryDirectory() as tmp:
        if "view" in parts:
            bench_view(Path(tmp), args.repeat, resources)
        if "failed" in parts:
            bench_failed(Path(tmp), args.repeat, resources, args.keep)
        if "rerun" in parts:
            bench_rerun(Path(tmp), args.repeat, resources)


if __name__ == "__main__":
    main()
