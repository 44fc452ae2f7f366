"""Rules on the chosen grasp (`GraspingConfig.choice`), judged on the descent's results only.

The descent and its feasibility check (`feasibility`) search; these rules only say which of the
feasible results may be chosen. Two of them, each from a measured failure of the real-size
baskets (see `ChoiceConfig`):

- the approach may rise only a little: a grasp on a basket's arch approached from below held it
  by the arch's side, and the basket slipped or was struck;
- a container with something arching over its opening (a cloud that rises `arch_height` above its
  opening, `ballpit.pipeline.opening.opening_height`) is held above its opening, not at its rim.

Everything here comes from the stage's own inputs: the partial cloud and the result poses.
"""

from __future__ import annotations

import numpy as np
import torch

from ballpit.pipeline.grasping.config import ChoiceConfig
from ballpit.pipeline.opening import opening_height


def allowed(cloud: np.ndarray, rotations: torch.Tensor, translations: torch.Tensor, config: ChoiceConfig) -> torch.Tensor:
    """(K,) bools: which of K grasp poses ((K, 3, 3) rotations, (K, 3) translations of the grasp
    frame, origin between the fingertips) the rules allow, for the observed cloud (N, 3)."""
    ok = torch.ones(len(rotations), dtype=torch.bool)
    if config.max_approach_up is not None:
        ok &= rotations[:, 2, 2] <= config.max_approach_up
    if config.arch_height is not None and len(cloud):
        xyz = np.asarray(cloud, dtype=np.float64)
        opening = opening_height(xyz)
        if float(xyz[:, 2].max()) - opening >= config.arch_height:
            ok &= translations[:, 2].double() >= opening + config.min_above_opening
    return ok
