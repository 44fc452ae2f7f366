"""The pour script: keyframe geometry, frames and offsets, segment order. Pure numpy, no IK."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from ballpit.config import build_config
from ballpit.pipeline.kinematics.config import KinematicsConfig
from ballpit.pipeline.kinematics.planner import (
    STATES,
    RigidMotion,
    build_pour_script,
    exit_point,
    pour_variants,
    rotation_about,
)

PIT = np.array([0.0, 0.55, 0.0])
CONTAINER = np.array([0.5, 0.0, 0.05])


def _grasp(position, rotvec) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    out[:3, 3] = position
    return out


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.rad2deg(Rotation.from_matrix(a[:3, :3] @ b[:3, :3].T).magnitude()))


grasps = st.builds(
    _grasp,
    st.tuples(st.floats(0.3, 0.7), st.floats(-0.3, 0.3), st.floats(0.02, 0.3)),
    st.tuples(st.floats(-3.0, 3.0), st.floats(-3.0, 3.0), st.floats(-3.0, 3.0)),
)
offsets = st.tuples(st.floats(-0.05, 0.05), st.floats(-0.05, 0.05), st.floats(-0.15, 0.0))


@settings(max_examples=40, deadline=None)
@given(grasp=grasps, offset=offsets)
def test_grasp_pose_is_the_hand_target_and_the_offset_locates_the_grasp_point(grasp, offset):
    config = KinematicsConfig(hand_offset=offset, pour_axis_frame="handle")
    script = build_pour_script(grasp, PIT, config)  # no container point: the grasp point stands in
    np.testing.assert_array_equal(script.hands["grasp"], grasp)
    grasp_point = grasp[:3, 3] - grasp[:3, :3] @ np.asarray(offset)
    carry = script.hands["pit"] @ np.linalg.inv(grasp)
    np.testing.assert_allclose(carry[:3, :3] @ grasp_point + carry[:3, 3], script.pivot, atol=1e-9)


def test_paper_offset_puts_the_grasp_point_ahead_of_the_hand_along_the_approach():
    grasp = _grasp([0.5, 0.1, 0.2], [np.pi, 0.0, 0.0])  # pointing down: approach is world -z
    script = build_pour_script(grasp, PIT, KinematicsConfig())
    carry = script.hands["pit"] @ np.linalg.inv(grasp)
    np.testing.assert_allclose(carry[:3, :3] @ [0.5, 0.1, 0.1] + carry[:3, 3], script.pivot, atol=1e-12)


@settings(max_examples=40, deadline=None)
@given(grasp=grasps, back_off=st.floats(0.0, 0.3), lift=st.floats(0.0, 0.4))
def test_pregrasp_backs_off_along_the_approach_and_lift_goes_straight_up(grasp, back_off, lift):
    config = KinematicsConfig(pregrasp_distance=back_off, lift_height=lift)
    hands = build_pour_script(grasp, PIT, config, CONTAINER).hands
    approach = grasp[:3, 2]
    np.testing.assert_allclose(hands["grasp"][:3, 3] - hands["pregrasp"][:3, 3], back_off * approach, atol=1e-12)
    np.testing.assert_allclose(hands["lift"][:3, 3] - hands["grasp"][:3, 3], [0.0, 0.0, lift], atol=1e-12)
    assert _angle_deg(hands["lift"], hands["grasp"]) < 1e-6 and _angle_deg(hands["pregrasp"], hands["grasp"]) < 1e-6


@settings(max_examples=40, deadline=None)
@given(
    grasp=grasps,
    pit=st.tuples(st.floats(-0.4, 0.4), st.floats(0.3, 0.7), st.floats(0.0, 0.1)),
    height=st.floats(0.1, 0.5),
    angle=st.floats(30.0, 180.0),
    frame=st.sampled_from(["world", "base", "handle"]),
)
def test_container_is_carried_over_the_pit_and_tipped_about_the_pivot(grasp, pit, height, angle, frame):
    config = KinematicsConfig(pour_height=height, pour_angle_deg=angle, pour_axis_frame=frame)
    script = build_pour_script(grasp, np.asarray(pit), config, CONTAINER)
    hands = script.hands
    above = np.asarray(pit) + np.array([0.0, 0.0, height])
    assert script.pivot[2] == pytest.approx(above[2], abs=1e-12)
    # set back from above the pit by pour_lead, against the way the opening tips
    tipped_up = (hands["pour"] @ np.linalg.inv(hands["pit"]))[:3, :3] @ np.array([0.0, 0.0, 1.0])
    back = above[:2] - script.pivot[:2]
    lead = config.hanging_pour_lead if script.hanging and config.hanging_pour_lead is not None else config.pour_lead
    if np.linalg.norm(tipped_up[:2]) > 1e-6:
        assert np.linalg.norm(back) == pytest.approx(lead, abs=1e-9)
        assert np.dot(back, tipped_up[:2]) > 0
    # The held container moves rigidly with the hand: its point ends at the pivot, still upright.
    carry = hands["pit"] @ np.linalg.inv(hands["grasp"])
    np.testing.assert_allclose(carry[:3, :3] @ CONTAINER + carry[:3, 3], script.pivot, atol=1e-9)
    assert carry[2, 2] == pytest.approx(1.0)
    # Pouring turns it by the pour angle about the pivot: the pivot stays, its up axis tips.
    tip = hands["pour"] @ np.linalg.inv(hands["pit"])
    np.testing.assert_allclose(tip[:3, :3] @ script.pivot + tip[:3, 3], script.pivot, atol=1e-9)
    tilt = config.hanging_pour_angle_deg if script.hanging else angle  # a hanging container's own tilt
    assert _angle_deg(hands["pour"], hands["pit"]) == pytest.approx(tilt, abs=1e-6)
    if frame != "world":
        assert abs(script.pour_axis[2]) < 1e-12  # both named frames keep the axis horizontal
    np.testing.assert_allclose(hands["level"], hands["pit"])


def test_without_lead_the_pivot_is_above_the_pit():
    grasp = _grasp([0.5, 0.1, 0.1], [np.pi, 0.0, 0.0])
    script = build_pour_script(grasp, PIT, KinematicsConfig(pour_lead=0.0), CONTAINER)
    np.testing.assert_allclose(script.pivot, np.asarray(PIT) + [0.0, 0.0, KinematicsConfig().pour_height], atol=1e-12)


def test_default_pour_tips_the_opening_below_horizontal_sideways_to_the_base():
    grasp = _grasp([0.5, 0.1, 0.1], [np.pi, 0.0, 0.0])
    script = build_pour_script(grasp, PIT, KinematicsConfig(), CONTAINER)
    tip = script.hands["pour"][:3, :3] @ script.hands["pit"][:3, :3].T
    up = tip @ np.array([0.0, 0.0, 1.0])
    assert up[2] == pytest.approx(np.cos(np.deg2rad(120.0)))
    np.testing.assert_allclose(script.pour_axis, [0.0, 1.0, 0.0], atol=1e-12)  # base -> pit is +y


def test_handle_frame_pours_about_the_line_from_the_pivot_to_the_grasp_point():
    grasp_point = CONTAINER + np.array([0.0, 0.07, 0.05])
    grasp = _grasp(grasp_point + np.array([0.0, 0.0, 0.1]), [np.pi, 0.0, 0.0])  # hand 10 cm above
    config = KinematicsConfig(pour_axis_frame="handle")
    script = build_pour_script(grasp, PIT, config, CONTAINER)
    handle = script.hands["pit"] @ np.linalg.inv(script.hands["grasp"])
    direction = handle[:3, :3] @ (grasp_point - CONTAINER)
    direction[2] = 0.0
    np.testing.assert_allclose(script.pour_axis, direction / np.linalg.norm(direction), atol=1e-9)


@settings(max_examples=25, deadline=None)
@given(grasp=grasps)
def test_segments_follow_the_state_machine_and_paths_end_on_their_keyframes(grasp):
    script = build_pour_script(grasp, PIT, KinematicsConfig(), CONTAINER)
    order = [s.state for s in script.segments]
    assert list(dict.fromkeys(order)) == list(STATES)
    previous = "initial"
    for seg in script.segments:
        if seg.motion == "cartesian":
            np.testing.assert_allclose(seg.path.at(1.0) @ script.hands[previous], script.hands[seg.goal], atol=1e-9)
            np.testing.assert_allclose(seg.path.at(0.0), np.eye(4), atol=1e-12)
        previous = seg.goal
    closed = [s.gripper_width for s in script.segments[order.index("close"):]]
    assert set(closed) == {0.0} and script.segments[order.index("grasp")].gripper_width == 0.08


def test_rigid_motion_reports_hand_travel():
    start = np.eye(4)
    start[:3, 3] = [0.1, 0.0, 0.0]
    arc = RigidMotion(np.zeros(3), np.array([0.0, 0.0, 2.0]), np.pi / 2, np.zeros(3))
    assert arc.hand_travel(start) == pytest.approx((0.1 * np.pi / 2, np.pi / 2))
    np.testing.assert_allclose((arc.at(1.0) @ start)[:3, 3], [0.0, 0.1, 0.0], atol=1e-12)
    assert RigidMotion.straight(np.array([0.0, 0.3, 0.4])).hand_travel(start) == pytest.approx((0.5, 0.0))


def test_variants_turn_the_grasp_about_its_approach_and_reverse_the_axis():
    grasp = _grasp([0.5, 0.1, 0.1], [np.pi, 0.0, 0.0])
    variants = pour_variants(grasp, KinematicsConfig())
    assert variants[0].label == "" and len(variants) == 4
    turned = variants[1].grasp
    np.testing.assert_allclose(turned[:3, 2], grasp[:3, 2], atol=1e-12)
    np.testing.assert_allclose(turned[:3, 0], -grasp[:3, 0], atol=1e-12)
    assert variants[2].reverse_pour and variants[3].reverse_pour and not variants[1].reverse_pour
    plain, reversed_ = (build_pour_script(grasp, PIT, KinematicsConfig(), CONTAINER, reverse_pour=r) for r in (False, True))
    np.testing.assert_array_equal(reversed_.pour_axis, -plain.pour_axis)
    assert len(pour_variants(grasp, KinematicsConfig(try_turned_grasp=False, try_reversed_pour=False))) == 1


def test_rotation_about_keeps_the_pivot_fixed():
    pivot = np.array([0.2, -0.1, 0.4])
    moved = rotation_about(np.array([1.0, 1.0, 0.0]), 1.0, pivot)
    np.testing.assert_allclose(moved[:3, :3] @ pivot + moved[:3, 3], pivot, atol=1e-12)


def test_kinematics_section_composes_into_the_root_config():
    config = build_config({"kinematics": {"durations": {"pour_s": 3.5}, "pour_axis_frame": "handle"}})
    assert config.kinematics.durations.pour_s == 3.5
    assert config.kinematics.hand_offset == (0.0, 0.0, -0.1)
    overridden = config.override(["kinematics.pour_angle_deg=90", "kinematics.durations.settle_s=2"])
    assert overridden.kinematics.pour_angle_deg == 90.0 and overridden.kinematics.durations.settle_s == 2.0


def _top_grasp(position, yaw: float) -> np.ndarray:
    """A hand pointing straight down at `position`, turned by `yaw` about the vertical."""
    out = np.eye(4)
    out[:3, :3] = Rotation.from_euler("zx", [yaw, np.pi]).as_matrix()
    out[:3, 3] = position
    return out


def _hanging_grasp(yaw: float) -> np.ndarray:
    """A basket held by the top of its arch: the grasp point 12 cm straight above the container
    point, the hand 10 cm above that."""
    return _top_grasp(CONTAINER + np.array([0.0, 0.0, 0.22]), yaw)


@settings(max_examples=30, deadline=None)
@given(yaw=st.floats(-np.pi, np.pi), half_turns=st.sampled_from([-1, 0, 1]), grip=st.floats(-90.0, 90.0))
def test_a_hanging_container_is_turned_to_a_set_angle_between_closing_direction_and_pour_axis(yaw, half_turns, grip):
    config = KinematicsConfig(hanging_grip_deg=grip)
    script = build_pour_script(_hanging_grasp(yaw), PIT, config, CONTAINER, half_turns)
    hands = script.hands
    assert script.hanging
    np.testing.assert_allclose(script.pour_axis, [0.0, 1.0, 0.0], atol=1e-12)  # still the base frame's x
    closing = hands["pit"][:3, 1]
    assert abs(closing[2]) < 1e-9
    assert abs(closing @ script.pour_axis) == pytest.approx(np.cos(np.deg2rad(grip)), abs=1e-9)
    # carried rigidly, upright, its point on the pivot; the half turns change only the grip turn
    carry = hands["pit"] @ np.linalg.inv(hands["grasp"])
    assert carry[2, 2] == pytest.approx(1.0)
    np.testing.assert_allclose(carry[:3, :3] @ CONTAINER + carry[:3, 3], script.pivot, atol=1e-9)
    plain = build_pour_script(_hanging_grasp(yaw), PIT, config, CONTAINER)
    assert abs(plain.grip_turn) <= np.pi / 2 + np.arctan2(config.pour_lead, 0.55)  # the least turn, up to the lead
    assert script.grip_turn == pytest.approx(plain.grip_turn + half_turns * np.pi)
    np.testing.assert_allclose(script.pivot, plain.pivot, atol=1e-12)
    move = next(s for s in script.segments if s.state == "move_to_pit")
    assert move.wrist_turn == pytest.approx(-script.grip_turn)  # the hand points down: joint 7 turns it


def test_a_basket_held_by_the_side_of_its_arch_hangs_and_a_grasp_level_with_the_rim_does_not():
    from ballpit.pipeline.kinematics.planner import hangs_under_hand

    config = KinematicsConfig()
    assert hangs_under_hand(CONTAINER + [0.0, 0.04, 0.05], CONTAINER, config)  # the arch's side
    assert hangs_under_hand(CONTAINER + [0.0, 0.0, 0.12], CONTAINER, config)  # its top
    assert not hangs_under_hand(CONTAINER + [0.0, 0.04, 0.01], CONTAINER, config)  # about level: a tab
    assert hangs_under_hand(CONTAINER + [0.1, 0.0, 0.05], CONTAINER, config)  # the side of a big basket's arch
    assert not hangs_under_hand(CONTAINER + [0.125, 0.0, 0.05], CONTAINER, config)  # too far out
    assert not hangs_under_hand(CONTAINER + [0.0, 0.04, 0.05], CONTAINER, KinematicsConfig(hanging_height=0.06))


def test_only_a_container_hanging_under_the_hand_gets_a_grip_turn():
    config = KinematicsConfig()
    beside = _top_grasp(CONTAINER + np.array([0.13, 0.0, 0.15]), 0.4)  # beside the opening, above it
    below = _top_grasp(CONTAINER + np.array([0.0, 0.0, 0.05]), 0.4)  # grasp point under the container point
    # A mug's handle: beside the opening and below its rim (both measured on logs).
    handle = _top_grasp(CONTAINER + np.array([0.045, 0.0, 0.1 - 0.012]), 0.4)
    for grasp, container in ((beside, CONTAINER), (below, CONTAINER), (handle, CONTAINER), (_hanging_grasp(0.4), None)):
        script = build_pour_script(grasp, PIT, config, container)
        assert not script.hanging and script.grip_turn == 0.0
    # Not turned, a hanging container plans as one that does not hang, its own lead and tilt aside.
    plain = KinematicsConfig(hanging_grip_deg=None, hanging_pour_lead=None, hanging_pour_angle_deg=None)
    off = build_pour_script(_hanging_grasp(0.4), PIT, plain, CONTAINER)
    assert off.hanging and off.grip_turn == 0.0
    untouched = build_pour_script(_hanging_grasp(0.4), PIT, KinematicsConfig(hanging_radius=0.0), CONTAINER)
    assert not untouched.hanging
    for name, hand in off.hands.items():
        np.testing.assert_allclose(hand, untouched.hands[name], atol=1e-12)


@settings(max_examples=30, deadline=None)
@given(yaw=st.floats(-np.pi, np.pi), lead=st.floats(0.0, 0.2), hanging_lead=st.floats(0.0, 0.2))
def test_a_hanging_container_is_set_back_by_its_own_lead_and_no_other_is(yaw, lead, hanging_lead):
    config = KinematicsConfig(pour_lead=lead, hanging_pour_lead=hanging_lead)
    script = build_pour_script(_hanging_grasp(yaw), PIT, config, CONTAINER)
    assert script.hanging
    above = PIT + np.array([0.0, 0.0, config.pour_height])
    back = above[:2] - script.pivot[:2]
    assert np.linalg.norm(back) == pytest.approx(hanging_lead, abs=1e-9)
    if hanging_lead > 1e-6:
        assert np.dot(back, _tip(script)[:2]) > 0  # against the way the opening tips
    _mug_plans_the_same(yaw, config, KinematicsConfig(pour_lead=lead))


def _mug_plans_the_same(yaw: float, config: KinematicsConfig, without: KinematicsConfig) -> None:
    """A mug held by its handle does not hang: its plan with `config` (a hanging rule's key set)
    is the same bits as with `without` (the key left at its default)."""
    handle = _top_grasp(CONTAINER + np.array([0.045, 0.0, 0.1 - 0.012]), yaw)
    mug = build_pour_script(handle, PIT, config, CONTAINER)
    plain = build_pour_script(handle, PIT, without, CONTAINER)
    assert not mug.hanging
    for name, hand in mug.hands.items():
        assert np.array_equal(hand, plain.hands[name]), name
    assert np.array_equal(mug.pivot, plain.pivot)
    assert [(seg.state, seg.path.angle if seg.path else None) for seg in mug.segments] == \
        [(seg.state, seg.path.angle if seg.path else None) for seg in plain.segments]


def _tip(script) -> np.ndarray:
    """Where the opening faces at the end of the pour, horizontally."""
    up = script.hands["pour"][:3, :3] @ np.linalg.inv(script.hands["pit"][:3, :3]) @ np.array([0.0, 0.0, 1.0])
    return up * np.array([1.0, 1.0, 0.0])


@settings(max_examples=30, deadline=None)
@given(yaw=st.floats(-np.pi, np.pi), half_turns=st.sampled_from([-1, 0, 1]), side=st.sampled_from([-0.05, -0.03, 0.03, 0.05]))
def test_a_basket_held_by_the_side_of_its_arch_is_tipped_away_from_that_side(yaw, half_turns, side):
    # The fingers close across the arch (the hand's y), so its side lies along the hand's x.
    grasp = _hanging_grasp(yaw)
    grasp[:3, 3] += side * grasp[:3, 0]
    config = KinematicsConfig()
    away = build_pour_script(grasp, PIT, config, CONTAINER, half_turns)
    assert away.hanging
    grip_side = (away.hands["pit"] @ np.linalg.inv(away.hands["grasp"]))[:3, :3] @ (side * grasp[:3, 0])
    assert _tip(away) @ grip_side < -0.5 * abs(side)  # away from the grasp side, clearly
    towards = build_pour_script(grasp, PIT, config, CONTAINER, half_turns, reverse_pour=True)  # the fallback variant
    assert _tip(towards) @ grip_side > 0.5 * abs(side)
    # the rule only picks the axis's sign: None leaves it as configured, and one of the two is that
    as_given = build_pour_script(grasp, PIT, KinematicsConfig(hanging_tip_offset=None), CONTAINER, half_turns)
    assert any(np.array_equal(as_given.pour_axis, s.pour_axis) for s in (away, towards))


def _handle_grasp(yaw: float, reach: float) -> np.ndarray:
    """A side grasp of a handle `reach` m off CONTAINER's vertical towards bearing `yaw`, just
    below the container point (a mug's or a bowl's: 3-40 mm below it in the logs): approach
    horizontal towards the container, fingers closing vertically. The grasp point sits 0.1 m
    ahead of the hand (`hand_offset`)."""
    radial = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    approach = -radial
    closing = np.array([0.0, 0.0, 1.0])
    grasp = np.eye(4)
    grasp[:3, :3] = np.column_stack([np.cross(closing, approach), closing, approach])
    grasp[:3, 3] = CONTAINER + reach * radial - 0.1 * approach + np.array([0.0, 0.0, -0.02])
    return grasp


@settings(max_examples=30, deadline=None)
@given(yaw=st.floats(-np.pi, np.pi), reach=st.floats(0.04, 0.15))
def test_with_tip_away_all_a_container_held_by_its_handle_is_tipped_away_from_it(yaw, reach):
    """Tipped towards its handle, a bowl's ball rolls out over the fingers and the arm (seeds 2034
    and 2035: 7 of 7 bowl pours that missed the pit). `tip_away=all` applies the rule of the
    hanging containers to every container (the default); "hanging" leaves a container that does
    not hang poured about the axis as configured."""
    grasp = _handle_grasp(yaw, reach)
    script = build_pour_script(grasp, PIT, KinematicsConfig(), CONTAINER)
    assert not script.hanging
    # The grip's side as the rule reads it: with the container carried over the pit (turned by
    # the change in bearing, container -> pit), before the pivot is set back; the set-back turns
    # the final pose by its own bearing change (8 degrees here), so a handle square to the tilt
    # may end up leaning up to that much towards it.
    grip_point = grasp[:3, :3] @ np.array([0.0, 0.0, 0.1]) + grasp[:3, 3]
    turn = np.arctan2(PIT[1], PIT[0]) - np.arctan2(CONTAINER[1], CONTAINER[0])
    grip_side = Rotation.from_euler("z", turn).as_matrix() @ (grip_point - CONTAINER) * np.array([1.0, 1.0, 0.0])
    grip_side /= np.linalg.norm(grip_side)
    assert _tip(script) @ grip_side <= 1e-9
    as_given = build_pour_script(grasp, PIT, KinematicsConfig(tip_away="hanging"), CONTAINER)
    np.testing.assert_array_equal(as_given.pour_axis, [0.0, 1.0, 0.0])  # the base frame's x
    assert np.array_equal(script.pour_axis, as_given.pour_axis) or np.array_equal(script.pour_axis, -as_given.pour_axis)
    if _tip(as_given) @ grip_side > 1e-9:  # the configured axis tipped it towards the handle: flipped
        np.testing.assert_array_equal(script.pour_axis, -as_given.pour_axis)


@settings(max_examples=30, deadline=None)
@given(yaw=st.floats(-np.pi, np.pi), reach=st.floats(0.04, 0.15))
def test_a_handle_held_container_falls_back_to_the_axis_across_before_the_reversed_one(yaw, reach):
    """The reversed-axis variant undoes the tip-away rule (seed 2038's one bowl miss: planned with
    it, tipped towards its handle). For a container held by a handle the variants therefore pour
    about the axis turned 90 deg about the vertical first, its sign again chosen away from the
    grip, and the reversed axis only after them."""
    grasp = _handle_grasp(yaw, reach)
    variants = pour_variants(grasp, KinematicsConfig(), CONTAINER)
    labels = [v.label for v in variants]
    assert labels == ["", "grasp turned 180 deg about its approach axis", "pour axis turned 90 deg about the vertical",
                      "grasp turned and pour axis turned 90 deg about the vertical", "pour axis reversed",
                      "grasp turned and pour axis reversed"]
    grip_point = grasp[:3, :3] @ np.array([0.0, 0.0, 0.1]) + grasp[:3, 3]
    turn = np.arctan2(PIT[1], PIT[0]) - np.arctan2(CONTAINER[1], CONTAINER[0])
    grip_side = Rotation.from_euler("z", turn).as_matrix() @ (grip_point - CONTAINER) * np.array([1.0, 1.0, 0.0])
    grip_side /= np.linalg.norm(grip_side)
    scripts = [build_pour_script(v.grasp, PIT, v.config, CONTAINER, reverse_pour=v.reverse_pour) for v in variants]
    plain, across = scripts[0], scripts[2]
    assert abs(float(across.pour_axis @ plain.pour_axis)) < 1e-9  # a quarter turn about the vertical
    for script in scripts[:4]:
        assert _tip(script) @ grip_side <= 1e-9  # away from the handle, or square to it
    assert _tip(scripts[4]) @ grip_side >= -1e-9  # the reversed axis: towards it, or square to it
    # Only where the rule tips the container away: not with tip_away "hanging", not without a
    # container point, not for a basket hanging under the hand, and not when switched off.
    for config, grasp_, container in ((KinematicsConfig(tip_away="hanging"), grasp, CONTAINER),
                                      (KinematicsConfig(), grasp, None),
                                      (KinematicsConfig(), _hanging_grasp(yaw), CONTAINER),
                                      (KinematicsConfig(try_across_pour=False), grasp, CONTAINER)):
        assert not any("90 deg" in v.label for v in pour_variants(grasp_, config, container))


def test_a_basket_held_at_the_top_of_its_arch_keeps_the_configured_pour_axis():
    for yaw in (0.0, 0.4, 2.0):
        for side in (-0.01, 0.01):  # 1 cm off, within hanging_tip_offset, across the arch: one side would flip
            grasp = _hanging_grasp(yaw)
            grasp[:3, 3] += side * grasp[:3, 0]
            script = build_pour_script(grasp, PIT, KinematicsConfig(), CONTAINER)
            assert script.hanging
            np.testing.assert_array_equal(script.pour_axis, [0.0, 1.0, 0.0])  # the base frame's x


def _box_rim(half_x: float, half_y: float, height: float, yaw: float) -> np.ndarray:
    """World points along the rim of a box basket standing at CONTAINER, turned by `yaw`; its
    arch spans the y axis, so the fingers close across it along x."""
    u = np.linspace(-1.0, 1.0, 41)
    edges = [np.column_stack([u * half_x, np.full_like(u, s * half_y)]) for s in (-1, 1)]
    edges += [np.column_stack([np.full_like(u, s * half_x), u * half_y]) for s in (-1, 1)]
    xy = np.vstack(edges) @ Rotation.from_euler("z", yaw).as_matrix()[:2, :2].T
    return np.column_stack([xy + CONTAINER[:2], np.full(len(xy), CONTAINER[2] + height)])


@settings(max_examples=30, deadline=None)
@given(yaw=st.floats(-np.pi, np.pi), half_turns=st.sampled_from([-1, 0, 1]), half_x=st.floats(0.05, 0.17),
       reverse=st.booleans())
def test_a_hanging_basket_is_aimed_so_its_exit_point_lies_over_the_pit_across_the_pour_axis(yaw, half_turns, half_x,
                                                                                           reverse):
    """The grip turn leaves a long lip sloping along the pour axis: the pivot is moved along the
    axis until the rim's lowest point at the deepest tilt lies over the pit's centre line, and
    nothing else changes (the tilt, the axis; the pivot moves along the axis only)."""
    grasp = _hanging_grasp(yaw)
    rim = _box_rim(half_x, 0.7 * half_x, 0.0, yaw + np.pi / 2)  # the hand's closing y along the box's x
    plain = build_pour_script(grasp, PIT, KinematicsConfig(exit_aim="off"), CONTAINER, half_turns, reverse, rim)
    aimed = build_pour_script(grasp, PIT, KinematicsConfig(), CONTAINER, half_turns, reverse, rim)
    assert plain.hanging and aimed.hanging
    along = aimed.pour_axis * [1.0, 1.0, 0.0] / np.linalg.norm(aimed.pour_axis[:2])
    before, after = exit_point(plain.hands, rim), exit_point(aimed.hands, rim)
    assert abs((after - PIT) @ along) < 1e-3
    np.testing.assert_allclose(aimed.pour_axis, plain.pour_axis, atol=1e-9)
    shift = aimed.pivot - plain.pivot
    assert np.linalg.norm(shift - (shift @ along) * along) < 2e-3  # along the axis (and the bearing's turn)
    assert _angle_deg(aimed.hands["pour"] @ np.linalg.inv(aimed.hands["pit"]),
                      plain.hands["pour"] @ np.linalg.inv(plain.hands["pit"])) < 1e-6
    if abs((before - PIT) @ along) > 0.01:
        assert np.linalg.norm(aimed.aim) > 0.009


def test_exit_aim_leaves_other_pours_exactly_as_they_were():
    rim = _box_rim(0.15, 0.1, 0.0, 0.3)
    beside = _top_grasp(CONTAINER + [0.06, 0.0, 0.1], 0.3)  # a mug's handle: not hanging
    for grasp, config in ((beside, KinematicsConfig()), (_hanging_grasp(0.3), KinematicsConfig(exit_aim="off"))):
        with_rim = build_pour_script(grasp, PIT, config, CONTAINER, rim=rim)
        without = build_pour_script(grasp, PIT, config, CONTAINER)
        assert np.array_equal(with_rim.aim, np.zeros(3))
        for name, hand in without.hands.items():
            assert np.array_equal(hand, with_rim.hands[name])
    everyone = build_pour_script(beside, PIT, KinematicsConfig(exit_aim="all"), CONTAINER, rim=rim)
    assert abs((exit_point(everyone.hands, rim) - PIT) @ (everyone.pour_axis * [1, 1, 0])) < 1e-3


@settings(max_examples=40, deadline=None)
@given(grasp=grasps, turn_deg=st.floats(-60, 60))
def test_a_turn_in_the_hand_taken_back_pours_the_container_where_the_plan_put_it(grasp, turn_deg):
    """`hold_turn`: the container turned in the hand about the approach axis after the close (the
    second look's measure); with the hand turned back by as much from the pit on, every point of
    it is where the plan without the turn put it, at the pit, in the pour and level again; up to
    the lift nothing changes, and the transport's IK seed turns joint 7 back."""
    turn = np.radians(turn_deg)
    plain = build_pour_script(grasp, PIT, KinematicsConfig(), CONTAINER)
    held = build_pour_script(grasp, PIT, KinematicsConfig(), CONTAINER, hold_turn=turn)
    for name in ("pregrasp", "grasp", "lift"):
        np.testing.assert_array_equal(held.hands[name], plain.hands[name])
    in_hand = np.eye(4)
    in_hand[:3, :3] = Rotation.from_rotvec([0.0, 0.0, turn]).as_matrix()  # about the hand's approach axis
    points = np.array([CONTAINER, CONTAINER + [0.05, 0.02, 0.04], grasp[:3, 3]])
    for name in ("pit", "pour", "level"):
        # a point of the container, turned in the hand at the grasp, then carried with the hand
        turned = held.hands[name] @ in_hand @ np.linalg.inv(grasp)
        planned = plain.hands[name] @ np.linalg.inv(grasp)
        np.testing.assert_allclose(points @ turned[:3, :3].T + turned[:3, 3], points @ planned[:3, :3].T + planned[:3, 3],
                                   atol=1e-9)
    wrist = {s.state: s.wrist_turn for s in held.segments if s.motion == "joint"}
    assert wrist["move_to_pit"] == pytest.approx({s.state: s.wrist_turn for s in plain.segments}["move_to_pit"] - turn)


@settings(max_examples=30, deadline=None)
@given(yaw=st.floats(-np.pi, np.pi), angle=st.floats(60.0, 170.0), hanging_angle=st.floats(60.0, 170.0))
def test_a_hanging_container_is_tilted_by_its_own_angle_and_no_other_is(yaw, angle, hanging_angle):
    config = KinematicsConfig(pour_angle_deg=angle, hanging_pour_angle_deg=hanging_angle)
    script = build_pour_script(_hanging_grasp(yaw), PIT, config, CONTAINER)
    assert script.hanging
    assert _angle_deg(script.hands["pour"], script.hands["pit"]) == pytest.approx(hanging_angle, abs=1e-6)
    tilts = [seg.path for seg in script.segments if seg.motion == "cartesian" and seg.state in ("pour", "unpour")]
    assert [np.rad2deg(path.angle) for path in tilts] == pytest.approx([hanging_angle, -hanging_angle])
    # Unset, the hanging container takes the pour angle, as every other does.
    unset = build_pour_script(_hanging_grasp(yaw), PIT, KinematicsConfig(pour_angle_deg=angle, hanging_pour_angle_deg=None),
                              CONTAINER)
    assert _angle_deg(unset.hands["pour"], unset.hands["pit"]) == pytest.approx(angle, abs=1e-6)
    _mug_plans_the_same(yaw, config, KinematicsConfig(pour_angle_deg=angle))
