"""The execution monitor's ball events (`record.monitor.EpisodeMonitor`), from scripted looks."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from ballpit.log import events as ev
from ballpit.record.config import PitFootprint
from ballpit.record.monitor import EpisodeMonitor, Observation

REST = np.array([0.5, 0.0, 0.05])


def _look(stamp: float, state: str, inside: list[bool], in_pit: list[bool]) -> Observation:
    return Observation(stamp, state, REST + [0.0, 0.0, 0.2], True, np.array(inside), np.array(in_pit), 0.0)


def _kinds(monitor: EpisodeMonitor, looks: list[Observation]) -> list[tuple[str, float]]:
    return [(e.kind, e.stamp) for o in looks for e in monitor.observe(o) if e.kind in (ev.BALL_IN_PIT, ev.BALL_LEFT_CONTAINER)]


def test_a_ball_carried_into_the_pits_volume_has_not_landed_until_it_leaves_the_container():
    """A large container lowered over the pit holds its ball inside the pit's volume: no
    `ball_in_pit` then (a log once said "landed in the ball pit" of a ball that never left the
    basket); the ball that falls out and lies in the pit is reported once, when it does."""
    monitor = EpisodeMonitor(REST.copy())
    looks = [
        _look(1.0, "move_to_pit", [True], [False]),
        _look(2.0, "pour", [True], [True]),  # in the container, the container dipping into the pit
        _look(3.0, "pour", [True], [True]),
        _look(4.0, "pour", [False], [True]),  # out of it, in the pit
        _look(5.0, "unpour", [False], [True]),
    ]
    assert _kinds(monitor, looks) == [(ev.BALL_IN_PIT, 4.0)]


def test_a_ball_beside_the_pit_left_the_container_and_did_not_land():
    monitor = EpisodeMonitor(REST.copy())
    looks = [_look(1.0, "pour", [True, True], [False, False]), _look(2.0, "pour", [False, True], [False, True]),
             _look(3.0, "pour", [False, False], [False, True])]
    assert _kinds(monitor, looks) == [(ev.BALL_LEFT_CONTAINER, 2.0), (ev.BALL_IN_PIT, 3.0)]


def test_the_pour_tilt_is_the_deepest_the_container_reached_in_the_pour_reported_as_it_ends():
    """`pour_tilt`: the container's deepest tilt during `pour` (not before or after it), with
    the plan's turn of the hand beside it, reported once when the pour ends."""
    monitor = EpisodeMonitor(REST.copy(), planned_tilt_deg=120.0)
    tilts = [("move_to_pit", 95.0), ("pour", 10.0), ("pour", 62.0), ("pour", 55.0), ("unpour", 99.0), ("return", 0.0)]
    events = [e for k, (state, tilt) in enumerate(tilts)
              for e in monitor.observe(dataclasses.replace(_look(float(k), state, [True], [False]), container_tilt_deg=tilt))
              if e.kind == ev.POUR_TILT]
    assert len(events) == 1 and events[0].stamp == 4.0
    assert dict(events[0].values) == {"max_tilt_deg": 62.0, "planned_tilt_deg": 120.0}
    assert events[0].message == "the container tipped at most 62 deg in the pour (the plan turned the hand 120)"


def test_an_episode_that_ends_inside_the_pour_reports_the_tilt_so_far_when_it_closes():
    """An episode stopped once its balls had landed ends inside `pour`: `close` reports the tilt
    up to then, once; after a pour that ended, or with none, it has nothing left to say."""
    inside = EpisodeMonitor(REST.copy(), planned_tilt_deg=120.0)
    for k, tilt in enumerate([0.0, 40.0, 118.0]):
        assert not [e for e in inside.observe(dataclasses.replace(_look(float(k), "pour", [False], [True]), container_tilt_deg=tilt))
                    if e.kind == ev.POUR_TILT]
    (event,) = inside.close(3.0)
    assert event.kind == ev.POUR_TILT and event.stamp == 3.0 and dict(event.values)["max_tilt_deg"] == 118.0
    assert event.message == "the container tipped at most 118 deg in the pour before the episode ended in it (the plan turned the hand 120)"
    assert inside.close(4.0) == []
    after = EpisodeMonitor(REST.copy())
    for k, state in enumerate(["pour", "unpour"]):
        after.observe(_look(float(k), state, [False], [True]))
    assert after.close(2.0) == []
    assert EpisodeMonitor(REST.copy()).close(0.0) == []


PIT = PitFootprint((0.0, 0.55), (0.14, 0.14))


def _at(stamp: float, state: str, inside: list[bool], in_pit: list[bool], positions: list[list[float]]) -> Observation:
    return dataclasses.replace(_look(stamp, state, inside, in_pit), ball_positions=np.array(positions, dtype=float))


def test_a_ball_that_leaves_the_container_says_how_far_beside_the_pit_it_left():
    """Where a ball leaves the container is where the pour aimed it: over the pit's footprint
    (0) or so far off its edge (the nearest point of the footprint, not its centre)."""
    monitor = EpisodeMonitor(REST.copy(), pit=PIT)
    left = [e for o in (_at(1.0, "pour", [True, True], [False, False], [[0.0, 0.55, 0.3], [0.0, 0.55, 0.3]]),
                        _at(2.0, "pour", [False, True], [False, False], [[0.05, 0.45, 0.25], [0.0, 0.55, 0.3]]),
                        _at(3.0, "pour", [False, False], [False, False], [[0.05, 0.45, 0.1], [0.2, 0.3, 0.25]]))
            for e in monitor.observe(o) if e.kind == ev.BALL_LEFT_CONTAINER]
    assert [e.message for e in left] == ["ball 0 left the container during pour, over the ball pit",
                                         "ball 1 left the container during pour, 125 mm beside the ball pit"]
    assert dict(left[0].values) == {"ball": 0.0, "x": 0.05, "y": 0.45, "z": 0.25, "outside_pit_m": 0.0}
    assert dict(left[1].values)["outside_pit_m"] == pytest.approx(np.hypot(0.06, 0.11))


def test_a_ball_bounced_out_of_the_pit_once_it_is_off_its_footprint_not_above_it():
    """A ball that lands in the pit and bounces above its walls' top is out of its volume but
    still over it: not out of the pit. Once off its footprint it is, reported once."""
    monitor = EpisodeMonitor(REST.copy(), pit=PIT)
    looks = [_at(1.0, "pour", [True], [False], [[0.0, 0.55, 0.3]]),
             _at(2.0, "pour", [False], [True], [[0.0, 0.55, 0.05]]),
             _at(3.0, "pour", [False], [False], [[0.1, 0.55, 0.2]]),  # bounced above the walls' top
             _at(4.0, "pour", [False], [True], [[0.1, 0.55, 0.05]]),
             _at(5.0, "pour", [False], [False], [[0.2, 0.55, 0.02]]),  # out over the wall
             _at(6.0, "unpour", [False], [False], [[0.3, 0.55, 0.02]])]
    assert [(e.kind, e.stamp) for o in looks for e in monitor.observe(o) if e.kind == ev.BALL_LEFT_PIT] == [(ev.BALL_LEFT_PIT, 5.0)]


def test_without_the_pit_or_positions_the_monitor_says_only_that_a_ball_left():
    for monitor, look in ((EpisodeMonitor(REST.copy()), _at(1.0, "pour", [False], [False], [[0.5, 0.5, 0.5]])),
                          (EpisodeMonitor(REST.copy(), pit=PIT), _look(1.0, "pour", [False], [False]))):
        (event,) = monitor.observe(look)
        assert event.message == "ball 0 left the container during pour" and dict(event.values) == {"ball": 0.0}


def test_a_ball_straight_from_the_container_into_the_pit_did_not_leave_it_again_when_it_bounces():
    """No look saw the ball between the container and the pit: its bounce above the walls is not
    the ball leaving the container. Bounced off the pit and back in, it lands in it again."""
    monitor = EpisodeMonitor(REST.copy(), pit=PIT)
    looks = [_at(1.0, "pour", [True], [False], [[0.0, 0.55, 0.3]]),
             _at(2.0, "pour", [False], [True], [[0.0, 0.55, 0.05]]),
             _at(3.0, "pour", [False], [False], [[0.0, 0.55, 0.2]]),  # above the walls' top
             _at(4.0, "pour", [False], [False], [[0.2, 0.55, 0.02]]),  # off the footprint
             _at(5.0, "pour", [False], [True], [[0.1, 0.55, 0.03]])]  # rolled back in
    kinds = [(e.kind, e.stamp, e.message) for o in looks for e in monitor.observe(o)]
    assert kinds == [(ev.BALL_IN_PIT, 2.0, "ball 0 landed in the ball pit during pour"),
                     (ev.BALL_LEFT_PIT, 4.0, "ball 0 bounced out of the ball pit during pour"),
                     (ev.BALL_IN_PIT, 5.0, "ball 0 landed in the ball pit again during pour")]


def _held(turn_z_deg: float, tilt_x_deg: float = 0.0) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    out = np.eye(4)
    out[:3, :3] = Rotation.from_euler("zx", [turn_z_deg, tilt_x_deg], degrees=True).as_matrix()
    return out


def test_the_turn_in_the_hand_is_measured_from_the_grasp_to_the_pour_against_the_plans():
    """`held_turn`: the container's pose in the hand at the last look before `close` against the
    first of `pour`, split into the turn about the approach axis and the rest, with the turn the
    plan expected; reported once, as the pour begins. Turns before the fingers close (the hand
    still arriving) and during the pour do not count."""
    monitor = EpisodeMonitor(REST.copy(), planned_held_turn_deg=30.0)
    lifted = dataclasses.replace(_look(0.0, "lift", [True], [False]), container_position=REST + [0.0, 0.0, 0.2])
    course = [("grasp", _held(-5.0)), ("grasp", _held(2.0)), ("close", _held(12.0)), ("lift", _held(20.0)), ("lift", _held(29.0)),
              ("move_to_pit", _held(30.0, 4.0)), ("move_to_pit", _held(30.0, 4.0)), ("pour", _held(30.0, 4.0)),
              ("pour", _held(60.0, 40.0)), ("unpour", _held(0.0))]
    events = [e for k, (state, held) in enumerate(course)
              for e in monitor.observe(dataclasses.replace(lifted, stamp=float(k), state=state, held_pose=held))
              if e.kind == ev.HELD_TURN]
    assert len(events) == 1 and events[0].stamp == 7.0 and events[0].severity == "info"
    values = dict(events[0].values)
    assert values["turn_deg"] == pytest.approx(28.0, abs=0.5)  # 30 - 2: from the last look before the closing
    assert values["other_deg"] == pytest.approx(4.0, abs=0.5) and values["planned_deg"] == 30.0
    assert events[0].message.startswith("the container turned +28 deg in the hand about its approach axis")
    assert events[0].message.endswith("(the plan expected +30)")


def test_no_turn_in_the_hand_is_reported_without_the_hands_pose_or_a_lift():
    rigid = EpisodeMonitor(REST.copy())
    states = ["grasp", "close", "lift", "move_to_pit", "pour"]
    blind = [e.kind for k, s in enumerate(states) for e in rigid.observe(
        dataclasses.replace(_look(float(k), s, [True], [False]), container_position=REST + [0.0, 0.0, 0.2]))]
    assert ev.HELD_TURN not in blind
    unlifted = EpisodeMonitor(REST.copy())  # the lift left it on the floor: nothing held to turn
    seen = [e.kind for k, s in enumerate(states) for e in unlifted.observe(
        dataclasses.replace(_look(float(k), s, [True], [False]), container_position=REST, held_pose=_held(10.0 * k)))]
    assert ev.HELD_TURN not in seen and ev.GRASP_MISSED in seen
    planned_rigid = EpisodeMonitor(REST.copy())
    said = [e.message for k, s in enumerate(states) for e in planned_rigid.observe(
        dataclasses.replace(_look(float(k), s, [True], [False]), container_position=REST + [0.0, 0.0, 0.2], held_pose=_held(5.0 * k)))
        if e.kind == ev.HELD_TURN]
    assert len(said) == 1 and said[0].endswith("(planned as carried rigidly)")


def test_a_robot_link_pressing_on_the_pit_or_the_floor_is_reported_once_when_it_first_presses_hard():
    """`robot_struck`: the first look at which a link presses on the floor or the ball pit with
    `struck_n` or more (a brush below it is not reported), named with the link, what it pressed
    on, the force and the state; once per episode."""
    monitor = EpisodeMonitor(REST.copy())
    looks = [dataclasses.replace(_look(1.0, "grasp", [True], [False]), robot_struck=("panda_leftfinger", "floor", 5.0)),
             dataclasses.replace(_look(2.0, "pour", [True], [False]), robot_struck=("panda_link6", "ball_pit", 314.2)),
             dataclasses.replace(_look(3.0, "pour", [True], [False]), robot_struck=("panda_link5", "floor", 400.0))]
    events = [e for o in looks for e in monitor.observe(o) if e.kind == ev.ROBOT_STRUCK]
    assert len(events) == 1
    struck = events[0]
    assert struck.stamp == 2.0 and struck.severity == "warning"
    assert struck.message == "panda_link6 pressed on the ball pit with 314 N during pour"
    assert dict(struck.values) == {"force_n": 314.2, "ball_pit": 1.0}
