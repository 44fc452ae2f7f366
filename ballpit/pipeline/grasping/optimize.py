"""L-NDF energy minimisation over SE(3): many candidate poses descended together, in one batch.

A candidate's pose is `(R_init @ exp(v), t)`; the optimiser descends on `t` (metres, world frame)
and the axis-angle delta `v` (radians) with Adam. Everything is batched over candidates: one
decoder call per iteration evaluates every query point of every live candidate.

Two ways of spending fewer decoder evaluations than the paper's 20 x 500, both optional and
both measured in `benchmarks/grasp_speed.py`:

- successive halving: at the iterations listed in `prune_at`, the worse half of the live
  candidates (by current energy) is dropped, so early iterations explore widely and late ones
  refine few;
- early stopping: stop once no live candidate has lowered its best energy by more than
  `early_stop_tol` over the last `early_stop_patience` iterations.

Adam is written out here (it is a few lines) rather than taken from `torch.optim` because
pruning slices its state together with the parameters; the update is the textbook one, so a
run without pruning equals `torch.optim.Adam` on the same parameters.

Determinism: the caller supplies the initial poses (drawn from a `torch.Generator`); nothing
here draws random numbers, and on a fixed number of torch threads every operation is
deterministic on CPU, so the same inputs give the same result bit for bit.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from ballpit.pipeline.grasping.model import LNDF, FeatureGrid
from ballpit.pipeline.grasping.rotations import axis_angle_to_matrix, random_rotations

# Energy of candidate poses: (B, 3, 3) rotations, (B, 3) translations -> (B,) energies.
EnergyFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
# Feasibility of candidate poses, same arguments -> (B,) bools (`feasibility.check`).
FeasibleFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]

_ADAM_BETAS = (0.9, 0.999)
_ADAM_EPS = 1e-8


@dataclass(frozen=True)
class Schedule:
    """How long to descend and which candidates to keep."""

    iterations: int
    learning_rate: float = 1e-2
    prune_at: tuple[int, ...] = ()
    min_candidates: int = 1
    early_stop_tol: float = 0.0  # 0 disables early stopping
    early_stop_patience: int = 20
    # Box (lo, hi), each (3,), that the translations are projected into after every step.
    bounds: tuple[torch.Tensor, torch.Tensor] | None = None
    # With a feasibility function, poses are also judged every `check_every` iterations (0:
    # only at the start, at pruning and at the end).
    check_every: int = 0


@dataclass(frozen=True)
class Trace:
    """What the descent did, for every candidate (indexed as the initial poses were given).

    `energies` (T + 1, K): the energy at each iteration, row T after the last step; NaN once a
    candidate was pruned. `rotations` (K, 3, 3) and `translations` (K, 3): each candidate's
    result: without a feasibility function its last pose (where it was pruned, or where the
    descent stopped); with one, the lowest-energy feasible pose it took at a check point, or its
    last pose if it never was feasible there. `at` (K,): the iteration of that pose, and
    `result_energies` (K,) its energy. `winner`: the candidate whose result is chosen (see
    `minimise`). `feasible` (K,): each result's verdict (all True without a feasibility
    function).
    """

    energies: torch.Tensor
    rotations: torch.Tensor
    translations: torch.Tensor
    winner: int
    feasible: torch.Tensor
    at: torch.Tensor
    result_energies: torch.Tensor

    @property
    def iterations_run(self) -> int:
        return self.energies.shape[0] - 1


def initial_poses(
    num: int, cloud: torch.Tensor, generator: torch.Generator, translations: str = "bbox"
) -> tuple[torch.Tensor, torch.Tensor]:
    """Random initial poses: rotations uniform on SO(3), drawn first; translations uniform inside
    the axis-aligned bounding box of the observed (N, 3) cloud (`"bbox"`, L-NDF's) or at
    observed points drawn uniformly (`"cloud"`)."""
    rotations = random_rotations(num, generator, dtype=torch.float64).to(cloud.dtype)
    if translations == "cloud":
        picks = torch.randint(len(cloud), (num,), generator=generator)
        return rotations, cloud[picks].clone()
    if translations != "bbox":
        raise ValueError(f"unknown initial translations {translations!r} (bbox or cloud)")
    lo, hi = cloud.min(0).values, cloud.max(0).values
    u = torch.rand(num, 3, generator=generator, dtype=torch.float64).to(cloud.dtype)
    return rotations, lo + u * (hi - lo)


def screen_initial_poses(
    num: int,
    rotations: torch.Tensor,
    translations: torch.Tensor,
    energy_fn: EnergyFn,
    feasible_fn: FeasibleFn | None = None,
    chunk: int = 256,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The `num` most promising of S sampled poses (S, 3, 3), (S, 3), as initial candidates.

    Without `feasible_fn`: the `num` lowest energies (one evaluation per sample, no gradient, in
    chunks of `chunk` poses). With it: the feasible samples by energy (only they are evaluated),
    then, if fewer than `num` are feasible, infeasible ones in the order they were drawn. Stable
    sorts: ties resolve by sample index. The descent then spends its decoder calls on poses that
    already hold something, instead of on the air that most random poses start in."""
    with torch.no_grad():
        if feasible_fn is None:
            scored = torch.arange(len(rotations))
        else:
            scored = feasible_fn(rotations, translations).nonzero()[:, 0]
        energy = torch.cat([energy_fn(rotations[i], translations[i]) for i in scored.split(chunk)]) \
            if len(scored) else torch.empty(0, dtype=translations.dtype)
        order = scored[torch.sort(energy, stable=True).indices]
        if len(order) < num:
            rest = torch.ones(len(rotations), dtype=torch.bool)
            rest[scored] = False
            order = torch.cat([order, rest.nonzero()[:, 0]])
    keep = order[:num]
    return rotations[keep].clone(), translations[keep].clone()


def minimise(
    energy_fn: EnergyFn,
    init_rotations: torch.Tensor,
    init_translations: torch.Tensor,
    schedule: Schedule,
    feasible_fn: FeasibleFn | None = None,
) -> Trace:
    """Descend all candidates together; return every candidate's energies and result pose.

    With `feasible_fn`, pruning drops infeasible candidates before feasible ones (by energy
    within each group), and every candidate keeps the lowest-energy feasible pose it took at a
    check point (its start, each pruning iteration, every `check_every` iterations, its end).
    The winner is the candidate with the best of those, so a descent that slides a feasible
    start into the container or off the handle cannot lose it. Only when no candidate was ever
    feasible does the lowest final energy win."""
    k = init_translations.shape[0]
    dtype = init_translations.dtype
    alive = torch.arange(k)
    r0 = init_rotations.detach().clone()
    x = torch.cat([init_translations.detach(), torch.zeros_like(init_translations)], 1)
    adam = _AdamState.zeros_like(x)
    history = torch.full((schedule.iterations + 1, k), math.nan, dtype=dtype)
    last_r, last_t = r0.clone(), init_translations.detach().clone()
    best = torch.full((k,), math.inf, dtype=dtype)
    best_at = torch.zeros(k, dtype=torch.long)
    kept = _KeptPoses(k, r0, dtype)
    early_stopping = schedule.early_stop_tol > 0
    step = 0
    for step in range(schedule.iterations):
        energy, grad = _energy_and_grad(energy_fn, r0[alive], x)
        history[step, alive] = energy.detach()
        if early_stopping:  # (each candidate's best energy serves nothing else)
            improved = energy.detach() < best[alive] - schedule.early_stop_tol
            best[alive] = torch.minimum(best[alive], energy.detach())
            best_at[alive] = torch.where(improved, step, best_at[alive])
        pruning = step in schedule.prune_at and len(alive) > schedule.min_candidates
        infeasible = None
        checking = step == 0 or (schedule.check_every > 0 and step % schedule.check_every == 0)
        if feasible_fn is not None and (pruning or checking):
            with torch.no_grad():
                poses = _poses(r0[alive], x)
                feasible_now = feasible_fn(*poses)
            kept.offer(alive, *poses, energy.detach(), feasible_now, step)
            infeasible = ~feasible_now
        if pruning:
            keep = _better_half(energy.detach(), schedule.min_candidates, infeasible)
            with torch.no_grad():
                last_r[alive], last_t[alive] = _poses(r0[alive], x)
            alive, x, grad = alive[keep], x[keep], grad[keep]
            adam = adam.select(keep)
        x = adam.step(x, grad, schedule.learning_rate)
        if schedule.bounds is not None:
            x[:, :3] = torch.maximum(torch.minimum(x[:, :3], schedule.bounds[1]), schedule.bounds[0])
        if early_stopping and step - int(best_at[alive].max()) >= schedule.early_stop_patience:
            break
    with torch.no_grad():
        rotations, translations = _poses(r0[alive], x)
        final = energy_fn(rotations, translations)
    history = history[: step + 2]
    history[-1, alive] = final
    last_r[alive], last_t[alive] = rotations, translations
    end = history.shape[0] - 1
    last_row = end - torch.isfinite(history).flip(0).to(torch.uint8).argmax(0)
    last_e = history[last_row, torch.arange(k)]
    if feasible_fn is None:
        return Trace(history, last_r, last_t, int(alive[final.argmin()]), torch.ones(k, dtype=torch.bool),
                     last_row, last_e)
    with torch.no_grad():
        kept.offer(alive, rotations, translations, final, feasible_fn(rotations, translations), end)
    if not torch.isfinite(kept.energy).any():  # never feasible: the lowest final energy, as without
        return Trace(history, last_r, last_t, int(alive[final.argmin()]), torch.zeros(k, dtype=torch.bool),
                     last_row, last_e)
    has = torch.isfinite(kept.energy)
    rot = torch.where(has[:, None, None], kept.rotations, last_r)
    trans = torch.where(has[:, None], kept.translations, last_t)
    return Trace(history, rot, trans, int(kept.energy.argmin()), has, torch.where(has, kept.at, last_row),
                 torch.where(has, kept.energy, last_e))


class _KeptPoses:
    """Per candidate, the lowest-energy feasible pose offered so far (energy inf: none yet)."""

    def __init__(self, k: int, r0: torch.Tensor, dtype: torch.dtype) -> None:
        self.energy = torch.full((k,), math.inf, dtype=dtype)
        self.rotations = r0.clone()
        self.translations = torch.zeros(k, 3, dtype=dtype)
        self.at = torch.full((k,), -1, dtype=torch.long)

    def offer(self, rows, rotations, translations, energy, feasible, step: int) -> None:
        better = feasible & (energy < self.energy[rows])
        idx = rows[better]
        self.energy[idx] = energy[better]
        self.rotations[idx] = rotations[better].detach()
        self.translations[idx] = translations[better].detach()
        self.at[idx] = step


def _poses(r0: torch.Tensor, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Parameters (B, 6) = (translation, axis-angle delta) -> rotations and translations."""
    return r0 @ axis_angle_to_matrix(x[:, 3:]), x[:, :3]


def _energy_and_grad(energy_fn: EnergyFn, r0: torch.Tensor, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    x = x.detach().requires_grad_(True)
    energy = energy_fn(*_poses(r0, x))
    # Summing keeps each candidate's gradient independent of how many candidates there are;
    # autograd.grad (not backward) leaves no .grad on the model's weights.
    (grad,) = torch.autograd.grad(energy.sum(), [x])
    return energy, grad


def _better_half(energy: torch.Tensor, min_keep: int, infeasible: torch.Tensor | None = None) -> torch.Tensor:
    """Indices of the ceil(B / 2) (at least `min_keep`) lowest energies, in their original order;
    with `infeasible` (B,) bools, every feasible candidate ranks before every infeasible one.

    Stable sorts make ties resolve by index, so pruning is deterministic.
    """
    keep = max(min_keep, math.ceil(energy.shape[0] / 2))
    order = torch.sort(energy, stable=True).indices
    if infeasible is not None:
        order = order[torch.sort(infeasible[order].to(torch.uint8), stable=True).indices]
    return order[:keep].sort().values


class _AdamState:
    """Adam's moments for a (B, P) parameter batch; rows can be selected when pruning."""

    def __init__(self, m: torch.Tensor, v: torch.Tensor, t: int = 0) -> None:
        self.m, self.v, self.t = m, v, t

    @staticmethod
    def zeros_like(x: torch.Tensor) -> _AdamState:
        return _AdamState(torch.zeros_like(x), torch.zeros_like(x))

    def select(self, rows: torch.Tensor) -> _AdamState:
        return _AdamState(self.m[rows], self.v[rows], self.t)

    def step(self, x: torch.Tensor, grad: torch.Tensor, lr: float) -> torch.Tensor:
        b1, b2 = _ADAM_BETAS
        self.t += 1
        self.m = b1 * self.m + (1 - b1) * grad
        self.v = b2 * self.v + (1 - b2) * grad * grad
        m_hat = self.m / (1 - b1**self.t)
        v_hat = self.v / (1 - b2**self.t)
        return (x - lr * m_hat / (v_hat.sqrt() + _ADAM_EPS)).detach()


@contextmanager
def torch_threads(n: int):
    """Run a block on exactly `n` intra-op threads, restoring the previous count afterwards.

    CPU kernels split reductions by thread, so the thread count is part of what makes a result
    reproducible bit for bit; the stage pins it from its config.
    """
    previous = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def minimise_reference(
    energy_fn: EnergyFn,
    init_rotations: torch.Tensor,
    init_translations: torch.Tensor,
    iterations: int,
    learning_rate: float,
) -> Trace:
    """The plain method, one candidate after another with `torch.optim.Adam`.

    The yardstick that `minimise` is checked against (tests) and timed against
    (`benchmarks/grasp_speed.py`); not used by the stage.
    """
    k = init_translations.shape[0]
    history = torch.empty(iterations + 1, k, dtype=init_translations.dtype)
    rotations, translations = torch.empty_like(init_rotations), torch.empty_like(init_translations)
    for i in range(k):
        x = torch.cat([init_translations[i], torch.zeros(3, dtype=init_translations.dtype)]).unsqueeze(0)
        x.requires_grad_(True)
        opt = torch.optim.Adam([x], lr=learning_rate, betas=_ADAM_BETAS, eps=_ADAM_EPS)
        r0 = init_rotations[i : i + 1]
        for step in range(iterations):
            energy = energy_fn(*_poses(r0, x))
            history[step, i] = energy.detach()[0]
            (x.grad,) = torch.autograd.grad(energy.sum(), [x])
            opt.step()
        with torch.no_grad():
            r, t = _poses(r0, x)
            history[iterations, i] = energy_fn(r, t)[0]
        rotations[i], translations[i] = r[0], t[0]
    return Trace(history, rotations, translations, int(history[-1].argmin()), torch.ones(k, dtype=torch.bool),
                 torch.full((k,), iterations), history[-1].clone())


def descriptor_energy(
    model: LNDF, grid: FeatureGrid, query_points: torch.Tensor, target: torch.Tensor, kind: str
) -> EnergyFn:
    """L-NDF's energy: the distance between the descriptors at a candidate's query points
    (Q, 3), moved by its pose, and the target descriptors (Q, D).

    `l1`: mean absolute difference over points and channels (L-NDF); `cosine`: one minus the
    mean cosine similarity per point.
    """
    if kind == "l1":
        def l1(rotations: torch.Tensor, translations: torch.Tensor) -> torch.Tensor:
            raw = pose_descriptors(model, grid, query_points, rotations, translations, normalised=False)
            return _NormalisedL1.apply(raw, target)

        return l1
    target = F.normalize(target, dim=-1)

    def cosine(rotations: torch.Tensor, translations: torch.Tensor) -> torch.Tensor:
        d = pose_descriptors(model, grid, query_points, rotations, translations)
        return 1.0 - (d * target).sum(-1).mean(-1)

    return cosine


_NORMALIZE_EPS = 1e-12  # F.normalize's default


class _NormalisedL1(torch.autograd.Function):
    """(B,) mean |a / |a| - target| over points and channels, for raw descriptors a (B, Q, D).

    The forward is `F.normalize` followed by the L1 mean, operation for operation, so energies
    are the same bits as `(model.descriptors(...) - target).abs().mean((1, 2))`. The backward is
    written out: autograd's chain through `normalize`, `sub` and `abs` made about a dozen passes
    over the (B, Q, D) tensor, the closed form below seven, and those passes were most of the
    backward pass, itself about four fifths of a descent step at 40 candidates (46 ms, 10 of them
    forward; `benchmarks/grasp_speed.py`'s profile). With d = a / n, n = max(|a|, eps) and
    s = sign(d - target) / (Q D):  dE/da = (s - d (s . d)) / n where |a| > eps, else s / eps.
    """

    @staticmethod
    def forward(ctx, raw: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        norm = raw.norm(2, dim=-1, keepdim=True)
        denom = norm.clamp_min(_NORMALIZE_EPS)
        d = raw / denom.expand_as(raw)
        diff = d - target
        ctx.save_for_backward(d, diff, denom, norm)
        return diff.abs().mean(dim=(1, 2))

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> tuple[torch.Tensor, None]:
        d, diff, denom, norm = ctx.saved_tensors
        scale = grad / (diff.shape[1] * diff.shape[2])
        s = diff.sign().mul_(scale[:, None, None])  # new tensors only: the saved ones stay intact
        radial = (s * d).sum(-1, keepdim=True)
        radial = torch.where(norm > _NORMALIZE_EPS, radial, radial.new_zeros(()))
        return s.sub_(d * radial).div_(denom), None


def pose_descriptors(
    model: LNDF, grid: FeatureGrid, query_points: torch.Tensor, rotations: torch.Tensor, translations: torch.Tensor,
    normalised: bool = True,
) -> torch.Tensor:
    """Descriptors (B, Q, D) at query points (Q, 3) moved by B poses, in one decoder call;
    `normalised=False`: before their L2 normalisation (`LNDF.descriptor_activations`)."""
    b, q = rotations.shape[0], query_points.shape[0]
    world = (query_points @ rotations.transpose(1, 2) + translations.unsqueeze(1)).reshape(1, b * q, 3)
    read_out = model.descriptors if normalised else model.descriptor_activations
    return read_out(grid, world).reshape(b, q, -1)
