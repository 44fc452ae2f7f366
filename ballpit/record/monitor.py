"""Watches an executing episode and reports what happened to the container and the balls.

The simulation knows things no stage output says: that the fingers brushed the container on
the way in, that the lift left it on the floor, that a ball jumped out on the way to the pit.
`EpisodeMonitor.observe` is called at a decimated rate with the planner's current state and
returns `/events` entries (each kind at most once, at the moment it first became true), which
the failure-mode classifier reads.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from ballpit.log import events as ev
from ballpit.log.types import Event
from ballpit.record.config import PitFootprint

# States before the fingers close, and those in which the container should be in the hand.
_BEFORE_CLOSE = {"initial", "settle", "pregrasp", "grasp"}
_CARRYING = {"move_to_pit", "pour", "unpour"}
_BEFORE_POUR = {"initial", "settle", "pregrasp", "grasp", "close", "lift", "move_to_pit"}
POUR = "pour"


@dataclass(frozen=True)
class MonitorConfig:
    displaced_m: float = 0.01  # container moved this far before the grasp closed
    lifted_m: float = 0.03  # the container rose at least this much by the end of the lift
    dropped_m: float = 0.03  # while carrying, container this close to its resting height: dropped
    tracking_rad: float = 0.2  # measured arm joints this far from the commanded ones
    struck_n: float = 20.0  # a robot link pressing on the floor or the ball pit this hard (N)


@dataclass
class Observation:
    """One look at the simulation."""

    stamp: float
    state: str
    container_position: np.ndarray
    robot_touches_container: bool
    balls_in_container: np.ndarray  # (N,) bool
    balls_in_pit: np.ndarray  # (N,) bool
    tracking_error: float  # max |commanded - measured| over the arm joints, rad
    container_tilt_deg: float = 0.0  # between the container's z axis and the world's
    ball_positions: np.ndarray | None = None  # (N, 3) world centres of the balls
    held_pose: np.ndarray | None = None  # (4, 4) the container's pose in the hand's frame (panda_hand)
    # The hardest a robot link pressed on the floor or the ball pit: (link, "floor" or
    # "ball_pit", normal force N); None when none touched them.
    robot_struck: tuple[str, str, float] | None = None


@dataclass
class EpisodeMonitor:
    resting_position: np.ndarray  # the container's position after settling
    config: MonitorConfig = field(default_factory=MonitorConfig)
    planned_tilt_deg: float = math.nan  # how far the plan turns the hand in the pour
    pit: PitFootprint | None = None  # where a ball that left the container would land in the pit
    planned_held_turn_deg: float = 0.0  # the turn in the hand the plan expected (its `pinch_turn`; 0: rigid)
    _reported: set[str] = field(default_factory=set)
    _balls_left: set[int] = field(default_factory=set)
    _balls_in_pit: set[int] = field(default_factory=set)
    _balls_out_of_pit: set[int] = field(default_factory=set)
    _previous_state: str = ""
    _max_rise: float = 0.0
    _max_tilt: float = 0.0  # deg, during the pour
    _held: np.ndarray | None = None  # the container in the hand at the last look
    _held_closed: np.ndarray | None = None  # ... at the last look before the fingers closed

    def _once(self, kind: str, message: str, stamp: float, severity: str = "warning", **values: float) -> list[Event]:
        if kind in self._reported:
            return []
        self._reported.add(kind)
        return [Event(kind, message, severity, tuple(values.items()), stamp)]

    def observe(self, o: Observation) -> list[Event]:
        out: list[Event] = []
        moved = float(np.linalg.norm(o.container_position[:2] - self.resting_position[:2]))
        rise = float(o.container_position[2] - self.resting_position[2])
        self._max_rise = max(self._max_rise, rise) if o.state == "lift" else self._max_rise
        if o.state in _BEFORE_CLOSE:
            if o.robot_touches_container:
                out += self._once(ev.CONTACT_BEFORE_GRASP, f"robot touched the container during {o.state}", o.stamp)
            if moved > self.config.displaced_m:
                out += self._once(ev.CONTAINER_DISPLACED, f"container moved {moved * 1000:.0f} mm during {o.state}", o.stamp, moved_m=moved)
        if self._previous_state == "lift" and o.state != "lift":
            if self._max_rise >= self.config.lifted_m:
                out += self._once(ev.CONTAINER_LIFTED, f"container rose {self._max_rise * 1000:.0f} mm", o.stamp, "info", rise_m=self._max_rise)
            else:
                out += self._once(ev.GRASP_MISSED, f"the lift raised the container {self._max_rise * 1000:.0f} mm only", o.stamp, "error", rise_m=self._max_rise)
        if o.state in _CARRYING and ev.CONTAINER_LIFTED in self._reported and rise < self.config.dropped_m:
            out += self._once(ev.GRASP_LOST, f"container fell out of the hand during {o.state}", o.stamp, "error", rise_m=rise)
        if o.state == "close" and self._previous_state != "close":
            self._held_closed = self._held  # the last look before the fingers close
        if o.state == POUR and self._previous_state != POUR:
            out += self._held_turn(o)
        self._held = o.held_pose
        if o.state == POUR:
            self._max_tilt = max(self._max_tilt, o.container_tilt_deg)
        elif self._previous_state == POUR:
            out += self._pour_tilt(o.stamp, "")
        if o.tracking_error > self.config.tracking_rad:
            out += self._once(ev.TRACKING_ERROR, f"arm {o.tracking_error:.2f} rad off its command during {o.state}", o.stamp, error_rad=o.tracking_error)
        if o.robot_struck is not None and o.robot_struck[2] >= self.config.struck_n:
            link, what, force = o.robot_struck
            out += self._once(ev.ROBOT_STRUCK, f"{link} pressed on the {what.replace('_', ' ')} with {force:.0f} N "
                              f"during {o.state}", o.stamp, force_n=force, ball_pit=float(what == "ball_pit"))
        out += self._balls(o)
        self._previous_state = o.state
        return out

    def _held_turn(self, o: Observation) -> list[Event]:
        """How far the container had turned in the hand from the last look before the fingers
        closed to the first of the pour: about the hand's approach axis (+z; the turn closing
        fingers give what they pinch, `pipeline.kinematics.pinch`) and about the other two,
        against the turn the plan expected. Nothing without both looks (a log without the
        hand's pose, or a pour that did not follow a lift)."""
        if o.held_pose is None or self._held_closed is None or ev.CONTAINER_LIFTED not in self._reported:
            return []
        turn = Rotation.from_matrix(o.held_pose[:3, :3] @ self._held_closed[:3, :3].T).as_rotvec()
        about_z, other = float(np.degrees(turn[2])), float(np.degrees(np.hypot(turn[0], turn[1])))
        planned = self.planned_held_turn_deg
        expected = f"the plan expected {planned:+.0f}" if planned else "planned as carried rigidly"
        return self._once(ev.HELD_TURN, f"the container turned {about_z:+.0f} deg in the hand about its approach axis "
                          f"(and {other:.0f} deg about the others) between the grasp and the pour ({expected})",
                          o.stamp, "info", turn_deg=about_z, other_deg=other, planned_deg=planned)

    def _pour_tilt(self, stamp: float, note: str) -> list[Event]:
        planned = "" if math.isnan(self.planned_tilt_deg) else f" (the plan turned the hand {self.planned_tilt_deg:.0f})"
        return self._once(ev.POUR_TILT, f"the container tipped at most {self._max_tilt:.0f} deg in the pour{note}{planned}",
                          stamp, "info", max_tilt_deg=self._max_tilt, planned_tilt_deg=self.planned_tilt_deg)

    def close(self, stamp: float) -> list[Event]:
        """What is left to report when the episode ends at `stamp`: the pour's tilt, when it
        ended inside the pour (stopped once its balls had landed, or out of time)."""
        if self._previous_state != POUR:
            return []
        return self._pour_tilt(stamp, " before the episode ended in it")

    def _balls(self, o: Observation) -> list[Event]:
        out = []
        for i, (inside, in_pit) in enumerate(zip(o.balls_in_container, o.balls_in_pit)):
            if not inside and not in_pit and i not in self._balls_left:
                self._balls_left.add(i)
                out.append(self._left(o, i))
            # A ball in the container counts as carried even while the container dips into the
            # pit's volume (a large basket lowered over it): it has not landed there.
            if in_pit and not inside and (i not in self._balls_in_pit or i in self._balls_out_of_pit):
                again = " again" if i in self._balls_out_of_pit else ""
                self._balls_in_pit.add(i)
                self._balls_out_of_pit.discard(i)
                # Out of the container now, whether or not a look saw it between the two: a later
                # bounce above the pit's walls is not the ball leaving the container.
                self._balls_left.add(i)
                out.append(Event(ev.BALL_IN_PIT, f"ball {i} landed in the ball pit{again} during {o.state}", "info",
                                 (("ball", float(i)),), o.stamp))
            # Out of the pit's footprint, not merely above it (a bounce above the walls' top); each
            # time it does, after it has landed in the pit (again).
            if (i in self._balls_in_pit and i not in self._balls_out_of_pit and not in_pit and not inside
                    and self._outside_pit(o, i) > 0.0):
                self._balls_out_of_pit.add(i)
                out.append(Event(ev.BALL_LEFT_PIT, f"ball {i} bounced out of the ball pit during {o.state}", "warning",
                                 (("ball", float(i)),), o.stamp))
        return out

    def _outside_pit(self, o: Observation, i: int) -> float:
        """How far ball `i` lies outside the pit's footprint (m); NaN when the look has no positions."""
        if self.pit is None or o.ball_positions is None:
            return math.nan
        return self.pit.outside_m(o.ball_positions[i])

    def _left(self, o: Observation, i: int) -> Event:
        """Ball `i` has just left the container: where, and how far beside the pit that is."""
        severity = "warning" if o.state in _BEFORE_POUR else "info"
        message, values = f"ball {i} left the container during {o.state}", [("ball", float(i))]
        outside = self._outside_pit(o, i)
        if o.ball_positions is not None and math.isfinite(outside):  # finite: the pit and the positions known
            x, y, z = (float(v) for v in o.ball_positions[i])
            values += [("x", x), ("y", y), ("z", z), ("outside_pit_m", outside)]
            where = "over the ball pit" if outside == 0.0 else f"{outside * 1000:.0f} mm beside the ball pit"
            message += f", {where}"
        return Event(ev.BALL_LEFT_CONTAINER, message, severity, tuple(values), o.stamp)
