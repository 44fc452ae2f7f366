"""RGB-D cameras of the world, and the exact deprojection of their depth images.

`render(world, camera)` returns a `CameraFrame`: RGB, metric depth, the simulator's instance mask
(ground truth), intrinsics and extrinsics (`world_from_camera`, optical convention: x right, y
down, z forward). `deproject(frame)` turns depth back into world points.

PyBullet's pixel convention, measured (reference-facts.md): TinyRenderer samples pixel (u, v) at
NDC x = 2u/W - 1, y = 1 - 2(v + 1)/H, not at the pixel centre. In pinhole terms that is
x/z = (u - W/2)/fx and y/z = (v - (H/2 - 1))/fy, so the intrinsics we publish carry cx = W/2 and
cy = H/2 - 1, and the textbook formula with integer pixel indices is exact for them. (The usual
cx = (W - 1)/2 would put points 1-2 mm off at a metre.)
"""

from __future__ import annotations

import numpy as np
import pybullet as p

from ballpit.log.types import CameraFrame, CameraIntrinsics, Pose
from ballpit.pipeline.perception import geometry
from ballpit.record.config import CameraConfig, CamerasConfig
from ballpit.record.world import World

# OpenGL camera axes (x right, y up, z backward) to optical ones (x right, y down, z forward).
GL_FROM_OPTICAL = np.diag([1.0, -1.0, -1.0, 1.0])


def intrinsics(camera: CameraConfig) -> CameraIntrinsics:
    """Pinhole intrinsics of PyBullet's projection (square pixels, vertical field of view)."""
    f = camera.height / (2.0 * np.tan(np.deg2rad(camera.fov_deg) / 2.0))
    return CameraIntrinsics(camera.width, camera.height, f, f, camera.width / 2.0, camera.height / 2.0 - 1.0,
                            camera.near, camera.far)


def _view_matrix(camera: CameraConfig) -> np.ndarray:
    """PyBullet's view matrix (camera_gl_from_world) as a row-major 4x4."""
    forward = np.subtract(camera.target, camera.position)
    # Looking straight down, world z cannot be "up" in the image; world x is used instead.
    vertical = np.linalg.norm(np.cross(forward, (0.0, 0.0, 1.0))) <= 1e-6 * np.linalg.norm(forward)
    up = (1.0, 0.0, 0.0) if vertical else (0.0, 0.0, 1.0)
    flat = p.computeViewMatrix(camera.position, camera.target, up)
    return np.array(flat).reshape(4, 4).T  # PyBullet matrices are column-major


def extrinsics(camera: CameraConfig) -> Pose:
    """`world_from_camera` in the optical convention."""
    return Pose.from_matrix(np.linalg.inv(_view_matrix(camera)) @ GL_FROM_OPTICAL)


def _projection(camera: CameraConfig) -> list[float]:
    return p.computeProjectionMatrixFOV(camera.fov_deg, camera.width / camera.height, camera.near, camera.far)


def metric_depth(buffer: np.ndarray, near: float, far: float) -> np.ndarray:
    """Metric z (float32) from PyBullet's depth buffer; NaN where nothing was hit."""
    d = buffer.astype(np.float64)
    z = far * near / (far - (far - near) * d)
    return np.where(d < 1.0, z, np.nan).astype(np.float32)


def render(world: World, camera: CameraConfig) -> CameraFrame:
    """One RGB-D frame of `camera` in `world`, stamped with the world's time."""
    view = _view_matrix(camera)
    _, _, rgba, depth, seg = p.getCameraImage(
        camera.width, camera.height, view.T.ravel().tolist(), _projection(camera),
        renderer=p.ER_TINY_RENDERER, physicsClientId=world.client,
    )
    rgba = np.asarray(rgba, dtype=np.uint8).reshape(camera.height, camera.width, 4)
    depth = np.asarray(depth, dtype=np.float32).reshape(camera.height, camera.width)
    # Without the link flag the segmentation value is the body id, -1 where nothing was hit.
    seg = np.asarray(seg, dtype=np.int32).reshape(camera.height, camera.width)
    return CameraFrame(
        name=camera.name,
        rgb=rgba[:, :, :3].copy(),
        depth=metric_depth(depth, camera.near, camera.far),
        intrinsics=intrinsics(camera),
        extrinsics=extrinsics(camera),
        stamp=world.time,
        gt_mask=seg,
    )


def capture(world: World, cameras: CamerasConfig) -> list[CameraFrame]:
    """A frame from every configured camera."""
    return [render(world, camera) for camera in cameras.cameras]


def deproject(frame: CameraFrame, mask: np.ndarray | None = None) -> np.ndarray:
    """World points (N, 3) float64 of the pixels of `mask` (all pixels if None) that saw something.

    The pinhole maths is the perception stage's (`ballpit.pipeline.perception.geometry`); what
    makes it exact for PyBullet is the principal point `intrinsics` publishes."""
    pixels = None if mask is None else np.asarray(mask, dtype=bool)
    return geometry.deproject(frame, pixels)[0]
