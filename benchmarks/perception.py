"""Perception benchmark: mask IoU, cloud precision and coverage, and time, per container class.

    .venv/bin/python benchmarks/perception.py [--instances 30] [--backend geometric] [--num-balls 1]
                                              [--width 640 --height 480] [--classes mug basket bowl]

For each evaluation class, instances 0..N-1 of the held-out `eval` split are placed in the world
(`ballpit.record.world`, random yaw and balls from the scene seed, settled) and seen by the
configured cameras (`ballpit.record.cameras`). The stage runs on the frames; the ground truth
(the container's body id and its mesh in its true pose) is used only to score it. Prints one row
per class and exits 1 if a class misses issue 4's floors (mean IoU 0.90, precision 0.98, 0.5 s).
"""

from __future__ import annotations

import argparse
import statistics
import sys

import numpy as np
import trimesh

from ballpit.datasets.containers import EVAL_CLASSES
from ballpit.datasets.splits import split_container
from ballpit.pipeline.perception import quality
from ballpit.pipeline.perception.config import PerceptionConfig
from ballpit.pipeline.perception.stage import perceive
from ballpit.record.cameras import capture
from ballpit.record.config import CamerasConfig, WorldConfig
from ballpit.record.world import World

import _allocator

FLOORS = {"iou": 0.90, "precision": 0.98, "time_s": 0.5}
SURFACE_SPACING = 0.001  # truth samples 1 mm apart: the nearest-sample error stays far below 5 mm


def true_surface(world: World) -> np.ndarray:
    """Points sampled on the rendered mesh of the container, in its settled world pose."""
    mesh: trimesh.Trimesh = world.container.visual_mesh().copy()
    mesh.apply_transform(world.container_pose().matrix())
    count = int(mesh.area / SURFACE_SPACING**2)
    return trimesh.sample.sample_surface(mesh, count, seed=0)[0]


def run_instance(object_class: str, index: int, config: PerceptionConfig, cameras: CamerasConfig, num_balls: int) -> dict[str, float]:
    world_config = WorldConfig(object_class=object_class, num_balls=num_balls)
    with World.build(world_config, split_container("eval", object_class, index, world_config.object_sizes), seed=index) as world:
        world.settle()
        frames = capture(world, cameras)
        target, surface = world.container_body, true_surface(world)
    result = perceive(frames, config.prompt(object_class), config, seed=index, target_body_id=target)
    if not result.ok:
        return {"ok": 0.0, "iou": 0.0, "precision": 0.0, "coverage": 0.0, "time_s": result.wall_time_s}
    ious = quality.mask_ious(result.masks, frames, target)
    return {
        "ok": 1.0,
        "iou": float(np.nanmean(list(ious.values()))),
        "precision": quality.cloud_precision(result.cloud.xyz, surface),
        "coverage": quality.cloud_coverage(result.cloud.xyz, quality.visible_surface(frames, target)),
        "time_s": result.wall_time_s,
    }


def summarise(object_class: str, rows: list[dict[str, float]]) -> tuple[str, bool]:
    mean = {key: statistics.fmean(r[key] for r in rows) for key in rows[0]}
    worst_iou = min(r["iou"] for r in rows)
    slowest = max(r["time_s"] for r in rows)
    passed = mean["iou"] >= FLOORS["iou"] and mean["precision"] >= FLOORS["precision"] and slowest <= FLOORS["time_s"]
    line = (
        f"{object_class:8s} {len(rows):4d} {int(sum(r['ok'] for r in rows)):4d} {mean['iou']:9.3f} {worst_iou:8.3f} "
        f"{mean['precision']:10.4f} {mean['coverage']:9.3f} {mean['time_s']:8.3f} {slowest:8.3f}  {'pass' if passed else 'FAIL'}"
    )
    return line, passed


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--instances", type=int, default=30)
    parser.add_argument("--backend", choices=["geometric", "oracle"], default="geometric")
    parser.add_argument("--num-balls", type=int, default=WorldConfig().num_balls)
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--classes", nargs="+", default=list(EVAL_CLASSES))
    args = parser.parse_args(argv)
    _allocator.tune()  # as the `ballpit` command does (BALLPIT_MALLOC=default: glibc's own settings)
    config = PerceptionConfig(backend=args.backend)
    cameras = CamerasConfig(cameras=tuple(c.model_copy(update={"width": args.width, "height": args.height}) for c in CamerasConfig().cameras))
    print(f"backend {args.backend}, {len(cameras.cameras)} cameras at {args.width}x{args.height}, "
          f"{args.num_balls} ball(s), eval instances 0..{args.instances - 1}")
    print(f"{'class':8s} {'n':>4s} {'ok':>4s} {'mean IoU':>9s} {'min IoU':>8s} {'precision':>10s} {'coverage':>9s} {'mean s':>8s} {'max s':>8s}")
    passed = True
    for object_class in args.classes:
        rows = [run_instance(object_class, i, config, cameras, args.num_balls) for i in range(args.instances)]
        line, ok = summarise(object_class, rows)
        print(line, flush=True)
        passed &= ok
    return 0 if passed else 1


if __name__ == "__main__":
    sys.exit(main())
