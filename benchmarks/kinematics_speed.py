"""Kinematics stage speed: `plan_pour` for handle grasps all round a container, and how many
needed a variant (the turned grasp, the pour axis turned across or reversed).

    .venv/bin/python benchmarks/kinematics_speed.py [--grasps 24] [--repeats 2] [--json FILE]
    python benchmarks/ab.py --baseline OLD_CHECKOUT --rounds 3 -- kinematics_speed.py      # against other code
    python -m cProfile -s cumtime benchmarks/kinematics_speed.py --grasps 8 | head -40       # where the time goes

The grasps are top-down grasps on a handle at `--grasps` bearings evenly round a container at the
pick-up place (the handle 7 cm from its axis, 10 cm up), the default `KinematicsConfig` (40 Hz),
the Panda from its ready posture: as the stage plans them in an episode, where about a third of
the plans in a Table II need a variant (session 17: 109 of 300 at seed 2045), each of which used
to cost a whole plan more. Prints the median and mean wall and CPU time per plan over the grasps
(each the best of `--repeats`), the slowest, and the variants' share.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from ballpit.log.types import Pose
from ballpit.pipeline import robot
from ballpit.pipeline.kinematics.config import KinematicsConfig
from ballpit.pipeline.kinematics.stage import plan_pour
from ballpit.pipeline.robot import PandaArm

import _allocator

PIT = np.array([0.0, 0.55, 0.0])
CONTAINER = np.array([0.5, 0.0, 0.05])


def handle_grasp(yaw: float, config: KinematicsConfig, radius: float = 0.07, height: float = 0.1) -> Pose:
    """From above, on a handle at bearing `yaw` round the container: the grasp (end-effector)
    frame whose panda_hand is 10 cm above the grasp point."""
    out = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    z = np.array([0.0, 0.0, -1.0])
    hand = np.eye(4)
    hand[:3, :3] = np.column_stack([np.cross(out, z), out, z])
    hand[:3, 3] = [*(CONTAINER[:2] + radius * out[:2]), height + 0.1]
    hand[:3, 3] -= hand[:3, :3] @ np.asarray(config.hand_offset)
    return Pose(hand[:3, 3], Rotation.from_matrix(hand[:3, :3]).as_quat())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--grasps", type=int, default=24, help="bearings round the container")
    parser.add_argument("--repeats", type=int, default=2, help="plans per grasp (the best counts)")
    parser.add_argument("--json", type=Path, help="write the figures here (benchmarks/ab.py reads them)")
    args = parser.parse_args()
    _allocator.tune()  # as the `ballpit` command does (BALLPIT_MALLOC=default: glibc's own settings)
    config, arm = KinematicsConfig(), PandaArm.load()
    ready = np.array(robot.READY)
    walls, cpus, variants = [], [], 0
    for yaw in np.linspace(-np.pi, np.pi, args.grasps, endpoint=False):
        grasp = handle_grasp(float(yaw), config)
        best_wall = best_cpu = float("inf")
        for _ in range(args.repeats):
            wall, cpu = time.perf_counter(), time.process_time()
            plan = plan_pour(grasp, ready, PIT, config, container_position=CONTAINER, arm=arm)
            best_wall, best_cpu = min(best_wall, time.perf_counter() - wall), min(best_cpu, time.process_time() - cpu)
        walls.append(best_wall)
        cpus.append(best_cpu)
        variants += any(e.kind == "pour_variant" for e in plan.events)
    figures = {"plan_median_s": statistics.median(walls), "plan_mean_s": statistics.fmean(walls),
               "plan_median_cpu_s": statistics.median(cpus), "plan_mean_cpu_s": statistics.fmean(cpus),
               "plan_max_s": max(walls)}
    print(f"{args.grasps} handle grasps round the container, {variants} planned with a variant")
    print(f"plan_pour per grasp: median {figures['plan_median_s']:.3f} s, mean {figures['plan_mean_s']:.3f} s, "
          f"slowest {figures['plan_max_s']:.3f} s wall; CPU median {figures['plan_median_cpu_s']:.3f} s, "
          f"mean {figures['plan_mean_cpu_s']:.3f} s")
    if args.json is not None:
        args.json.write_text(json.dumps(figures))


if __name__ == "__main__":
    main()
