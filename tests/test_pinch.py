"""The closing fingers' turn of what they pinch (`pipeline.kinematics.pinch`) and the pour
planned for it: the prediction from a cloud, and where the planner uses it."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from ballpit.configbase import as_recorded
from ballpit.pipeline.kinematics.config import KinematicsConfig
from ballpit.pipeline.kinematics.pinch import pinch_motion
from ballpit.pipeline.kinematics.planner import build_pour_script, exit_point, transformed
from ballpit.pipeline.pinch import pinched

from test_planner import CONTAINER, PIT, _box_rim, _top_grasp

CONFIG = KinematicsConfig(pinch_turn="hanging")


def _hand(position, rotvec) -> np.ndarray:
    """world_from_hand: the commanded link at `position`, turned by `rotvec`."""
    out = np.eye(4)
    out[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    out[:3, 3] = position
    return out


def _grasp_point(hand: np.ndarray) -> np.ndarray:
    return hand[:3, :3] @ -np.asarray(CONFIG.hand_offset) + hand[:3, 3]


def _bar(hand: np.ndarray, angle_deg: float, offset_y: float, length: float = 0.2, radius: float = 0.006,
         n: int = 4000, seed: int = 0) -> np.ndarray:
    """World points of a round bar `length` long through the hand's grasp point, lying across
    its approach axis at `angle_deg` from the pads' axis (the hand's x), `offset_y` m off the
    fingers' midplane."""
    rng = np.random.default_rng(seed)
    along = rng.uniform(-length / 2, length / 2, n)
    around = rng.uniform(0.0, 2 * np.pi, n)
    a = np.deg2rad(angle_deg)
    direction = np.array([np.cos(a), np.sin(a), 0.0])
    side = np.array([-np.sin(a), np.cos(a), 0.0])
    local = (along[:, None] * direction + radius * np.cos(around)[:, None] * side
             + radius * np.sin(around)[:, None] * np.array([0.0, 0.0, 1.0]) + [0.0, offset_y, 0.0])
    return transformed(_hand_frame(hand), local)


def _hand_frame(hand: np.ndarray) -> np.ndarray:
    """The world transform of the frame with the hand's axes at its grasp point."""
    frame = hand.copy()
    frame[:3, 3] = _grasp_point(hand)
    return frame


hands = st.builds(
    _hand,
    st.tuples(st.floats(0.3, 0.7), st.floats(-0.3, 0.3), st.floats(0.05, 0.4)),
    st.tuples(st.floats(-3.0, 3.0), st.floats(-3.0, 3.0), st.floats(-3.0, 3.0)),
)


@settings(max_examples=40, deadline=None)
@given(hand=hands, angle=st.floats(-80.0, 80.0), offset=st.floats(-0.02, 0.02))
def test_a_bar_across_the_pads_is_turned_into_line_with_them_and_centred(hand, angle, offset):
    """Whatever the hand's pose, a bar pinched at an angle to the pads and off their midplane is
    predicted to turn by minus that angle about the approach axis and to move onto the midplane:
    its points, moved, lie along the hand's x through the grasp point."""
    bar = _bar(hand, angle, offset)
    pinch = pinch_motion(bar, hand, CONFIG)
    assert pinch is not None
    assert np.rad2deg(pinch.turn) == pytest.approx(-angle, abs=1.5)
    # the bar's nearest point to the approach axis lies offset * cos(angle)^2 off the midplane
    assert pinch.shift == pytest.approx(-offset * np.cos(np.deg2rad(angle)) ** 2, abs=1.5e-3)
    assert pinch.elongation > CONFIG.pinch_min_elongation and pinch.points >= CONFIG.pinch_min_points
    local = (transformed(pinch.motion, bar) - _grasp_point(hand)) @ hand[:3, :3]
    near = np.abs(local[:, 0]) < 0.02
    assert np.abs(local[near, 1]).max() < 0.009  # the bar's radius and the fit's error, no more
    # a rigid motion about the approach axis: heights along it and distances kept
    np.testing.assert_allclose(local[:, 2], ((bar - _grasp_point(hand)) @ hand[:3, :3])[:, 2], atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(pinch.motion[:3, :3]), 1.0, atol=1e-9)


@settings(max_examples=40, deadline=None)
@given(angle=st.floats(-80.0, 80.0), tilt=st.floats(-40.0, 40.0),
       rotvec=st.tuples(st.floats(-3.0, 3.0), st.floats(-3.0, 3.0), st.floats(-3.0, 3.0)))
def test_the_pinched_parts_slope_is_its_direction_from_level(angle, tilt, rotvec):
    """A bar through the grasp point at `angle` across the pads and `tilt` out of their plane, in a
    grasp frame turned any way in the world: `slope` against the world's up (in the grasp frame)
    is the bar's angle from level in the world, whichever way the grasp faces, to within the error
    of the direction read (a steep bar's reads a little flatter: the window's depth cuts its
    ends aslant, 28 deg for 30)."""
    rng = np.random.default_rng(0)
    a, t = np.deg2rad(angle), np.deg2rad(tilt)
    direction = np.array([np.cos(a) * np.cos(t), np.sin(a) * np.cos(t), np.sin(t)])
    side = np.cross(direction, [0.0, 0.0, 1.0])
    side /= np.linalg.norm(side)
    up_side = np.cross(direction, side)
    along, around = rng.uniform(-0.1, 0.1, 4000), rng.uniform(0.0, 2 * np.pi, 4000)
    local = (along[:, None] * direction + 0.005 * (np.cos(around)[:, None] * side + np.sin(around)[:, None] * up_side))
    world_from_grasp = Rotation.from_rotvec(rotvec).as_matrix()
    part = pinched(local, 0.04, 0.02, 20, 2.0)
    assert part is not None
    level = np.degrees(np.arcsin(abs((world_from_grasp @ direction)[2])))
    error = np.degrees(np.arccos(min(1.0, abs(float(part.axis @ direction)))))
    assert error <= 0.1 * abs(tilt) + 1.0
    assert abs(np.degrees(part.slope(world_from_grasp[2])) - level) <= error + 1e-6
    assert abs(np.degrees(part.slope(np.array([0.0, 0.0, 2.0]))) - abs(tilt)) <= error + 1e-6


def test_a_bar_lying_along_the_pads_is_left_where_it_is():
    hand = _hand([0.5, 0.0, 0.3], [np.pi, 0.0, 0.0])
    pinch = pinch_motion(_bar(hand, 0.0, 0.0), hand, CONFIG)
    assert pinch is not None and abs(pinch.turn) < np.deg2rad(1.0) and abs(pinch.shift) < 1e-3
    np.testing.assert_allclose(pinch.motion, np.eye(4), atol=0.02)


def test_nothing_is_predicted_without_a_bar_between_the_pads():
    hand = _hand([0.5, 0.0, 0.3], [np.pi, 0.0, 0.0])
    centre = _grasp_point(hand)
    rng = np.random.default_rng(1)
    # a round blob: no direction to turn into line
    blob = centre + rng.normal(scale=0.008, size=(500, 3))
    assert pinch_motion(blob, hand, CONFIG) is None
    # a bar beside the fingers, not between them
    beside = _bar(hand, 30.0, 0.0) + hand[:3, 0] * 0.0 + hand[:3, 1] * 0.08
    assert pinch_motion(beside, hand, CONFIG) is None
    # too few points
    assert pinch_motion(_bar(hand, 30.0, 0.0, n=400), hand, CONFIG.model_copy(update={"pinch_min_points": 200})) is None
    assert pinch_motion(np.zeros((0, 3)), hand, CONFIG) is None


def test_points_outside_the_pads_do_not_change_the_prediction():
    hand = _hand([0.5, 0.0, 0.3], [np.pi, 0.0, 0.0])
    bar = _bar(hand, 25.0, 0.005)
    body = _grasp_point(hand) + np.random.default_rng(2).uniform(-0.15, 0.15, (3000, 3)) * [1, 1, 0] + [0, 0, -0.08]
    alone, with_body = pinch_motion(bar, hand, CONFIG), pinch_motion(np.vstack([bar, body]), hand, CONFIG)
    assert alone is not None and with_body is not None
    assert with_body.turn == alone.turn and with_body.points == alone.points


@settings(max_examples=25, deadline=None)
@given(yaw=st.floats(-np.pi, np.pi), turn=st.floats(-60.0, 60.0), half_turns=st.sampled_from([-1, 0, 1]))
def test_a_hanging_container_is_planned_as_the_pinch_leaves_it(yaw, turn, half_turns):
    """A basket held by the top of its arch: the pour planned with the pinch's motion is the pour
    of the container moved by it (its point and its rim), and the exit aim then puts the moved
    rim's exit point over the pit; with `pinch_turn=off` the motion is ignored."""
    hand = _top_grasp(CONTAINER + [0.0, 0.0, 0.22], yaw)
    grasp_point = _grasp_point(hand)
    motion = np.eye(4)
    motion[:3, :3] = Rotation.from_rotvec(hand[:3, 2] * np.deg2rad(turn)).as_matrix()
    motion[:3, 3] = grasp_point - motion[:3, :3] @ grasp_point
    rim = _box_rim(0.16, 0.11, 0.0, yaw + np.pi / 2)
    pinched = build_pour_script(hand, PIT, CONFIG, CONTAINER, half_turns, rim=rim, pinch=motion)
    premoved = build_pour_script(hand, PIT, CONFIG, transformed(motion, CONTAINER), half_turns, rim=transformed(motion, rim))
    assert pinched.hanging and pinched.pinched
    for name, pose in premoved.hands.items():
        np.testing.assert_allclose(pinched.hands[name], pose, atol=1e-12)
    along = pinched.pour_axis * [1.0, 1.0, 0.0] / np.linalg.norm(pinched.pour_axis[:2])
    assert abs((exit_point(pinched.hands, transformed(motion, rim)) - PIT) @ along) < 1e-3
    off = KinematicsConfig(pinch_turn="off")
    ignored = build_pour_script(hand, PIT, off, CONTAINER, half_turns, rim=rim, pinch=motion)
    rigid = build_pour_script(hand, PIT, off, CONTAINER, half_turns, rim=rim)
    for name, pose in rigid.hands.items():
        assert np.array_equal(ignored.hands[name], pose)


def test_a_container_that_does_not_hang_is_planned_rigid_unless_all_say_so():
    """A mug held by its handle (beside the opening, not hanging): "hanging" leaves its plan as
    it was, bit for bit; "all" plans it moved too."""
    hand = _top_grasp(CONTAINER + [0.06, 0.0, 0.1], 0.3)
    grasp_point = _grasp_point(hand)
    motion = np.eye(4)
    motion[:3, :3] = Rotation.from_rotvec(hand[:3, 2] * np.deg2rad(20.0)).as_matrix()
    motion[:3, 3] = grasp_point - motion[:3, :3] @ grasp_point
    rim = _box_rim(0.05, 0.05, 0.0, 0.0)
    plain = build_pour_script(hand, PIT, CONFIG, CONTAINER, rim=rim)
    given_pinch = build_pour_script(hand, PIT, CONFIG, CONTAINER, rim=rim, pinch=motion)
    assert not plain.hanging and not given_pinch.pinched
    for name, pose in plain.hands.items():
        assert np.array_equal(given_pinch.hands[name], pose)
    everyone = KinematicsConfig(pinch_turn="all")
    moved_all = build_pour_script(hand, PIT, everyone, CONTAINER, rim=rim, pinch=motion)
    premoved = build_pour_script(hand, PIT, everyone, transformed(motion, CONTAINER), rim=transformed(motion, rim))
    for name, pose in premoved.hands.items():
        np.testing.assert_allclose(moved_all.hands[name], pose, atol=1e-12)
    assert not np.allclose(moved_all.hands["pit"], plain.hands["pit"])


def test_the_default_plans_the_container_rigid():
    """Not the default (session 28: its fresh tests did not all pass): a default plan, and the
    replay of a log recorded before the key existed, carry the container rigidly."""
    assert KinematicsConfig().pinch_turn == "off"
    assert KinematicsConfig(**as_recorded({"kinematics": {"pour_lead": 0.08}})["kinematics"]).pinch_turn == "off"


# -- in the real world ----------------------------------------------------------------------------


def _turn_in_hand_deg(path) -> tuple[float, float]:
    """From a recorded episode: the turn (deg) the plan expected (its `pinch_turn` event; 0 if
    none) and the container's turn in the hand about the approach axis from the gripper's
    closing to the start of the pour, measured (the hand by forward kinematics of the logged
    joints, the container from /sim/objects), checked against the recorder's `held_turn`."""
    from ballpit.log import topics
    from ballpit.log.reader import EpisodeReader
    from ballpit.pipeline.robot import panda_model
    from ballpit.replay.view.robot import joint_series
    from ballpit.replay.view.verdict import tracks

    log = EpisodeReader(path)
    states = {s.state: s.stamp for s in log.values(topics.PLANNER_STATE)}
    events = log.values(topics.EVENTS)
    planned = [dict(e.values)["turn_deg"] for e in events if e.kind == "pinch_turn"]
    recorded = [dict(e.values) for e in events if e.kind == "held_turn"]
    body = tracks({topics.OBJECTS: list(log.messages(topics.OBJECTS))})["object"]
    joints = joint_series(list(log.messages(topics.JOINT_STATE)))
    assert joints is not None
    stamps = (states["close"], states["pour"])
    rows = [max(0, int(np.searchsorted(joints.times, s + 1e-9)) - 1) for s in stamps]
    hands = panda_model().link_poses(joints.names, np.nan_to_num(joints.positions[rows]))["panda_hand"]
    held = [np.linalg.inv(h) @ body.matrix(s) for h, s in zip(hands, stamps)]
    turn = Rotation.from_matrix(held[1][:3, :3] @ held[0][:3, :3].T).as_rotvec()
    measured = float(np.rad2deg(turn[2]))
    # the recorder's own measure (its `held_turn` event) says the same, with the plan's expectation
    assert len(recorded) == 1 and recorded[0]["turn_deg"] == pytest.approx(measured, abs=2.0)
    assert recorded[0]["planned_deg"] == (planned[0] if planned else 0.0)
    return (planned[0] if planned else 0.0), measured


@pytest.mark.slow
def test_a_basket_grasped_across_its_arch_turns_in_the_hand_as_planned(tmp_path):
    """The model, in the PyBullet world: a basket held by the top of its arch with the hand
    turned 30 deg about its approach (the ground-truth arch grasp, turned: the arch then crosses
    the pads at -30 deg) turns in the hand by about +30 deg between the closing and the pour
    (measured: 28), the arch back in line with the pads; the plan expected that turn from the
    cloud. With `pinch_turn=off` the plan expects none and the basket turns all the same."""
    from conftest import tiny_resources
    from failure_episodes import Recipe, moved_grasp, record_failure

    resources = tiny_resources(0, [])
    got = {}
    for setting in ("hanging", "off"):
        recipe = Recipe("", "", (f"kinematics.pinch_turn={setting}",), grasp=moved_grasp(turn_deg=30.0),
                        object_class="basket")
        got[setting] = _turn_in_hand_deg(record_failure(tmp_path / f"{setting}.mcap", f"turned-{setting}", resources, recipe))
    planned, measured = got["hanging"]
    assert planned == pytest.approx(30.0, abs=6.0)
    assert measured == pytest.approx(planned, abs=8.0)
    rigid_planned, rigid_measured = got["off"]
    assert rigid_planned == 0.0 and rigid_measured == pytest.approx(measured, abs=8.0)
