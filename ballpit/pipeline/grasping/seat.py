"""Seating the chosen grasp: advance it along its approach axis until the fingers cover the handle.

The descriptor energy places the grasp origin (between the fingertips) where the demos' query
points matched, and on handles unlike the training shapes it can stop short: on the external-mesh
corpus's mugs (tube handles, session 8) the chosen grasps sat 5-18 mm behind the handle's centre
line along the approach axis, so the finger pads, which reach 14 mm past the origin, covered the
top 0-4 mm of the bar, and 3 of 5 tall mugs slipped out on the lift.

Measured in the grasp frame (x across the fingers' width, y the closing direction, z the
approach), the *facing surface* is the `rank`-th lowest z among the cloud points between the open
fingers (|x| <= `feasibility.finger_half_width`, |y| <= the open gap, z in `feasibility.between_z`):
the first material the closing fingers meet, seen from the hand. On the ten shipped demos it lies
4.0-5.9 mm behind the origin (the handle's top face, half a bar's thickness behind its centre
line); on the held-out Table II of seed 2027 it lay at -15.5..-0.6 mm for every basket and bowl
and -9.8..+7.5 mm for the mugs; on the corpus's failed tall mugs at +10..+12 mm.

A grasp whose facing surface lies ahead of `max_surface_z` is moved forward along its approach axis
so that the surface lands at `surface_z`, by at most `max_advance`, keeping the largest advance (in
`step` steps) that leaves the open gripper feasible against the cloud (`feasibility.check`): no
finger or palm through it, nothing below the floor. A grasp at or behind `max_surface_z` is
returned exactly as it came, so grasps that already hold are not touched. Pure: the cloud and the
pose in, the advance out.
"""

from __future__ import annotations

import torch

from ballpit.pipeline.grasping import feasibility
from ballpit.pipeline.grasping.config import FeasibilityConfig, SeatConfig


def facing_surface(cloud: torch.Tensor, rotations: torch.Tensor, translations: torch.Tensor, config: SeatConfig,
                   gripper: FeasibilityConfig) -> torch.Tensor:
    """(B,) grasp-frame z of the first material between the open fingers of each of B poses (the
    `config.rank`-th lowest; NaN when fewer points lie there)."""
    local = (cloud.unsqueeze(0) - translations.unsqueeze(1)) @ rotations
    w, gap, (z0, z1) = gripper.finger_half_width, gripper.finger_y[0], gripper.between_z
    between = (local[..., 0].abs() <= w) & (local[..., 1].abs() <= gap) & (local[..., 2] >= z0) & (local[..., 2] <= z1)
    z = torch.where(between, local[..., 2], torch.full_like(local[..., 2], float("inf")))
    k = min(config.rank, z.shape[1])
    kth = z.topk(k, dim=1, largest=False).values[:, -1] if k else torch.full((len(z),), float("inf"))
    return torch.where(torch.isfinite(kth), kth, torch.full_like(kth, float("nan")))


def seat(cloud: torch.Tensor, rotation: torch.Tensor, translation: torch.Tensor, config: SeatConfig,
         gripper: FeasibilityConfig) -> float:
    """How far (m, >= 0) to advance the grasp (3, 3), (3,) along its approach axis (see the module)."""
    if not config.enabled:
        return 0.0
    surface = float(facing_surface(cloud, rotation[None], translation[None], config, gripper)[0])
    if not surface > config.max_surface_z:  # also NaN: nothing between the fingers to seat on
        return 0.0
    wanted = min(surface - config.surface_z, config.max_advance)
    steps = int(wanted // config.step)
    advances = torch.tensor([wanted] + [k * config.step for k in range(steps, 0, -1)], dtype=translation.dtype)
    advances = advances[advances > 0]
    if not len(advances):
        return 0.0
    moved = translation[None] + advances[:, None] * rotation[:, 2][None]
    ok = feasibility.check(cloud, rotation[None].expand(len(advances), 3, 3), moved, gripper).feasible
    return float(advances[ok][0]) if bool(ok.any()) else 0.0
