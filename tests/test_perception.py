"""The perception stage on small PyBullet scenes: deprojection, the geometric and oracle backends,
failures, determinism and the quality metrics.

The scene is built here with pybullet directly (its own DIRECT client): a floor, the Panda at the
origin, and an open box of five slabs (a "tray") at (0.5, 0, 0), seen by the config's three
cameras. Frames are converted to `CameraFrame` by a small helper that follows PyBullet's
conventions (column-major matrices, OpenGL camera axes, TinyRenderer's pixel sampling).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pybullet as p
import pybullet_data
import pytest

from ballpit.errors import ConfigError
from ballpit.log.types import CameraFrame, CameraIntrinsics, Pose
from ballpit.pipeline.perception import quality
from ballpit.pipeline.perception.config import GeometricConfig, PerceptionConfig
from ballpit.pipeline.perception.crop import crop_camera
from ballpit.pipeline.perception.geometry import deproject, world_image
from ballpit.pipeline.perception.stage import perceive
from ballpit.record.config import CameraConfig, CamerasConfig

WIDTH, HEIGHT = 320, 240
TRAY_CENTRE = np.array([0.5, 0.0, 0.0])
# (centre, half extents) of the tray's slabs in the world: a 0.16 x 0.12 x 0.08 open box, 8 mm walls.
TRAY_SLABS = (
    ((0.5, 0.0, 0.004), (0.08, 0.06, 0.004)),
    ((0.576, 0.0, 0.044), (0.004, 0.06, 0.036)),
    ((0.424, 0.0, 0.044), (0.004, 0.06, 0.036)),
    ((0.5, 0.056, 0.044), (0.072, 0.004, 0.036)),
    ((0.5, -0.056, 0.044), (0.072, 0.004, 0.036)),
)
CUBE = ((0.5, 0.0, 0.05), (0.05, 0.05, 0.05))  # a solid 10 cm cube, top face at z = 0.1
BALL_RADIUS = GeometricConfig().ball_radius
# Two balls resting on the tray's floor (top at z = 0.008), one against a wall.
BALLS = ((0.49, 0.01, 0.008 + BALL_RADIUS), (0.55, -0.03, 0.008 + BALL_RADIUS))


def _add_box(client: int, centre, half, mass: float = 0.0) -> int:
    shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=client)
    visual = p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=(0.8, 0.3, 0.2, 1), physicsClientId=client)
    return p.createMultiBody(mass, shape, visual, basePosition=centre, physicsClientId=client)


def _add_compound(client: int, slabs) -> int:
    """One body made of several boxes, so that the simulator gives it one id."""
    shapes = p.createCollisionShapeArray(
        [p.GEOM_BOX] * len(slabs), halfExtents=[h for _, h in slabs], collisionFramePositions=[c for c, _ in slabs], physicsClientId=client
    )
    visuals = p.createVisualShapeArray(
        [p.GEOM_BOX] * len(slabs), halfExtents=[h for _, h in slabs], visualFramePositions=[c for c, _ in slabs], physicsClientId=client
    )
    return p.createMultiBody(0.0, shapes, visuals, basePosition=(0, 0, 0), physicsClientId=client)


def render(client: int, camera: CameraConfig) -> CameraFrame:
    """One RGB-D frame in the project's conventions (metric z, NaN where nothing was hit)."""
    view = p.computeViewMatrix(camera.position, camera.target, (0, 0, 1), physicsClientId=client)
    proj = p.computeProjectionMatrixFOV(camera.fov_deg, camera.width / camera.height, camera.near, camera.far, physicsClientId=client)
    _, _, rgba, zbuf, seg = p.getCameraImage(camera.width, camera.height, view, proj, renderer=p.ER_TINY_RENDERER, physicsClientId=client)
    zbuf = np.reshape(zbuf, (camera.height, camera.width)).astype(np.float64)
    depth = camera.far * camera.near / (camera.far - (camera.far - camera.near) * zbuf)
    depth[zbuf >= 1.0] = np.nan
    seg = np.reshape(seg, (camera.height, camera.width)).astype(np.int64)
    gt = np.where(seg < 0, -1, seg & 0xFFFFFF).astype(np.int32)
    # OpenGL camera (x right, y up, z backward) -> optical (x right, y down, z forward).
    camera_from_world = np.diag([1.0, -1.0, -1.0, 1.0]) @ np.reshape(view, (4, 4)).T
    f = camera.height / (2.0 * np.tan(np.radians(camera.fov_deg) / 2.0))
    # TinyRenderer samples pixel (u, v) at NDC (2u/W - 1, 1 - 2(v+1)/H): cx = W/2, cy = H/2 - 1.
    intrinsics = CameraIntrinsics(camera.width, camera.height, f, f, camera.width / 2.0, camera.height / 2.0 - 1.0, camera.near, camera.far)
    rgb = np.reshape(rgba, (camera.height, camera.width, 4))[..., :3].astype(np.uint8)
    return CameraFrame(camera.name, rgb, depth.astype(np.float32), intrinsics, Pose.from_matrix(np.linalg.inv(camera_from_world)), 1.0, gt)


def cameras(width: int = WIDTH, height: int = HEIGHT) -> list[CameraConfig]:
    return [c.model_copy(update={"width": width, "height": height}) for c in CamerasConfig().cameras]


def _add_ball(client: int, centre) -> int:
    shape = p.createCollisionShape(p.GEOM_SPHERE, radius=BALL_RADIUS, physicsClientId=client)
    visual = p.createVisualShape(p.GEOM_SPHERE, radius=BALL_RADIUS, rgbaColor=(0.1, 0.3, 0.9, 1), physicsClientId=client)
    return p.createMultiBody(0.0, shape, visual, basePosition=centre, physicsClientId=client)


def build_scene(*, slabs=TRAY_SLABS, robot: bool = True, extra: tuple = (), balls: tuple = (), size=(WIDTH, HEIGHT)) -> tuple[list[CameraFrame], int]:
    """Frames of the three cameras and the container's body id."""
    client = p.connect(p.DIRECT)
    try:
        p.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=client)
        p.loadURDF("plane.urdf", physicsClientId=client)
        if robot:
            p.loadURDF("franka_panda/panda.urdf", useFixedBase=True, physicsClientId=client)
        target = _add_compound(client, slabs)
        for centre, half in extra:
            _add_box(client, centre, half)
        for centre in balls:
            _add_ball(client, centre)
        return [render(client, camera) for camera in cameras(*size)], target
    finally:
        p.disconnect(client)


def tray_distance(points: np.ndarray) -> np.ndarray:
    """Exact distance of points to the tray's surface (the union of its slabs' surfaces)."""
    out = np.full(len(points), np.inf)
    for centre, half in TRAY_SLABS:
        q = np.abs(points - np.asarray(centre)) - np.asarray(half)
        outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
        inside = np.minimum(q.max(axis=1), 0.0)
        out = np.minimum(out, np.abs(outside + inside))
    return out


@pytest.fixture(scope="module")
def tray_scene():
    return build_scene()


@pytest.fixture(scope="module")
def geometric_result(tray_scene):
    frames, _ = tray_scene
    return perceive(frames, "a tray", PerceptionConfig(), seed=3)


def test_deprojection_of_a_box_top_face_is_exact_to_half_a_millimetre():
    frames, target = build_scene(slabs=(CUBE,), robot=False)
    for frame in frames:
        points, _ = deproject(frame, frame.gt_mask == target)
        # The top face, away from its edges (where a pixel may see a side face).
        top = points[(points[:, 2] > 0.09) & (np.abs(points[:, :2] - TRAY_CENTRE[:2]).max(axis=1) < 0.04)]
        assert len(top) > 200, frame.name
        assert np.abs(top[:, 2] - 0.1).max() < 5e-4, frame.name
        assert np.abs(top[:, :2] - TRAY_CENTRE[:2]).max() < 0.04 + 5e-4


def test_the_image_grid_deprojection_agrees_with_the_per_pixel_one(tray_scene):
    frame = tray_scene[0][1]
    points, index = deproject(frame)
    grid = world_image(frame).reshape(-1, 3)
    np.testing.assert_allclose(grid[index], points, rtol=0, atol=1e-12)
    assert np.isnan(np.delete(grid, index, axis=0)).all()


def test_geometric_backend_matches_the_ground_truth(tray_scene, geometric_result):
    frames, target = tray_scene
    result = geometric_result
    assert result.ok, result.reason
    assert not result.ground_truth and not any(m.ground_truth for m in result.masks)
    ious = quality.mask_ious(result.masks, frames, target)
    assert min(ious.values()) >= 0.9, ious
    assert quality.cloud_precision(result.cloud.xyz, tray_distance) >= 0.98
    assert quality.cloud_coverage(result.cloud.xyz, quality.visible_surface(frames, target)) >= 0.9


def test_mask_quality_leaves_out_what_lies_on_the_floor():
    """A tray whose floor has no thickness to speak of (1 mm, as a mesh's single-surface floor):
    depth cannot tell it from the floor it lies on, so the crop leaves it out. Against every
    container pixel the IoU is poor; leaving out those within 5 mm of the floor, the crop is right."""
    thin = (((0.5, 0.0, 0.0005), (0.08, 0.06, 0.0005)), *TRAY_SLABS[1:])
    frames, target = build_scene(slabs=thin)
    result = perceive(frames, "a tray", PerceptionConfig(), seed=3)
    assert result.ok, result.reason
    everything = quality.mask_ious(result.masks, frames, target, band=0.0)
    above = quality.mask_ious(result.masks, frames, target)
    assert max(everything.values()) < 0.8, everything
    assert min(above.values()) >= 0.9, above
    visible = quality.visible_surface(frames, target)
    assert visible[:, 2].min() >= quality.FLOOR_BAND - 1e-3
    assert quality.cloud_coverage(result.cloud.xyz, visible) >= 0.9


def test_geometric_backend_does_not_read_the_ground_truth(tray_scene, geometric_result):
    frames, _ = tray_scene
    blind = [dataclasses.replace(frame, gt_mask=None) for frame in frames]
    result = perceive(blind, "a tray", PerceptionConfig(), seed=3)
    assert result.ok
    for a, b in zip(result.masks, geometric_result.masks):
        np.testing.assert_array_equal(a.labels, b.labels)


def test_result_outputs_are_consistent(tray_scene, geometric_result):
    frames, _ = tray_scene
    result = geometric_result
    assert [d.camera for d in result.detections] == [f.name for f in frames] == [m.camera for m in result.masks]
    assert sum(len(c) for c in result.camera_clouds) == len(result.cloud)
    assert result.sample.xyz.shape == (PerceptionConfig().num_points, 3) and result.sample.xyz.dtype == np.float32
    for stats, cloud in zip(result.outliers, result.camera_clouds):
        assert stats.kept == len(cloud) == stats.mask_points - stats.crop_removed
        assert np.all(cloud.xyz >= stats.box_min - 1e-6) and np.all(cloud.xyz <= stats.box_max + 1e-6)
        assert stats.as_tensor().data.shape == (11,)


def test_same_seed_same_result_and_the_seed_moves_the_sample(tray_scene, geometric_result):
    frames, _ = tray_scene
    again = perceive(frames, "a tray", PerceptionConfig(), seed=3)
    np.testing.assert_array_equal(again.sample.xyz, geometric_result.sample.xyz)
    np.testing.assert_array_equal(again.cloud.xyz, geometric_result.cloud.xyz)
    other = perceive(frames, "a tray", PerceptionConfig(), seed=4)
    assert not np.array_equal(other.sample.xyz, geometric_result.sample.xyz)


def test_voxel_thinning_keeps_one_measured_point_per_voxel(tray_scene, geometric_result):
    frames, _ = tray_scene
    thinned = perceive(frames, "a tray", PerceptionConfig(voxel_size=0.01), seed=3)
    assert thinned.ok and len(thinned.cloud) < len(geometric_result.cloud) / 4
    keys = np.floor(thinned.cloud.xyz / 0.01).astype(np.int64)
    assert len(np.unique(keys, axis=0)) == len(keys)
    original = {tuple(x) for x in geometric_result.cloud.xyz.tolist()}
    assert all(tuple(x) in original for x in thinned.cloud.xyz.tolist())


def test_oracle_backend_is_labelled_ground_truth_and_exact(tray_scene):
    frames, target = tray_scene
    result = perceive(frames, "a tray", PerceptionConfig(backend="oracle"), seed=0, target_body_id=target)
    assert result.ok and result.ground_truth
    assert all(m.ground_truth for m in result.masks)
    assert all(d.detections[0].label == "ground truth" for d in result.detections)
    assert min(quality.mask_ious(result.masks, frames, target).values()) == 1.0
    assert quality.cloud_precision(result.cloud.xyz, tray_distance) >= 0.99


def test_oracle_backend_without_its_inputs_fails_with_a_reason(tray_scene):
    frames, target = tray_scene
    config = PerceptionConfig(backend="oracle")
    assert "target_body_id" in perceive(frames, "x", config, seed=0).reason
    blind = [dataclasses.replace(frame, gt_mask=None) for frame in frames]
    assert "gt_mask" in perceive(blind, "x", config, seed=0, target_body_id=target).reason
    assert "not visible" in perceive(frames, "x", config, seed=0, target_body_id=target + 100).reason


def _with_depth(frames: list[CameraFrame], depth: np.ndarray) -> list[CameraFrame]:
    return [dataclasses.replace(frame, depth=depth) for frame in frames]


@pytest.mark.parametrize(
    ("change", "reason"),
    [
        (lambda fs: _with_depth(fs, np.full((HEIGHT, WIDTH), np.nan, np.float32)), "no valid depth in any camera"),
        (lambda fs: _with_depth(fs, np.zeros((0, 0), np.float32)), "depth image of shape"),
        (lambda fs: [], "no camera frames"),
    ],
)
def test_unusable_depth_fails_with_a_reason(tray_scene, change, reason):
    frames, _ = tray_scene
    result = perceive(change(frames), "a tray", PerceptionConfig(), seed=0)
    assert result.status == "failed" and reason in result.reason
    assert len(result.sample) == 0


def test_one_blind_camera_is_a_warning_not_a_failure(tray_scene):
    frames, target = tray_scene
    blind = dataclasses.replace(frames[0], depth=np.full((HEIGHT, WIDTH), np.nan, np.float32))
    result = perceive([blind, *frames[1:]], "a tray", PerceptionConfig(), seed=0)
    assert result.ok and result.warnings == [f"camera {frames[0].name}: no valid depth"]
    assert not result.masks[0].labels.any() and len(result.camera_clouds[0]) == 0


def test_an_empty_workspace_fails_with_a_reason():
    frames, _ = build_scene(slabs=(((2.0, 2.0, 0.01), (0.01, 0.01, 0.01)),), robot=True)
    result = perceive(frames, "a tray", PerceptionConfig(), seed=0)
    assert result.status == "failed" and "within 0.3 m" in result.reason


def test_too_few_points_fails_with_a_reason(tray_scene):
    frames, _ = tray_scene
    result = perceive(frames, "a tray", PerceptionConfig(min_points=10**7), seed=0)
    assert result.status == "failed" and result.reason.startswith("too few points")
    assert len(result.masks) == 3 and len(result.cloud) > 0  # what was computed is kept


def test_the_prior_picks_the_cluster_nearest_the_expected_position():
    # A second, larger block stands 0.22 m away: inside the workspace, but farther than the tray.
    frames, target = build_scene(extra=(((0.5, 0.22, 0.05), (0.04, 0.04, 0.05)),))
    result = perceive(frames, "a tray", PerceptionConfig(), seed=0)
    assert result.ok
    assert min(quality.mask_ious(result.masks, frames, target).values()) >= 0.9
    moved = PerceptionConfig(geometric=GeometricConfig(expected_position=(0.5, 0.22, 0.0)))
    assert quality.mask_ious(perceive(frames, "a tray", moved, seed=0).masks, frames, target)["left"] < 0.1


def test_balls_resting_in_the_container_are_not_part_of_it():
    # At the config's 640x480: the ball detector's vote threshold assumes that resolution.
    frames, target = build_scene(balls=BALLS, size=(640, 480))

    def foreign_pixels(config: PerceptionConfig) -> int:
        result = perceive(frames, "a tray", config, seed=0)
        assert result.ok
        return sum(int(np.count_nonzero((m.labels > 0) & (f.gt_mask != target))) for f, m in zip(frames, result.masks))

    assert foreign_pixels(PerceptionConfig(geometric=GeometricConfig(ball_radius=0.0))) > 200  # the balls join the tray
    assert foreign_pixels(PerceptionConfig()) == 0


def test_a_ball_alone_in_a_wide_container_is_not_taken_for_the_container():
    # The walls of a container whose floor lies flush with the table (a scanned mesh's
    # zero-thickness floor is segmented away with the table) and a ball alone in its middle: the
    # ball's cluster is the one nearest the prior, and it is all ball.
    frames, target = build_scene(slabs=TRAY_SLABS[1:], balls=((0.497, 0.0, BALL_RADIUS),), size=(640, 480))
    result = perceive(frames, "a tray", PerceptionConfig(), seed=0)
    assert result.ok, result.reason
    assert min(quality.mask_ious(result.masks, frames, target).values()) >= 0.9


def test_the_crop_drops_a_stray_mask_pixel_far_behind_the_object(tray_scene):
    # Fig. 8 of the paper: a mask pixel off the object sees the floor far behind it.
    frames, target = tray_scene
    for frame in frames:
        mask = frame.gt_mask == target
        stray = (0, WIDTH // 2)  # top row: the floor, farther than anything on the tray
        mask[stray] = True
        cloud, stats = crop_camera(frame, mask, None, neighbors=20, std_ratio=1.5, max_points=0, rng=np.random.default_rng(0))
        stray_index = stray[0] * WIDTH + stray[1]
        assert stray_index not in set(cloud.fields["pixel"].tolist())
        assert stats.sor_removed >= 1 and stats.crop_removed >= 1
        assert stats.kept == stats.mask_points - stats.crop_removed and stats.kept > 0.99 * np.count_nonzero(frame.gt_mask == target)


def test_quality_metrics_on_a_plane():
    grid = np.stack(np.meshgrid(np.linspace(0, 0.1, 101), np.linspace(0, 0.1, 101)), axis=-1).reshape(-1, 2)
    surface = np.column_stack([grid, np.zeros(len(grid))])  # z = 0, samples 1 mm apart
    cloud = np.array([[0.05, 0.05, 0.003], [0.05, 0.05, 0.01], [0.02, 0.07, -0.004], [0.5, 0.5, 0.0]])
    by_samples = quality.cloud_precision(cloud, surface)
    by_function = quality.cloud_precision(cloud, lambda points: np.abs(points[:, 2]))
    assert by_samples == 0.5 and by_function == 0.75  # the far point is off the sampled patch only
    left_half = surface[surface[:, 0] <= 0.05]
    # Points up to 5 mm right of the half's edge are covered too: x in (0.05, 0.055], 5 of 101 columns.
    assert quality.cloud_coverage(left_half, surface) == pytest.approx(56 / 101)
    assert quality.cloud_coverage(np.zeros((0, 3)), surface) == 0.0
    assert np.isnan(quality.mask_iou(np.zeros((2, 2), bool), np.zeros((2, 2), bool)))
    assert quality.mask_iou(np.eye(2, dtype=bool), np.ones((2, 2), bool)) == 0.5


def test_prompts_per_class_default_to_the_papers():
    config = PerceptionConfig()
    assert config.prompt("bowl") == "a bowl with a handle"
    with pytest.raises(ConfigError, match="no prompt for class 'vase'"):
        config.prompt("vase")
