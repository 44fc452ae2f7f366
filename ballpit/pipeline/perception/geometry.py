"""Pinhole geometry of the perception stage: pixels with depth to 3-D points, and back.

Pure numpy. A pixel (u, v) (column, row) with metric depth z lies at the camera point
((u - cx) z / fx, (v - cy) z / fy, z) in the optical frame (x right, y down, z forward), and at
`world_from_camera` applied to that in the world. The intrinsics say where the principal point is;
nothing here assumes a renderer's convention.
"""

from __future__ import annotations

import numpy as np

from ballpit.log.types import CameraFrame, CameraIntrinsics


def valid_depth(frame: CameraFrame) -> np.ndarray:
    """(H, W) bool: pixels that saw something (finite depth inside the renderer's range)."""
    depth = frame.depth
    with np.errstate(invalid="ignore"):
        return np.isfinite(depth) & (depth > 0.0) & (depth < frame.intrinsics.far)


def camera_points(intrinsics: CameraIntrinsics, u: np.ndarray, v: np.ndarray, z: np.ndarray) -> np.ndarray:
    """(N, 3) float64 points in the optical frame of pixels (u, v) at depths z."""
    z = np.asarray(z, dtype=np.float64)
    x = (np.asarray(u, dtype=np.float64) - intrinsics.cx) * z / intrinsics.fx
    y = (np.asarray(v, dtype=np.float64) - intrinsics.cy) * z / intrinsics.fy
    return np.stack([x, y, z], axis=-1)


def transform(matrix: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 rigid transform to (N, 3) points."""
    # einsum rather than `points @ R.T`: float64 (N, 3) x (3, 3) through BLAS is ~10x slower here.
    return np.einsum("ij,nj->ni", matrix[:3, :3], points) + matrix[:3, 3]


def deproject(frame: CameraFrame, pixels: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """World points (N, 3) float64 of a frame's valid pixels, and their flat pixel indices (N,).

    `pixels` (H, W) bool restricts the result to those pixels (still only where depth is valid).
    Flat indices are row-major (`v * W + u`), so `labels.ravel()[index]` addresses them.
    """
    keep = valid_depth(frame) if pixels is None else valid_depth(frame) & pixels
    index = np.flatnonzero(keep)
    v, u = np.divmod(index, frame.intrinsics.width)
    cam = camera_points(frame.intrinsics, u, v, frame.depth.ravel()[index])
    return transform(frame.extrinsics.matrix(), cam), index


def world_image(frame: CameraFrame) -> np.ndarray:
    """(H, W, 3) float64 world points of every pixel, NaN where the depth is not valid.

    Same formula as `deproject`, computed on the image grid: a pixel's world ray is a sum of a
    per-column and a per-row term, so no pixel indices are gathered (several times faster for a
    whole image).
    """
    k, m = frame.intrinsics, frame.extrinsics.matrix()
    a = (np.arange(k.width, dtype=np.float64) - k.cx) / k.fx
    b = (np.arange(k.height, dtype=np.float64) - k.cy) / k.fy
    z = np.where(valid_depth(frame), frame.depth, np.nan).astype(np.float64)
    out = np.empty((k.height, k.width, 3))
    for i in range(3):
        out[..., i] = m[i, 3] + z * ((m[i, 0] * a)[None, :] + (m[i, 1] * b + m[i, 2])[:, None])
    return out


def box_corners(intrinsics: CameraIntrinsics, box: tuple[float, float, float, float], z_min: float, z_max: float) -> np.ndarray:
    """(8, 3) optical-frame points: the four corners of a pixel box at depth z_min and at z_max."""
    x0, y0, x1, y1 = box
    u = np.array([x0, x1, x1, x0] * 2)
    v = np.array([y0, y0, y1, y1] * 2)
    z = np.repeat([z_min, z_max], 4)
    return camera_points(intrinsics, u, v, z)


def surface_normals(frame: CameraFrame, pixels: np.ndarray, max_step: float) -> np.ndarray:
    """(N, 3) world unit normals, facing the camera, at flat pixel indices `pixels`.

    From central differences of the depth image; NaN at the image border, next to a pixel
    without depth, and where a neighbour is more than `max_step` away (an occlusion edge, where
    the difference spans two surfaces).
    """
    k, depth = frame.intrinsics, frame.depth
    v, u = np.divmod(pixels, k.width)
    inner = (u > 0) & (u < k.width - 1) & (v > 0) & (v < k.height - 1)
    u, v = np.clip(u, 1, k.width - 2), np.clip(v, 1, k.height - 2)

    def at(du: int, dv: int) -> np.ndarray:
        return camera_points(k, u + du, v + dv, depth[v + dv, u + du])

    dx, dy = at(1, 0) - at(-1, 0), at(0, 1) - at(0, -1)
    # x right and y down: dy x dx points back toward the camera.
    normals = np.cross(dy, dx)
    length = np.linalg.norm(normals, axis=1)
    steep = (np.linalg.norm(dx, axis=1) > max_step) | (np.linalg.norm(dy, axis=1) > max_step)
    bad = ~inner | steep | ~(length > 0.0)
    normals = normals / np.where(bad, np.nan, length)[:, None]
    return np.einsum("ij,nj->ni", frame.extrinsics.matrix()[:3, :3], normals)
