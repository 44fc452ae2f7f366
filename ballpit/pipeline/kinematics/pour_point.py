"""Where to pour from: the centre of the container's opening, estimated from its partial cloud.

Pivoting the pour about the opening keeps it over the pit as the container tilts, so the balls
leave from above the pit's centre. The opening's height is `ballpit.pipeline.opening`'s (the
grasp stage's choice rules read it too).
"""

from __future__ import annotations

import numpy as np

from ballpit.log.types import PointCloud
from ballpit.pipeline.opening import OPENING_SLICE_M, opening_height

__all__ = ["OPENING_SLICE_M", "RIM_DEPTH_M", "opening_height", "pour_point", "rim_points"]


def pour_point(cloud: PointCloud) -> np.ndarray:
    """The point of the container to bring over the pit and pour about: the middle of the
    cloud's footprint, at the height of its rim (`opening_height`)."""
    xyz = cloud.xyz.astype(np.float64)
    if len(xyz) == 0:
        raise ValueError("the container's cloud is empty: no opening to pour from")
    lo, hi = xyz.min(axis=0), xyz.max(axis=0)
    return np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, opening_height(xyz)])


RIM_DEPTH_M = 0.01


def rim_points(cloud: PointCloud) -> np.ndarray:
    """(N, 3) the cloud's points of the rim: within `RIM_DEPTH_M` below the opening's height
    (`opening_height`), and not above it by more than a slice (a handle arching over the opening
    is left out but for its feet)."""
    xyz = cloud.xyz.astype(np.float64)
    if len(xyz) == 0:
        return xyz.reshape(0, 3)
    top = opening_height(xyz)
    return xyz[(xyz[:, 2] >= top - RIM_DEPTH_M) & (xyz[:, 2] <= top + OPENING_SLICE_M)]
