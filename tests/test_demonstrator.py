"""The scripted demonstrator and demo sets: demos hold, land on the handle, and reload exactly."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ballpit.config import Config
from ballpit.datasets import shapes
from ballpit.datasets.containers import make_container
from ballpit.datasets.demos import DemoSet, DemoSetError, default_demo_path
from ballpit.pipeline.grasping.query_points import query_points_from_config
from ballpit.record.config import CamerasConfig, DemonstrationConfig
from ballpit.record.demonstrator import attempt_demos, choose_grasp, make_demo_set, regenerate_default_demos


def small_config() -> Config:
    """The default config with 160x120 cameras, to keep rendering cheap."""
    config = Config()
    cameras = CamerasConfig(cameras=tuple(c.model_copy(update={"width": 160, "height": 120})
                                          for c in config.cameras.cameras))
    return config.model_copy(update={"cameras": cameras})


@pytest.fixture(scope="module")
def handle_demo():
    config = small_config()
    demo = DemonstrationConfig(num_demos=1, max_attempts=1, cloud_points=512)
    results = list(attempt_demos(config, demo))
    return config, demo, results


def test_handle_demo_holds_the_mug_by_its_handle(handle_demo):
    _, _, (result,) = handle_demo
    assert result.success and result.reason == "held"
    assert result.rise > 0.12
    # The measured grasp, in the object frame, is one of the handle frame's equivalents.
    frames = result.container.grasps["handle"][0].equivalents()
    grasp = result.grasp_object.matrix()
    assert min(np.linalg.norm(f[:3, 3] - grasp[:3, 3]) for f in frames) < 0.005
    assert max(abs(f[:3, 2] @ grasp[:3, 2]) for f in frames) > 0.99
    assert result.grasp_object.frame_id == result.container.name


def test_demo_cloud_is_the_partial_surface_of_the_mug(handle_demo):
    _, _, (result,) = handle_demo
    assert result.cloud.xyz.shape == (512, 3) and result.cloud.frame_id == "world"
    local = shapes.apply(np.linalg.inv(result.object_pose.matrix()), result.cloud.xyz)
    assert result.container.occupancy(local).mean() > 0.0
    near = shapes.union_contains(result.container.pieces, local, margin=0.002)
    assert near.all(), "every cloud point lies on the mug"
    assert len(result.frames) == 3


def test_query_points_come_from_the_grasping_config(handle_demo):
    config, _, (result,) = handle_demo
    g = config.grasping
    # a lattice holds about num_query_points (as many as fill the box evenly)
    np.testing.assert_array_equal(result.query_points, query_points_from_config(g))
    assert (result.query_points >= np.array(g.query_box_min) - 1e-6).all()
    assert (result.query_points <= np.array(g.query_box_max) + 1e-6).all()


def test_demo_set_round_trips_and_its_bytes_are_stable(handle_demo, tmp_path):
    config, demo, results = handle_demo
    demo_set = make_demo_set(results, config, demo)
    a = demo_set.save(tmp_path / "a.npz")
    b = demo_set.save(tmp_path / "b.npz")
    assert a.read_bytes() == b.read_bytes()
    loaded = DemoSet.load(a)
    assert loaded.target == "handle" and loaded.instances == demo_set.instances and loaded.seeds == demo_set.seeds
    for name in ("clouds", "grasp_world", "grasp_object", "object_poses", "query_points"):
        assert np.array_equal(getattr(loaded, name), getattr(demo_set, name))
    assert loaded.hand_offset == tuple(config.kinematics.hand_offset)
    # grasp_world = object pose @ grasp_object for every demo, up to how far the closing fingers
    # nudged the mug (the object pose is taken when the cameras fire, the grasp once closed).
    nudge = np.linalg.inv(loaded.object_poses @ loaded.grasp_object) @ loaded.grasp_world
    assert np.linalg.norm(nudge[:, :3, 3], axis=1).max() < 0.002
    assert Rotation.from_matrix(nudge[:, :3, :3]).magnitude().max() < np.deg2rad(1.0)


def test_a_failed_set_and_a_bad_file_are_refused(handle_demo, tmp_path):
    config, demo, results = handle_demo
    failed = [type(r)(**{**r.__dict__, "success": False}) for r in results]
    with pytest.raises(RuntimeError, match="no demonstration held"):
        make_demo_set(failed, config, demo)
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(DemoSetError):
        DemoSet.load(bad)


def test_choose_grasp_turns_the_wrist_least():
    mug = make_container("mug", 0)
    frame = mug.grasps["handle"][0]
    yaw = np.pi / 2
    world_from_object = np.eye(4)
    world_from_object[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    for k, equivalent in enumerate(frame.equivalents()):
        reference = (world_from_object @ equivalent)[:3, :3]
        chosen = choose_grasp(mug, "handle", world_from_object, reference)
        assert np.allclose(chosen, world_from_object @ equivalent), k
    with pytest.raises(ValueError, match="no 'handle'"):
        choose_grasp(make_container("cup", 0), "handle", world_from_object, np.eye(3))


def test_shipped_demo_set_loads():
    demo_set = DemoSet.load(default_demo_path("handle", "mug"))
    assert len(demo_set) == 10 and demo_set.target == "handle"
    assert demo_set.clouds.shape == (10, 2048, 3) and demo_set.clouds.dtype == np.float32
    assert all(name.startswith("mug-") for name in demo_set.instances)
    assert default_demo_path().stat().st_size < 3_000_000


@pytest.mark.slow
def test_rim_demo_is_a_config_away():
    demo = DemonstrationConfig(target="rim", object_class="bowl", num_demos=1, max_attempts=3, cloud_points=256)
    results = list(attempt_demos(small_config(), demo))
    assert any(r.success for r in results)
    assert all(r.container.object_class == "bowl" for r in results)


@pytest.mark.slow
def test_shipped_demo_set_regenerates_bit_for_bit(tmp_path):
    """The recipe remakes the shipped file byte for byte, except on a machine its `.machine` file
    names as one where the simulation's last bits differ (`versions.machine`, or that line and the
    CPU's family and model, `versions.cpu_id`, where the line alone did not tell): there the recipe
    must be deterministic (made twice, the same bytes) and give the same header (config,
    instances) and query points; only the simulated arrays may differ."""
    from ballpit.log.versions import cpu_id, machine

    regenerate_default_demos(tmp_path / "again.npz")
    shipped = default_demo_path()
    differs = [line.split(":", 1)[1].strip() for line in shipped.with_suffix(".machine").read_text().splitlines()
               if line.startswith("differs on:")]
    if not {machine(), f"{machine()}, cpu {cpu_id()}"} & set(differs):
        assert (tmp_path / "again.npz").read_bytes() == shipped.read_bytes()
        return
    again, reference = np.load(tmp_path / "again.npz"), np.load(shipped)
    assert sorted(again.files) == sorted(reference.files)
    for name in ("header", "query_points"):
        assert np.array_equal(again[name], reference[name]), name
    regenerate_default_demos(tmp_path / "twice.npz")
    assert (tmp_path / "twice.npz").read_bytes() == (tmp_path / "again.npz").read_bytes()
