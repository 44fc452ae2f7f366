"""The kinematics stage end to end: plans for typical grasps, limits, events, determinism."""

import numpy as np
import pybullet
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from ballpit.log.types import Pose
from ballpit.pipeline import robot
from ballpit.pipeline.kinematics.config import KinematicsConfig
from ballpit.pipeline.kinematics.planner import STATES
from ballpit.pipeline.kinematics.stage import plan_pour
from ballpit.pipeline.robot import ARM_JOINTS, FINGER_JOINTS, PandaArm, panda_urdf_path

PIT = np.array([0.0, 0.55, 0.0])
CONTAINER = np.array([0.5, 0.0, 0.05])
READY = np.array(robot.READY)
KEYFRAMES = ["initial", "pregrasp", "grasp", "lift", "pit", "pour", "level", "return", "home"]
# A coarser trajectory for the tests that only need some plan: a third of the tracking work.
QUICK = KinematicsConfig(trajectory_rate_hz=20.0)


HAND_OFFSET = np.array(KinematicsConfig().hand_offset)


def _grasp_for_hand(hand: Pose) -> Pose:
    """The grasp (end-effector) frame that puts panda_hand at `hand`: hand @ T(-hand_offset)."""
    m = hand.matrix()
    m[:3, 3] -= m[:3, :3] @ HAND_OFFSET
    return Pose.from_matrix(m)


def _hand_of(grasp: Pose) -> np.ndarray:
    m = grasp.matrix()
    m[:3, 3] += m[:3, :3] @ HAND_OFFSET
    return m


def _down_grasp() -> Pose:
    """Hand at (0.5, 0.1, 0.1) pointing down (approach = world -z), fingers closing along y."""
    return _grasp_for_hand(Pose([0.5, 0.1, 0.1], Rotation.from_euler("x", 180, degrees=True).as_quat()))


def _side_grasp() -> Pose:
    """Approaching a handle on the -y side of the container horizontally, along world +y: the
    hand 10 cm short of the handle at (0.5, -0.07, 0.08)."""
    rot = Rotation.from_euler("z", 90, degrees=True) * Rotation.from_euler("y", 90, degrees=True)
    return _grasp_for_hand(Pose([0.5, -0.17, 0.08], rot.as_quat()))


def _handle_grasp(yaw: float, radius: float = 0.07, height: float = 0.1) -> Pose:
    """From above, on the top of a handle at bearing `yaw` around the container (grasp point
    `height` above the floor, the hand 10 cm above it)."""
    out = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    z = np.array([0.0, 0.0, -1.0])
    rot = np.column_stack([np.cross(out, z), out, z])
    position = np.array([*(CONTAINER[:2] + radius * out[:2]), height + 0.1])
    return _grasp_for_hand(Pose(position, Rotation.from_matrix(rot).as_quat()))


@pytest.fixture(scope="module")
def arm() -> PandaArm:
    return PandaArm.load()


@pytest.fixture(scope="module", params=["down", "side"])
def typical(request, arm):
    grasp = _down_grasp() if request.param == "down" else _side_grasp()
    config = KinematicsConfig()
    return grasp, config, plan_pour(grasp, READY, PIT, config, container_position=CONTAINER, arm=arm)


def test_typical_grasps_reach_every_keyframe(typical):
    _, _, plan = typical
    assert plan.ok, [e.message for e in plan.events]
    assert [k.name for k in plan.keyframes] == KEYFRAMES
    for keyframe in plan.keyframes:
        assert keyframe.converged and keyframe.position_error_mm < 1.0 and keyframe.rotation_error_deg < 1.0


def test_keyframes_are_where_the_joints_put_the_hand(typical, arm):
    grasp, config, plan = typical
    np.testing.assert_allclose(plan.keyframe("grasp").hand_pose.matrix(), _hand_of(grasp), atol=1e-9)
    for keyframe in plan.keyframes:
        reached = arm.forward(keyframe.joints)
        assert np.linalg.norm(reached[:3, 3] - keyframe.hand_pose.position) < 1e-3
        k = round(keyframe.stamp * config.trajectory_rate_hz)
        np.testing.assert_array_equal(plan.arm_positions[k], keyframe.joints)


def test_trajectory_respects_joint_position_and_velocity_limits(typical, arm):
    _, config, plan = typical
    q = plan.arm_positions
    assert np.all(q >= arm.lower + config.joint_limit_margin - 1e-9)
    assert np.all(q <= arm.upper - config.joint_limit_margin + 1e-9)
    speed = np.abs(np.diff(q, axis=0)) * config.trajectory_rate_hz
    assert np.all(speed <= np.minimum(arm.max_velocity, config.max_joint_velocity) + 1e-9)


def test_time_grid_states_and_transitions_agree(typical):
    _, config, plan = typical
    times = plan.trajectory.times
    np.testing.assert_allclose(np.diff(times), 1.0 / config.trajectory_rate_hz)
    assert list(dict.fromkeys(plan.states)) == list(STATES)
    assert [t.state for t in plan.transitions] == list(STATES)
    for transition in plan.transitions[1:]:
        k = round(transition.stamp * config.trajectory_rate_hz)
        assert plan.states[k] == transition.previous and plan.states[k + 1] == transition.state
        assert transition.reason
    assert plan.trajectory.names == [*ARM_JOINTS, *FINGER_JOINTS]
    assert plan.trajectory.kind == "planned" and plan.trajectory.velocities.shape == plan.trajectory.positions.shape


def test_approach_and_lift_are_straight_lines(typical, arm):
    _, _, plan = typical
    for state, start, end in (("grasp", "pregrasp", "grasp"), ("lift", "grasp", "lift")):
        a, b = plan.keyframe(start).hand_pose, plan.keyframe(end).hand_pose
        rows = [i for i, s in enumerate(plan.states) if s == state]
        hands = arm.forward(plan.arm_positions[rows])
        direction = (b.position - a.position) / np.linalg.norm(b.position - a.position)
        offsets = hands[:, :3, 3] - a.position
        off_line = offsets - np.outer(offsets @ direction, direction)
        assert np.linalg.norm(off_line, axis=1).max() < 1e-3
        tilt = Rotation.from_matrix(hands[:, :3, :3] @ a.matrix()[:3, :3].T).magnitude()
        assert np.rad2deg(tilt).max() < 1.0


def test_pour_turns_the_held_container_over_the_pit(typical, arm):
    grasp, config, plan = typical
    grasp_hand = arm.forward(plan.keyframe("grasp").joints)
    poured = arm.forward(plan.keyframe("pour").joints)
    carry = poured @ np.linalg.inv(grasp_hand)
    np.testing.assert_allclose(carry[:3, :3] @ CONTAINER + carry[:3, 3], plan.pour_pivot, atol=2e-3)
    above = PIT + np.array([0.0, 0.0, config.pour_height])
    assert plan.pour_pivot[2] == pytest.approx(above[2])
    # Set back by the lead, moved by the exit aim along the axis. The side grasp's point lies 3 cm
    # above the container point and 7 cm off it, so the container hangs and takes its own lead;
    # the down grasp's lies below it.
    side = np.allclose(grasp.position, _side_grasp().position)
    lead = 0.04 if side else 0.08
    assert (config.hanging_pour_lead, config.pour_lead) == (0.04, 0.08)
    assert np.linalg.norm(plan.pour_pivot[:2] - plan.aim[:2] - above[:2]) == pytest.approx(lead)
    up = carry[:3, :3] @ np.array([0.0, 0.0, 1.0])
    tilt = config.hanging_pour_angle_deg if side else config.pour_angle_deg  # the hanging one's own tilt
    assert (config.hanging_pour_angle_deg, config.pour_angle_deg) == (140.0, 120.0)
    assert up[2] == pytest.approx(np.cos(np.deg2rad(tilt)), abs=0.02)  # opening down


def test_container_stays_upright_on_the_way_to_the_pit(typical, arm):
    # The pit keyframe is seeded with the lift joints turned about the base, so the joint-space
    # move is nearly a pure base rotation and does not spill the balls early.
    _, _, plan = typical
    rows = [i for i, s in enumerate(plan.states) if s in ("lift", "move_to_pit")]
    grasped = arm.forward(plan.keyframe("grasp").joints)[:3, :3]
    carry = arm.forward(plan.arm_positions[rows])[:, :3, :3] @ grasped.T
    assert np.rad2deg(np.arccos(np.clip(carry[:, 2, 2], -1.0, 1.0))).max() < 2.0


def test_gripper_opens_for_the_approach_and_stays_closed_from_close_on(typical):
    _, config, plan = typical
    states = np.array(plan.states)
    before = np.isin(states, ["settle", "pregrasp", "grasp"])
    assert np.all(plan.gripper_width[before] == config.gripper_open_width)
    after_close = np.flatnonzero(states == "close")[-1]
    assert np.all(plan.gripper_width[after_close:] == config.gripper_closed_width)
    np.testing.assert_allclose(plan.trajectory.positions[:, 7:], np.column_stack([plan.gripper_width] * 2) / 2)


def test_sample_interpolates_between_grid_points(typical):
    _, config, plan = typical
    dt = 1.0 / config.trajectory_rate_hz
    k = len(plan.states) // 2
    at = plan.sample(plan.trajectory.times[k])
    np.testing.assert_array_equal(at.positions, plan.trajectory.positions[k])
    np.testing.assert_array_equal(at.velocities, plan.trajectory.velocities[k])
    assert at.state == plan.states[k]
    mid = plan.sample(plan.trajectory.times[k] + dt / 2)
    np.testing.assert_allclose(mid.positions, plan.trajectory.positions[k : k + 2].mean(axis=0))
    assert mid.state == plan.states[k + 1]
    np.testing.assert_array_equal(plan.sample(-1.0).positions, plan.trajectory.positions[0])
    after = plan.sample(plan.duration + 5.0)
    np.testing.assert_array_equal(after.positions, plan.trajectory.positions[-1])
    assert not after.velocities.any() and after.state == "home"


def test_samples_at_sim_rate_are_the_one_at_a_time_interpolation_bit_for_bit(typical):
    """What the execution loop commands (one `samples` call for every step) is, row by row, the
    single-sample interpolation `weights @ pair` that the loop computed step by step before."""
    _, _, plan = typical
    times, positions, velocities = plan.trajectory.times, plan.trajectory.positions, plan.trajectory.velocities
    t = np.concatenate([[-1.0, times[0]], 0.3 + np.arange(9000) / 240.0, [times[-1], times[-1] + 1.0]])
    batch = plan.samples(t)
    for i, ti in enumerate(t):
        if ti <= times[0] or ti >= times[-1]:
            k = 0 if ti <= times[0] else len(times) - 1
            expected_p, expected_v, state = positions[k], np.zeros(9), plan.states[k]
        else:
            k = int(np.searchsorted(times, ti, side="right"))
            w = float((ti - times[k - 1]) / (times[k] - times[k - 1]))
            weights = np.array([1.0 - w, w])
            expected_p, expected_v = weights @ positions[k - 1 : k + 1], weights @ velocities[k - 1 : k + 1]
            state = plan.states[k if w > 0.0 else k - 1]
        assert batch.positions[i].tobytes() == expected_p.tobytes(), ti
        assert batch.velocities[i].tobytes() == expected_v.tobytes(), ti
        assert batch.states[i] == state


def test_unreachable_grasp_is_an_event_not_a_crash(arm):
    config = QUICK.model_copy(update={"ik_restarts": 2, "try_turned_grasp": False, "try_reversed_pour": False})
    far = Pose([1.6, 0.0, 0.3], _down_grasp().quaternion)
    plan = plan_pour(far, READY, PIT, config, arm=arm)
    assert not plan.ok
    failed = [e for e in plan.events if e.kind == "ik_not_converged" and e.severity == "error"]
    assert failed and "pregrasp" in failed[0].message
    assert dict(failed[0].values)["position_error_mm"] > 100.0
    assert not plan.keyframe("pregrasp").converged
    assert np.all(np.isfinite(plan.trajectory.positions)) and plan.states[-1] == "home"


def test_plans_are_deterministic(arm):
    a = plan_pour(_down_grasp(), READY, PIT, QUICK, container_position=CONTAINER, arm=arm)
    b = plan_pour(_down_grasp(), READY, PIT, QUICK, container_position=CONTAINER, arm=arm)
    np.testing.assert_array_equal(a.trajectory.positions, b.trajectory.positions)
    np.testing.assert_array_equal(a.manipulability, b.manipulability)
    assert a.events == b.events and a.transitions == b.transitions and a.states == b.states


def test_low_manipulability_and_joint_limits_become_warnings(arm):
    config = QUICK.model_copy(update={"manipulability_threshold": 1.0})
    start = READY.copy()
    start[6] = arm.upper[6] - config.joint_limit_margin
    plan = plan_pour(_down_grasp(), start, PIT, config, container_position=CONTAINER, arm=arm)
    kinds = {e.kind: e for e in plan.events}
    assert kinds["singularity"].severity == "warning" and kinds["singularity"].stamp == 0.0
    assert "panda_joint7 at its upper limit" in kinds["joint_limit"].message
    assert "during initial" in kinds["joint_limit"].message
    assert plan.ok


@settings(max_examples=4, deadline=None)
@given(yaw=st.floats(-np.pi, np.pi))
def test_handle_grasps_all_around_the_container_plan_without_errors(arm, yaw):
    plan = plan_pour(_handle_grasp(yaw), READY, PIT, QUICK, container_position=CONTAINER, arm=arm)
    assert plan.ok, [e.message for e in plan.events]


def test_any_initial_joints_reach_the_same_pregrasp(arm):
    # The first reach is solved from the home joints, so where the arm starts does not matter.
    start = np.array([2.0, 1.0, -2.0, -0.5, 2.0, 3.0, -2.0])
    plan = plan_pour(_down_grasp(), start, PIT, QUICK, container_position=CONTAINER, arm=arm)
    reference = plan_pour(_down_grasp(), READY, PIT, QUICK, container_position=CONTAINER, arm=arm)
    assert plan.ok
    np.testing.assert_array_equal(plan.keyframe("pregrasp").joints, reference.keyframe("pregrasp").joints)


def test_inputs_are_validated(arm):
    with pytest.raises(ValueError, match="7 finite"):
        plan_pour(_down_grasp(), READY[:6], PIT, QUICK, arm=arm)
    with pytest.raises(ValueError, match="outside"):
        plan_pour(_down_grasp(), READY + np.array([0, 0, 0, 3.0, 0, 0, 0]), PIT, QUICK, arm=arm)
    with pytest.raises(ValueError, match="world frame"):
        plan_pour(Pose([0.5, 0, 0.1], [0, 0, 0, 1], "camera"), READY, PIT, QUICK, arm=arm)


def _execute_in_pybullet(plan, steps_per_sample: int) -> np.ndarray:
    """Run the plan on a bare Panda with POSITION_CONTROL (URDF forces, feed-forward velocities,
    default gains) and return the measured arm joints at every plan sample."""
    client = pybullet.connect(pybullet.DIRECT)
    try:
        hz = steps_per_sample / (plan.trajectory.times[1] - plan.trajectory.times[0])
        pybullet.setTimeStep(1.0 / hz, physicsClientId=client)
        robot = pybullet.loadURDF(str(panda_urdf_path()), useFixedBase=True, physicsClientId=client)
        count = pybullet.getNumJoints(robot, physicsClientId=client)
        info = [pybullet.getJointInfo(robot, j, physicsClientId=client) for j in range(count)]
        index = {i[1].decode(): i[0] for i in info}
        joints = [index[n] for n in plan.trajectory.names]
        forces = [info[j][10] for j in joints]
        for j, q in zip(joints, plan.trajectory.positions[0], strict=True):
            pybullet.resetJointState(robot, j, q, physicsClientId=client)
        measured = []
        for step in range(steps_per_sample * (len(plan.states) - 1) + 1):
            if step % steps_per_sample == 0:
                measured.append([pybullet.getJointState(robot, j, physicsClientId=client)[0] for j in joints[:7]])
            # Command the next step's reference, so the step ends where the plan says.
            command = plan.sample((step + 1) / hz)
            pybullet.setJointMotorControlArray(
                robot, joints, pybullet.POSITION_CONTROL, targetPositions=command.positions.tolist(),
                targetVelocities=command.velocities.tolist(), forces=forces, physicsClientId=client,
            )
            pybullet.stepSimulation(physicsClientId=client)
        return np.asarray(measured)
    finally:
        pybullet.disconnect(client)


@pytest.mark.slow
def test_plan_tracks_in_pybullet_position_control(arm):
    config = KinematicsConfig()
    plan = plan_pour(_down_grasp(), READY, PIT, config, container_position=CONTAINER, arm=arm)
    measured = _execute_in_pybullet(plan, steps_per_sample=round(240 / config.trajectory_rate_hz))
    assert np.abs(measured - plan.arm_positions).max() < 0.01
    hands, planned = arm.forward(measured), arm.forward(plan.arm_positions)
    assert np.linalg.norm(hands[:, :3, 3] - planned[:, :3, 3], axis=1).max() < 5e-3


def _top_hand(position, yaw_deg: float) -> Pose:
    """panda_hand pointing straight down at `position`, turned by `yaw_deg` about the vertical."""
    return Pose(position, Rotation.from_euler("zx", [yaw_deg, 180.0], degrees=True).as_quat())


def test_a_grasp_the_wrist_cannot_reach_from_home_is_turned_first(arm):
    # Turned 135 deg, the hand needs joint 7 past its limit from the home posture: IK only finds a
    # far, twisted posture, and the joint-space move there sweeps the hand below the pre-grasp.
    # The grasp point lies 10 cm beside the container point, above it: a container that does not
    # hang is meant (hanging_radius 0: none does), so that no grip turn is planned.
    grasp = _grasp_for_hand(_top_hand([0.5, 0.1, 0.2], 135.0))
    config = QUICK.model_copy(update={"hanging_radius": 0.0})
    plan = plan_pour(grasp, READY, PIT, config, container_position=CONTAINER, arm=arm)
    assert plan.ok and plan.events[0].kind == "pour_variant" and "turned" in plan.events[0].message
    rows = [i for i, s in enumerate(plan.states) if s == "pregrasp"]
    hands = arm.forward(plan.arm_positions[rows])
    end = plan.keyframe("pregrasp").hand_pose.matrix()
    assert ((hands[:, :3, 3] - end[:3, 3]) @ end[:3, 2]).max() < 0.01  # never past the pre-grasp pose
    plain = plan_pour(grasp, READY, PIT, config.model_copy(update={"try_turned_grasp": False}),
                         container_position=CONTAINER, arm=arm)
    assert abs(plain.keyframe("pregrasp").joints - READY).max() > abs(plan.keyframe("pregrasp").joints - READY).max()


# At these yaws (a half turn apart: the same grip) the plan as given is kept although its transport
# swings joints 2-5 (0.6-0.7 rad) and tilts the container up to 8 deg on the way, where the variant
# plans beside them (165, 171) keep it within 0.5: a defect of the variant choice (the first that
# plans without errors is taken), found by this test in session 34 (it had passed by the luck of
# its 4 random yaws) and pinned by the xfail below; fixing it changes plans, so it needs its own
# measured change. Left out of the property so that CI does not pass or fail by the draw.
# `kinematics.max_transport_tilt_deg` carries them level when set below 8 deg
# (`test_with_a_tilt_limit_the_tilted_transports_are_carried_level_and_the_log_says_so`); its
# measured setting is for the tilts that spill and drop baskets (tens of degrees), not these.
TILTED_TRANSPORT = ((-15.0, -10.5), (165.0, 169.5))


@settings(max_examples=4, deadline=None)
@given(yaw=st.floats(-180.0, 180.0).filter(lambda y: not any(lo <= y <= hi for lo, hi in TILTED_TRANSPORT)))
def test_a_hanging_container_is_poured_near_the_closing_direction(arm, yaw):
    _poured_near_the_closing_direction_and_carried_upright(arm, yaw)


@pytest.mark.xfail(strict=True, reason="the plan as given is kept though its transport tilts the container 8 deg (TILTED_TRANSPORT)")
@pytest.mark.parametrize("yaw", [-12.0, 168.0])
def test_a_hanging_container_at_a_tilted_transports_yaw_is_carried_upright(arm, yaw):
    _poured_near_the_closing_direction_and_carried_upright(arm, yaw)


def _poured_near_the_closing_direction_and_carried_upright(arm, yaw):
    # A basket held by the top of its arch: the grasp point 12 cm above the container point.
    grasp = _grasp_for_hand(_top_hand(CONTAINER + [0.0, 0.0, 0.22], yaw))
    plan = plan_pour(grasp, READY, PIT, QUICK, container_position=CONTAINER, arm=arm)
    assert plan.ok, [e.message for e in plan.events]
    pit = arm.forward(plan.keyframe("pit").joints)
    angle = np.deg2rad(QUICK.hanging_grip_deg)
    assert abs(pit[:3, 1] @ plan.pour_axis) == pytest.approx(np.cos(angle), abs=1e-3)  # fingers close near the axis
    rows = [i for i, s in enumerate(plan.states) if s in ("lift", "move_to_pit")]
    grasped = arm.forward(plan.keyframe("grasp").joints)[:3, :3]
    carry = arm.forward(plan.arm_positions[rows])[:, :3, :3] @ grasped.T
    assert np.rad2deg(np.arccos(np.clip(carry[:, 2, 2], -1.0, 1.0))).max() < 2.0  # upright on the way
    # the wrist had room for the turn: the move to the pit is short, no restart far away
    start, end = plan.keyframe("lift").joints, plan.keyframe("pit").joints
    assert np.abs(end - start)[1:6].max() < 1.0


def test_a_hanging_basket_with_a_long_lip_is_aimed_and_the_log_says_how_far(arm):
    """A 30 cm box basket held by the top of its arch: the plan moves the pivot along the pour axis
    (an `exit_aim` info event with the shift) and the arm still reaches every keyframe; with
    `exit_aim=off` the same plan as without a rim."""
    grasp = _grasp_for_hand(_top_hand(CONTAINER + [0.0, 0.0, 0.22], 30.0))
    u = np.linspace(-1.0, 1.0, 31)
    half_x, half_y = 0.15, 0.1  # the closing direction (hand y) along the box's long side
    turn = Rotation.from_euler("z", 120.0, degrees=True).as_matrix()[:2, :2]
    xy = np.vstack([np.column_stack([u * half_x, np.full_like(u, s * half_y)]) for s in (-1, 1)]
                   + [np.column_stack([np.full_like(u, s * half_x), u * half_y]) for s in (-1, 1)]) @ turn.T
    rim = np.column_stack([xy + CONTAINER[:2], np.full(len(xy), CONTAINER[2] + 0.05)])
    plan = plan_pour(grasp, READY, PIT, QUICK, container_position=CONTAINER, rim=rim, arm=arm)
    assert plan.ok, [e.message for e in plan.events]
    aims = [e for e in plan.events if e.kind == "exit_aim"]
    assert len(aims) == 1 and aims[0].severity == "info"
    assert dict(aims[0].values)["shift_m"] == pytest.approx(np.linalg.norm(plan.aim)) and np.linalg.norm(plan.aim) > 0.01
    off = QUICK.model_copy(update={"exit_aim": "off"})
    unaimed = plan_pour(grasp, READY, PIT, off, container_position=CONTAINER, rim=rim, arm=arm)
    plain = plan_pour(grasp, READY, PIT, off, container_position=CONTAINER, arm=arm)
    assert not any(e.kind == "exit_aim" for e in unaimed.events)
    np.testing.assert_array_equal(unaimed.trajectory.positions, plain.trajectory.positions)


def test_variants_dropped_at_their_first_unreached_keyframe_give_the_same_plan(arm, monkeypatch):
    """`plan_pour` drops a variant at the first keyframe its IK does not reach (the plan's only
    errors) instead of planning it to the end: the plan it returns is the one planning every
    variant in full gives, bit for bit, when a later variant succeeds (the turned grasp, the
    reversed axis), when the first does, and when none does (then each is planned in full and
    the fewest errors win)."""
    from ballpit.pipeline.kinematics import stage

    cases = {"turned": _handle_grasp(np.deg2rad(-120.0)), "reversed": _handle_grasp(np.deg2rad(-75.0)),
             "as given": _down_grasp(), "out of reach": _grasp_for_hand(_top_hand([1.2, 0.0, 0.2], 0.0))}
    dropped: dict[str, list[bool]] = {}
    real = stage._assemble

    def assemble(name):
        def counted(ctx, q0, rescript=None, until_error=False):
            plan = real(ctx, q0, rescript, until_error)
            dropped.setdefault(name, []).append(plan is None)
            return plan
        return counted

    fast = {}
    config = QUICK.model_copy(update={"min_arm_height": None})  # a raised pour is one more plan: not this test's
    for name, grasp in cases.items():
        monkeypatch.setattr(stage, "_assemble", assemble(name))
        fast[name] = plan_pour(grasp, READY, PIT, config, container_position=CONTAINER, arm=arm)
    monkeypatch.setattr(stage, "_assemble", lambda ctx, q0, rescript=None, until_error=False: real(ctx, q0, rescript))
    full = {name: plan_pour(g, READY, PIT, config, container_position=CONTAINER, arm=arm) for name, g in cases.items()}
    for name in cases:
        a, b = fast[name], full[name]
        assert np.array_equal(a.trajectory.positions, b.trajectory.positions) and a.states == b.states, name
        assert [(e.kind, e.message, e.stamp) for e in a.events] == [(e.kind, e.message, e.stamp) for e in b.events], name
        assert [(k.name, k.converged) for k in a.keyframes] == [(k.name, k.converged) for k in b.keyframes], name
    assert fast["as given"].ok and dropped["as given"] == [False]
    assert fast["turned"].ok and "grasp turned" in fast["turned"].events[0].message and dropped["turned"] == [True, False]
    assert fast["reversed"].ok and "axis reversed" in fast["reversed"].events[0].message
    assert dropped["reversed"][0] and dropped["reversed"][-1] is False
    # out of reach: every variant dropped early, then every one planned in full
    n = len(dropped["out of reach"]) // 2
    assert not fast["out of reach"].ok and n >= 2 and dropped["out of reach"] == [True] * n + [False] * n


def test_a_basket_whose_arch_lies_across_the_pads_is_planned_turned_and_the_log_says_by_how_much(arm):
    """A 30 cm box basket seen as a cloud, held by the top of an arch that crosses the pads at
    25 deg: with `pinch_turn=hanging`, `plan_episode` plans its pour for the basket turned -25
    deg about the approach axis (a "pinch_turn" info event with the turn); with `pinch_turn=off`
    (the default), the rigid plan, bit for bit the one `plan_pour` makes from the cloud's pour
    point and rim, and no such event."""
    from ballpit.log.types import PointCloud
    from ballpit.pipeline.kinematics.pour_point import pour_point, rim_points
    from ballpit.pipeline.kinematics.stage import plan_episode

    hand = _top_hand(CONTAINER + [0.0, 0.0, 0.22], 30.0)
    grasp_point = hand.matrix()[:3, :3] @ -HAND_OFFSET + hand.matrix()[:3, 3]
    rng = np.random.default_rng(3)
    u = rng.uniform(-1.0, 1.0, 3000)
    half_x, half_y, height = 0.15, 0.1, 0.08
    walls = np.vstack([np.column_stack([u * half_x, np.full_like(u, s * half_y)]) for s in (-1, 1)]
                      + [np.column_stack([np.full_like(u, s * half_x), u * half_y]) for s in (-1, 1)])
    z = rng.uniform(0.0, height, len(walls))
    box = np.column_stack([walls + CONTAINER[:2], CONTAINER[2] - height + z])
    # the arch: a bar through the grasp point, 25 deg from the hand's x (the pads' axis)
    pads = hand.matrix()[:3, :3]
    a = np.deg2rad(25.0)
    along = pads @ np.array([np.cos(a), np.sin(a), 0.0])
    t_ = rng.uniform(-0.1, 0.1, 1500)
    around = rng.uniform(0.0, 2 * np.pi, 1500)
    side, up = pads @ np.array([-np.sin(a), np.cos(a), 0.0]), pads[:, 2]
    arch = grasp_point + t_[:, None] * along + 0.006 * (np.cos(around)[:, None] * side + np.sin(around)[:, None] * up)
    cloud = PointCloud(np.vstack([box, arch]).astype(np.float32))
    grasp = _grasp_for_hand(hand)

    plan = plan_episode(grasp, cloud, READY, PIT, QUICK.model_copy(update={"pinch_turn": "hanging"}), arm=arm)
    turns = [e for e in plan.events if e.kind == "pinch_turn"]
    assert plan.pinched and len(turns) == 1 and turns[0].severity == "info"
    assert dict(turns[0].values)["turn_deg"] == pytest.approx(-25.0, abs=2.0)
    off = QUICK.model_copy(update={"pinch_turn": "off"})
    rigid = plan_episode(grasp, cloud, READY, PIT, off, arm=arm)
    assert not any(e.kind == "pinch_turn" for e in rigid.events)
    direct = plan_pour(grasp, READY, PIT, off, container_position=pour_point(cloud), rim=rim_points(cloud), arm=arm)
    np.testing.assert_array_equal(rigid.trajectory.positions, direct.trajectory.positions)
    assert not np.allclose(rigid.keyframe("pit").hand_pose.position, plan.keyframe("pit").hand_pose.position, atol=0.01)


def test_arm_lowest_reads_the_joints_from_joint_3_to_the_hand_as_the_urdf_places_them(arm):
    """`arm_lowest` against the URDF model's own link frames (`RobotModel.link_poses`, another
    path through the kinematics): the lowest of the joint-3-to-hand line and the hand's ends."""
    from ballpit.pipeline.kinematics.stage import arm_lowest

    config = KinematicsConfig(arm_radius=0.05, hand_radius=0.02)
    rng = np.random.default_rng(0)
    q = rng.uniform(arm.lower, arm.upper, size=(64, 7))
    poses = robot.panda_model().link_poses(list(ARM_JOINTS), q)
    line = np.stack([poses[name][:, :3, 3] for name in
                     ("panda_link3", "panda_link4", "panda_link5", "panda_link6", "panda_link7", "panda_hand")], 1)
    s = np.linspace(0.0, 1.0, 101)[None, None, :, None]
    along = line[:, :-1, None] * (1.0 - s) + line[:, 1:, None] * s  # (B, 5, 101, 3)
    hand = poses["panda_hand"]
    ends = np.stack([hand[:, :3, 3] + k * 0.1 * hand[:, :3, 1] for k in (1.0, -1.0)], 1)
    expected = np.minimum(along[..., 2].min(axis=(1, 2)) - 0.05, ends[..., 2].min(axis=1) - 0.02)
    np.testing.assert_allclose(arm_lowest(arm, q, config), expected, atol=1e-9)


def test_a_pour_that_takes_the_arm_down_is_raised_until_it_clears(arm):
    """A basket held 30 cm above its opening's centre, by the top of its arch: tipped about that
    point the hand swings down beside it. With `min_arm_height` above the arm's lowest point in
    the pour, the plan is raised by the shortfall (a `pour_raised` event saying so) and its arm
    stays at that height, within a few mm (the raised plan's IK differs); with it below the lowest
    point, the plan is the one planned without it, bit for bit."""
    from ballpit.pipeline.kinematics.stage import _pour_lowest

    grasp = _grasp_for_hand(_top_hand(CONTAINER + [0.0, 0.0, 0.4], 30.0))
    off = QUICK.model_copy(update={"min_arm_height": None})
    plain = plan_pour(grasp, READY, PIT, off, container_position=CONTAINER, arm=arm)
    assert plain.ok, [e.message for e in plain.events]
    low = _pour_lowest(arm, plain, off)
    assert low < 0.15, "the test needs a pour that takes the arm low"
    target = low + 0.05
    raised = plan_pour(grasp, READY, PIT, off.model_copy(update={"min_arm_height": target}),
                       container_position=CONTAINER, arm=arm)
    assert raised.ok
    events = [e for e in raised.events if e.kind == "pour_raised"]
    assert len(events) == 1 and events[0].severity == "info"
    values = dict(events[0].values)
    assert values["raise_m"] == pytest.approx(0.05) and values["lowest_m"] == pytest.approx(low)
    assert _pour_lowest(arm, raised, off) == pytest.approx(values["lowest_after_m"])
    assert _pour_lowest(arm, raised, off) > target - 0.01
    up = raised.keyframe("pour").hand_pose.position[2] - plain.keyframe("pour").hand_pose.position[2]
    assert up == pytest.approx(0.05, abs=1e-3)
    same = plan_pour(grasp, READY, PIT, off.model_copy(update={"min_arm_height": low - 0.01}),
                     container_position=CONTAINER, arm=arm)
    np.testing.assert_array_equal(same.trajectory.positions, plain.trajectory.positions)
    assert [e.kind for e in same.events] == [e.kind for e in plain.events]
    # Raised by at most `max_pour_raise`.
    capped = plan_pour(grasp, READY, PIT, off.model_copy(update={"min_arm_height": target, "max_pour_raise": 0.02}),
                       container_position=CONTAINER, arm=arm)
    assert dict(next(e for e in capped.events if e.kind == "pour_raised").values)["raise_m"] == pytest.approx(0.02)


# -- the move to the pit kept level (`max_transport_tilt_deg`, session 35) ------------------------

# The lift and pit joints of two recorded real-size basket transports (eval 2088, episodes 63 and
# 18): the first's joint line tilts the hand 79 deg on the way, with the arm turning joint 1 and
# trading joints 2-3 across (each about 3 rad); the second's 167 deg, the arm turned over through
# its wrist (joint 5 turning 3.2 rad).
TURNING = (np.array([1.263, -1.574, -1.494, -2.363, -0.113, 2.295, -0.331]),
           np.array([-0.11, 1.085, 1.45, -1.953, 0.309, 1.493, -0.769]))
TURNED_OVER = (np.array([0.796, -0.857, -1.023, -2.791, 2.893, 2.528, 0.934]),
               np.array([0.182, -1.354, 1.602, -2.128, -0.3, 2.157, 0.053]))


def _tilts(arm, start, joints) -> np.ndarray:
    up = arm.forward(np.vstack([start[None], joints]))[:, 2, :3]  # world z in the hand's axes
    return np.degrees(np.arccos(np.clip(up @ up[0], -1.0, 1.0)))


def test_a_level_path_keeps_the_hand_level_and_where_the_joint_line_puts_it(arm):
    from ballpit.pipeline.kinematics.stage import level_path

    start, goal = TURNING
    line = start + np.linspace(0.0, 1.0, 81)[:, None] * (goal - start)
    assert _tilts(arm, start, line).max() > 70.0  # the joint move this replaces
    lower, upper = arm.lower + 0.02, arm.upper - 0.02
    path = level_path(arm, start, goal, 80, lower, upper, 0.2, 1.0, 1.0)
    assert path is not None and path.shape == (81, 7)
    assert np.array_equal(path[0], start) and np.abs(path[-1] - goal).max() < 1e-3
    assert _tilts(arm, start, path).max() < 1.5  # level (the goal's own tilt is 0 here: a turn about z)
    places = arm.forward(path)[:, :3, 3] - arm.forward(line)[:, :3, 3]
    assert np.linalg.norm(places, axis=1).max() < 1e-3  # the hand goes where the joint move takes it
    assert np.abs(np.diff(path, axis=0)).max() <= 0.2 and (path >= lower).all() and (path <= upper).all()


def test_no_level_path_is_made_up_where_the_arm_turns_over(arm):
    from ballpit.pipeline.kinematics.stage import level_path

    start, goal = TURNED_OVER
    assert level_path(arm, start, goal, 80, arm.lower + 0.02, arm.upper - 0.02, 0.2, 1.0, 1.0) is None


@pytest.mark.parametrize("yaw", [-12.0, 168.0])
def test_with_a_tilt_limit_the_tilted_transports_are_carried_level_and_the_log_says_so(arm, yaw):
    """The yaws of `TILTED_TRANSPORT`: the joint move tilts the hand 8 deg on the way; with
    `max_transport_tilt_deg` 2 the plan carries it level, and a "transport_levelled" event says by
    how much it was planned otherwise. Everything else of the plan is the same."""
    grasp = _grasp_for_hand(_top_hand(CONTAINER + [0.0, 0.0, 0.22], yaw))
    plain = plan_pour(grasp, READY, PIT, QUICK, container_position=CONTAINER, arm=arm)
    level = plan_pour(grasp, READY, PIT, QUICK.model_copy(update={"max_transport_tilt_deg": 2.0}),
                      container_position=CONTAINER, arm=arm)
    assert plain.ok and level.ok
    moving = [i for i, s in enumerate(plain.states) if s == "move_to_pit"]
    start = plain.arm_positions[moving[0] - 1]
    assert _tilts(arm, start, plain.arm_positions[moving]).max() > 5.0
    moving_level = [i for i, s in enumerate(level.states) if s == "move_to_pit"]
    assert _tilts(arm, start, level.arm_positions[moving_level]).max() < 1.5
    [event] = [e for e in level.events if e.kind == "transport_levelled"]
    values = dict(event.values)
    assert values["joint_tilt_deg"] > 5.0 and values["tilt_deg"] < 1.5
    assert event.stamp == pytest.approx(level.trajectory.times[moving_level[0] - 1])
    assert not [e for e in plain.events if e.kind == "transport_levelled"]
    # the same keyframes: only the way between lift and pit differs
    for a, b in zip(plain.keyframes, level.keyframes, strict=True):
        assert a.name == b.name and np.abs(a.joints - b.joints).max() < 1e-9
    before = [i for i, s in enumerate(plain.states) if s not in ("move_to_pit",)][: moving[0]]
    assert np.array_equal(plain.arm_positions[before], level.arm_positions[before])


def test_a_transport_within_the_limit_is_the_same_plan(arm):
    grasp = _grasp_for_hand(_top_hand(CONTAINER + [0.0, 0.0, 0.22], 40.0))
    plain = plan_pour(grasp, READY, PIT, QUICK, container_position=CONTAINER, arm=arm)
    limited = plan_pour(grasp, READY, PIT, QUICK.model_copy(update={"max_transport_tilt_deg": 30.0}),
                        container_position=CONTAINER, arm=arm)
    assert np.array_equal(plain.trajectory.positions, limited.trajectory.positions)
    assert [e.kind for e in plain.events] == [e.kind for e in limited.events]
