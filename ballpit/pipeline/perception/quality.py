"""How good a perception was, measured against the simulator's ground truth.

The stage never calls these; the analysis does, with ground truth the caller supplies: the
frames' `gt_mask` and the container's body id for mask IoU (over what depth can tell from the
floor: `mask_ious`), and the container's true surface for
cloud precision (fraction of cloud points within `tolerance` of the surface) and coverage
(fraction of the truly visible surface within `tolerance` of the cloud).

The surface is either a callable giving each point's distance to it, or a set of points sampled on
it (M, 3); with samples, the distance to the nearest sample overstates the true one by up to the
sampling spacing, so sample densely (spacing well under `tolerance`).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy.spatial import cKDTree

from ballpit.log.types import CameraFrame, Mask
from ballpit.pipeline.perception.geometry import deproject, world_image

TOLERANCE = 0.005
FLOOR_BAND = 0.005  # m above the floor: where depth cannot tell a container from it
Surface = Callable[[np.ndarray], np.ndarray] | np.ndarray


def mask_iou(predicted: np.ndarray, truth: np.ndarray) -> float:
    """Intersection over union of two (H, W) bool masks; NaN when both are empty."""
    union = np.count_nonzero(predicted | truth)
    return float(np.count_nonzero(predicted & truth) / union) if union else float("nan")


def floor_band(frame: CameraFrame, body_mask: np.ndarray, band: float = FLOOR_BAND) -> np.ndarray:
    """(H, W) bool: the pixels of `body_mask` whose surface lies less than `band` above the floor
    (world z = 0), from the frame's depth."""
    z = world_image(frame)[..., 2]
    with np.errstate(invalid="ignore"):
        return body_mask & (z < band)


def mask_ious(masks: list[Mask], frames: list[CameraFrame], target_body_id: int,
              band: float = FLOOR_BAND) -> dict[str, float]:
    """Per camera: IoU of the predicted container mask against the simulator's, leaving out (of
    both) the container's pixels less than `band` above the floor (`floor_band`): lying on the
    floor, a depth camera cannot tell them from it. They are the foot of a wall, and all of a
    floor with no thickness, as meshes from data sets have (the corpus's 33 cm basket scored
    0.44-0.66 for a perfect crop of everything above the floor); 0 keeps every pixel."""
    by_name = {frame.name: frame for frame in frames}
    out = {}
    for mask in masks:
        frame = by_name[mask.camera]
        truth = frame.body_mask(target_body_id)
        keep = ~floor_band(frame, truth, band) if band > 0 else np.ones_like(truth)
        out[mask.camera] = mask_iou((mask.labels > 0) & keep, truth & keep)
    return out


def distance_to_surface(points: np.ndarray, surface: Surface) -> np.ndarray:
    """(N,) distance of each point to the surface (a distance callable or sampled points)."""
    points = np.asarray(points, dtype=np.float64)
    if callable(surface):
        return np.asarray(surface(points), dtype=np.float64)
    return cKDTree(np.asarray(surface, dtype=np.float64)).query(points)[0]


def cloud_precision(points: np.ndarray, surface: Surface, tolerance: float = TOLERANCE) -> float:
    """Fraction of the cloud's points within `tolerance` of the surface; NaN for an empty cloud."""
    if len(points) == 0:
        return float("nan")
    return float(np.mean(distance_to_surface(points, surface) <= tolerance))


def visible_surface(frames: list[CameraFrame], target_body_id: int, band: float = FLOOR_BAND) -> np.ndarray:
    """(M, 3) world points of the container that the cameras truly saw (its gt-mask pixels), but
    for those less than `band` above the floor (as `mask_ious`)."""
    points = []
    for frame in frames:
        truth = frame.body_mask(target_body_id)
        points.append(deproject(frame, truth & ~floor_band(frame, truth, band) if band > 0 else truth)[0])
    return np.concatenate(points)


def cloud_coverage(points: np.ndarray, visible: np.ndarray, tolerance: float = TOLERANCE) -> float:
    """Fraction of the truly visible surface points within `tolerance` of the cloud."""
    if len(visible) == 0:
        return float("nan")
    if len(points) == 0:
        return 0.0
    distance = cKDTree(np.asarray(points, dtype=np.float64)).query(visible, distance_upper_bound=tolerance * 2)[0]
    return float(np.mean(distance <= tolerance))
