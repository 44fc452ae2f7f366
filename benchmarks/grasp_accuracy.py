"""Grasp accuracy of the L-NDF stage with the shipped mug-handle demos, per class, on held-out
instances (eval split; `--split train` for tuning) in random yaw.

    python benchmarks/grasp_accuracy.py                       # 20 instances of mug, basket, bowl
    python benchmarks/grasp_accuracy.py --per-class 5 --classes mug --json out.json

Each instance's scene is drawn from its seed as an episode's is (random yaw, no balls unless
`--balls`); after the world settles, the three cameras fire and the grasp stage runs twice:

- on the *oracle* cloud: the camera points under the ground-truth mask (as the demos were made),
  so grasp errors are not confused with perception errors;
- on the *perception* cloud: `perceive` with the default (geometric) backend.

Each predicted grasp frame is scored two ways:

- physically, as L-NDF scored its grasps: in a freshly built (identical) world, the arm is
  teleported so that panda_hand = grasp @ T(hand_offset) with the gripper open; a pose the arm
  cannot reach or one that starts the robot more than `PENETRATION_TOL` inside the container or the
  floor fails; otherwise the gripper closes, the hand lifts by the demonstrator's lift height and
  holds, and the grasp succeeds if both fingers still touch the container and it rose by at least
  the demonstrator's `min_lift_fraction` of the lift;
- geometrically: the distance between the grasp origin and the nearest ground-truth handle
  frame's, and the rotation angle to the closest of that frame's symmetric equivalents.

The stage time is measured around every `predict_grasp` call (the demos' target descriptors are
computed once, as in a run).
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pybullet as p
from scipy.spatial.transform import Rotation

from ballpit.config import Config
from ballpit.datasets.containers import SIZES, Container
from ballpit.datasets.demos import DemoSet
from ballpit.datasets.splits import split_container
from ballpit.log.types import PointCloud
from ballpit.pipeline.grasping.model import load_model
from ballpit.pipeline.grasping.query_points import query_points_from_config
from ballpit.pipeline.grasping.stage import demo_targets, predict_grasp, rerank_inputs
from ballpit.pipeline.kinematics.ik import IKOptions, solve_ik_restarts
from ballpit.pipeline.perception.stage import perceive
from ballpit.pipeline.robot import FINGER_LINKS, HAND_LINK, PandaArm
from ballpit.record.demonstrator import move_hand, observe
from ballpit.record.world import World
from ballpit.stages.resources import DEFAULT_WEIGHTS, demos_path, grasp_demos

import _allocator

CLASSES = ("mug", "basket", "bowl")
CLOUDS = ("oracle", "perception")
# Allowed overlap (m) of the placed robot with the container or floor: PyBullet's contact margin
# and the fingers' collision meshes leave a millimetre or so on a clean placement.
PENETRATION_TOL = 0.002
# The arm counts as at the grasp if its hand is this close (m, rad) to the commanded pose.
REACH_TOL = (0.005, np.deg2rad(3.0))
IK_RESTARTS = 32


@dataclass
class Trial:
    object_class: str
    index: int
    cloud: str  # "oracle" | "perception"
    success: bool
    reason: str
    distance_mm: float
    angle_deg: float
    stage_s: float


def translation(offset) -> np.ndarray:
    m = np.eye(4)
    m[:3, 3] = offset
    return m


def geometric_error(grasp: np.ndarray, container: Container, world_from_object: np.ndarray) -> tuple[float, float]:
    """(m, rad) to the nearest ground-truth handle frame, the angle up to its symmetries."""
    best = (np.inf, np.inf)
    for frame in container.grasps["handle"]:
        equivalents = world_from_object @ frame.equivalents()
        distance = float(np.linalg.norm(equivalents[0, :3, 3] - grasp[:3, 3]))
        angle = min(Rotation.from_matrix(e[:3, :3].T @ grasp[:3, :3]).magnitude() for e in equivalents)
        best = min(best, (distance, float(angle)))
    return best


def place_arm(world: World, arm: PandaArm, hand: np.ndarray, home: np.ndarray) -> bool:
    """Teleport the arm so that panda_hand is at `hand` (4x4); False if IK cannot get there.

    The kinematics stage's solver, from home with random restarts: PyBullet's IK, started far
    from the goal, often stops short.
    """
    result = solve_ik_restarts(arm, hand, home, home, IKOptions(), IK_RESTARTS, rng_seed=0)
    world.reset_arm(result.joints[0])
    reached = world.hand_pose().matrix()
    position_error = np.linalg.norm(reached[:3, 3] - hand[:3, 3])
    angle_error = Rotation.from_matrix(reached[:3, :3].T @ hand[:3, :3]).magnitude()
    return position_error < REACH_TOL[0] and angle_error < REACH_TOL[1]


def penetration(world: World) -> float:
    """Deepest overlap (m, >= 0) of the robot with the container, or of the hand and fingers
    with the floor (the arm's base stands on it)."""
    c = world.client
    gripper = [i for i, name in world.link_names.items() if name in (HAND_LINK, *FINGER_LINKS)]
    points = list(p.getClosestPoints(world.robot, world.container_body, 0.0, physicsClientId=c))
    for link in gripper:
        points += p.getClosestPoints(world.robot, world.floor, 0.0, linkIndexA=link, physicsClientId=c)
    return max([0.0] + [-float(cp[8]) for cp in points])


def lift_test(config: Config, arm: PandaArm, container: Container, seed: int, grasp: np.ndarray) -> tuple[bool, str]:
    """Place the open gripper at `grasp` (world_from_grasp) in a fresh world, close, lift, hold."""
    demo = config.demo  # the demonstrator's close, lift and hold: the demos' own test
    hz = config.world.time_step_hz
    with World.build(config.world, container, seed) as world:
        world.settle()
        home = np.asarray(config.world.robot_home, dtype=np.float64)
        if not place_arm(world, arm, grasp @ translation(config.kinematics.hand_offset), home):
            return False, "unreachable"
        depth = penetration(world)
        if depth > PENETRATION_TOL:
            return False, f"starts {depth * 1000:.0f} mm inside"
        start_z = world.container_pose().position[2]
        world.close_gripper()
        world.step(round(demo.close_s * hz))
        lifted = world.hand_pose().matrix()
        lifted[2, 3] += demo.lift_height
        move_hand(world, lifted, demo.lift_s)
        world.step(round(demo.hold_s * hz))
        rise = world.container_pose().position[2] - start_z
        if not world.fingers_touching():
            return False, "dropped"
        if rise < demo.min_lift_fraction * demo.lift_height:
            return False, f"rose only {rise * 1000:.0f} mm"
        return True, "held"


def scene_clouds(config: Config, container: Container, seed: int) -> tuple[np.ndarray, dict[str, PointCloud | None]]:
    """The settled container pose (world_from_object) and its clouds by kind (None: perception
    failed)."""
    with World.build(config.world, container, seed) as world:
        world.settle()
        world_from_object = world.container_pose().matrix()
        frames, oracle = observe(world, config.cameras, config.perception.num_points, seed)
        prompt = config.perception.prompts.get(container.object_class, container.object_class)
        perceived = perceive(frames, prompt, config.perception, seed, target_body_id=world.container_body)
    return world_from_object, {"oracle": oracle, "perception": perceived.sample if perceived.ok else None}


def run_instance(
    config: Config, resources: dict, split: str, object_class: str, index: int, stage_seed: int, kinds: list[str]
) -> list[Trial]:
    container = split_container(split, object_class, index, config.world.object_sizes)
    seed = container.seed  # the scene (yaw) of an instance is drawn from its seed, as for demos
    world_from_object, clouds = scene_clouds(config, container, seed)
    trials = []
    for kind in kinds:
        cloud = clouds[kind]
        if cloud is None:
            trials.append(Trial(object_class, index, kind, False, "perception failed", np.nan, np.nan, np.nan))
            continue
        start = time.perf_counter()
        result = predict_grasp(cloud, resources["targets"], resources["query_points"], resources["model"],
                               config.grasping, stage_seed, **resources.get("rerank", {}))
        elapsed = time.perf_counter() - start
        grasp = result.grasp_pose.matrix()
        distance, angle = geometric_error(grasp, container, world_from_object)
        success, reason = lift_test(config, resources["arm"], container, seed, grasp)
        trials.append(Trial(object_class, index, kind, success, reason, distance * 1000, np.rad2deg(angle), elapsed))
    return trials


def summary(trials: list[Trial]) -> str:
    """Per class and cloud: physical success rate, median / 90th-percentile geometric errors,
    failure reasons, median stage time."""
    lines = [(f"{'class':8s} {'cloud':11s} {'n':>3s} {'lifted':>7s} {'dist mm (med/p90)':>18s} "
             f"{'angle deg (med/p90)':>20s} {'stage s':>8s}  failures")]
    for object_class in dict.fromkeys(t.object_class for t in trials):
        for kind in ("oracle", "perception"):
            rows = [t for t in trials if t.object_class == object_class and t.cloud == kind]
            if not rows:
                continue
            d = np.array([t.distance_mm for t in rows])
            a = np.array([t.angle_deg for t in rows])
            s = [t.stage_s for t in rows if np.isfinite(t.stage_s)]
            fails: dict[str, int] = {}
            for t in rows:
                if not t.success:
                    key = "inside" if t.reason.startswith("starts") else t.reason.split(" ")[0]
                    fails[key] = fails.get(key, 0) + 1
            rate = 100.0 * np.mean([t.success for t in rows])
            lines.append(
                f"{object_class:8s} {kind:11s} {len(rows):3d} {rate:6.1f}% "
                f"{np.nanmedian(d):8.1f} /{np.nanpercentile(d, 90):7.1f} "
                f"{np.nanmedian(a):9.1f} /{np.nanpercentile(a, 90):8.1f} "
                f"{statistics.median(s) if s else float('nan'):8.2f}  "
                + ", ".join(f"{k} {v}" for k, v in sorted(fails.items()))
            )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--per-class", type=int, default=20, help="instances per class")
    parser.add_argument("--first", type=int, default=0, help="first instance index")
    parser.add_argument("--split", default="eval", choices=("eval", "train"),
                        help="eval: the held-out figures; train: for tuning the stage without touching eval")
    parser.add_argument("--classes", nargs="+", default=list(CLASSES), choices=CLASSES)
    parser.add_argument("--weights", type=Path, default=DEFAULT_WEIGHTS)
    parser.add_argument("--balls", type=int, default=0, help="balls in the container (episodes have 1)")
    parser.add_argument("--sizes", default="compact", choices=SIZES, help="the containers' size ranges (world.object_sizes)")
    parser.add_argument("--seed", type=int, default=0, help="the grasp stage's seed")
    parser.add_argument("--grasping", type=json.loads, default={},
                        help='overrides of GraspingConfig as JSON, e.g. \'{"iterations": 300}\'')
    parser.add_argument("--clouds", nargs="+", default=list(CLOUDS), choices=CLOUDS)
    parser.add_argument("--descriptor-layers", type=int, nargs="+",
                        help="decoder blocks whose activations form the descriptor (default: the weights')")
    parser.add_argument("--json", type=Path, help="write every trial here")
    args = parser.parse_args()
    _allocator.tune()  # as the `ballpit` command does (BALLPIT_MALLOC=default: glibc's own settings)
    config = Config.model_validate({"world": {"num_balls": args.balls, "object_sizes": args.sizes}, "grasping": args.grasping})
    model, sha = load_model(args.weights)
    if args.descriptor_layers:  # a read-out choice, not a weight: the same network serves any
        model.cfg = model.cfg.model_copy(update={"descriptor_layers": tuple(args.descriptor_layers)})
    query_points = query_points_from_config(config.grasping)
    demos = grasp_demos(DemoSet.load(demos_path(config.grasping.demos)))
    resources = {
        "model": model,
        "targets": demo_targets(model, demos, query_points, config.grasping),
        "query_points": query_points,
        "rerank": rerank_inputs(model, demos, config.grasping),
        "arm": PandaArm.load(),
    }
    print(f"weights {args.weights} sha256 {sha[:16]}, {args.per_class} {args.split} instances per class, {args.sizes} sizes", flush=True)
    trials: list[Trial] = []
    for object_class in args.classes:
        for index in range(args.first, args.first + args.per_class):
            for trial in run_instance(config, resources, args.split, object_class, index, args.seed, args.clouds):
                trials.append(trial)
                print(f"  {object_class} {index:3d} {trial.cloud:10s} {trial.reason:22s} "
                      f"{trial.distance_mm:6.1f} mm {trial.angle_deg:6.1f} deg {trial.stage_s:5.2f} s", flush=True)
    print(summary(trials))
    if args.json:
        args.json.write_text(json.dumps([asdict(t) for t in trials], indent=1))


if __name__ == "__main__":
    main()
