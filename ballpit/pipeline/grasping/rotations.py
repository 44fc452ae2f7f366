"""SO(3) and SE(3) helpers for the grasp optimiser, batched over leading dimensions (torch).

Axis-angle vectors are the rotation parameterisation the optimiser descends on: a candidate's
rotation is `R_init @ exp(v)` with `v` starting at zero, so `exp` must be smooth (and its
gradient exact) at and near `v = 0`; Taylor series take over below `_SMALL_ANGLE`.
"""

from __future__ import annotations

import torch

_SMALL_ANGLE = 1e-4  # radians; below it the closed forms lose precision and get NaN gradients


def skew(v: torch.Tensor) -> torch.Tensor:
    """(..., 3) -> (..., 3, 3) cross-product matrices, `skew(a) @ b == a x b`."""
    zero = torch.zeros_like(v[..., 0])
    x, y, z = v.unbind(-1)
    rows = (
        torch.stack([zero, -z, y], -1),
        torch.stack([z, zero, -x], -1),
        torch.stack([-y, x, zero], -1),
    )
    return torch.stack(rows, -2)


def axis_angle_to_matrix(v: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula: (..., 3) axis * angle -> (..., 3, 3) rotation matrices."""
    theta2 = (v * v).sum(-1, keepdim=True).unsqueeze(-1)
    small = theta2 < _SMALL_ANGLE**2
    # Substitute 1 where the angle is small so that the unused branch stays finite (and so does
    # its gradient, which torch.where still propagates as zero times the branch's gradient).
    safe2 = torch.where(small, torch.ones_like(theta2), theta2)
    theta = safe2.sqrt()
    a = torch.where(small, 1.0 - theta2 / 6.0, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24.0, (1.0 - torch.cos(theta)) / safe2)
    k = skew(v)
    eye = torch.eye(3, dtype=v.dtype, device=v.device).expand(k.shape)
    return eye + a * k + b * (k @ k)


def matrix_to_axis_angle(r: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotation matrices -> (..., 3) axis-angle with angle in [0, pi].

    Goes through the quaternion, which is well conditioned at every angle including pi.
    """
    q = matrix_to_quaternion(r)
    q = torch.where(q[..., 3:] < 0, -q, q)  # w >= 0 picks the angle in [0, pi]
    xyz, w = q[..., :3], q[..., 3:]
    sin_half = xyz.norm(dim=-1, keepdim=True)
    angle = 2.0 * torch.atan2(sin_half, w)
    # angle / sin(angle / 2) -> 2 as the angle -> 0.
    scale = torch.where(sin_half < 1e-8, 2.0 / w.clamp_min(1e-8), angle / sin_half.clamp_min(1e-12))
    return xyz * scale


def matrix_to_quaternion(r: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) -> (..., 4) unit quaternions (x, y, z, w), sign not normalised.

    Picks, per matrix, the largest of the four candidate denominators (Shepperd's method).
    """
    m = r
    trace = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    candidates = torch.stack(
        [
            torch.stack([1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2],
                         m[..., 0, 1] + m[..., 1, 0], m[..., 0, 2] + m[..., 2, 0],
                         m[..., 2, 1] - m[..., 1, 2]], -1),
            torch.stack([m[..., 0, 1] + m[..., 1, 0],
                         1 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2],
                         m[..., 1, 2] + m[..., 2, 1], m[..., 0, 2] - m[..., 2, 0]], -1),
            torch.stack([m[..., 0, 2] + m[..., 2, 0], m[..., 1, 2] + m[..., 2, 1],
                         1 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2],
                         m[..., 1, 0] - m[..., 0, 1]], -1),
            torch.stack([m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0],
                         m[..., 1, 0] - m[..., 0, 1], 1 + trace], -1),
        ],
        -2,
    )  # (..., 4, 4): row i is 4 * q_i * q
    diag = torch.stack(
        [candidates[..., 0, 0], candidates[..., 1, 1], candidates[..., 2, 2], candidates[..., 3, 3]],
        -1,
    )
    best = diag.argmax(-1, keepdim=True)
    row = torch.gather(candidates, -2, best.unsqueeze(-1).expand(*best.shape[:-1], 1, 4)).squeeze(-2)
    return row / row.norm(dim=-1, keepdim=True)


def quaternion_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """(..., 4) quaternions (x, y, z, w), any norm -> (..., 3, 3) rotation matrices."""
    q = q / q.norm(dim=-1, keepdim=True)
    x, y, z, w = q.unbind(-1)
    rows = (
        torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        torch.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        torch.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    )
    return torch.stack(rows, -2)


def random_rotations(n: int, generator: torch.Generator, dtype=torch.float64) -> torch.Tensor:
    """(n, 3, 3) rotations uniform on SO(3) (Haar): normalised 4-D Gaussians are uniform on S^3."""
    q = torch.randn(n, 4, generator=generator, dtype=dtype)
    return quaternion_to_matrix(q)
