"""The height of a container's opening, from its partial cloud.

The opening is found in horizontal slices of the cloud `OPENING_SLICE_M` thick: the highest slice
whose footprint (convex hull area) is at least `OPENING_AREA_FRACTION` of the largest slice's is
the rim. A handle over the opening (a basket's arch) is a thin strip: its slices are far smaller.
The kinematics stage pours about the opening (`kinematics.pour_point`); the grasp stage's choice
rules tell a cloud with something arching over its opening by it (`grasping.choice`).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import ConvexHull, QhullError

OPENING_SLICE_M = 0.005
OPENING_AREA_FRACTION = 0.5


def _footprint_area(xy: np.ndarray) -> float:
    if len(xy) < 3:
        return 0.0
    try:
        return float(ConvexHull(xy).volume)  # in 2-D, the hull's "volume" is its area
    except QhullError:  # all points on a line: no area
        return 0.0


def opening_height(xyz: np.ndarray) -> float:
    """The height (world z) of a container's opening from its cloud (N, 3): the top of the
    highest slice as wide as the body, so that a handle arching over the opening is not taken
    for its rim. Without a handle above the rim it is the cloud's top."""
    z = xyz[:, 2]
    bins = np.floor((z - z.min()) / OPENING_SLICE_M).astype(np.int64)
    areas = np.array([_footprint_area(xyz[bins == b, :2]) for b in range(int(bins.max()) + 1)])
    wide = np.flatnonzero(areas >= OPENING_AREA_FRACTION * areas.max())
    return float(z[bins == wide.max()].max())
