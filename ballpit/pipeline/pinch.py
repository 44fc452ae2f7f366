"""What a parallel-jaw grip pinches: the direction of the points between its pads.

Closing fingers turn what they pinch (an arch, a handle, a wall's edge) into line with their
pads, about the approach axis, and centre it between them. `pinched` reads that part from a
cloud in the grasp frame (origin at the grasp point between the pads; x along the pads, y the
closing direction, z the approach): the points within `half_width` of the approach axis (the
open fingers' reach) and `depth` of the grasp point along it (the pads' extent), their
principal direction across the axis, and how clear it is. A round window, not a box: a box's
corners bias the direction towards its sides. Used by the grasp stage to turn the grasp into
line with what it will pinch (`grasping.align`) and by the pour planner to predict the turn
of a grasp that is not (`kinematics.pinch_turn`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, eq=False)
class Pinched:
    """`angle` (rad, within (-pi/2, pi/2]): the pinched points' principal direction across the
    approach axis, from the pads' axis (the grasp frame's x); `centre` (3,) their centroid in
    the grasp frame; `points` how many; `elongation` the ratio of their two principal spreads
    across the axis (inf for points on a line); `axis` (3,) their principal direction in 3D
    (unit, grasp frame; its sign is arbitrary), which `slope` compares with the vertical."""

    angle: float
    centre: np.ndarray
    points: int
    elongation: float
    axis: np.ndarray

    def slope(self, up: np.ndarray) -> float:
        """The angle (rad, [0, pi/2]) of the pinched part's 3D direction from level, `up` (3,)
        the vertical in the grasp frame: 0 for a bar lying level (an arch's top), pi/2 for one
        standing upright (a mug's handle seen from its side). A steep bar reads a little under
        its slope (the window's depth cuts its ends aslant: 28 deg for a 1 cm bar at 30)."""
        up = np.asarray(up, dtype=np.float64)
        return float(np.arcsin(min(1.0, abs(float(self.axis @ up)) / float(np.linalg.norm(up)))))


def pinched(local: np.ndarray, half_width: float, depth: float, min_points: int, min_elongation: float) -> Pinched | None:
    """The part of the cloud `local` (N, 3, grasp frame) the pads would pinch; None when fewer
    than `min_points` lie there or their elongation is below `min_elongation` (no direction)."""
    xyz = np.asarray(local, dtype=np.float64).reshape(-1, 3)
    inside = (np.hypot(xyz[:, 0], xyz[:, 1]) <= half_width) & (np.abs(xyz[:, 2]) <= depth)
    part = xyz[inside]
    if len(part) < max(min_points, 2):
        return None
    centre = part.mean(axis=0)
    offsets = part - centre
    covariance = offsets.T @ offsets / len(offsets)
    # across the approach axis: the covariance's x-y block (the same bits as from x and y alone)
    spreads, directions = np.linalg.eigh(covariance[:2, :2])
    elongation = float(np.sqrt(max(spreads[1], 0.0) / spreads[0])) if spreads[0] > 0.0 else float("inf")
    if elongation < min_elongation:
        return None
    major = directions[:, 1]
    # A line, not a direction: the angle from the pads' axis within (-90, 90] degrees.
    angle = float((np.arctan2(major[1], major[0]) + np.pi / 2) % np.pi - np.pi / 2)
    axis = np.linalg.eigh(covariance)[1][:, 2]
    return Pinched(angle, centre, int(len(part)), elongation, axis)
