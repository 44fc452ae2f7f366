"""The paper's crop: from one camera's mask to that camera's cloud of the container.

The mask's pixels are lifted to 3-D; statistical outlier removal (open3d: drop points whose mean
distance to their k nearest neighbours is above `std_ratio` standard deviations) finds the depth
range the object really spans, because pixels on a mask's edge often see the floor or background
far behind it. The mask's box corners, lifted at the minimum and maximum of that range, bound a
world box; the camera's cloud is the mask's points inside it. Outlier removal thus shapes the box
only: a sparse point inside the object's box is kept.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from ballpit.log.types import CameraFrame, PointCloud, Tensor
from ballpit.pipeline.perception.geometry import box_corners, deproject, transform

# Column order of `OutlierStats.as_tensor`.
OUTLIER_COLUMNS = (
    "mask_points", "sor_input", "sor_removed", "crop_removed", "kept",
    "box_min_x", "box_min_y", "box_min_z", "box_max_x", "box_max_y", "box_max_z",
)


@dataclass(frozen=True, eq=False)
class OutlierStats:
    """What the crop did to one camera's mask: counts of points and the world box it kept."""

    camera: str
    mask_points: int
    sor_input: int
    sor_removed: int
    crop_removed: int
    kept: int
    box_min: np.ndarray
    box_max: np.ndarray

    def as_tensor(self) -> Tensor:
        """For the log: one float64 row in the order of `OUTLIER_COLUMNS`."""
        counts = [self.mask_points, self.sor_input, self.sor_removed, self.crop_removed, self.kept]
        return Tensor(f"outliers/{self.camera}", np.array([*counts, *self.box_min, *self.box_max], dtype=np.float64))


def mask_box(mask: np.ndarray) -> tuple[float, float, float, float]:
    """(u_min, v_min, u_max, v_max) of a non-empty mask's pixels, inclusive."""
    rows = np.flatnonzero(mask.any(axis=1))
    cols = np.flatnonzero(mask.any(axis=0))
    return float(cols[0]), float(rows[0]), float(cols[-1]), float(rows[-1])


def statistical_inliers(points: np.ndarray, neighbors: int, std_ratio: float) -> np.ndarray:
    """Indices of the points open3d's statistical outlier removal keeps."""
    if len(points) <= neighbors:
        return np.arange(len(points))  # too few for the statistic: nothing is an outlier
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    _, kept = cloud.remove_statistical_outlier(neighbors, std_ratio)
    return np.asarray(kept, dtype=np.int64)


def _sor_sample(count: int, max_points: int, rng: np.random.Generator) -> np.ndarray:
    # Outlier removal costs O(n k log n); the depth range it yields barely changes on a subsample.
    if max_points == 0 or count <= max_points:
        return np.arange(count)
    return np.sort(rng.choice(count, max_points, replace=False))


def _world_box(frame: CameraFrame, box: tuple[float, float, float, float], z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    corners = transform(frame.extrinsics.matrix(), box_corners(frame.intrinsics, box, float(z.min()), float(z.max())))
    return corners.min(axis=0), corners.max(axis=0)


def crop_camera(
    frame: CameraFrame,
    mask: np.ndarray,
    box: tuple[float, float, float, float] | None,
    *,
    neighbors: int,
    std_ratio: float,
    max_points: int,
    rng: np.random.Generator,
) -> tuple[PointCloud, OutlierStats]:
    """One camera's cropped cloud (world frame, with rgb) and what the crop removed.

    `box` is the detector's pixel box when there is one; otherwise the mask's own box is used.
    """
    points, index = deproject(frame, mask)
    empty = np.zeros(3)
    if len(points) == 0:
        return _cloud(frame, points, index), OutlierStats(frame.name, 0, 0, 0, 0, 0, empty, empty)
    sample = _sor_sample(len(points), max_points, rng)
    inliers = sample[statistical_inliers(points[sample], neighbors, std_ratio)]
    depth = frame.depth.ravel()[index[inliers]]
    lo, hi = _world_box(frame, box if box is not None else mask_box(mask), depth)
    inside = np.all((points >= lo) & (points <= hi), axis=1)
    stats = OutlierStats(frame.name, len(points), len(sample), len(sample) - len(inliers), int((~inside).sum()), int(inside.sum()), lo, hi)
    return _cloud(frame, points[inside], index[inside]), stats


def _cloud(frame: CameraFrame, points: np.ndarray, index: np.ndarray) -> PointCloud:
    rgb = frame.rgb.reshape(-1, 3)[index]
    return PointCloud(points.astype(np.float32), rgb, {"pixel": index.astype(np.int32)}, "world", frame.stamp)
