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
  something), and they span at most `max_between_span` along the closing axis (something the
  fingers can pinch, not a thin band crossing them askew, which can leave them as they close) and
  stand for at least `min_area_between` of surface (`between_area`: enough to hold; off by
  default, see its config);
- at most `max_points_beyond` cloud points lie in the slab between the fingers just past their
  tips (`beyond_depth` along the approach): a handle or an arch is a bar with air behind it, while
  a wall or a rim, which the descriptor field can rank as well as a handle, goes on past the tips;
  and at most `max_fraction_beyond` of the points between the fingers, however dense the cloud;
- the arm can approach that way: the approach axis (z) rises at most `max_approach_up` and
  points back toward the robot's base at most `max_approach_toward_base` (cosines).

With `approach_distance` set, the boxes of the cloud and floor tests are swept back along the
approach axis by it (`checked_boxes`): the open gripper must also come in clear from the
pre-grasp pose. The collision penalty of the descent keeps the boxes at the pose.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass

import torch

from ballpit.pipeline.grasping.config import FeasibilityConfig

Box = tuple[tuple[float, float, float], tuple[float, float, float]]


@dataclass(frozen=True)
class Feasibility:
    """Per candidate (B,): points of the cloud inside the gripper, the deepest corner below the
    floor estimate (m, <= 0 when clear), points between the fingers, their extent along the
    closing axis (m, `between_span`) and the surface they stand for (m^2, `between_area`),
    points in the slab between the fingers past their tips (`beyond`), whether the arm can
    approach that way, and the verdict."""

    collisions: torch.Tensor
    below_floor: torch.Tensor
    between: torch.Tensor
    span: torch.Tensor
    area: torch.Tensor
    beyond: torch.Tensor
    reachable: torch.Tensor
    feasible: torch.Tensor


def gripper_boxes(config: FeasibilityConfig) -> list[Box]:
    """The fingers' and the palm's boxes in the grasp frame, open gripper."""
    w, (y0, y1), (z0, z1) = config.finger_half_width, config.finger_y, config.finger_z
    fingers = [((-w, y0, z0), (w, y1, z1)), ((-w, -y1, z0), (w, -y0, z1))]
    return fingers + [config.palm_box]


def checked_boxes(config: FeasibilityConfig) -> list[Box]:
    """The boxes the verdict judges: `gripper_boxes` swept back along -z by
    `approach_distance`, the volume the open gripper passes through from the pre-grasp pose
    (the boxes themselves when it is 0)."""
    d = config.approach_distance
    if d == 0.0:
        return gripper_boxes(config)
    return [((lo[0], lo[1], lo[2] - d), hi) for lo, hi in gripper_boxes(config)]


def _in_grasp_frames(cloud: torch.Tensor, rotations: torch.Tensor, translations: torch.Tensor) -> torch.Tensor:
    """The (N, 3) cloud in each of B grasp frames: (B, N, 3)."""
    return (cloud.unsqueeze(0) - translations.unsqueeze(1)) @ rotations


def _corner_heights(rotations: torch.Tensor, translations: torch.Tensor, config: FeasibilityConfig,
                    boxes: Callable[[FeasibilityConfig], list[Box]] = checked_boxes) -> torch.Tensor:
    """World z (B, C) of every corner of the gripper's `boxes` (those the verdict judges, by
    default), in each of B grasp frames."""
    corners = _box_corners(tuple(boxes(config)), rotations.dtype)
    return (corners @ rotations.transpose(1, 2) + translations.unsqueeze(1))[..., 2]


@functools.lru_cache(maxsize=64)
def _box_bounds(boxes: tuple[Box, ...], dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
    """(K, 3) lower and upper corners of K boxes, made once per gripper and dtype (as `_box_corners`)."""
    return torch.tensor([lo for lo, _ in boxes], dtype=dtype), torch.tensor([hi for _, hi in boxes], dtype=dtype)


@functools.lru_cache(maxsize=64)
def _box_corners(boxes: tuple[Box, ...], dtype: torch.dtype) -> torch.Tensor:
    """(8 * len(boxes), 3) corners of the boxes, box by box: made once per gripper and dtype
    (the descent asks for them at every step); nothing writes into the tensor returned."""
    return torch.tensor([[(lo, hi)[k >> i & 1][i] for i in range(3)] for lo, hi in boxes for k in range(8)], dtype=dtype)


def check(cloud: torch.Tensor, rotations: torch.Tensor, translations: torch.Tensor, config: FeasibilityConfig) -> Feasibility:
    """Judge B candidate grasp frames (B, 3, 3), (B, 3) against the (N, 3) cloud."""
    local = _in_grasp_frames(cloud, rotations, translations)
    collisions = _collisions(local, config)
    heights = _corner_heights(rotations, translations, config)
    below_floor = (heights.min(-1).values - cloud[:, 2].min()).clamp(max=0.0)
    inside = _between_fingers(local, config)
    between = inside.sum(-1)
    span = between_span(local[..., 1], inside, config.span_rank)
    area = between_area(cloud, between)
    beyond = points_beyond(local, config)
    reachable = approach_ok(rotations, translations, config)
    feasible = (
        _cloud_tests(cloud, local, inside, collisions, config, span=span, area=area, beyond=beyond)
        & (below_floor >= -config.floor_tolerance)
        & reachable
    )
    return Feasibility(collisions, below_floor, between, span, area, beyond, reachable, feasible)


def _collisions(local: torch.Tensor, config: FeasibilityConfig) -> torch.Tensor:
    """(B,) cloud points (`local`, (B, N, 3) in each grasp frame) inside the gripper's boxes
    (swept along the approach: `checked_boxes`)."""
    collisions = torch.zeros(local.shape[0], dtype=torch.long)
    for lo, hi in checked_boxes(config):
        collisions += ((local >= local.new_tensor(lo)) & (local <= local.new_tensor(hi))).all(-1).sum(-1)
    return collisions


def _between_fingers(local: torch.Tensor, config: FeasibilityConfig) -> torch.Tensor:
    """(B, N) whether each point of `local` lies between the open fingers (`between_z` long)."""
    w, y0, (z0, z1) = config.finger_half_width, config.finger_y[0], config.between_z
    return ((local >= local.new_tensor((-w, -y0, z0))) & (local <= local.new_tensor((w, y0, z1)))).all(-1)


def _cloud_tests(cloud: torch.Tensor, local: torch.Tensor, inside: torch.Tensor, collisions: torch.Tensor,
                 config: FeasibilityConfig, *, span: torch.Tensor | None = None, area: torch.Tensor | None = None,
                 beyond: torch.Tensor | None = None) -> torch.Tensor:
    """(B,) the verdict of the tests against the cloud (all but the floor and reach), the one
    place that says which limits apply: `check` passes every measure it has computed, the
    batched `feasible` none, and a measure not given is computed here only where its limit is set."""
    between = inside.sum(-1)
    ok = (collisions <= config.max_collision_points) & (between >= config.min_points_between)
    if config.max_between_span is not None:
        span = between_span(local[..., 1], inside, config.span_rank) if span is None else span
        ok &= span <= config.max_between_span
    if config.min_area_between is not None:
        area = between_area(cloud, between) if area is None else area
        ok &= area >= config.min_area_between
    if config.max_points_beyond is not None or config.max_fraction_beyond is not None:
        beyond = points_beyond(local, config) if beyond is None else beyond
        if config.max_points_beyond is not None:
            ok &= beyond <= config.max_points_beyond
        if config.max_fraction_beyond is not None:
            ok &= _fraction_ok(beyond, between, config.max_fraction_beyond)
    return ok


def _cloud_verdict(cloud: torch.Tensor, rotations: torch.Tensor, translations: torch.Tensor,
                   config: FeasibilityConfig) -> torch.Tensor:
    """(B,) `check(...).feasible` for poses already within reach and clear of the floor."""
    local = _in_grasp_frames(cloud, rotations, translations)
    return _cloud_tests(cloud, local, _between_fingers(local, config), _collisions(local, config), config)


def _fraction_ok(beyond: torch.Tensor, between: torch.Tensor, limit: float) -> torch.Tensor:
    """(B,) whether the points past the tips are at most `limit` of those between the fingers
    (exact in integers: `beyond <= limit * between`, and none past the tips where none between)."""
    return beyond.double() <= limit * between.double()


def points_beyond(local: torch.Tensor, config: FeasibilityConfig) -> torch.Tensor:
    """(B,) cloud points (`local`, (B, N, 3) in each grasp frame) in the slab the open fingers
    bound (-w < x <= w for `finger_half_width` w, -y0 < y <= y0 for the fingers' inner face y0)
    from their tips (`finger_z[1]`, excluded) to `beyond_depth` further along the approach axis."""
    w, y0, tip = config.finger_half_width, config.finger_y[0], config.finger_z[1]
    lo, hi = local.new_tensor((-w, -y0, tip)), local.new_tensor((w, y0, tip + config.beyond_depth))
    return ((local > lo) & (local <= hi)).all(-1).sum(-1)


def between_area(cloud: torch.Tensor, between: torch.Tensor) -> torch.Tensor:
    """(B,) the surface (m^2) that `between` (B,) points of the (N, 3) cloud stand for: each
    point stands for the cloud's bounding-box surface over N, a stand-in for the visible surface
    that scales with the object, so that the estimate does not depend on its size or on how many
    points the cloud has."""
    if len(cloud) == 0:
        return between.new_zeros(between.shape, dtype=cloud.dtype)
    x, y, z = (cloud.max(0).values - cloud.min(0).values).unbind()
    per_point = 2 * (x * y + y * z + z * x) / len(cloud)
    return between.to(cloud.dtype) * per_point


def between_span(y: torch.Tensor, inside: torch.Tensor, rank: int) -> torch.Tensor:
    """(B,) extent (m) along the closing axis of the points between the fingers: the `rank`-th
    highest minus the `rank`-th lowest of `y` (B, N) where `inside` (B, N); 0 where fewer than
    `2 * rank` points are inside (too few to measure: `min_points_between` judges those)."""
    k = min(rank, y.shape[-1])
    if k == 0:
        return y.new_zeros(y.shape[0])
    inf = y.new_tensor(float("inf"))
    low = torch.where(inside, y, inf).topk(k, dim=-1, largest=False).values[:, -1]
    high = torch.where(inside, y, -inf).topk(k, dim=-1).values[:, -1]
    return torch.where(inside.sum(-1) >= 2 * k, high - low, y.new_zeros(()))


def feasible(cloud: torch.Tensor, rotations: torch.Tensor, translations: torch.Tensor, config: FeasibilityConfig,
             chunk: int = 256, subsample: int = 8) -> torch.Tensor:
    """(B,) `check(...).feasible`, the same verdicts, cheaper for many poses: each test runs only
    on the poses that passed the cheaper ones before it. Reach (the pose alone), then the floor
    (the boxes' corners), then collisions with every `subsample`-th cloud point, then `check`'s
    tests against the full cloud, `chunk` poses at a time (only the measures whose limits are set:
    the points past the tips are not counted where neither rule on them is set, e.g. in the
    screening of the descent's starts).

    The subsample test only rejects, and only with certainty: a pose is dropped when more than
    `max_collision_points` of its subsample points lie inside the boxes shrunk by `_rounding_margin`,
    a bound on how far two evaluations of the same point's grasp-frame coordinates (any summation
    order) can differ, so `check` would count those points as inside too."""
    verdict = approach_ok(rotations, translations, config)
    rows = verdict.nonzero()[:, 0]
    if len(rows):
        floor = cloud[:, 2].min()
        clear = _corner_heights(rotations[rows], translations[rows], config).min(-1).values - floor >= -config.floor_tolerance
        verdict[rows[~clear]] = False
        rows = rows[clear]
    sparse = cloud[::subsample]
    if len(rows) and subsample > 1 and len(sparse):
        margin = _rounding_margin(cloud, translations)
        boxes = [(torch.tensor(lo, dtype=cloud.dtype) + margin, torch.tensor(hi, dtype=cloud.dtype) - margin)
                 for lo, hi in checked_boxes(config)]
        survivors = []
        for part in rows.split(chunk):
            local = _in_grasp_frames(sparse, rotations[part], translations[part])
            inside = sum(((local >= lo) & (local <= hi)).all(-1).sum(-1) for lo, hi in boxes)
            keep = inside <= config.max_collision_points
            verdict[part[~keep]] = False
            survivors.append(part[keep])
        rows = torch.cat(survivors)
    for part in rows.split(chunk):
        verdict[part] = _cloud_verdict(cloud, rotations[part], translations[part], config)
    return verdict


def _rounding_margin(cloud: torch.Tensor, translations: torch.Tensor) -> torch.Tensor:
    """An upper bound (m) on the difference between two float evaluations of a point's
    grasp-frame coordinates `(p - t) @ R` (a 3-term dot product with |R| <= 1: each is within
    about 3 units of rounding of |p - t| of the exact value), with a factor 4 to spare."""
    scale = 1.0 + cloud.abs().max() + translations.abs().max()
    return 16 * torch.finfo(cloud.dtype).eps * scale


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
    corners of their depth below the cloud's lowest point. Zero for a clear pose.

    The depth's gradient is written out (`_BoxDepth`): autograd's chain through `minimum`,
    `min` and `clamp` (`where`, `masked_fill`, `eq`, `scatter`) took about 9 of a descent step's
    54 ms at 40 candidates (`benchmarks/grasp_speed.py`'s profile), for a gradient that is +-1 per
    point inside a box, on the coordinate of its nearest face."""
    local = _in_grasp_frames(cloud, rotations, translations)
    lo, hi = _box_bounds(tuple(gripper_boxes(config)), local.dtype)
    total = _BoxDepth.apply(local, lo, hi)
    heights = _corner_heights(rotations, translations, config, gripper_boxes)
    return total + (cloud[:, 2].min() - heights).clamp(min=0.0).sum(-1)


class _BoxDepth(torch.autograd.Function):
    """(B,) sum over boxes k and points n of max(0, min over faces of the depth of local[b, n]
    inside box k), for local (B, N, 3) and boxes lo, hi (K, 3): the same values, summed in the
    same order, as `torch.minimum(local - lo, hi - local).min(-1)` clamped and summed box by box,
    so the same bits forward. Backward: d/d local is +1
    (nearest face a lower one) or -1 (an upper one) on that face's coordinate, for every point at
    depth >= 0 (where `clamp`'s gradient passes), summed over the boxes: exact small integers
    times the incoming gradient, as autograd's are, ties between faces aside."""

    @staticmethod
    def forward(ctx, local: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
        # Every box at once, (B, K, N, 3): element-wise the same operations as box by box, and
        # each (b, k) row's sum over the points the same reduction; the boxes' sums are then
        # added in box order onto zero, as the loop did (tests: bit for bit against autograd).
        shifted = local.unsqueeze(1)
        below, above = shifted - lo[:, None, :], hi[:, None, :] - shifted
        lower = below <= above
        depth, face = torch.where(lower, below, above).min(-1)
        sums = depth.clamp(min=0.0).sum(-1)
        total = local.new_zeros(local.shape[0])
        for k in range(lo.shape[0]):
            total = total + sums[:, k]
        ctx.save_for_backward(depth >= 0, face, lower.gather(-1, face.unsqueeze(-1)).squeeze(-1))
        ctx.shape = local.shape
        return total

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> tuple[torch.Tensor, None, None]:
        masks, faces, signs = ctx.saved_tensors  # each (B, K, N)
        out = grad.new_zeros(ctx.shape)
        g = grad[:, None, None]
        values = torch.where(signs, g, -g) * masks
        for k in range(masks.shape[1]):  # box by box: the order each point's gradient is summed in
            out.scatter_add_(-1, faces[:, k].unsqueeze(-1), values[:, k].unsqueeze(-1))
        return out, None, None
