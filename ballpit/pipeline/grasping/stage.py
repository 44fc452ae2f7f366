"""The grasp stage: partial cloud + mug-handle demos -> grasp pose, by L-NDF energy minimisation.

    targets = demo_targets(model, demos, query_points, config)     # once per model, demos and points
    result = predict_grasp(cloud, targets, query_points, model, config, seed)

A pure function: the model comes in already loaded, the query points come in already made
(`query_points.query_points_from_config`), the demos come in as their mean descriptors at the
query points (`demo_targets`, computed once and reused by the caller: it encodes every demo),
randomness comes from `seed` only, and nothing is read or written. Poses in and out are grasp frames, `world_from_grasp`: the panda_hand's axes
(closing along y, approach along +z) with the origin between the fingertips, the end-effector
frame of L-NDF's descriptor. The query points live in that frame, so the optimiser's rotations
turn about the fingertips rather than the wrist; the kinematics stage puts the panda_hand at
`kinematics.hand_offset` from it.

The stage record (timing, input digest) is the recorder's job: it wraps this call.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from ballpit.log.types import PointCloud, Pose, PoseSet
from ballpit.pipeline.grasping import choice, feasibility, seat
from ballpit.pipeline.grasping.config import GraspingConfig
from ballpit.pipeline.grasping.model import LNDF, FeatureGrid
from ballpit.pipeline.grasping.optimize import (
    Schedule,
    Trace,
    descriptor_energy,
    initial_poses,
    minimise,
    pose_descriptors,
    screen_initial_poses,
    torch_threads,
)
from ballpit.pipeline.grasping.query_points import rerank_query_points
from ballpit.pipeline.grasping.rotations import matrix_to_quaternion
from ballpit.pipeline.pinch import pinched


@dataclass(frozen=True)
class GraspDemo:
    """One demonstration: the object's cloud (N, 3) in the world and the grasp that was made,
    `world_from_grasp` (4, 4)."""

    cloud: np.ndarray
    world_from_grasp: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "cloud", np.asarray(self.cloud, dtype=np.float32).reshape(-1, 3))
        object.__setattr__(self, "world_from_grasp", np.asarray(self.world_from_grasp, dtype=np.float64).reshape(4, 4))


def demos_from_arrays(clouds: Sequence[np.ndarray], world_from_grasp: np.ndarray) -> list[GraspDemo]:
    """Demos from parallel sequences: K clouds (each (N_k, 3)) and K grasp frames (K, 4, 4)."""
    poses = np.asarray(world_from_grasp).reshape(-1, 4, 4)
    if len(clouds) != len(poses):
        raise ValueError(f"{len(clouds)} demo clouds but {len(poses)} grasp poses")
    return [GraspDemo(c, p) for c, p in zip(clouds, poses)]


@dataclass(eq=False)
class GraspResult:
    """What the stage decided and how.

    `energies` (T + 1, K): every candidate's energy at every iteration (NaN after it was pruned).
    `candidates`: each candidate's result `world_from_grasp` (its best feasible pose at a check
    point, else its last; `optimize.minimise`), values "energy" and "at" (the energy and
    iteration of that pose), "iterations" (how long it was descended), the gripper verdict and
    "chosen" (1 for the winner); `initial_candidates`: the poses the descent started from.
    `descriptors` and `target_descriptors` (Q, D): at the chosen pose, and the demos' mean.
    """

    grasp_pose: Pose
    candidates: PoseSet
    initial_candidates: PoseSet
    energies: np.ndarray
    descriptors: np.ndarray
    target_descriptors: np.ndarray
    winner: int


def predict_grasp(
    cloud: PointCloud,
    target_descriptors: np.ndarray,
    query_points: np.ndarray,
    model: LNDF,
    config: GraspingConfig,
    seed: int,
    rerank_points: np.ndarray | None = None,
    rerank_targets: np.ndarray | None = None,
) -> GraspResult:
    """Find the grasp on `cloud` whose query-point descriptors best match `target_descriptors`
    (Q, D), the demos' mean at the `query_points` (Q, 3) (`demo_targets`). With
    `config.rerank.enabled`, the feasible results are ranked again by the energy at
    `rerank_points` (R, 3) against `rerank_targets` (R, D) (the demos' mean there)."""
    if len(cloud) == 0:
        raise ValueError("the grasp stage needs a non-empty cloud")
    if len(target_descriptors) != len(query_points):
        raise ValueError(f"{len(target_descriptors)} target descriptors for {len(query_points)} query points")
    if config.rerank.enabled and (rerank_points is None or rerank_targets is None
                                  or len(rerank_points) != len(rerank_targets)):
        raise ValueError("grasping.rerank is enabled: the stage needs the re-rank lattice and the demos' descriptors "
                         "there, one per point")
    with torch_threads(config.num_threads), _frozen(model):
        q = torch.from_numpy(np.asarray(query_points, dtype=np.float32))
        target = torch.from_numpy(np.asarray(target_descriptors, dtype=np.float32))
        points = torch.from_numpy(np.asarray(cloud.xyz, dtype=np.float32))
        with torch.no_grad():
            grid = model.encode(points.unsqueeze(0))
        generator = torch.Generator().manual_seed(seed)
        energy_fn = descriptor_energy(model, grid, q, target, config.energy)
        feasible_fn = None
        if config.feasibility.enabled and config.feasibility.collision_weight > 0:
            energy_fn = _with_collision_penalty(energy_fn, points, config)
        screen_fn = None
        if config.feasibility.enabled:
            def feasible_fn(rotations: torch.Tensor, translations: torch.Tensor) -> torch.Tensor:
                return feasibility.feasible(points, rotations, translations, config.feasibility)

            screen_fn = feasible_fn
            beyond_rules = {"max_points_beyond": None, "max_fraction_beyond": None}
            if any(getattr(config.feasibility, key) is not None for key in beyond_rules):
                # A start's fingertips say little of where its descent ends: the rules judge
                # results (checks, pruning, the choice), not which random poses start.
                starts = config.feasibility.model_copy(update=beyond_rules)

                def screen_fn(rotations: torch.Tensor, translations: torch.Tensor) -> torch.Tensor:
                    return feasibility.feasible(points, rotations, translations, starts)
        if config.init_samples > 0:
            r_init, t_init = initial_poses(max(config.init_samples, config.num_inits), points, generator,
                                           config.init_translations)
            r_init, t_init = screen_initial_poses(config.num_inits, r_init, t_init, energy_fn, screen_fn)
        else:
            r_init, t_init = initial_poses(config.num_inits, points, generator, config.init_translations)
        trace = minimise(energy_fn, r_init, t_init, _schedule(config, points), feasible_fn)
        with torch.no_grad():
            reranked = None
            if config.rerank.enabled:
                assert rerank_points is not None and rerank_targets is not None
                reranked = _rerank_energies(model, grid, trace, rerank_points, rerank_targets, config)
            allowed = None
            if config.choice.active:
                allowed = choice.allowed(cloud.xyz, trace.rotations, trace.translations, config.choice)
            w = _winner(trace, reranked, allowed)
            rotation = trace.rotations[w]
            advance = seat.seat(points, rotation, trace.translations[w], config.seat, config.feasibility)
            translation = trace.translations[w] + advance * rotation[:, 2]
            turn, slope = _align_turn(points, rotation, translation, config) if config.align.enabled else (None, None)
            if turn:
                rotation = rotation @ _about_z(turn)
            chosen = pose_descriptors(model, grid, q, rotation[None], translation[None])[0]
            verdict = feasibility.check(points, trace.rotations, trace.translations, config.feasibility)
            surface = seat.facing_surface(points, trace.rotations, trace.translations, config.seat, config.feasibility)
    return _result(trace, w, r_init, t_init, chosen, target, cloud.frame_id, verdict, surface, advance, reranked,
                   allowed, turn, slope)


def _about_z(angle: float) -> torch.Tensor:
    c, s = math.cos(angle), math.sin(angle)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float32)


def _align_turn(points: torch.Tensor, rotation: torch.Tensor, translation: torch.Tensor,
                config: GraspingConfig) -> tuple[float, float]:
    """The turn (rad) about the grasp's approach axis that lays the points its pads will pinch
    along them (`grasping.align`, `ballpit.pipeline.pinch`), and those points' slope from level
    (rad; NaN when nothing with a direction lies between the pads). The turn is 0 when nothing
    with a direction lies between them, when they slope more than `align.max_slope_deg`, or
    when the turn would put the fingers or the palm into the cloud (more
    than `feasibility.max_collision_points` of its points inside them) where the grasp as
    chosen had none there. The rest of the gripper check is not asked again: it judges what
    lies between the fingers, which a turn into line makes narrower (measured on the 33 cm
    corpus basket: with the whole check, most turns were refused for fewer than
    `min_points_between` of the grasp stage's subsampled cloud between the fingers)."""
    local = ((points - translation) @ rotation).double().numpy()
    part = pinched(local, config.feasibility.finger_y[0], config.align.depth, config.align.min_points,
                   config.align.min_elongation)
    if part is None:
        return 0.0, float("nan")
    slope = part.slope(rotation[2].double().numpy())  # the cloud frame's z in the grasp frame
    if part.angle == 0.0 or slope > math.radians(config.align.max_slope_deg):
        return 0.0, slope
    if config.feasibility.enabled:
        poses = torch.stack([rotation, rotation @ _about_z(part.angle)])
        inside = feasibility.check(points, poses, translation.expand(2, 3), config.feasibility).collisions
        limit = config.feasibility.max_collision_points
        if bool(inside[0] <= limit) and not bool(inside[1] <= limit):
            return 0.0, slope
    return part.angle, slope


def _rerank_energies(model: LNDF, grid: FeatureGrid, trace: Trace, points: np.ndarray, targets: np.ndarray,
                     config: GraspingConfig, chunk: int = 8) -> torch.Tensor:
    """(K,) every candidate's result scored by the energy at the re-rank lattice (no penalty)."""
    energy = descriptor_energy(model, grid, torch.from_numpy(np.asarray(points, dtype=np.float32)),
                               torch.from_numpy(np.asarray(targets, dtype=np.float32)), config.energy)
    rows = torch.arange(len(trace.rotations)).split(chunk)  # bounds the (chunk, R, D) descriptors
    return torch.cat([energy(trace.rotations[i], trace.translations[i]) for i in rows])


def _winner(trace: Trace, reranked: torch.Tensor | None, allowed: torch.Tensor | None = None) -> int:
    """The chosen candidate: among the feasible results, the one with the lowest re-rank energy,
    or without a re-rank the descent's winner (`optimize.minimise`: the lowest descent energy);
    the descent's winner when no result is feasible. Ties go to the lower index. With `allowed`
    (K,) bools (`choice.allowed`), only the feasible results it allows compete while any does, by
    the same energies: a winner it allows stays the winner, so the rules change nothing where
    they hold."""
    feasible = trace.feasible
    if allowed is not None and bool((feasible & allowed).any()):
        feasible = feasible & allowed
    if not bool(feasible.any()):
        return trace.winner
    if reranked is None and bool(feasible[trace.winner]):
        return trace.winner
    energy = trace.result_energies if reranked is None else reranked
    return int(torch.where(feasible, energy, torch.full_like(energy, float("inf"))).argmin())


def demo_targets(model: LNDF, demos: Sequence[GraspDemo], query_points: np.ndarray, config: GraspingConfig) -> np.ndarray:
    """(Q, D) float32: the mean over `demos` of the descriptors at each demo's grasp query points,
    the target of `predict_grasp`. Costs one encoding per demo: compute it once per model, demo
    set and query points (`ballpit.stages.resources` does)."""
    if not demos:
        raise ValueError("the grasp stage needs at least one demo")
    with torch_threads(config.num_threads), _frozen(model), torch.no_grad():
        q = torch.from_numpy(np.asarray(query_points, dtype=np.float32))
        total = torch.zeros(())
        for k, demo in enumerate(demos):
            pose = torch.from_numpy(demo.world_from_grasp.astype(np.float32))
            grid = model.encode(torch.from_numpy(demo.cloud).unsqueeze(0))
            d = pose_descriptors(model, grid, q, pose[None, :3, :3], pose[None, :3, 3])[0]
            total = d if k == 0 else total + d
        return (total / len(demos)).numpy()


def rerank_inputs(model: LNDF, demos: Sequence[GraspDemo], config: GraspingConfig) -> dict[str, np.ndarray]:
    """The keyword arguments `predict_grasp` needs for `config.rerank` (none when it is off):
    the lattice and the demos' mean descriptors there. Compute once, like `demo_targets`."""
    if not config.rerank.enabled:
        return {}
    points = rerank_query_points(config)
    return {"rerank_points": points, "rerank_targets": demo_targets(model, demos, points, config)}


def _with_collision_penalty(energy_fn, points: torch.Tensor, config: GraspingConfig):
    weight = config.feasibility.collision_weight
    # A guide for the descent, not the verdict: an even subsample of the cloud (the perception
    # stage's clouds are in random order) keeps its cost a fraction of the decoder's.
    stride = max(1, len(points) // config.feasibility.penalty_points)
    points = points[::stride]

    def energy(rotations: torch.Tensor, translations: torch.Tensor) -> torch.Tensor:
        penalty = feasibility.collision_penalty(points, rotations, translations, config.feasibility)
        return energy_fn(rotations, translations) + weight * penalty

    return energy


def _schedule(config: GraspingConfig, cloud: torch.Tensor) -> Schedule:
    bounds = None
    if config.translation_margin is not None:
        margin = config.translation_margin
        bounds = (cloud.min(0).values - margin, cloud.max(0).values + margin)
    return Schedule(
        iterations=config.iterations,
        learning_rate=config.learning_rate,
        prune_at=config.prune_at,
        early_stop_tol=config.early_stop_tol,
        early_stop_patience=config.early_stop_patience,
        bounds=bounds,
        check_every=config.feasibility.check_every,
    )


class _frozen:
    """Evaluate a model without tracking its weights' gradients, restoring its flags after:
    the optimiser differentiates with respect to the poses only, and the caller's model must
    come out as it went in."""

    def __init__(self, model: LNDF) -> None:
        self.model = model

    def __enter__(self) -> None:
        self.flags = [p.requires_grad for p in self.model.parameters()]
        self.training = self.model.training
        self.model.eval().requires_grad_(False)

    def __exit__(self, *exc) -> None:
        for p, flag in zip(self.model.parameters(), self.flags):
            p.requires_grad_(flag)
        self.model.train(self.training)


def _result(
    trace: Trace,
    winner: int,
    r_init: torch.Tensor,
    t_init: torch.Tensor,
    chosen: torch.Tensor,
    target: torch.Tensor,
    frame_id: str,
    verdict: feasibility.Feasibility,
    surface: torch.Tensor,
    advance: float,
    reranked: torch.Tensor | None = None,
    allowed: torch.Tensor | None = None,
    turn: float | None = None,
    slope: float | None = None,
) -> GraspResult:
    energies = trace.energies.numpy()
    finite = np.isfinite(energies)
    last_row = finite.shape[0] - 1 - np.argmax(finite[::-1], axis=0)  # last finite row per column
    values = {
        # Each candidate's result (its best feasible pose at a check point, else its last; see
        # `optimize.minimise`): its energy, the iteration it was taken at, and how long the
        # candidate was descended in all.
        "energy": trace.result_energies.double().numpy(),
        "at": trace.at.double().numpy(),
        "iterations": last_row.astype(np.float64),
        # The open gripper against the cloud at each result (whether or not the config ranked
        # by it): 1/0 verdict, cloud points inside the gripper, points between the fingers,
        # extent of those points along the closing axis (m, `feasibility.between_span`) and the
        # surface they stand for (m^2, `feasibility.between_area`), points past the fingertips
        # (`feasibility.points_beyond`), deepest corner below the floor estimate (m), approach
        # the arm can take (1/0).
        "feasible": verdict.feasible.double().numpy(),
        "collision_points": verdict.collisions.double().numpy(),
        "points_between": verdict.between.double().numpy(),
        "between_span": verdict.span.double().numpy(),
        "between_area": verdict.area.double().numpy(),
        "points_beyond": verdict.beyond.double().numpy(),
        "below_floor": verdict.below_floor.double().numpy(),
        "reachable": verdict.reachable.double().numpy(),
        "chosen": (np.arange(energies.shape[1]) == winner).astype(np.float64),
        # The facing surface between the fingers (m, grasp-frame z, NaN: none) and, for the chosen
        # candidate, how far the grasp pose was seated beyond its result along the approach axis
        # (`seat`; the grasp pose is the chosen candidate's moved by that much).
        "surface_z": surface.double().numpy(),
        "seat_advance": np.where(np.arange(energies.shape[1]) == winner, advance, 0.0),
    }
    if allowed is not None:  # 1/0: whether the choice rules allow each result (`GraspingConfig.choice`)
        values["choice_ok"] = allowed.double().numpy()
    if reranked is not None:  # the re-rank's energy of each result (`GraspingConfig.rerank`)
        values["rerank_energy"] = reranked.double().numpy()
    if turn is not None:  # the chosen grasp's turn about its approach axis (rad, `GraspingConfig.align`)
        values["align_turn"] = np.where(np.arange(energies.shape[1]) == winner, turn, 0.0)
    if slope is not None:  # the chosen grasp's pinched part's slope from level (rad, NaN: none; `align`)
        values["align_slope"] = np.where(np.arange(energies.shape[1]) == winner, slope, np.nan)
    candidates = _pose_set("grasp_candidates", trace.rotations, trace.translations, frame_id, values)
    seated = trace.translations.clone()
    seated[winner] += advance * trace.rotations[winner][:, 2]
    final = trace.rotations.clone()
    if turn:
        final[winner] = final[winner] @ _about_z(turn)
    chosen_pose = _pose_set("grasp_pose", final, seated, frame_id, {}).pose(winner)
    initial = _pose_set("grasp_initial_candidates", r_init, t_init, frame_id, {})
    return GraspResult(
        grasp_pose=chosen_pose,
        candidates=candidates,
        initial_candidates=initial,
        energies=energies,
        descriptors=chosen.numpy(),
        target_descriptors=target.numpy(),
        winner=winner,
    )


def _pose_set(name, rotations, translations, frame_id, values) -> PoseSet:
    """Candidate poses (K, 3, 3) and (K, 3) -> a PoseSet in float64 with quaternion w >= 0."""
    quaternions = matrix_to_quaternion(rotations.double())
    quaternions = torch.where(quaternions[:, 3:] < 0, -quaternions, quaternions)
    return PoseSet(name, translations.double().numpy(), quaternions.numpy(), values, frame_id)
