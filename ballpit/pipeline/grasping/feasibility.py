"""Which grasp candidates the open gripper could physically take, judged from the observed cloud.

L-NDF ranks candidates by descriptor energy alone, so a pose whose query points look like the
demos' can still put a finger through the container wall, the palm under the floor, or close on
air. The stage uses this check to choose poses, never to move them: it screens many random
poses for the descent's starts, prunes infeasible candidates before feasible ones, and returns
the lowest-energy feasible pose any candidate took at a check point (`optimize.minimise`).
Everything here comes from the stage's own inputs: the partial cloud and the poses.

In the grasp frame (x across the fingers' width, y the closing direction, z the approach, origin
between the fingertips) the open Panda gripper is three boxes, measured on the URDF with the
fingers open (`GripperBoxes` defaults, each shrunk by a few millimetres so that the collision
margin does not count): two fingers and the palm. A candidate is feasible when

- at most `max_collision_points` cloud points lie inside the fingers or the palm;
- no corner of those boxes lies more than `floor_tolerance` below the cloud's lowest point (the
  container stands on the floor, so its lowest observed point estimates the floor);
- at least `min_points_between` cloud points lie between the fingers (the gripper closes on
  something);
- the arm can approach that way: the approach axis (z) rises at most `max_approach_up` and
  points back toward the robot's base at most `max_approach_toward_base` (cosines).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ballpit.pipeline.grasping.config import FeasibilityConfig

Box = tuple[tuple[float, float, float], tuple[float, float, float]]


@dataclass(frozen=True)
class Feasibility:
    """Per candidate (B,): points of the cloud inside the gripper, the deepest corner below the
    floor estimate (m, <= 0 when clear), points between the fingers, whether the arm can
    approach that way, and the verdict."""

    collisions: torch.Tensor
    below_floor: torch.Tensor
    between: torch.Tensor
    reachable: torch.Tensor
    feasible: torch.Tensor


def gripper_boxes(config: FeasibilityConfig) -> list[Box]:
    """The fingers' and the palm's boxes in the grasp frame, open gripper."""
    w, (y0, y1), (z0, z1) = config.finger_half_width, config.finger_y, config.finger_z
    fingers = [((-w, y0, z0), (w, y1, z1)), ((-w, -y1, z0), (w, -y0, z1))]
    return fingers + [config.palm_box]


def _in_grasp_frames(cloud: torch.Tensor, rotations: torch.Tensor, translations: torch.Tensor) -> torch.Tensor:
    """The (N, 3) cloud in each of B grasp frames: (B, N, 3)."""
    return (cloud.unsqueeze(0) - translations.unsqueeze(1)) @ rotations


def _corner_heights(rotations: torch.Tensor, translations: torch.Tensor, config: FeasibilityConfig) -> torch.Tensor:
    """World z (B, C) of every corner of the gripper's boxes, in each of B grasp frames."""
    corners = torch.tensor(
        [[(lo, hi)[k >> i & 1][i] for i in range(3)] for lo, hi in gripper_boxes(config) for k in range(8)],
        dtype=rotations.dtype,
    )
    return (corners @ rotations.transpose(1, 2) + translations.unsqueeze(1))[..., 2]


def check(cloud: torch.Tensor, rotations: torch.Tensor, translations: torch.Tensor, config: FeasibilityConfig) -> Feasibility:
    """Judge B candidate grasp frames (B, 3, 3), (B, 3) against the (N, 3) cloud."""
    local = _in_grasp_frames(cloud, rotations, translations)
    collisions = torch.zeros(len(rotations), dtype=torch.long)
    for lo, hi in gripper_boxes(config):
        collisions += ((local >= local.new_tensor(lo)) & (local <= local.new_tensor(hi))).all(-1).sum(-1)
    heights = _corner_heights(rotations, translations, config)
    below_floor = (heights.min(-1).values - cloud[:, 2].min()).clamp(max=0.0)
    w, y0, (z0, z1) = config.finger_half_width, config.finger_y[0], config.between_z
    between_lo, between_hi = local.new_tensor((-w, -y0, z0)), local.new_tensor((w, y0, z1))
    between = ((local >= between_lo) & (local <= between_hi)).all(-1).sum(-1)
    reachable = approach_ok(rotations, translations, config)
    feasible = (
        (collisions <= config.max_collision_points)
        & (below_floor >= -config.floor_tolerance)
        & (between >= config.min_points_between)
        & reachable
    )
    return Feasibility(collisions, below_floor, between, reachable, feasible)


def feasible(cloud: torch.Tensor, rotations: torch.Tensor, translations: torch.Tensor, config: FeasibilityConfig,
             chunk: int = 256) -> torch.Tensor:
    """(B,) `check(...).feasible`, cheaper for many poses: the cloud is only tested against the
    poses the arm can approach, `chunk` at a time."""
    verdict = approach_ok(rotations, translations, config)
    for rows in verdict.nonzero()[:, 0].split(chunk):
        verdict[rows] = check(cloud, rotations[rows], translations[rows], config).feasible
    return verdict


def approach_ok(rotations: torch.Tensor, translations: torch.Tensor, config: FeasibilityConfig) -> torch.Tensor:
    """(B,) whether each grasp's approach axis is one the arm at `robot_base_xy` can take."""
    approach = rotations[:, :, 2]
    to_base = translations.new_tensor(config.robot_base_xy) - translations[:, :2]
    to_base = to_base / to_base.norm(dim=-1, keepdim=True).clamp(min=1e-9)
    toward_base = (approach[:, :2] * to_base).sum(-1)
    return (approach[:, 2] <= config.max_approach_up) & (toward_base <= config.max_approach_toward_base)


def collision_penalty(cloud: torch.Tensor, rotations: torch.Tensor, translations: torch.Tensor, config: FeasibilityConfig) -> torch.Tensor:
    """(B,) differentiable measure (m) of how far the open gripper is inside the cloud and
    below the floor estimate: the sum over cloud points of each point's depth inside the finger
    and palm boxes (distance to the nearest face, 0 outside), plus the sum over the boxes'
    corners of their depth below the cloud's lowest point. Zero for a clear pose."""
    local = _in_grasp_frames(cloud, rotations, translations)
    total = local.new_zeros(len(rotations))
    for lo, hi in gripper_boxes(config):
        depth = torch.minimum(local - local.new_tensor(lo), local.new_tensor(hi) - local).min(-1).values  # > 0 inside
        total = total + depth.clamp(min=0.0).sum(-1)
    heights = _corner_heights(rotations, translations, config)
    return total + (cloud[:, 2].min() - heights).clamp(min=0.0).sum(-1)
