"""Wall time of whole episodes, per stage, with logging off and on, in the same run.

    .venv/bin/python benchmarks/episode_speed.py [--episodes 3] [--classes mug basket bowl] [key=value ...]

Runs the same episodes (shipped weights and demos, default config unless overridden) twice,
interleaved (alternating which goes first): once without a log (`EpisodeWriter(None, ...)`) and once with
the default logging, and prints
the median wall time per stage and per episode, and the cost of logging as a ratio.
Floors (issue 6): one episode at most 15 s; logging at most 10 % on top.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

from ballpit.config import Config
from ballpit.record.run import eval_specs
from ballpit.record.runner import run_episode
from ballpit.stages.resources import Resources

STAGES = ("perception", "grasping", "kinematics", "execution")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=3, help="per class")
    parser.add_argument("--classes", nargs="+", default=["mug", "basket", "bowl"])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("overrides", nargs="*")
    args = parser.parse_args()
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
                summary = run_episode(spec, config, resources, out)
                for stage in STAGES:
                    times[mode].setdefault(stage, []).append(summary.stage_times.get(stage, float("nan")))
                times[mode].setdefault("episode", []).append(summary.wall_time_s)
                if out is not None:
                    times[mode].setdefault("log MB", []).append(out.stat().st_size / 1e6)
    print(f"{len(specs)} episodes ({', '.join(args.classes)}), medians:")
    print(f"{'':<12}{'logging off':>12}{'logging on':>12}{'ratio':>8}")
    for key in (*STAGES, "episode"):
        off, on = statistics.median(times["off"][key]), statistics.median(times["on"][key])
        print(f"{key:<12}{off:>11.2f}s{on:>11.2f}s{on / off:>8.2f}")
    print(f"{'log size':<12}{'':>12}{statistics.median(times['on']['log MB']):>10.1f}MB")
    worst = max(times["on"]["episode"])
    print(f"slowest episode with logging: {worst:.2f} s (floor 15 s); logging cost "
          f"{statistics.median(times['on']['episode']) / statistics.median(times['off']['episode']) - 1:+.1%} (floor +10 %)")


if __name__ == "__main__":
    main()
