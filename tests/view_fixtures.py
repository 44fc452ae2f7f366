"""A synthetic episode that touches every topic the Rerun view draws, for its tests and benchmark.

`write_view_episode` writes one log and returns what it wrote (`ViewEpisode`), so that tests can
check the view's row counts against it. With `failed_stage="grasping"` the episode stops after
perception like a real failed trial: the grasp stage's record says failed, and there is no grasp,
plan, joint trajectory or object motion.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ballpit.config import Config
from ballpit.log import topics
from ballpit.log import types as t
from ballpit.log.writer import EpisodeWriter

CAMERAS = ("left", "front", "right")
ARM = [f"panda_joint{i}" for i in range(1, 8)]
FINGERS = ["panda_finger_joint1", "panda_finger_joint2"]
STATES = ["initial", "settle", "move_to_container", "move_to_pit", "pour", "unpour", "return", "home"]
OBJ_MESH = b"v 0 0 0\nv 0.1 0 0\nv 0 0.1 0\nv 0 0 0.1\nf 1 2 3\nf 1 2 4\nf 1 3 4\nf 2 3 4\n"


@dataclass(frozen=True)
class ViewEpisode:
    """What was written: the counts the view's rows must match."""

    path: Path
    episode_id: str
    joint_samples: int
    object_messages: int  # also the number of contact sets, written at the same instants
    balls: int
    candidates: int
    iterations: int
    finite_energies: tuple[int, ...]
    transitions: int
    events: int
    stages: int


def _unit(q: np.ndarray) -> np.ndarray:
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def _frame(rng: np.random.Generator, name: str, h: int, w: int) -> t.CameraFrame:
    v, u = np.mgrid[0:h, 0:w]
    body = (u - w / 2) ** 2 + (v - h / 2) ** 2 < (min(h, w) / 4) ** 2
    depth = np.where(body, 0.9, 1.4).astype(np.float32)
    depth[:2] = np.nan
    gt = np.where(body, 3, -1).astype(np.int32)  # body id 3 on background -1, like the simulator
    gt[: h // 4, : w // 4] = 0  # body 0 (the floor in PyBullet) is a real body, not background
    return t.CameraFrame(
        name=name,
        rgb=rng.integers(0, 256, (h, w, 3), dtype=np.uint8),
        depth=depth,
        intrinsics=t.CameraIntrinsics(w, h, 0.9 * w, 0.9 * w, w / 2, h / 2),
        extrinsics=t.Pose([0.5, -0.6, 0.8], _unit(np.array([0.9, 0.0, 0.0, 0.4]))),
        stamp=0.5,
        gt_mask=gt,
    )


def _write_perception(log: EpisodeWriter, rng: np.random.Generator, h: int, w: int) -> None:
    for cam in CAMERAS:
        frame = _frame(rng, cam, h, w)
        log.camera_frame(frame)
        log.write(topics.perception_mask(cam), t.Mask(cam, (frame.gt_mask == 3).astype(np.int32), stamp=0.6))
        box = (w / 4, h / 4, 3 * w / 4, 3 * h / 4)
        log.write(topics.perception_detections(cam), t.Detections(cam, [t.Detection(box, "mug", 0.87, "a mug"), t.Detection((0, 0, 5, 5), "mug", 0.31)], 0.6))
        log.write(topics.perception_camera_cloud(cam), t.PointCloud(rng.normal(0.5, 0.03, (200, 3)).astype(np.float32), stamp=0.6))
    log.write(topics.PERCEPTION_CLOUD, t.PointCloud(rng.normal(0.5, 0.03, (600, 3)).astype(np.float32), rng.integers(0, 256, (600, 3), dtype=np.uint8), stamp=0.6))
    log.write(topics.PERCEPTION_QUALITY, t.Tensor("quality", np.array([0.92, 0.88]), 0.6))
    log.write(topics.stage("perception"), t.StageRecord("perception", "ok", "abc123", "{}", 0.4, stamp=0.6))
    log.stage_boundary()


def _write_grasp(log: EpisodeWriter, rng: np.random.Generator, n: int, iterations: int) -> tuple[int, ...]:
    energies = np.cumsum(rng.uniform(-0.01, 0.0, (iterations + 1, n)), axis=0) + rng.uniform(0.5, 1.0, n)
    energies[iterations // 2 :, n // 2 :] = np.nan  # the worse half pruned halfway
    last = np.where(np.isnan(energies[-1]), energies[iterations // 2 - 1], energies[-1])
    quats = _unit(rng.normal(size=(n, 4)))
    positions = rng.normal([0.5, 0.0, 0.1], 0.03, (n, 3))
    log.write(topics.GRASP_ENERGIES, t.Tensor("energies", energies.astype(np.float32), 0.9))
    log.write(topics.GRASP_CANDIDATES, t.PoseSet("grasp_candidates", positions, quats, {"energy": last}, stamp=0.9))
    log.write(topics.GRASP_GROUND_TRUTH, t.PoseSet("handle", positions[:2], quats[:2], stamp=0.9))
    log.write(topics.GRASP_QUERY_POINTS, t.PointCloud(rng.uniform(-0.04, 0.02, (100, 3)).astype(np.float32), frame_id="gripper", stamp=0.9))
    best = int(np.argmin(last))
    log.write(topics.GRASP_POSE, t.Pose(positions[best], quats[best]), 0.9)
    log.write(topics.stage("grasping"), t.StageRecord("grasping", "ok", "def456", "{}", 3.1, stamp=0.9))
    log.stage_boundary()
    return tuple(int(c) for c in np.isfinite(energies).sum(axis=0))


def _write_motion(log: EpisodeWriter, rng: np.random.Generator, times: np.ndarray, objects_hz: float, balls: int) -> int:
    q = np.cumsum(rng.normal(0, 2e-3, (len(times), 7)), axis=0) + [0, -0.5, 0, -2.0, 0, 1.6, 0.8]
    fingers = np.full((len(times), 2), 0.02)
    log.write(topics.KINEMATICS_PLAN, t.JointTrajectory("planned", ARM, times, q, stamp=times[0]))
    for k, state in enumerate(STATES):
        log.write(topics.PLANNER_STATE, t.PlannerTransition(STATES[k - 1] if k else "", state, "reached", float(times[k * len(times) // len(STATES)])))
    log.write(topics.EVENTS, t.Event("ik_not_converged", "IK off by 12 mm", "error", (("position_error_mm", 12.0), ("rotation_error_deg", 3.0)), float(times[len(times) // 3])))
    log.write(topics.EVENTS, t.Event("singularity", "manipulability low", "warning", (("manipulability", 0.01),), float(times[len(times) // 2])))
    log.write(topics.stage("kinematics"), t.StageRecord("kinematics", "ok", "0a0b0c", "{}", 0.8, stamp=float(times[0])))
    log.stage_boundary()
    every = max(1, round((1.0 / objects_hz) / (times[1] - times[0])))
    messages = 0
    for k, stamp in enumerate(times):
        log.joint_sample(topics.JOINT_COMMAND, ARM, stamp, q[k])
        log.joint_sample(topics.JOINT_STATE, ARM + FINGERS, stamp, np.concatenate([q[k], fingers[k]]), np.zeros(9), np.zeros(9))
        if k % every == 0:
            children = ["object"] + [f"ball/{b}" for b in range(balls)]
            poses = [t.Pose([0.5, 0.0, 0.001 * k], [0, 0, 0, 1])] + [t.Pose([0.5, 0.01 * b, 0.05], [0, 0, 0, 1]) for b in range(balls)]
            log.write(topics.OBJECTS, t.Transforms(children, poses, stamp), stamp)
            touching = messages % 3  # 0, 1 or 2 contacts: some instants have none
            log.write(topics.CONTACTS, t.ContactSet(["panda_leftfinger"] * touching, ["object"] * touching,
                                                    np.full((touching, 3), 0.5), np.full(touching, 4.0)), stamp)
            messages += 1
    log.stage_boundary()
    return messages


def write_view_episode(
    path: Path,
    rng: np.random.Generator,
    *,
    episode_id: str = "ep-0001",
    duration_s: float = 2.0,
    rate_hz: float = 240.0,
    objects_hz: float = 30.0,
    image_size: tuple[int, int] = (48, 64),
    candidates: int = 8,
    iterations: int = 30,
    balls: int = 2,
    failed_stage: str = "",
) -> ViewEpisode:
    card = t.EpisodeCard(episode_id, "eval", "mug", "mug-eval-3", 11, 0.3, balls)
    finite: tuple[int, ...] = ()
    samples = object_messages = 0
    with EpisodeWriter(path, card, Config().to_json()) as log:
        log.attach("object/mesh.obj", OBJ_MESH, "model/obj")
        _write_perception(log, rng, *image_size)
        if failed_stage == "grasping":
            log.write(topics.stage("grasping"), t.StageRecord("grasping", "failed", "def456", "{}", 0.1, "empty cloud", stamp=0.9))
            log.write(topics.OUTCOME, t.EpisodeOutcome(False, balls, 0, "grasping", "no grasp pose", stamp=1.0))
        else:
            finite = _write_grasp(log, rng, candidates, iterations)
            times = 1.0 + np.arange(int(duration_s * rate_hz)) / rate_hz
            object_messages = _write_motion(log, rng, times, objects_hz, balls)
            samples = len(times)
            log.write(topics.OUTCOME, t.EpisodeOutcome(False, balls, balls - 1, "kinematics", "a ball stayed in the cup", stamp=float(times[-1])))
    grasped = not failed_stage
    return ViewEpisode(
        path=path,
        episode_id=episode_id,
        joint_samples=samples,
        object_messages=object_messages,
        balls=balls,
        candidates=candidates if grasped else 0,
        iterations=iterations,
        finite_energies=finite,
        transitions=len(STATES) if grasped else 0,
        events=2 if grasped else 0,
        stages=3 if grasped else 2,
    )
