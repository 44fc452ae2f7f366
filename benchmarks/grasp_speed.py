"""Grasp prediction speed: the plain reference method against the project's stage, one process.

    python benchmarks/grasp_speed.py              # reference once, stage median of --repeats
    python benchmarks/grasp_speed.py --sweep      # candidate optimiser settings, several scenes
    python benchmarks/ab.py --baseline OLD_CHECKOUT -- grasp_speed.py --no-reference --repeats 8
    python -m cProfile -s tottime benchmarks/grasp_speed.py --no-reference --repeats 5 | head -40   # where the time goes

Reference: candidates one after another (`optimize.minimise_reference`, torch.optim.Adam),
1000 random query points in the paper's box, 20 initialisations x 500 iterations. Stage:
`predict_grasp` at the default `GraspingConfig`, given the demos' target descriptors, which a
run computes once (`demo_targets`, timed on its own: the first episode of a worker pays it). Both run on one torch
thread (the stage's default) with the same occupancy network: the shipped weights (`--weights`).
For accuracy the sweep scores every setting's chosen pose by the *reference* energy (1000
points) and by its distance to the true handle grasp, so settings are compared on the same
footing; `benchmarks/grasp_accuracy.py` measures accuracy in the world.

Scenes are procedural mugs (`training.synthetic.mug`) in random yaw, seen from one random side
above; demos are 10 other mugs grasped at the handle.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from ballpit.log.types import PointCloud
from ballpit.pipeline.grasping.config import GraspingConfig
from ballpit.pipeline.grasping.model import LNDF, load_model
from ballpit.pipeline.grasping.optimize import (
    descriptor_energy,
    initial_poses,
    minimise_reference,
    pose_descriptors,
    torch_threads,
)
from ballpit.pipeline.grasping.query_points import box_query_points, query_points_from_config
from ballpit.pipeline.grasping.stage import GraspDemo, demo_targets, predict_grasp
from ballpit.stages.resources import DEFAULT_WEIGHTS
from ballpit.training.synthetic import mug, partial_cloud, surface_points

import _allocator

PAPER = GraspingConfig(num_inits=20, iterations=500, num_query_points=1000, query_shape="box", prune_at=())
SWEEP = {
    "paper 20x500, 1000 pts (batched)": PAPER,
    "20x500, 300 grid pts": PAPER.model_copy(update={"num_query_points": 300, "query_shape": "grid"}),
    "20x200, 150 grid pts": PAPER.model_copy(update={"iterations": 200, "num_query_points": 150, "query_shape": "grid"}),
    "32x300 halving@40,80,160, 150 grid": PAPER.model_copy(
        update={"num_inits": 32, "iterations": 300, "num_query_points": 150, "query_shape": "grid", "prune_at": (40, 80, 160)}
    ),
    # Halved (session 21): 0.54x the time, not adopted (README: over Table II seeds 2055 and 2056 it broke 4, fixed 2).
    "40x50 halving@5,12,25, 150 grid": GraspingConfig(iterations=50, prune_at=(5, 12, 25)),
    "default: 40x100 halving@10,25,50, 150 grid": GraspingConfig(),
}


def mug_scene(rng: np.random.Generator, yaw: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """A partial cloud of a random mug at (0.5, 0, 0) in random yaw, and its handle grasp
    `world_from_grasp` (fingertips on the outer handle bar, approaching the cup, closing across
    the bar's thickness)."""
    radius, height, wall, handle = rng.uniform(0.035, 0.05), rng.uniform(0.08, 0.11), 0.006, rng.uniform(0.02, 0.03)
    surface, normals = surface_points(mug(radius, height, wall, handle), 6000, rng)
    view = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), -1.0])
    cloud = partial_cloud(surface, normals, view / np.linalg.norm(view))
    yaw = rng.uniform(-np.pi, np.pi) if yaw is None else yaw
    c, s = np.cos(yaw), np.sin(yaw)
    turn = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    grasp = np.eye(4)
    grasp[:3, :3] = turn @ np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
    grasp[:3, 3] = turn @ np.array([radius + handle, 0.0, height / 2]) + [0.5, 0.0, 0.0]
    return (cloud @ turn.T + [0.5, 0.0, 0.0]).astype(np.float32), grasp


def demo_set(seed: int = 100, count: int = 10) -> list[GraspDemo]:
    rng = np.random.default_rng(seed)
    return [GraspDemo(*mug_scene(rng)) for _ in range(count)]


def reference_grasp(model: LNDF, cloud: np.ndarray, demos: list[GraspDemo], seed: int) -> tuple[float, np.ndarray]:
    """The plain method at the paper's setting -> (seconds, chosen world_from_grasp)."""
    q = torch.from_numpy(box_query_points(1000, PAPER.query_box_min, PAPER.query_box_max, seed=0))
    start = time.perf_counter()
    model.requires_grad_(False)
    target = torch.from_numpy(demo_targets(model, demos, q.numpy(), PAPER))
    points = torch.from_numpy(cloud)
    with torch.no_grad():
        grid = model.encode(points[None])
    r0, t0 = initial_poses(PAPER.num_inits, points, torch.Generator().manual_seed(seed))
    trace = minimise_reference(descriptor_energy(model, grid, q, target, "l1"), r0, t0, PAPER.iterations, PAPER.learning_rate)
    elapsed = time.perf_counter() - start
    pose = np.eye(4)
    w = trace.winner
    pose[:3, :3] = trace.rotations[w].double().numpy()
    pose[:3, 3] = trace.translations[w].double().numpy()
    return elapsed, pose


def rerank_extra(model: LNDF, config: GraspingConfig) -> dict:
    """`predict_grasp`'s re-rank inputs when the config asks for the re-rank (a package without
    it, timed by `benchmarks/ab.py`, needs none); once per run, like the demo targets."""
    if not getattr(getattr(config, "rerank", None), "enabled", False):
        return {}
    from ballpit.pipeline.grasping.stage import rerank_inputs

    key = (id(model), config.model_dump_json())
    if key not in _RERANK:
        _RERANK[key] = rerank_inputs(model, demo_set(), config)
    return _RERANK[key]


_RERANK: dict = {}


def stage_grasp(model: LNDF, cloud: np.ndarray, targets: np.ndarray, config: GraspingConfig, seed: int) -> tuple[float, np.ndarray]:
    query_points = query_points_from_config(config)
    extra = rerank_extra(model, config)
    start = time.perf_counter()
    result = predict_grasp(PointCloud(cloud), targets, query_points, model, config, seed, **extra)
    return time.perf_counter() - start, result.grasp_pose.matrix()


def timed_targets(model: LNDF, demos: list[GraspDemo], config: GraspingConfig) -> tuple[float, np.ndarray]:
    start = time.perf_counter()
    targets = demo_targets(model, demos, query_points_from_config(config), config)
    return time.perf_counter() - start, targets


def reference_energy(model: LNDF, cloud: np.ndarray, demos: list[GraspDemo], pose: np.ndarray) -> float:
    """The paper's energy (1000 random points) of a world_from_grasp pose: the common yardstick."""
    q = torch.from_numpy(box_query_points(1000, PAPER.query_box_min, PAPER.query_box_max, seed=12345))
    target = torch.from_numpy(demo_targets(model, demos, q.numpy(), PAPER))
    with torch.no_grad():
        grid = model.encode(torch.from_numpy(cloud)[None])
        r = torch.from_numpy(pose[:3, :3]).float()
        t = torch.from_numpy(pose[:3, 3]).float()
        d = pose_descriptors(model, grid, q, r[None], t[None])[0]
    return float((d - target).abs().mean())


def handle_error(pose: np.ndarray, truth: np.ndarray) -> float:
    """Distance (m) between the fingertip centres (grasp-frame origins) of a grasp and of the
    true handle grasp."""
    return float(np.linalg.norm(pose[:3, 3] - truth[:3, 3]))


def compare(model: LNDF, repeats: int, seed: int, reference: bool = True, json_path: Path | None = None) -> None:
    demos = demo_set()
    cloud, truth = mug_scene(np.random.default_rng(seed))
    ref_time, ref_pose = reference_grasp(model, cloud, demos, seed) if reference else (math.nan, None)
    # A run computes the demos' target descriptors once (`GraspResources.targets`) and every
    # episode's stage call reuses them.
    targets_time, targets = timed_targets(model, demos, GraspingConfig())
    stage_grasp(model, cloud, targets, GraspingConfig(), seed)  # the first call warms up torch
    runs, cpu = [], []
    for i in range(max(1, repeats)):
        # Every call on another scene: a stage's time depends on the cloud.
        scene, _ = mug_scene(np.random.default_rng(seed + 1000 + i)) if i else (cloud, truth)
        start = time.process_time()
        runs.append(stage_grasp(model, scene, targets, GraspingConfig(), seed + i))
        cpu.append(time.process_time() - start)
    fast_time, fast_cpu = statistics.median(t for t, _ in runs), statistics.median(cpu)
    fast_pose = runs[0][1]
    if reference:
        print(f"reference (one by one, 20 x 500, 1000 pts): {ref_time:8.2f} s")
    print(f"demo targets, once per run (10 encodings):   {targets_time:8.3f} s")
    print(f"stage default (median of {len(runs)} calls):        {fast_time:8.3f} s wall, {fast_cpu:.3f} s CPU "
          f"(aim 0.4 s: {fast_time / 0.4:.2f}x)")
    if reference:
        print(f"ratio:                                       {ref_time / fast_time:8.1f} x")
    for name, pose in (("reference", ref_pose), ("stage", fast_pose)):
        if pose is not None:
            print(f"{name:9s}: reference energy {reference_energy(model, cloud, demos, pose):.4f}, "
                  f"handle error {handle_error(pose, truth) * 1000:.1f} mm")
    if json_path is not None:
        json_path.write_text(json.dumps({"stage_s": fast_time, "stage_cpu_s": fast_cpu, "demo_targets_s": targets_time,
                                         "reference_s": ref_time}))


def sweep(model: LNDF, scenes: int, seed: int) -> None:
    demos = demo_set()
    rng = np.random.default_rng(seed)
    clouds = [mug_scene(rng) for _ in range(scenes)]
    print(f"{'setting':40s} {'median s':>9s} {'ref energy':>11s} {'handle err mm':>14s}", flush=True)
    for name, config in SWEEP.items():
        times, energies, errors = [], [], []
        _, targets = timed_targets(model, demos, config)
        for i, (cloud, truth) in enumerate(clouds):
            elapsed, pose = stage_grasp(model, cloud, targets, config, seed + i)
            times.append(elapsed)
            energies.append(reference_energy(model, cloud, demos, pose))
            errors.append(handle_error(pose, truth) * 1000)
        print(f"{name:40s} {statistics.median(times):9.3f} {np.mean(energies):11.5f} {np.median(errors):14.1f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--sweep", action="store_true", help="compare optimiser settings instead")
    parser.add_argument("--scenes", type=int, default=4)
    parser.add_argument("--weights", type=Path, default=DEFAULT_WEIGHTS)
    parser.add_argument("--no-reference", action="store_true", help="skip the paper's method (38 s)")
    parser.add_argument("--json", type=Path, help="write the figures here (benchmarks/ab.py reads them)")
    args = parser.parse_args()
    _allocator.tune()  # as the `ballpit` command does (BALLPIT_MALLOC=default: glibc's own settings)
    model, _ = load_model(args.weights)
    with torch_threads(1):
        if args.sweep:
            sweep(model, args.scenes, args.seed)
        else:
            compare(model, args.repeats, args.seed, not args.no_reference, args.json)


if __name__ == "__main__":
    main()
