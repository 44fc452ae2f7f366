"""Query points: the rigid point set, in the grasp frame, whose descriptors describe a grasp pose.

The grasp frame has the panda_hand's axes and its origin between the fingertips (0.1 m ahead of
the panda_hand origin): x across the fingers' width, y the closing direction, z the approach.
The paper's box is x in [-0.04, 0.04], y in [-0.02, 0.02], z in [-0.05, 0.02].

Query points are an input of the grasp stage (and are logged), so they are made once, here,
from the config and a seed, not inside the stage.
"""

from __future__ import annotations

import numpy as np

from ballpit.pipeline.grasping.config import GraspingConfig


def box_query_points(
    count: int, box_min: tuple[float, float, float], box_max: tuple[float, float, float], seed: int
) -> np.ndarray:
    """(count, 3) float32 points uniform in the box (L-NDF's query points)."""
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(box_min), np.asarray(box_max)
    return (lo + rng.random((count, 3)) * (hi - lo)).astype(np.float32)


def grid_query_points(
    count: int, box_min: tuple[float, float, float], box_max: tuple[float, float, float]
) -> np.ndarray:
    """About `count` float32 points on a regular lattice filling the box, cell sizes as equal as
    the box allows (a lattice covers the box evenly with fewer points than random samples)."""
    lo, hi = np.asarray(box_min, dtype=np.float64), np.asarray(box_max, dtype=np.float64)
    size = hi - lo
    spacing = (np.prod(size) / count) ** (1.0 / 3.0)
    per_axis = np.maximum(1, np.round(size / spacing)).astype(int)
    # Cell centres, so that the lattice is symmetric about the box's centre.
    axes = [lo[i] + (np.arange(n) + 0.5) * size[i] / n for i, n in enumerate(per_axis)]
    mesh = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    return mesh.astype(np.float32)


def query_points_from_config(config: GraspingConfig) -> np.ndarray:
    """The query points a config asks for."""
    if config.query_shape == "grid":
        return grid_query_points(config.num_query_points, config.query_box_min, config.query_box_max)
    return box_query_points(
        config.num_query_points, config.query_box_min, config.query_box_max, config.query_seed
    )


def rerank_query_points(config: GraspingConfig) -> np.ndarray:
    """The lattice the final re-rank scores candidates on (`GraspingConfig.rerank`): in the same
    box as the descent's query points."""
    return grid_query_points(config.rerank.num_query_points, config.query_box_min, config.query_box_max)
