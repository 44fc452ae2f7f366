"""Cameras: frames carry what they claim, and deprojection is exact to PyBullet's pixels."""

import numpy as np
import pybullet as p
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ballpit.datasets.containers import make_container
from ballpit.log.types import CameraIntrinsics
from ballpit.record.cameras import deproject, intrinsics, metric_depth, render
from ballpit.record.config import CameraConfig, CamerasConfig, WorldConfig
from ballpit.record.world import World

HALF = np.array([0.05, 0.04, 0.03])
CENTRE = np.array([0.5, 0.3, 0.03])  # resting on the floor, clear of the container and the pit


@pytest.fixture(scope="module")
def world_with_box():
    world = World.build(WorldConfig(num_balls=1), make_container("mug", 0), 0)
    shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=HALF.tolist(), physicsClientId=world.client)
    visual = p.createVisualShape(p.GEOM_BOX, halfExtents=HALF.tolist(), physicsClientId=world.client)
    box = p.createMultiBody(0.0, shape, visual, basePosition=CENTRE.tolist(), physicsClientId=world.client)
    yield world, box
    world.close()


def box_surface_distance(points: np.ndarray) -> np.ndarray:
    local = np.abs(points - CENTRE) - HALF
    outside = np.linalg.norm(np.maximum(local, 0.0), axis=1)
    return outside + np.minimum(local.max(axis=1), 0.0)


def test_box_top_face_deprojects_within_half_a_millimetre(world_with_box):
    world, box = world_with_box
    camera = CameraConfig(name="top", position=(0.5, 0.3, 0.9), target=(0.5, 0.3, 0.0), width=320, height=240)
    frame = render(world, camera)
    points = deproject(frame, frame.gt_mask == box)
    assert len(points) > 500
    top = CENTRE[2] + HALF[2]
    assert np.abs(points[:, 2] - top).max() < 5e-4
    assert (np.abs(points[:, :2] - CENTRE[:2]) <= HALF[:2] + 5e-4).all()
    # The face is seen whole: its extent is short by less than a pixel's footprint (2.9 mm) per edge.
    assert np.allclose(points[:, :2].max(axis=0) - points[:, :2].min(axis=0), 2 * HALF[:2], atol=6e-3)


def test_the_usual_pixel_centre_convention_would_miss(world_with_box):
    world, box = world_with_box
    camera = CameraConfig(name="oblique", position=(0.9, -0.1, 0.6), target=tuple(CENTRE), width=320, height=240)
    frame = render(world, camera)
    ours = box_surface_distance(deproject(frame, frame.gt_mask == box))
    k = frame.intrinsics
    frame.intrinsics = CameraIntrinsics(k.width, k.height, k.fx, k.fy, (k.width - 1) / 2, (k.height - 1) / 2)
    centred = box_surface_distance(deproject(frame, frame.gt_mask == box))
    assert np.abs(ours).max() < 5e-4 < np.abs(centred).max()


# Cameras on the box's far side from the robot (within 80 degrees of the base-to-box direction):
# from the near side the arm can hide the box entirely.
AWAY_FROM_ROBOT = float(np.arctan2(CENTRE[1], CENTRE[0]))


@settings(max_examples=12, deadline=None)
@given(
    st.floats(AWAY_FROM_ROBOT - 1.4, AWAY_FROM_ROBOT + 1.4), st.floats(0.25, 0.8), st.floats(0.3, 0.9),
    st.sampled_from([(96, 72), (160, 120), (200, 150)]), st.floats(30.0, 70.0),
)
def test_every_box_point_lies_on_its_surface(world_with_box, azimuth, distance, height, size, fov):
    world, box = world_with_box
    eye = CENTRE + [distance * np.cos(azimuth), distance * np.sin(azimuth), height]
    camera = CameraConfig(name="c", position=tuple(eye), target=tuple(CENTRE), width=size[0], height=size[1],
                          fov_deg=fov)
    frame = render(world, camera)
    points = deproject(frame, frame.gt_mask == box)
    assert len(points) > 20
    assert np.abs(box_surface_distance(points)).max() < 5e-4


def test_frame_contents(world_with_box):
    world, box = world_with_box
    camera = CamerasConfig().cameras[0].model_copy(update={"width": 128, "height": 96})
    frame = render(world, camera)
    assert frame.rgb.shape == (96, 128, 3) and frame.rgb.dtype == np.uint8
    assert frame.depth.shape == (96, 128) and frame.depth.dtype == np.float32
    assert frame.gt_mask.dtype == np.int32 and world.container_body in np.unique(frame.gt_mask)
    assert frame.stamp == world.time and frame.name == camera.name
    pose = frame.extrinsics.matrix()
    assert np.allclose(pose[:3, 3], camera.position)
    forward = np.subtract(camera.target, camera.position)
    assert np.allclose(pose[:3, 2], forward / np.linalg.norm(forward))
    assert pose[2, 1] < 0, "image y points down in the world"
    k = intrinsics(camera)
    assert (k.cx, k.cy) == (64.0, 47.0) and k.fx == pytest.approx(48 / np.tan(np.deg2rad(22.5)))


def test_sky_is_nan_and_background(world_with_box):
    world, _ = world_with_box
    camera = CameraConfig(name="up", position=(0.5, 0.0, 2.0), target=(0.5, 0.1, 4.0), width=64, height=48)
    frame = render(world, camera)
    assert np.isnan(frame.depth).all() and (frame.gt_mask == -1).all()
    assert deproject(frame).shape == (0, 3)


def test_metric_depth_inverts_the_depth_buffer():
    near, far = 0.1, 10.0
    z = np.array([0.2, 1.0, 3.3])
    buffer = (far - far * near / z) / (far - near)
    assert np.allclose(metric_depth(np.append(buffer, 1.0), near, far)[:3], z, rtol=1e-6)
    assert np.isnan(metric_depth(np.array([1.0]), near, far)[0])
