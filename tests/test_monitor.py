"""The execution monitor's ball events (`record.monitor.EpisodeMonitor`), from scripted looks."""

from __future__ import annotations

import numpy as np

from ballpit.log import events as ev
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
