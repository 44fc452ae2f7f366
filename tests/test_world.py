"""The PyBullet world: physical sanity per class, determinism, robot access, ground truth."""

from pathlib import Path

import numpy as np
import pybullet as p
import pybullet_data
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from ballpit.datasets.containers import CLASSES, EVAL_CLASSES, make_container
from ballpit.datasets.splits import split_seed
from ballpit.log.types import Pose
from ballpit.record.config import WorldConfig
from ballpit.record.scene import container_for, plan_scene
from ballpit.record.world import World

MAX_TILT = np.deg2rad(2.0)


def _balls_for(cls: str, n: int) -> int:
    # A bottle's neck is narrower than a ball: it is only checked for standing upright.
    return 0 if cls == "bottle" else n


def check_sanity(cls: str, seed: int, num_balls: int, sizes: str = "compact") -> None:
    container = make_container(cls, seed, sizes)
    with World.build(WorldConfig(num_balls=_balls_for(cls, num_balls)), container, seed) as world:
        assert world.min_distance() > -1e-4, "nothing interpenetrates at the start"
        world.settle(max_s=3.0)
        assert world.container_tilt() < MAX_TILT
        assert world.balls_in_container().all()
        assert np.linalg.norm(world.container_pose().position[:2] - [0.5, 0.0]) < 0.005


@pytest.mark.parametrize("cls", CLASSES)
@pytest.mark.parametrize("seed,num_balls", [(0, 1), (1, 7)])
def test_container_settles_upright_with_its_balls_inside(cls, seed, num_balls):
    check_sanity(cls, seed, num_balls)


@pytest.mark.parametrize("cls", EVAL_CLASSES)
@pytest.mark.parametrize("seed,num_balls", [(0, 1), (1, 7)])
def test_a_real_size_container_settles_upright_with_its_balls_inside(cls, seed, num_balls):
    check_sanity(cls, seed, num_balls, "real")


@pytest.mark.slow
@pytest.mark.parametrize("cls", CLASSES)
@pytest.mark.parametrize("num_balls", [1, 7])
def test_sanity_over_ten_seeds(cls, num_balls):
    for seed in range(10):
        check_sanity(cls, seed, num_balls)


def _run(seed: int, container_seed: int = 2) -> np.ndarray:
    with World.build(WorldConfig(num_balls=3), make_container("basket", container_seed), seed) as world:
        home = np.array(world.config.robot_home)
        for k in range(120):
            world.command_arm(home + 0.3 * np.sin(k / 40.0))
            world.step()
        world.close_gripper()
        world.step(60)
        return world.state_vector()


def test_same_seed_gives_the_same_state_bit_for_bit():
    a, b = _run(5), _run(5)
    assert a.tobytes() == b.tobytes()
    assert not np.array_equal(a, _run(6))


def test_worlds_in_one_process_are_independent():
    cfg = WorldConfig(num_balls=1)
    with World.build(cfg, make_container("mug", 0), 0) as a, World.build(cfg, make_container("mug", 0), 0) as b:
        assert a.client != b.client
        before = b.state_vector()
        a.step(120)
        assert np.array_equal(b.state_vector(), before)
        assert not np.array_equal(a.state_vector(), before)


@settings(max_examples=12, deadline=None)
@given(st.sampled_from(["mug", "basket", "bowl", "box"]), st.integers(0, 10_000), st.integers(0, 12),
       st.floats(-180.0, 180.0), st.floats(0.0, 90.0))
def test_scene_drops_balls_apart_above_the_container(cls, seed, num_balls, yaw_lo, yaw_span):
    container = make_container(cls, seed, "real" if seed % 2 else "compact")
    cfg = WorldConfig(num_balls=num_balls, yaw_range_deg=(yaw_lo, yaw_lo + yaw_span))
    scene = plan_scene(cfg, container, seed)
    assert scene.ball_positions.shape == (num_balls, 3)
    assert yaw_lo - 1e-9 <= np.rad2deg(scene.container_yaw) <= yaw_lo + yaw_span + 1e-9
    if num_balls > 1:
        d = np.linalg.norm(scene.ball_positions[:, None] - scene.ball_positions[None], axis=-1)
        assert d[np.triu_indices(num_balls, 1)].min() >= 2 * cfg.ball_radius
    if scene.ball_start == "drop":
        assert (scene.ball_positions[:, 2] > container.height + cfg.ball_radius).all()
    else:  # only where no fall from above clears the handle
        assert scene.ball_start == "inside" and cls == "basket"
    again = plan_scene(cfg, container, seed)
    assert np.array_equal(again.ball_positions, scene.ball_positions)


# A small round basket under a wide arch (eval split, compact sizes, found by an evaluation at seed 8): no
# ball of the default radius can fall into it from above without touching the arch.
NARROW_BASKET = 1526230


@pytest.mark.parametrize("num_balls", [1, 3])
def test_balls_start_inside_a_basket_that_no_fall_from_above_can_enter(num_balls):
    container = make_container("basket", NARROW_BASKET, "compact")
    cfg = WorldConfig(num_balls=num_balls)
    scene = plan_scene(cfg, container, 388083658)
    assert scene.ball_start == "inside"
    local = (scene.ball_positions - scene.container_position) @ np.array(
        [[np.cos(scene.container_yaw), -np.sin(scene.container_yaw), 0.0],
         [np.sin(scene.container_yaw), np.cos(scene.container_yaw), 0.0], [0.0, 0.0, 1.0]])
    assert (local[:, 2] < container.rim_height).all()
    with World.build(cfg, container, 388083658) as world:
        assert world.min_distance() > -1e-4, "nothing interpenetrates at the start"
        world.settle(max_s=3.0)
        assert world.balls_in_container().all()
    # Containers that balls can fall into keep the drop (and their scenes, bit for bit).
    assert plan_scene(cfg, make_container("basket", 2), 5).ball_start == "drop"


def test_outcome_counts_balls_in_the_ball_pit():
    cfg = WorldConfig(num_balls=2)
    with World.build(cfg, make_container("mug", 3), 3) as world:
        world.settle()
        assert not world.outcome().success and world.outcome().balls_in_pit == 0
        pit = np.array(cfg.ball_pit_position)
        p.resetBasePositionAndOrientation(world.balls[0], (pit + [0.05, 0.0, 0.03]).tolist(), (0, 0, 0, 1),
                                          physicsClientId=world.client)
        world.step(240)
        assert world.outcome().balls_in_pit == 1 and not world.outcome().success
        p.resetBasePositionAndOrientation(world.balls[1], (pit + [-0.05, 0.05, 0.03]).tolist(), (0, 0, 0, 1),
                                          physicsClientId=world.client)
        world.step(240)
        outcome = world.outcome()
        assert outcome.success and outcome.balls_total == 2 and outcome.balls_in_pit == 2
        assert world.balls_in_pit().all() and not world.balls_in_container().any()


def test_friction_mapping_follows_the_config():
    container = make_container("mug", 0)
    for choice, expected in (("dynamic", 0.8), ("static", 1.2)):
        with World.build(WorldConfig(num_balls=0, lateral_friction=choice), container, 0) as world:
            info = p.getDynamicsInfo(world.container_body, -1, physicsClientId=world.client)
            assert info[1] == pytest.approx(expected)


def test_container_mass_and_inertia_reach_the_simulator():
    container = make_container("bowl", 4)
    with World.build(WorldConfig(num_balls=0), container, 4) as world:
        info = p.getDynamicsInfo(world.container_body, -1, physicsClientId=world.client)
        assert info[0] == pytest.approx(container.mass_properties.mass)
        moments = np.linalg.eigvalsh(container.mass_properties.inertia)
        assert np.allclose(sorted(info[2]), moments, rtol=1e-6)
        # The object frame is the bottom centre at the planned pose, not the centre of mass.
        assert np.allclose(world.container_pose().matrix(), world.scene.container_pose().matrix(), atol=1e-9)


@pytest.mark.parametrize("mesh", [False, True])
def test_object_mass_sets_the_simulated_mass_and_scales_the_inertia(mesh, tmp_path):
    extra = {}
    if mesh:  # an external mesh, whose mass otherwise comes from its pieces at 1000 kg/m^3
        extra = {"object_mesh": str(Path(pybullet_data.getDataPath()) / "objects" / "mug.urdf"),
                 "decomposition": "vhacd"}
    config = WorldConfig(num_balls=0, object_class="bowl", object_mass=0.3, **extra)
    default = container_for(config.model_copy(update={"object_mass": None}), 4, cache_dir=tmp_path)
    given = container_for(config, 4, cache_dir=tmp_path)
    assert default.mass_properties.mass != pytest.approx(0.3)
    with World.build(config, given, 4) as world:
        mass, _, moments, *_ = p.getDynamicsInfo(world.container_body, -1, physicsClientId=world.client)
    ratio = 0.3 / default.mass_properties.mass
    assert mass == pytest.approx(0.3)
    assert np.allclose(sorted(moments), np.linalg.eigvalsh(default.mass_properties.inertia) * ratio, rtol=1e-6)
    assert np.array_equal(given.mass_properties.com, default.mass_properties.com)
    assert [piece.vertices.tolist() for piece in given.pieces] == [piece.vertices.tolist() for piece in default.pieces]


def test_object_mass_must_be_a_positive_weight():
    for bad in (0.0, -1.0, 51.0):
        with pytest.raises(ValueError, match="object_mass"):
            WorldConfig(object_mass=bad)


def test_arm_tracks_joint_commands_and_reports_measured_joints():
    with World.build(WorldConfig(num_balls=0), make_container("mug", 0), 0) as world:
        target = np.array(world.config.robot_home) + [0.2, -0.1, 0.1, 0.2, 0.0, -0.1, 0.3]
        world.command_arm(target)
        world.step(480)
        state = world.joint_state()
        assert state.names[:7] == [f"panda_joint{i}" for i in range(1, 8)]
        assert np.abs(state.positions[:7] - target).max() < 2e-3
        assert state.stamp == pytest.approx(2.0)


def test_gripper_opens_and_closes():
    with World.build(WorldConfig(num_balls=0), make_container("mug", 0), 0) as world:
        assert world.gripper_width() == pytest.approx(0.08)
        world.close_gripper()
        world.step(240)
        assert world.gripper_width() < 0.002
        world.command_gripper(0.05)
        world.step(240)
        assert world.gripper_width() == pytest.approx(0.05, abs=1e-3)
        assert world.gripper_contacts() == []


def test_inverse_kinematics_reaches_a_top_down_pose():
    with World.build(WorldConfig(num_balls=0), make_container("mug", 0), 0) as world:
        target = world.hand_pose()
        goal = type(target)(target.position + [0.15, 0.1, -0.25], target.quaternion)
        world.reset_arm(world.inverse_kinematics(goal))
        assert np.linalg.norm(world.hand_pose().position - goal.position) < 1e-4
        reached = world.hand_pose().matrix()[:3, :3]
        assert np.allclose(reached, goal.matrix()[:3, :3], atol=1e-3)


def test_the_robot_pressed_into_the_ball_pit_is_a_contact_with_it():
    """`robot_world_contacts`: nothing while the hand hangs over the pit; driven down into it,
    its links touch the pit (and the floor inside it), pressing hard."""
    with World.build(WorldConfig(num_balls=0), make_container("mug", 0), 0) as world:
        down = world.hand_pose().quaternion
        pit = np.array(world.config.ball_pit_position)
        world.reset_arm(world.inverse_kinematics(Pose(pit + [0.0, 0.0, 0.30], down)))
        world.step(60)
        assert world.robot_world_contacts() == []
        world.command_arm(world.inverse_kinematics(Pose(pit + [0.0, 0.0, 0.05], down)))
        world.step(240)
        contacts = world.robot_world_contacts()
        assert {what for what, _ in contacts} <= {"ball_pit", "floor"} and any(what == "ball_pit" for what, _ in contacts)
        assert max(c.normal_force for _, c in contacts) > 100.0
        assert all(c.link.startswith("panda_") for _, c in contacts)
        assert world.gripper_contacts() == []  # the container is elsewhere


def test_ball_pit_holds_a_dropped_ball():
    cfg = WorldConfig(num_balls=1)
    with World.build(cfg, make_container("mug", 1), 1) as world:
        pit = np.array(cfg.ball_pit_position)
        p.resetBasePositionAndOrientation(world.balls[0], (pit + [0.1, -0.1, 0.3]).tolist(), (0, 0, 0, 1),
                                          physicsClientId=world.client)
        world.step(720)
        assert world.balls_in_pit().all()


def test_container_for_follows_the_config(tmp_path):
    by_seed = container_for(WorldConfig(object_class="bowl"), episode_seed=7)
    assert by_seed.object_class == "bowl" and by_seed.seed == split_seed("eval", 7)
    fixed = container_for(WorldConfig(object_class="basket", object_split="train", object_instance=3), 7)
    assert fixed.seed == split_seed("train", 3)
    mesh = Path(pybullet_data.getDataPath()) / "objects" / "mug.urdf"
    handle = (0.0, 0.07, 0.06, 1.0, 0.0, 0.0, 0.0)
    external = container_for(WorldConfig(object_mesh=str(mesh), object_handle_frame=handle, decomposition="vhacd"), 0,
                             cache_dir=tmp_path)
    assert external.seed == -1 and np.allclose(external.grasps["handle"][0].object_from_grasp[:3, 3], handle[:3])
    with World.build(WorldConfig(num_balls=1), external, 0, cache_dir=tmp_path) as world:
        assert world.min_distance() > -1e-4
        world.settle()
        assert world.container_tilt() < MAX_TILT and world.balls_in_container().all()


def _swing(world: World, steps: int) -> np.ndarray:
    """(steps, 9) joint targets: the arm moves off home, the gripper closes to 2 cm."""
    home = np.array(world.config.robot_home)
    arm = home + 0.3 * np.sin(np.arange(steps) / 40.0)[:, None]
    return np.hstack([arm, np.full((steps, 2), 0.01)])


def test_follow_is_the_per_step_loop_in_fewer_calls():
    cfg = WorldConfig(num_balls=2)
    with World.build(cfg, make_container("mug", 4), 4) as a, World.build(cfg, make_container("mug", 4), 4) as b:
        a.step(5)
        b.step(5)
        targets = _swing(a, 30)
        measured = []
        for row in targets:
            a.command_arm(row[:7])
            a.command_gripper(2 * row[7])
            a.step()
            measured.append(a.joint_state())
        stretch = b.follow(targets[:13], record_every=4)
        rest = b.follow(targets[13:], record_every=4)
        assert a.state_vector().tobytes() == b.state_vector().tobytes()
        # Recorded after steps 8, 12, 16, ... since the build, across both calls.
        expected = [s for s in measured if round(s.stamp * cfg.time_step_hz) % 4 == 0]
        times = np.concatenate([stretch.times, rest.times])
        assert np.allclose(times * cfg.time_step_hz, [8, 12, 16, 20, 24, 28, 32])
        assert np.array_equal(times, [s.stamp for s in expected])
        positions = np.concatenate([stretch.positions, rest.positions])
        assert np.array_equal(positions, [s.positions for s in expected])
        assert stretch.names == expected[0].names and stretch.kind == "measured"
        assert np.array_equal(rest.efforts[-1], expected[-1].efforts)


def test_command_joints_is_command_arm_and_command_gripper():
    cfg = WorldConfig(num_balls=0)
    with World.build(cfg, make_container("mug", 0), 0) as a, World.build(cfg, make_container("mug", 0), 0) as b:
        for row in _swing(a, 20):
            a.command_arm(row[:7])
            a.command_gripper(2 * row[7], force=25.0)
            a.step()
            b.command_joints(row, gripper_force=25.0)
            b.step()
        assert a.state_vector().tobytes() == b.state_vector().tobytes()


def test_command_and_step_is_command_joints_then_step():
    cfg = WorldConfig(num_balls=1)
    with World.build(cfg, make_container("mug", 2), 2) as a, World.build(cfg, make_container("mug", 2), 2) as b:
        rows = _swing(a, 25)
        rows[::3, 7:] = [-0.01, 0.09]  # finger targets outside their travel: clipped alike
        velocities = np.gradient(rows, axis=0) * cfg.time_step_hz
        prepared = b.prepare_commands(rows, velocities)
        for k, row in enumerate(rows):
            a.command_joints(row, velocities=velocities[k])
            a.step()
            b.command_and_step(prepared, k)
        assert a.step_count == b.step_count == len(rows)
        assert a.state_vector().tobytes() == b.state_vector().tobytes()
        measured, lists = a.joint_state(), b.joint_lists()
        for array, values in zip((measured.positions, measured.velocities, measured.efforts), lists, strict=True):
            assert array.tobytes() == np.array(values).tobytes()


def test_ball_in_cavity_follows_the_container_pose():
    """`balls_in_container` against the object frame through the 4x4 inverse, for a container
    turned and moved: the same verdict for points inside, outside and beside its cavity."""
    container = make_container("bowl", 3)
    with World.build(WorldConfig(num_balls=0), container, 3) as world:
        rng = np.random.default_rng(0)
        for quat in Rotation.random(5, random_state=1).as_quat():
            pose = Pose(rng.uniform(-0.5, 0.5, 3), quat)
            lo, hi = container.cavity.vertices.min(axis=0), container.cavity.vertices.max(axis=0)
            local = rng.uniform(lo - 0.2 * (hi - lo), hi + 0.2 * (hi - lo), size=(400, 3))
            world_points = local @ pose.matrix()[:3, :3].T + pose.position
            inverse = np.linalg.inv(pose.matrix())
            expected = container.in_cavity(world_points @ inverse[:3, :3].T + inverse[:3, 3])
            assert 50 < expected.sum() < 350, "the sample straddles the cavity"
            assert np.array_equal(world.balls_in_container(pose, world_points), expected)
