"""Wall time of whole episodes, per stage, with logging off and on, in the same run.

    .venv/bin/python benchmarks/episode_speed.py [--episodes 3] [--classes mug basket bowl] [key=value ...]
    python benchmarks/ab.py --baseline OLD_CHECKOUT -- episode_speed.py --episodes 1      # against other code
    python -m cProfile -s tottime benchmarks/episode_speed.py --episodes 1 | head -50     # where the time goes

Runs the same episodes (shipped weights and demos, default config unless overridden) twice,
interleaved (alternating which goes first): once without a log (`EpisodeWriter(None, ...)`) and once with
the default logging, and prints
the median wall time per stage and per episode, and the cost of logging as a ratio.
Aims (issue 18): one episode at most 2.5 s; logging at most 3 % on top. CPU time per episode
(`cpu`) is printed too: on a machine other jobs share it is steadier than wall time.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

from ballpit.config import Config
from ballpit.record.run import eval_specs
from ballpit.record.runner import run_episode
from ballpit.stages.resources import Resources

import _allocator

STAGES = ("perception", "grasping", "kinematics", "execution")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=3, help="per class")
    parser.add_argument("--classes", nargs="+", default=["mug", "basket", "bowl"])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path, help="write the figures here (benchmarks/ab.py reads them)")
    parser.add_argument("overrides", nargs="*")
    args = parser.parse_args()
    _allocator.tune()  # as the `ballpit` command does (BALLPIT_MALLOC=default: glibc's own settings)
    config = Config().override(args.overrides)
    t0 = time.perf_counter()
    resources = Resources.load(config)
    print(f"resources loaded in {time.perf_counter() - t0:.2f} s (once per process)")
    specs = [s for cls in args.classes for s in eval_specs(cls, args.episodes, args.seed)]
    times: dict[str, dict[str, list[float]]] = {"off": {}, "on": {}}
    with tempfile.TemporaryDirectory() as tmp:
        for k, spec in enumerate(specs):
            # alternate which mode goes first, so that neither always runs on a warmer machine
            for mode in (("off", "on") if k % 2 == 0 else ("on", "off")):
                out = Path(tmp) / f"{spec.episode_id}.mcap" if mode == "on" else None
                cpu = time.process_time()
                summary = run_episode(spec, config, resources, out)
                times[mode].setdefault("cpu", []).append(time.process_time() - cpu)
                for stage in STAGES:
                    times[mode].setdefault(stage, []).append(summary.stage_times.get(stage, float("nan")))
                times[mode].setdefault("episode", []).append(summary.wall_time_s)
                if out is not None:
                    times[mode].setdefault("log MB", []).append(out.stat().st_size / 1e6)
    print(f"{len(specs)} episodes ({', '.join(args.classes)}), medians:")
    print(f"{'':<12}{'logging off':>12}{'logging on':>12}{'ratio':>8}")
    figures = {}
    for key in (*STAGES, "episode", "cpu"):
        off, on = statistics.median(times["off"][key]), statistics.median(times["on"][key])
        print(f"{key:<12}{off:>11.2f}s{on:>11.2f}s{on / off:>8.2f}")
        figures[f"{key}_off_s"], figures[f"{key}_on_s"] = off, on
    print(f"{'log size':<12}{'':>12}{statistics.median(times['on']['log MB']):>10.1f}MB")
    worst = max(times["on"]["episode"])
    cost = statistics.median(times["on"]["episode"]) / statistics.median(times["off"]["episode"]) - 1
    print(f"slowest episode with logging: {worst:.2f} s (aim 2.5 s); logging cost {cost:+.1%} (aim +3 %); "
          f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    if args.json is not None:
        figures.update({"slowest_on_s": worst, "logging_cost": cost, "log_mb": statistics.median(times["on"]["log MB"])})
        args.json.write_text(json.dumps(figures))


if __name__ == "__main__":
    main()
