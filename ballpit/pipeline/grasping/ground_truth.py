"""The ground-truth grasp: an oracle in place of the L-NDF stage (`episode.grasp=ground_truth`).

It takes the container's ground-truth handle grasp frames (logged on `/grasp/ground_truth`, so
a re-run can rebuild it) and returns the first, in the shape of a grasp stage result, so that
everything downstream (kinematics, execution, the log) runs exactly as with a predicted grasp.
Kinematics tries the frame's 180-degree twin itself when the first does not plan.
"""

from __future__ import annotations

import numpy as np

from ballpit.log.types import PoseSet
from ballpit.pipeline.grasping.config import GraspingConfig
from ballpit.pipeline.grasping.stage import GraspResult


def ground_truth_grasp(ground_truth: PoseSet, config: GraspingConfig) -> GraspResult:
    n = len(ground_truth.positions)
    if n == 0:
        raise ValueError("the container has no ground-truth handle grasp")
    candidates = PoseSet("candidates", ground_truth.positions, ground_truth.quaternions, {"energy": np.zeros(n)}, ground_truth.frame_id)
    return GraspResult(
        grasp_pose=ground_truth.pose(0),
        candidates=candidates,
        initial_candidates=candidates,
        energies=np.zeros((1, n)),
        descriptors=np.zeros((0, 0), np.float32),
        target_descriptors=np.zeros((0, 0), np.float32),
        winner=0,
    )
