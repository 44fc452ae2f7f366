"""A stage's time on a recorded run's own inputs, re-timed alone in one process.

    .venv/bin/python benchmarks/stage_speed.py runs/t2-2052                      # grasping, 20 per class
    .venv/bin/python benchmarks/stage_speed.py runs/t2-2052 --stage kinematics --per-class 10
    .venv/bin/python benchmarks/stage_speed.py runs/held --stage held           # a run with held.enabled=true
    .venv/bin/python benchmarks/stage_speed.py runs/t2-2052 --per-class 5 grasping.iterations=75   # a setting
    .venv/bin/python benchmarks/stage_speed.py runs/t2-2052 --against grasping.iterations=75      # both, interleaved
    python benchmarks/ab.py --baseline OLD_CHECKOUT -- stage_speed.py runs/t2-2052 --per-class 5   # other code
    python -m cProfile -s tottime benchmarks/stage_speed.py runs/t2-2052 --per-class 3 | head -40    # where it goes

A Table II run records every stage's wall time (`/stage/NAME`, the `time_*_s` columns of its
index), but with two workers on two cores that figure is as much the machine's as the stage's:
at seed 2052 (session 19) the grasp stage's recorded median was 2.06 s over the first 20 mugs,
which ran first, and 1.07 s over the first 20 baskets, while re-timed here, alone, they took
1.04 and 1.09 s (all 60 of the three classes: 1.04 s against 1.60 s recorded, every chosen pose
the recorded one). This
script takes the first `--per-class` episodes of each class from RUN's index, gathers the stage's
inputs from each log as `ballpit replay rerun STAGE` does (the recorded cloud, grasp or scalars,
the run's config from the log, `key=value` overrides on top), calls the stage once to warm up,
then times it `--repeats` times per episode (the best counts) and prints, per class and over all,
the median and 90th percentile of wall and CPU time, beside the times the run recorded for the
same episodes. Without overrides it also checks that each result is the recorded one (for the
grasp: the same chosen pose, bit for bit), so the figure is of the same computation. With
`--against KEY=VALUE ...` each episode is also timed with those overrides on top, the two sides
interleaved (which goes first alternates), and the summary adds the median per-episode ratio and,
for the grasp, how far the chosen pose moved: a setting's speed and how much it changes, on real
inputs, before any what-if says what it does to the outcomes.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.spatial.transform import Rotation

from ballpit.errors import UserError
from ballpit.log import topics
from ballpit.log import types as t
from ballpit.log.reader import EpisodeReader
from ballpit.replay.rerun import episode_config
from ballpit.stages.call import recorded_world_inputs
from ballpit.stages.resources import Resources
from ballpit.stages.table import stage_for

import _allocator

TIMED = ("perception", "grasping", "kinematics", "held", "repour")  # the last two: runs with `held.enabled`


def choose(run: Path, per_class: int, stage: str = "grasping") -> pd.DataFrame:
    """The first `per_class` episodes of each class in the run's index (by episode id) that ran
    `stage` (the second look's stages run only where it was on, and `repour` only where the look
    was trusted)."""
    index = run / "index.parquet"
    if not index.is_file():
        raise UserError(f"{run}: no index.parquet: give a run directory (`ballpit evaluate --out`)")
    table = pd.read_parquet(index).sort_values("episode_id")
    if stage in ("held", "repour"):
        ran = [EpisodeReader(run / rel).last(topics.stage(stage)) is not None for rel in table.path]
        table = table[ran]
        if table.empty:
            raise UserError(f"{run}: no episode ran the {stage} stage (recorded with held.enabled=true?)")
    return table.groupby("object_class", sort=True).head(per_class)


def same_result(stage: str, log: EpisodeReader, output) -> bool | None:
    """Whether a re-run's result is the recorded one (None: not checked for this stage)."""
    if stage == "grasping":
        recorded = log.last(topics.GRASP_POSE)
        return recorded is not None and recorded == output.grasp_pose
    if stage == "held":
        recorded = log.last(topics.HELD_MOTION)
        return recorded is not None and recorded == t.Pose.from_matrix(output.motion)
    return None


def pose_change(a, b) -> tuple[float, float]:
    """Between two grasp results: how far the chosen pose moved (mm) and turned (deg)."""
    ma, mb = a.grasp_pose.matrix(), b.grasp_pose.matrix()
    turn = Rotation.from_matrix(ma[:3, :3].T @ mb[:3, :3]).magnitude()
    return float(np.linalg.norm(ma[:3, 3] - mb[:3, 3]) * 1000), float(np.degrees(turn))


def prepare(log: EpisodeReader, stage_name: str, overrides: list[str], resources: dict):
    """The stage's call on the log's recorded inputs under `overrides`, ready to time."""
    config = episode_config(log, overrides)
    stage = stage_for(stage_name, config)
    # Loaded once per weights, demos and models, as a run's worker does (an episode's config
    # differs from the next one's in its world: the container drawn)
    key = (config.perception.model_dump_json(), config.grasping.model_dump_json())
    if key not in resources:
        resources[key] = Resources(config)
    res = resources[key]
    gathered = stage.gather(log, res, config)
    scalars = {**gathered.scalars}
    if stage.world_inputs:
        record = log.last(topics.stage(stage_name))
        if record is None:
            raise UserError(f"{log.path}: no {stage_name} record, so none of its simulator inputs")
        scalars |= recorded_world_inputs(record, stage, log.path)
    section = getattr(config, stage.section)
    return lambda: stage.function(**gathered.data, **scalars, config=section, **stage.extra(res))


def timed(call, repeats: int) -> tuple[float, float, object]:
    """The best wall and CPU time of `repeats` calls, and the last result."""
    walls, cpus, output = [], [], None
    for _ in range(repeats):
        wall, cpu = time.perf_counter(), time.process_time()
        output = call()
        walls.append(time.perf_counter() - wall)
        cpus.append(time.process_time() - cpu)
    return min(walls), min(cpus), output


def time_episode(path: Path, stage_name: str, overrides: list[str], against: list[str] | None, repeats: int,
                 resources: dict, order: int) -> dict:
    log = EpisodeReader(path)
    record = log.last(topics.stage(stage_name))
    row = {"episode_id": log.card.episode_id, "object_class": log.card.object_class,
           "recorded_s": record.wall_time_s if record is not None else float("nan")}
    sides = {"": prepare(log, stage_name, overrides, resources)}
    if against is not None:
        sides["b_"] = prepare(log, stage_name, [*overrides, *against], resources)
    outputs = {}
    for prefix in sorted(sides, reverse=bool(order % 2)):  # which side goes first alternates
        row[prefix + "wall_s"], row[prefix + "cpu_s"], outputs[prefix] = timed(sides[prefix], repeats)
    row["same"] = None if overrides else same_result(stage_name, log, outputs[""])
    if against is not None and stage_name == "grasping":
        row["moved_mm"], row["turned_deg"] = pose_change(outputs[""], outputs["b_"])
    return row


def summary(rows: pd.DataFrame, label: str) -> str:
    q = rows[["wall_s", "cpu_s", "recorded_s"]]
    med, p90 = q.median(), q.quantile(0.9)
    line = (f"{label:8s} n={len(rows):3d}  wall median {med.wall_s:6.3f} s (p90 {p90.wall_s:6.3f})  "
            f"CPU median {med.cpu_s:6.3f} s  | recorded in the run: median {med.recorded_s:6.3f} s (p90 {p90.recorded_s:6.3f})")
    if "b_wall_s" in rows:
        ratio = (rows.b_wall_s / rows.wall_s).median()
        line += f"\n{'':8s} against: wall median {rows.b_wall_s.median():6.3f} s, {ratio:.2f}x (median per-episode ratio)"
        if "moved_mm" in rows:
            line += (f"; chosen pose unchanged in {int(((rows.moved_mm == 0) & (rows.turned_deg == 0)).sum())} of {len(rows)}, "
                     f"moved median {rows.moved_mm.median():.1f} mm (max {rows.moved_mm.max():.1f}), "
                     f"turned median {rows.turned_deg.median():.1f} deg")
    return line


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run", type=Path, help="a run directory with index.parquet and episodes/")
    parser.add_argument("overrides", nargs="*", help="key=value config overrides on top of each log's config")
    parser.add_argument("--stage", default="grasping", choices=TIMED)
    parser.add_argument("--per-class", type=int, default=20)
    parser.add_argument("--repeats", type=int, default=1, help="timed calls per episode (the best counts)")
    parser.add_argument("--against", metavar="KEY=VALUE", nargs="+",
                        help="also time the stage with these overrides on top, interleaved episode by episode")
    parser.add_argument("--json", type=Path, help="write the figures here (for benchmarks/ab.py)")
    args = parser.parse_intermixed_args(argv)
    _allocator.tune()  # as the `ballpit` command does (BALLPIT_MALLOC=default: glibc's own settings)
    if args.per_class < 1 or args.repeats < 1:
        parser.error("--per-class and --repeats: at least 1")
    try:
        chosen = choose(args.run, args.per_class, args.stage)
        resources: dict = {}
        first = args.run / chosen.path.iloc[0]
        time_episode(first, args.stage, args.overrides, args.against, 1, resources, 0)  # warm-up: torch, caches
        rows = []
        for k, rel in enumerate(chosen.path):
            rows.append(time_episode(args.run / rel, args.stage, args.overrides, args.against, args.repeats,
                                     resources, k))
            print(f"  {rows[-1]['episode_id']}: {rows[-1]['wall_s']:.3f} s (recorded {rows[-1]['recorded_s']:.3f} s)",
                  file=sys.stderr)
    except UserError as err:
        print(f"stage_speed: error: {err}", file=sys.stderr)
        return 2
    except OSError as err:
        print(f"stage_speed: error: {err.filename or ''}: {err.strerror or err}", file=sys.stderr)
        return 2
    table = pd.DataFrame(rows)
    print(f"{args.stage} stage on {args.run}'s recorded inputs, alone in one process, best of {args.repeats} per "
          f"episode{' with ' + ' '.join(args.overrides) if args.overrides else ''}"
          f"{'; against ' + ' '.join(args.against) if args.against else ''}:")
    for name, group in table.groupby("object_class"):
        print(summary(group, str(name)))
    print(summary(table, "all"))
    checked = table.same.dropna()
    if len(checked):
        print(f"same result as recorded: {int(checked.sum())} of {len(checked)}")
    if args.json:
        figures = {f"{args.stage}_median_s": float(table.wall_s.median()),
                   f"{args.stage}_cpu_median_s": float(table.cpu_s.median()),
                   "recorded_median_s": float(table.recorded_s.median())}
        if args.against:
            figures["against_median_s"] = float(table.b_wall_s.median())
        args.json.write_text(json.dumps(figures))
    return 0


if __name__ == "__main__":
    sys.exit(main())
