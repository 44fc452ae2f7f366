"""Single unit quaternions (x, y, z, w) in plain floats, for the code that runs at every look of
an episode (the container's pose, a ball's place in its cavity).

SciPy 1.17's `Rotation` spends 20-30 us per call on one rotation (array-API dispatch and
checks around its Cython core): `from_quat`, `*` and `as_quat` took 90 us per container pose,
a third of the execution loop's own cost. These functions compute what those do, in the same
order of operations, so they give the same bits on this machine (`tests/test_quaternion.py`
compares them with SciPy bit for bit; `scripts/log_digests.py` proves the logs unchanged):
`normalised` is `Rotation.from_quat(q).as_quat()`, `multiply(p, q)` is
`(Rotation.from_quat(p) * Rotation.from_quat(q)).as_quat()` for unit p and q, and `matrix` is
`Rotation.from_quat(q).as_matrix()` for a unit q. Batches and everything else go to SciPy.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

Quat = tuple[float, float, float, float]


def normalised(q: Sequence[float] | np.ndarray) -> Quat:
    """`q` divided by its norm."""
    x, y, z, w = (float(v) for v in q)
    n = math.sqrt(x * x + y * y + z * z + w * w)
    if n == 0.0:
        raise ValueError("a quaternion of zero norm is no rotation")
    return x / n, y / n, z / n, w / n


def multiply(p: Quat, q: Quat) -> Quat:
    """The rotation `p` after `q` (`p * q`), normalised."""
    px, py, pz, pw = p
    qx, qy, qz, qw = q
    return normalised((
        pw * qx + qw * px + (py * qz - pz * qy),
        pw * qy + qw * py + (pz * qx - px * qz),
        pw * qz + qw * pz + (px * qy - py * qx),
        pw * qw - px * qx - py * qy - pz * qz,
    ))


def matrix(q: Quat) -> np.ndarray:
    """The rotation matrix (3, 3) of the unit quaternion `q`."""
    x, y, z, w = q
    x2, y2, z2, w2 = x * x, y * y, z * z, w * w
    xy, zw, xz, yw, yz, xw = x * y, z * w, x * z, y * w, y * z, x * w
    return np.array([
        [x2 - y2 - z2 + w2, 2 * (xy - zw), 2 * (xz + yw)],
        [2 * (xy + zw), -x2 + y2 - z2 + w2, 2 * (yz - xw)],
        [2 * (xz - yw), 2 * (yz + xw), -x2 - y2 + z2 + w2],
    ])
