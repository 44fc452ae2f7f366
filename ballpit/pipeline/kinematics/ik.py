"""Differential inverse kinematics for the Panda hand: damped least squares, batched.

One step (`ik_step`) moves the joints towards a target hand pose:

    e   = [p_target - p, log(R_target R^T)]          world-frame pose error (m, rad)
    dq  = J^T (J J^T + damping^2 I)^-1 e              damped least squares
        + (I - J^+ J) posture_gain (q_posture - q)    posture, only in the task's null space
    dq *= min(1, min_i max_step_i / |dq_i|)            per-joint step (velocity) limit, uniform
    q'  = clip(q + dq, lower, upper)                   joint position limits

and reports, for the joints it started from, the residual (mm, deg), the manipulability
sqrt(det J J^T) and the smallest singular value of J, plus which joints the step clipped.
`solve_ik` iterates steps until the tolerance is met. Every row of a batch is independent, which
is how the planner tries several initial guesses for one target at once.

The arithmetic is numpy (`PandaArm.jacobian`): a plan takes thousands of steps on one or a few
configurations, where torch's per-operation overhead dominated.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ballpit.pipeline.robot import PandaArm


@dataclass(frozen=True, eq=False)
class IKOptions:
    """How `solve_ik` iterates. Tolerances bound the residual; `max_step` (rad per step, a
    scalar or one per joint) is the velocity limit times the step's duration when tracking."""

    damping: float = 0.05
    posture_gain: float = 0.05
    position_tolerance_mm: float = 1.0
    rotation_tolerance_deg: float = 1.0
    max_iterations: int = 200
    max_step: float | np.ndarray = 0.2


@dataclass(frozen=True, eq=False)
class IKResult:
    """The outcome of `solve_ik` per batch row (numpy): final `joints` (B, 7) and the residual,
    manipulability and smallest singular value there; `limit_hits` (B, 7) is any joint clipped on
    the way; `iterations` (B,) the steps taken."""

    joints: np.ndarray
    position_error_mm: np.ndarray
    rotation_error_deg: np.ndarray
    manipulability: np.ndarray
    min_singular_value: np.ndarray
    converged: np.ndarray
    limit_hits: np.ndarray
    iterations: np.ndarray


def rotation_log(rot: np.ndarray) -> np.ndarray:
    """Rotation vectors (B, 3) of rotation matrices (B, 3, 3), exact up to and including pi."""
    antisym = (rot - rot.transpose(0, 2, 1)) / 2
    skew = np.stack([antisym[:, 2, 1], antisym[:, 0, 2], antisym[:, 1, 0]], axis=1)  # sin(angle) axis
    sin = np.linalg.norm(skew, axis=1)
    cos = (np.trace(rot, axis1=1, axis2=2) - 1.0) / 2.0
    angle = np.arctan2(sin, cos)
    small = sin < 1e-7
    scale = np.where(small, 1.0, angle / np.where(small, 1.0, sin))
    out = skew * scale[:, None]
    # Near pi the skew part vanishes; the axis is then the largest column of (R + I), up to sign.
    flip = small & (cos < 0)
    if flip.any():
        sym = rot[flip] + np.eye(3)
        column = np.take_along_axis(sym, np.linalg.norm(sym, axis=1).argmax(axis=1)[:, None, None], axis=2)[:, :, 0]
        norm = np.maximum(np.linalg.norm(column, axis=1, keepdims=True), 1e-12)
        out[flip] = column / norm * angle[flip, None]
    return out


def pose_error(current: np.ndarray, target: np.ndarray) -> np.ndarray:
    """World-frame error (B, 6) from `current` to `target` poses (B, 4, 4): position, then the
    rotation vector of target R current R^T (matching the Jacobian's angular rows)."""
    dp = target[:, :3, 3] - current[:, :3, 3]
    dr = rotation_log(target[:, :3, :3] @ current[:, :3, :3].transpose(0, 2, 1))
    return np.concatenate([dp, dr], axis=1)


def manipulability(jac: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Yoshikawa's sqrt(det J J^T) and the smallest singular value, per row of (B, 6, 7)."""
    sigma = np.linalg.svd(jac, compute_uv=False)
    return sigma.prod(axis=1), sigma[:, -1]


# Singular values below this are treated as zero when projecting onto the null space.
_RANK_EPS = 1e-9


def _damped_step(jac: np.ndarray, error: np.ndarray, posture_pull: np.ndarray, damping: float):
    """DLS task step plus the posture pull projected onto the null space, from one SVD.

    With J = U S V^T: J^T (J J^T + d^2 I)^-1 = V diag(s / (s^2 + d^2)) U^T, and the exact null
    space projector is I - V_r V_r^T over the non-zero singular values. The projector is exact
    (not damped) because a damped one would let the posture pull leak into the task and leave a
    steady-state error of a few millimetres.
    """
    u, sigma, vh = np.linalg.svd(jac, full_matrices=False)  # (B,6,6), (B,6), (B,6,7)
    gain = sigma / (sigma**2 + damping**2)
    task = np.einsum("bji,bj->bi", vh, gain * np.einsum("bji,bj->bi", u, error))
    v_rank = vh * (sigma > _RANK_EPS)[:, :, None]
    null = posture_pull - np.einsum("bji,bj->bi", v_rank, np.einsum("bji,bi->bj", v_rank, posture_pull))
    return task + null, sigma


def _limit_step(dq: np.ndarray, max_step: np.ndarray) -> np.ndarray:
    # Uniform scaling keeps the direction of the step, so the hand keeps moving along the
    # commanded twist instead of veering off when one joint saturates.
    ratio = (np.abs(dq) / max_step).max(axis=1, keepdims=True)
    return dq / np.maximum(ratio, 1.0)


@dataclass(frozen=True, eq=False)
class IKStep:
    """One batched step: `joints` (B, 7) after the step; the residual and the singular values of
    J (`sigma`, (B, 6)) describe the joints it started from; `limit_hits` (B, 7) are the joints
    that the step clipped at a limit."""

    joints: np.ndarray
    position_error_mm: np.ndarray
    rotation_error_deg: np.ndarray
    sigma: np.ndarray
    limit_hits: np.ndarray


def ik_step(arm: PandaArm, q: np.ndarray, target: np.ndarray, posture: np.ndarray, options: IKOptions,
            lower: np.ndarray, upper: np.ndarray) -> IKStep:
    """One damped-least-squares step for joints (B, 7) towards hand targets (B, 4, 4).

    `posture` (7,) or (B, 7) is pulled towards in the null space; `lower`/`upper` (7,) are the
    joint bounds the result is clipped to (the URDF limits, possibly shrunk by a margin).
    """
    jac, pose = arm.jacobian(q)
    error = pose_error(pose, target)
    dq, sigma = _damped_step(jac, error, options.posture_gain * (posture - q), options.damping)
    dq = _limit_step(dq, np.asarray(options.max_step, dtype=np.float64))
    wanted = q + dq
    clipped = np.minimum(np.maximum(wanted, lower), upper)
    return IKStep(
        joints=clipped,
        position_error_mm=np.linalg.norm(error[:, :3], axis=1) * 1e3,
        rotation_error_deg=np.rad2deg(np.linalg.norm(error[:, 3:], axis=1)),
        sigma=sigma,
        limit_hits=clipped != wanted,
    )


def _converged(step: IKStep, options: IKOptions) -> np.ndarray:
    return (step.position_error_mm <= options.position_tolerance_mm) & (
        step.rotation_error_deg <= options.rotation_tolerance_deg
    )


def solve_ik(
    arm: PandaArm,
    target: np.ndarray,
    seed: np.ndarray,
    posture: np.ndarray,
    options: IKOptions,
    lower: np.ndarray | None = None,
    upper: np.ndarray | None = None,
) -> IKResult:
    """Iterate `ik_step` from `seed` (B, 7) towards `target` (B, 4, 4) until every row is within
    tolerance or `options.max_iterations` steps were taken. Rows that converge stop moving.

    The last evaluation is never applied, so the reported residual is that of the returned joints.
    Bounds default to the URDF limits.
    """
    q = np.array(seed, dtype=np.float64).reshape(-1, arm.dof)
    goal = np.asarray(target, dtype=np.float64).reshape(-1, 4, 4)
    rest = np.asarray(posture, dtype=np.float64)
    lo = np.asarray(arm.lower if lower is None else lower, dtype=np.float64)
    hi = np.asarray(arm.upper if upper is None else upper, dtype=np.float64)
    hits = np.zeros(q.shape, dtype=bool)
    iterations = np.zeros(q.shape[0], dtype=np.int64)
    for it in range(options.max_iterations + 1):
        step = ik_step(arm, q, goal, rest, options, lo, hi)
        done = _converged(step, options)
        if it == options.max_iterations or bool(done.all()):
            break
        moving = ~done
        q = np.where(moving[:, None], step.joints, q)
        hits |= step.limit_hits & moving[:, None]
        iterations += moving
    return IKResult(
        joints=q,
        position_error_mm=step.position_error_mm,
        rotation_error_deg=step.rotation_error_deg,
        manipulability=step.sigma.prod(axis=1),
        min_singular_value=step.sigma[:, -1].copy(),
        converged=done,
        limit_hits=hits,
        iterations=iterations,
    )


def restart_seeds(arm: PandaArm, seed: np.ndarray, count: int, rng_seed: int) -> np.ndarray:
    """`seed` followed by `count` configurations drawn uniformly inside the joint limits from a
    generator seeded with `rng_seed` (so that the same call always tries the same guesses)."""
    rng = np.random.default_rng(rng_seed)
    draws = rng.uniform(arm.lower, arm.upper, size=(count, arm.dof))
    return np.vstack([np.asarray(seed, dtype=np.float64).reshape(1, arm.dof), draws])


def _select(result: IKResult, seed: np.ndarray) -> int:
    # Among the rows that converged, the one nearest the seed keeps the motion short; without
    # any, the smallest residual (metres and radians weighted alike, 1 mm ~ 0.057 deg) wins.
    if result.converged.any():
        distance = np.abs(result.joints - seed).sum(axis=1)
        return int(np.argmin(np.where(result.converged, distance, np.inf)))
    cost = result.position_error_mm * 1e-3 + np.deg2rad(result.rotation_error_deg)
    return int(np.argmin(cost))


def solve_ik_restarts(
    arm: PandaArm,
    target: np.ndarray,
    seed: np.ndarray,
    posture: np.ndarray,
    options: IKOptions,
    restarts: int,
    rng_seed: int,
    lower: np.ndarray | None = None,
    upper: np.ndarray | None = None,
) -> IKResult:
    """Solve one target (4, 4) from `seed` (7,); if that fails, from `restarts` random guesses at
    once (one batch), and keep the converged solution nearest the seed. Returns a 1-row result."""
    seed = np.asarray(seed, dtype=np.float64)
    first = solve_ik(arm, target, seed, posture, options, lower, upper)
    if first.converged[0] or restarts == 0:
        return first
    guesses = restart_seeds(arm, seed, restarts, rng_seed)
    targets = np.repeat(np.reshape(target, (1, 4, 4)), len(guesses), axis=0)
    batch = solve_ik(arm, targets, guesses, posture, options, lower, upper)
    best = _select(batch, seed)
    return IKResult(**{name: value[best : best + 1] for name, value in vars(batch).items()})
