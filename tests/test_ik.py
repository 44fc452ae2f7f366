"""The Panda chain and the damped-least-squares IK: FK against PyBullet, convergence, limits."""

import numpy as np
import pybullet
import pytest
import pytorch_kinematics as pk
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from ballpit.pipeline import robot
from ballpit.pipeline.kinematics.ik import (
    IKOptions,
    ik_step,
    manipulability,
    pose_error,
    rotation_log,
    solve_ik,
    solve_ik_restarts,
)
from ballpit.pipeline.robot import ARM_JOINTS, HAND_LINK, PandaArm, panda_urdf_path

READY = np.array(robot.READY)


@pytest.fixture(scope="module")
def arm() -> PandaArm:
    return PandaArm.load()


@pytest.fixture()
def bullet():
    client = pybullet.connect(pybullet.DIRECT)
    robot = pybullet.loadURDF(str(panda_urdf_path()), useFixedBase=True, physicsClientId=client)
    names = {pybullet.getJointInfo(robot, j, physicsClientId=client)[1].decode(): j
             for j in range(pybullet.getNumJoints(robot, physicsClientId=client))}
    links = {pybullet.getJointInfo(robot, j, physicsClientId=client)[12].decode(): j for j in names.values()}
    yield client, robot, [names[n] for n in ARM_JOINTS], links[HAND_LINK]
    pybullet.disconnect(client)


def _random_joints(arm: PandaArm, count: int, seed: int, margin: float = 0.05) -> np.ndarray:
    return np.random.default_rng(seed).uniform(arm.lower + margin, arm.upper - margin, size=(count, arm.dof))


def _residual(arm: PandaArm, q: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Position (mm) and rotation (deg) error, computed independently of the solver."""
    reached = arm.forward(q)
    dp = np.linalg.norm(reached[:, :3, 3] - target[:, :3, 3], axis=1) * 1e3
    rel = np.einsum("bij,bkj->bik", target[:, :3, :3], reached[:, :3, :3])
    return dp, np.rad2deg(Rotation.from_matrix(rel).magnitude())


def test_arm_reads_the_urdf_limits(arm):
    assert arm.lower[3] == pytest.approx(-3.1416) and arm.upper[3] == pytest.approx(0.0)
    assert arm.upper[5] == pytest.approx(3.8223)
    np.testing.assert_allclose(arm.max_velocity, [2.175] * 4 + [2.61] * 3)


def test_forward_kinematics_matches_pybullet(arm, bullet):
    client, robot, joints, hand = bullet
    configs = _random_joints(arm, 25, seed=1, margin=0.0)
    ours = arm.forward(configs)
    for q, pose in zip(configs, ours, strict=True):
        for j, value in zip(joints, q, strict=True):
            pybullet.resetJointState(robot, j, value, physicsClientId=client)
        state = pybullet.getLinkState(robot, hand, computeForwardKinematics=True, physicsClientId=client)
        np.testing.assert_allclose(pose[:3, 3], state[4], atol=1e-6)
        np.testing.assert_allclose(pose[:3, :3], Rotation.from_quat(state[5]).as_matrix(), atol=1e-6)


def test_arm_limits_are_the_urdf_ones_pytorch_kinematics_reads(arm):
    chain = pk.build_serial_chain_from_urdf(panda_urdf_path().read_bytes(), HAND_LINK)
    lower, upper = chain.get_joint_limits()
    np.testing.assert_array_equal(arm.lower, lower)
    np.testing.assert_array_equal(arm.upper, upper)
    np.testing.assert_array_equal(arm.max_velocity, chain.get_joint_velocity_limits()[1])


def test_numpy_chain_matches_pytorch_kinematics(arm):
    # The IK runs on the numpy chain; pytorch-kinematics (float32 origins) is the reference.
    q = _random_joints(arm, 40, seed=8, margin=0.0)
    jac, pose = arm.jacobian(q)
    chain = pk.build_serial_chain_from_urdf(panda_urdf_path().read_bytes(), HAND_LINK).to(dtype=torch.float64)
    ref_jac, ref_pose = chain.jacobian(torch.as_tensor(q), ret_eef_pose=True)
    np.testing.assert_allclose(pose, ref_pose.numpy(), atol=1e-6)
    np.testing.assert_allclose(jac, ref_jac.numpy(), atol=1e-6)
    np.testing.assert_array_equal(arm.forward(q), pose)
    np.testing.assert_array_equal(arm.forward(q[0]), pose[0])
    # and the geometric Jacobian is the derivative of that FK
    dq = 1e-6
    moved = arm.forward(q + dq * np.eye(7)[2])
    np.testing.assert_allclose((moved[:, :3, 3] - pose[:, :3, 3]) / dq, jac[:, :3, 2], atol=1e-5)


def test_ik_reaches_random_reachable_poses(arm):
    configs = _random_joints(arm, 12, seed=2)
    targets = arm.forward(configs)
    options = IKOptions(position_tolerance_mm=0.1, rotation_tolerance_deg=0.1)
    solved = np.vstack([solve_ik_restarts(arm, t, READY, READY, options, 8, i).joints for i, t in enumerate(targets)])
    dp, dr = _residual(arm, solved, targets)
    assert dp.max() < 1.0 and dr.max() < 1.0
    assert np.all(solved >= arm.lower) and np.all(solved <= arm.upper)


def test_restarts_are_deterministic_and_rescue_a_bad_seed(arm):
    target = arm.forward(_random_joints(arm, 1, seed=7)[0])
    bad_seed = np.array([2.5, 1.5, -2.5, -0.2, 2.5, 3.5, -2.5])
    options = IKOptions(max_iterations=60)
    assert not solve_ik(arm, target, bad_seed, READY, options).converged[0]
    a = solve_ik_restarts(arm, target, bad_seed, READY, options, 8, rng_seed=3)
    b = solve_ik_restarts(arm, target, bad_seed, READY, options, 8, rng_seed=3)
    assert a.converged[0]
    np.testing.assert_array_equal(a.joints, b.joints)


def test_batched_solve_converges_from_nearby_seeds_like_single_rows(arm):
    configs = _random_joints(arm, 16, seed=3)
    seeds = configs + np.random.default_rng(4).uniform(-0.2, 0.2, configs.shape)
    targets = arm.forward(configs)
    batch = solve_ik(arm, targets, seeds, READY, IKOptions())
    assert batch.converged.mean() >= 0.9
    dp, dr = _residual(arm, batch.joints, targets)
    np.testing.assert_allclose(dp, batch.position_error_mm, atol=1e-6)
    np.testing.assert_allclose(dr, batch.rotation_error_deg, atol=1e-6)
    row = solve_ik(arm, targets[5], seeds[5], READY, IKOptions())
    np.testing.assert_allclose(row.joints[0], batch.joints[5], atol=1e-9)


def test_unreachable_target_stays_inside_limits(arm):
    target = np.eye(4)
    target[:3, 3] = [1.5, 0.0, 0.5]
    result = solve_ik(arm, target, READY, READY, IKOptions(max_iterations=100))
    assert not result.converged[0]
    assert result.position_error_mm[0] > 500.0
    assert np.all(result.joints >= arm.lower) and np.all(result.joints <= arm.upper)


def test_bounds_clip_the_solution_and_are_reported_as_hits(arm):
    wanted = READY + np.array([0.3, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    lower, upper = READY - 0.05, READY + 0.05
    result = solve_ik(arm, arm.forward(wanted), READY, READY, IKOptions(posture_gain=0.0), lower, upper)
    assert not result.converged[0]
    assert np.all(result.joints >= lower) and np.all(result.joints <= upper)
    assert result.limit_hits[0, 0] and result.joints[0, 0] == pytest.approx(upper[0])


def test_step_reports_manipulability_and_smallest_singular_value(arm):
    q = _random_joints(arm, 5, seed=5)
    j, pose = arm.jacobian(q)
    step = ik_step(arm, q, pose, READY, IKOptions(), arm.lower, arm.upper)
    product, smallest = manipulability(j)
    np.testing.assert_allclose(product, np.sqrt(np.linalg.det(j @ j.transpose(0, 2, 1))), rtol=1e-9)
    np.testing.assert_allclose(step.sigma.prod(axis=1), product, rtol=1e-12)
    np.testing.assert_allclose(smallest, np.linalg.svd(j, compute_uv=False)[:, -1], rtol=1e-9)
    assert np.abs(step.position_error_mm).max() < 1e-9 and np.abs(step.rotation_error_deg).max() < 1e-6


def test_posture_moves_only_in_the_null_space(arm):
    q = _random_joints(arm, 6, seed=6)
    jac, pose = arm.jacobian(q)
    step = ik_step(arm, q, pose, READY, IKOptions(posture_gain=0.5, max_step=10.0), arm.lower - 1.0, arm.upper + 1.0)
    dq = (step.joints - q)[:, :, None]
    assert (np.linalg.norm(dq, axis=1) > 1e-3).all()  # the posture does pull the joints ...
    assert np.linalg.norm(jac @ dq, axis=1).max() < 1e-9  # ... without moving the hand


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31), max_step=st.floats(1e-3, 0.5), offset=st.floats(0.01, 0.5))
def test_step_respects_velocity_and_position_limits(arm, seed, max_step, offset):
    q = _random_joints(arm, 4, seed=seed, margin=0.0)
    target = arm.forward(q + offset)
    lo, hi = arm.lower, arm.upper
    step = ik_step(arm, q, target, READY, IKOptions(max_step=max_step), lo, hi)
    assert (np.abs(step.joints - q) <= max_step + 1e-12).all()
    assert ((step.joints >= lo) & (step.joints <= hi)).all()
    at_bound = (step.joints == lo) | (step.joints == hi)
    assert (step.limit_hits <= at_bound).all()


@settings(max_examples=50, deadline=None)
@given(rotvec=st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3), angle=st.floats(0.0, np.pi))
def test_rotation_log_inverts_the_exponential(rotvec, angle):
    axis = np.asarray(rotvec)
    if np.linalg.norm(axis) < 1e-3:
        axis = np.array([1.0, 0.0, 0.0])
    vector = axis / np.linalg.norm(axis) * angle
    matrix = Rotation.from_rotvec(vector).as_matrix()[None]
    back = rotation_log(matrix)[0]
    np.testing.assert_allclose(Rotation.from_rotvec(back).as_matrix(), matrix[0], atol=1e-7)
    assert np.linalg.norm(back) == pytest.approx(angle, abs=1e-7)


def test_pose_error_is_zero_at_the_target_and_signed_towards_it(arm):
    pose = arm.forward(READY[None])
    moved = pose.copy()
    moved[:, :3, 3] += [0.01, -0.02, 0.03]
    assert np.abs(pose_error(pose, pose)).max() == 0.0
    np.testing.assert_allclose(pose_error(pose, moved)[0, :3], [0.01, -0.02, 0.03], atol=1e-15)
