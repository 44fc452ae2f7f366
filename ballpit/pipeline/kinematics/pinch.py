"""What closing the fingers does to what they pinch: it turns it into line with the pads.

A parallel-jaw gripper closing on a bar (a basket's arch, a mug's handle, a wall's edge) that
lies across its pads at an angle squeezes it until it lies flat along them, and centres it
between the fingers. While the container stands on the table its friction holds it; once lifted
it turns, about the hand's approach axis, by that angle. Measured on the corpus's 33 cm basket
(corpus seed 7, 100 episodes): the container's turn in the hand from the closing to the pour
follows the angle between the cloud's points between the pads and the pads' long axis (the
hand's x) with a correlation of -0.71 (up to 50 degrees; median 7.5; about 0.7 of the angle
for that 1.1 kg basket, nearly the whole of it for a light one: 28 of 30 deg). The pour planner takes the container
as carried rigidly from the grasp, so a big basket's predicted exit point was off by 5.8 cm
(median) and by more than 10 cm in 30 of 95 pours; with the turn predicted from the cloud,
1.8 cm and 17. `kinematics.pinch_turn` says where the planner uses it (not by default).

`pinch_motion` predicts that motion from the grasp's cloud (`ballpit.pipeline.pinch.pinched`:
the points between the closing fingers, within half the open width of the approach axis and
`pinch_depth` of the grasp point along it, and their principal direction across the axis): the
turn that lays it along the hand's x, with the shift that centres it between the pads. Nothing
is predicted for a grasp with too few points there (`pinch_min_points`) or none with a
direction (`pinch_min_elongation`: the ratio of the two principal spreads). The grasp stage can
instead turn the grasp into line with what it pinches (`grasping.align`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from ballpit.pipeline.kinematics.config import KinematicsConfig
from ballpit.pipeline.pinch import pinched


@dataclass(frozen=True, eq=False)
class Pinch:
    """The predicted motion of the container in the hand as the fingers close on it.

    `turn` (rad) about the hand's approach axis (+z), `shift` (m) along the closing direction
    (the hand's y) that centres the pinched part; `motion` the world transform (4, 4) that
    moves the container's points at the grasp to where they will be in the closed hand;
    `points` how many cloud points lay between the pads, `elongation` the ratio of their two
    principal spreads across the approach axis."""

    turn: float
    shift: float
    motion: np.ndarray
    points: int
    elongation: float


def pinch_motion(cloud: np.ndarray, world_from_hand: np.ndarray, config: KinematicsConfig) -> Pinch | None:
    """The motion the closing fingers give the container seen as `cloud` (N, 3, world) held by
    the hand at `world_from_hand` (the commanded link `panda_hand`: fingers close along its y,
    approach along +z); None when too few points lie between the pads or they have no
    direction (`ballpit.pipeline.pinch.pinched`)."""
    hand = np.asarray(world_from_hand, dtype=np.float64)
    grasp_point = hand[:3, :3] @ -np.asarray(config.hand_offset, dtype=np.float64) + hand[:3, 3]
    local = (np.asarray(cloud, dtype=np.float64).reshape(-1, 3) - grasp_point) @ hand[:3, :3]
    part = pinched(local, config.gripper_open_width / 2, config.pinch_depth, config.pinch_min_points,
                   config.pinch_min_elongation)
    if part is None:
        return None
    turn, centre = -part.angle, part.centre
    # In the hand's frame: turned about the approach axis through the pinched part's centre,
    # then moved along the closing direction until that centre lies between the pads.
    local_motion = np.eye(4)
    local_motion[:3, :3] = Rotation.from_rotvec([0.0, 0.0, turn]).as_matrix()
    local_motion[:3, 3] = centre - local_motion[:3, :3] @ centre + np.array([0.0, -centre[1], 0.0])
    to_local = np.eye(4)
    to_local[:3, :3] = hand[:3, :3].T
    to_local[:3, 3] = -hand[:3, :3].T @ grasp_point
    motion = np.linalg.inv(to_local) @ local_motion @ to_local
    return Pinch(turn, float(-centre[1]), motion, part.points, part.elongation)
