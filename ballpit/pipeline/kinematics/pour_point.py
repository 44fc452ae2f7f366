"""Where to pour from: the centre of the container's opening, estimated from its partial cloud.

Pivoting the pour about the opening keeps it over the pit as the container tilts, so the balls
leave from above the pit's centre. The opening is found in horizontal slices of the cloud
`OPENING_SLICE_M` thick: the highest slice whose footprint (convex hull area) is at least
`OPENING_AREA_FRACTION` of the largest slice's is the rim. A handle over the opening (a basket's
arch) is a thin strip: its slices are far smaller.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import ConvexHull, QhullError

from ballpit.log.types import PointCloud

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
