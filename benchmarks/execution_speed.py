"""The execution loop's own cost beside PyBullet's: how much of an episode's simulation is not physics.

    .venv/bin/python benchmarks/execution_speed.py [--episodes 2] [--classes mug basket bowl] [--no-log] [key=value ...]
    python benchmarks/ab.py --baseline OLD_CHECKOUT --rounds 3 -- execution_speed.py --episodes 1   # against other code
    py-spy record -r 250 -o exec.svg -- .venv/bin/python benchmarks/execution_speed.py   # where it goes (pip install py-spy)

Runs whole episodes (shipped weights and demos, default config unless overridden, logging on
unless `--no-log`) with `pybullet.stepSimulation` wrapped in a timer, and prints per class the
execution stage's wall time, the part of it spent in stepping, and the rest: commanding the
joints, reading and logging them at every step, and the looks at 30 Hz (object poses, contacts,
the monitor). The rest per step and the rest as a fraction of the stepping are the figures to
compare: on a machine whose speed changes by the hour (README, Current figures) the fraction
moves far less than either time, since both halves run on the same core at the same moment.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

import pybullet

from ballpit.config import Config
from ballpit.record import runner
from ballpit.record.run import eval_specs
from ballpit.record.runner import run_episode
from ballpit.stages.resources import Resources

import _allocator


class _SteppingTimer:
    """Wraps `pybullet.stepSimulation` (every caller looks it up on the module) and sums its wall time."""

    def __init__(self) -> None:
        self.wall, self.calls = 0.0, 0
        self._step = pybullet.stepSimulation

    def __call__(self, *args, **kwargs):
        t0 = time.perf_counter()
        out = self._step(*args, **kwargs)
        self.wall += time.perf_counter() - t0
        self.calls += 1
        return out

    def reset(self) -> None:
        self.wall, self.calls = 0.0, 0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=2, help="per class")
    parser.add_argument("--classes", nargs="+", default=["mug", "basket", "bowl"])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-log", action="store_true", help="run without a log (`EpisodeWriter(None, ...)`)")
    parser.add_argument("--json", type=Path, help="write the figures here (benchmarks/ab.py reads them)")
    parser.add_argument("overrides", nargs="*")
    args = parser.parse_args()
    _allocator.tune()  # as the `ballpit` command does (BALLPIT_MALLOC=default: glibc's own settings)
    config = Config().override(args.overrides)
    resources = Resources.load(config)
    timer = _SteppingTimer()
    pybullet.stepSimulation = timer
    # Only the execution stage's stepping counts (the settle before it steps too).
    calls: list[tuple[float, int]] = []
    original = runner._Episode.execute

    def execute(self, plan):
        timer.reset()
        original(self, plan)
        calls.append((timer.wall, timer.calls))

    runner._Episode.execute = execute
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for cls in args.classes:
            for spec in eval_specs(cls, args.episodes, args.seed):
                out = None if args.no_log else Path(tmp) / f"{spec.episode_id}.mcap"
                calls.clear()
                summary = run_episode(spec, config, resources, out)
                if not calls:  # the episode ended before its execution
                    continue
                stepping, steps = calls[0]
                total = summary.stage_times["execution"]
                rows.append({"class": cls, "execution": total, "stepping": stepping, "rest": total - stepping,
                             "steps": steps})
    pybullet.stepSimulation, runner._Episode.execute = timer._step, original
    print(f"{len(rows)} episodes, logging {'off' if args.no_log else 'on'}; load average {os.getloadavg()[0]:.1f} "
          f"on {os.cpu_count()} cores")
    print(f"{'':<8}{'execution':>11}{'stepping':>10}{'rest':>8}{'rest/step':>11}{'rest/stepping':>15}")
    figures = {}
    for cls in [*args.classes, "all"]:
        sel = [r for r in rows if cls in ("all", r["class"])]
        if not sel:
            continue
        med = {k: statistics.median(r[k] for r in sel) for k in ("execution", "stepping", "rest")}
        per_step = statistics.median(r["rest"] / r["steps"] for r in sel)
        fraction = statistics.median(r["rest"] / r["stepping"] for r in sel)
        print(f"{cls:<8}{med['execution']:>10.3f}s{med['stepping']:>9.3f}s{med['rest']:>7.3f}s"
              f"{per_step * 1e6:>9.1f}us{fraction:>15.2f}")
        if cls == "all":
            figures = {"execution_s": med["execution"], "stepping_s": med["stepping"], "rest_s": med["rest"],
                       "rest_per_step_us": per_step * 1e6, "rest_over_stepping": fraction}
    if args.json is not None:
        args.json.write_text(json.dumps(figures))


if __name__ == "__main__":
    main()
