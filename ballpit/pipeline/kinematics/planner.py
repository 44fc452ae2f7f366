"""The paper's pour state machine as a pure script of Cartesian keyframes and segments.

States, in order: initial, settle, pregrasp, grasp, close, lift, move_to_pit, pour, unpour,
return, home. Each state is one or two segments: a hold, a joint-space move to a keyframe, or a
Cartesian path (a rigid motion of the hand). This module only does geometry; the kinematics stage
(`stage.py`) turns the script into joints with IK and times it.

Frames (all `world_from_*` 4x4 matrices):
- `grasp`: the target of the commanded link `panda_hand` at the grasp (fingers close along its
  y, approach along its +z): the stage's grasp pose (the end-effector frame) @ hand_offset.
- the grasp point: grasp @ Translation(-config.hand_offset). `hand_offset` is where the hand
  sits in the descriptor (end-effector) frame, so with the paper's (0, 0, -0.1) the grasp point
  is 10 cm ahead of the hand along the approach axis, between the finger pads. It is the default
  container point and defines the "handle" pour frame; the hand keyframes below do not depend
  on it.
- `pregrasp`: the grasp pose backed off by `pregrasp_distance` along its -z (approach) axis.
- `lift`: the grasp keyframe raised by `lift_height` along world z.
- `pit`: the lift keyframe moved rigidly so that the container point (the pour pivot) sits
  `pour_height` above the ball pit, and turned about world z by the change in bearing from the
  robot base (container -> pit), so that the arm keeps the same posture relative to its base.
- `pour`: the pit keyframe rotated by `pour_angle_deg` about `pour_axis` through the pivot
  (`hanging_pour_angle_deg` for a container that hangs under the hand, when set).
  `pour_axis_frame` "world" reads the axis in world axes; "base" in a frame with z up and x the
  horizontal direction from the robot base to the pivot, so (1, 0, 0) tips the container
  sideways as seen from the robot; "handle" in a frame with z up and x the horizontal direction
  from the pivot to the (carried) grasp point, so (1, 0, 0) turns the container about the line
  through its handle, the way a hand pours from a mug.
- `level`: the end of unpour, the reverse rotation, back at `pit`.
Return is a joint-space move back to the joints of `lift` (above the pick-up place, container
still held); home one to the home joints.

A container that hangs under the hand (`hangs_under_hand`: grasped above its opening's centre, as
a basket by the top of its arch) is also turned about the vertical through the container point
on the way to the pit, by the grip turn, so that the fingers' closing direction lies
`hanging_grip_deg` (15) off the base frame's x, the default pour axis. Its weight (0.2-0.6 N m of
torque about the grip at 90 degrees for the baskets) then loads the grip mostly about the closing
direction, which stays nearly horizontal. Measured in simulation (true arch grasp, oracle cloud,
50 baskets): not turned, so poured at whatever angle to the closing direction the grasp's yaw
gives, the arch turns between the pads (median 55 degrees), the fingers slide to one side, and
23 of 50 baskets never tip past 100 degrees, the ball still inside; turned to 15 degrees, they
stay within 7 degrees of the hand
(median; 22 at most) and every ball leaves during the pour. Exactly 0 is worse again: the ball
rolls out in the plane of the arch and comes to rest on the arch and the fingers (8 of 50). The
closing direction is a line, so the turn is taken modulo a half turn; the stage picks the one
its wrist (joint 7) has room for.

Held by the side of its arch (the grasp point at least `hanging_tip_offset` off the container
point's vertical), a hanging container is tipped away from that side: the pour axis's sign is
chosen so (`_tips_towards_grip`). Tipped towards it, the ball rolls to the arch's foot under the
fingers and can stay there: on seed 1218's 100 baskets, 9 of the 39 tipped that way failed and 1
of the 61 tipped away; a what-if of seed 2027's baskets without the rule broke 10 and fixed none.
With `tip_away` "all" the rule holds for every container, a mug or a bowl held by its handle
too: tipped towards its handle, a bowl's ball rolls out over the fingers and the arm and lands
beside the pit (seeds 2034 and 2035: all 7 bowl pours that missed the pit were tipped within 26
degrees of the handle's direction, which the base-frame axis gives when the handle points
along world x over the pit; what-ifs of seeds 2033-2035's bowls with it: 8 fixed, 0 broken).

A hanging container is also aimed by where its balls leave (`exit_aim`): with the fingers 15
degrees off the axis, its lip slopes along the axis at the deepest tilt, the balls roll to the low
end and leave there. The exit point (`exit_point`: the cloud's rim carried rigidly with the hand
to the pour keyframe, its lowest point) is brought over the pit's centre line by moving the pivot
along the axis. On the corpus's 33 cm basket it lay 15 cm along the axis, beside the pit: aimed,
4 of 5 poured instead of 2 (what-if from the recorded grasps); on seed 2027's procedural baskets,
1 fixed and 1 broken of 100. A hanging container is set back by its own lead,
`hanging_pour_lead` (0.04 m, against `pour_lead`'s 0.08 m): a big basket's lip lies far ahead
of its opening's centre; with the full lead the 33 cm basket dropped its ball into the pit's
footprint and still missed (9 of 24 misses of 100), and the smaller lead keeps more of them.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
from scipy.spatial.transform import Rotation

from ballpit.pipeline.kinematics.config import KinematicsConfig

STATES = (
    "initial",
    "settle",
    "pregrasp",
    "grasp",
    "close",
    "lift",
    "move_to_pit",
    "pour",
    "unpour",
    "return",
    "home",
)

# Below this horizontal length (m) a direction that defines a pour frame's x axis is too
# ill-defined to use (pivot above the base, grasp above the pivot); world x stands in.
_MIN_ARM = 0.01


def translation(offset: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, 3] = offset
    return out


def rotation_about(axis: np.ndarray, angle: float, pivot: np.ndarray) -> np.ndarray:
    """The world transform rotating by `angle` about the line through `pivot` along `axis`."""
    rot = np.eye(4)
    rot[:3, :3] = Rotation.from_rotvec(np.asarray(axis) / np.linalg.norm(axis) * angle).as_matrix()
    return translation(pivot) @ rot @ translation(-np.asarray(pivot))


@dataclass(frozen=True, eq=False)
class RigidMotion:
    """A world-frame screw applied to the hand: rotation by `angle` about `axis` through `pivot`,
    then `shift`. `at(s)` is the fraction `s` in [0, 1] of it, so paths are straight lines (no
    rotation) or arcs about the pivot (no shift)."""

    shift: np.ndarray
    axis: np.ndarray
    angle: float
    pivot: np.ndarray

    @staticmethod
    def straight(shift: np.ndarray) -> RigidMotion:
        return RigidMotion(np.asarray(shift, dtype=np.float64), np.array([0.0, 0.0, 1.0]), 0.0, np.zeros(3))

    def at(self, s: float) -> np.ndarray:
        return translation(s * self.shift) @ rotation_about(self.axis, s * self.angle, self.pivot)

    def hand_travel(self, start: np.ndarray) -> tuple[float, float]:
        """Path length (m) of the hand origin and rotation (rad) of the hand from `start`."""
        radius = np.linalg.norm(np.cross(self.axis / np.linalg.norm(self.axis), start[:3, 3] - self.pivot))
        return float(np.linalg.norm(self.shift) + abs(self.angle) * radius), abs(self.angle)


@dataclass(frozen=True, eq=False)
class Segment:
    """One part of a state. `motion` is "hold", "joint" (to keyframe `goal`) or "cartesian"
    (`path` applied to the hand pose at the segment's start, ending at keyframe `goal`).
    `gripper_width` (m) is the opening commanded by the segment's end, ramped linearly.
    `done` says, in words, what is true when it ends: the reason of the next transition.
    `base_turn` (rad) lets the stage seed the goal's IK with the start joints, joint 1 turned by it
    (and joint 7 by `wrist_turn`); `seed_from_home` seeds it with the home joints instead, for the
    first reach, whose start (the episode's initial joints) can be anything."""

    state: str
    motion: Literal["hold", "joint", "cartesian"]
    goal: str
    min_duration: float
    gripper_width: float
    done: str
    path: RigidMotion | None = None
    base_turn: float = 0.0
    wrist_turn: float = 0.0
    seed_from_home: bool = False


@dataclass(frozen=True, eq=False)
class PourScript:
    """Hand keyframes (`world_from_hand`, 4x4) by name and the segments, in order.
    Keyframes "initial", "return" and "home" are joint keyframes and have no Cartesian target.
    A Cartesian segment's path starts at the hand keyframe its previous segment ended at."""

    hands: dict[str, np.ndarray]
    segments: tuple[Segment, ...]
    pivot: np.ndarray
    pour_axis: np.ndarray
    hanging: bool = False  # the container hangs under the hand (see `hangs_under_hand`)
    grip_turn: float = 0.0  # rad about world z added on the way to the pit (`hanging_grip_deg`)
    aim: np.ndarray = field(default_factory=lambda: np.zeros(3))  # the pivot's move along the axis (`exit_aim`)
    pinched: bool = False  # planned for the container moved by the closing fingers (`pinch_turn`)


def _bearing(point: np.ndarray) -> float:
    return float(np.arctan2(point[1], point[0]))


def _horizontal_unit(vector: np.ndarray) -> np.ndarray | None:
    flat = np.asarray(vector, dtype=np.float64) * np.array([1.0, 1.0, 0.0])
    norm = np.linalg.norm(flat)
    return flat / norm if norm >= _MIN_ARM else None


def transformed(transform: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(N, 3) or (3,) points moved by the world transform `transform` (4, 4)."""
    return np.asarray(points, dtype=np.float64) @ transform[:3, :3].T + transform[:3, 3]


def _apply(transform: np.ndarray, point: np.ndarray) -> np.ndarray:
    return transform[:3, :3] @ point + transform[:3, 3]


def _pour_axis(config: KinematicsConfig, grasp_point: np.ndarray, pivot: np.ndarray) -> np.ndarray:
    """The pour axis in world axes, read in the frame `config.pour_axis_frame` names;
    `grasp_point` is where the grasp point is once over the pit."""
    axis = np.asarray(config.pour_axis, dtype=np.float64)
    if config.pour_axis_frame == "world":
        return axis / np.linalg.norm(axis)
    x = _horizontal_unit(pivot) if config.pour_axis_frame == "base" else _horizontal_unit(grasp_point - pivot)
    if x is None:
        x = np.array([1.0, 0.0, 0.0])
    z = np.array([0.0, 0.0, 1.0])
    axis = np.column_stack([x, np.cross(z, x), z]) @ axis
    return axis / np.linalg.norm(axis)


def _transport(lifted: np.ndarray, pivot: np.ndarray, extra_turn: float = 0.0) -> np.ndarray:
    """World transform taking the lifted container point to the pivot, turned about world z by
    the change in bearing from the robot base (plus `extra_turn`, rad)."""
    turn = _bearing(pivot) - _bearing(lifted) + extra_turn
    return translation(pivot) @ rotation_about(np.array([0.0, 0.0, 1.0]), turn, np.zeros(3)) @ translation(-lifted)


def pour_angle_deg(config: KinematicsConfig, hanging: bool) -> float:
    """The tilt of the pour (deg): `hanging_pour_angle_deg` for a container that hangs under the
    hand (`hangs_under_hand`) when set, else `pour_angle_deg`."""
    if hanging and config.hanging_pour_angle_deg is not None:
        return config.hanging_pour_angle_deg
    return config.pour_angle_deg


def hangs_under_hand(grasp_point: np.ndarray, container: np.ndarray, config: KinematicsConfig) -> bool:
    """Whether the container hangs under the hand: its grasp point lies at least
    `config.hanging_height` above the container point (the opening's centre) and within
    `config.hanging_radius` of it horizontally, as a basket held by its arch (a mug's or a
    bowl's handle lies beside the opening and below its rim). The grip then carries the whole
    turning load of the pour, and a parallel-jaw grip resists it unequally about different axes
    (see `hanging_grip_deg`)."""
    offset = np.asarray(grasp_point, dtype=np.float64) - np.asarray(container, dtype=np.float64)
    return bool(offset[2] >= config.hanging_height and np.hypot(offset[0], offset[1]) <= config.hanging_radius)


def _grip_turn(config: KinematicsConfig, hand: np.ndarray, above: np.ndarray) -> float:
    """The turn about world z (rad, within +-pi/2) that brings the fingers' closing direction of
    the hand pose `hand` over the pit `hanging_grip_deg` off the base frame's x axis (the
    horizontal direction from the robot base to the pit); 0 when the closing direction is
    (nearly) vertical and no turn about z changes it."""
    closing = _horizontal_unit(hand[:3, 1])
    radial = _horizontal_unit(above)
    if config.hanging_grip_deg is None or closing is None or radial is None:
        return 0.0
    target = _bearing(radial) + np.deg2rad(config.hanging_grip_deg)
    # A line, not a direction: the closing direction and its opposite are the same grip.
    return float((target - _bearing(closing) + np.pi / 2) % np.pi - np.pi / 2)


def _tip_direction(axis: np.ndarray, angle_deg: float) -> np.ndarray:
    """The horizontal direction an upright opening tips towards when turned by `angle_deg`
    about `axis`: the way the balls leave it, rolling out with some speed."""
    up = rotation_about(axis, np.deg2rad(angle_deg), np.zeros(3))[:3, :3] @ np.array([0.0, 0.0, 1.0])
    horizontal = np.array([up[0], up[1], 0.0])
    norm = np.linalg.norm(horizontal)
    return horizontal / norm if norm > 1e-9 else np.zeros(3)


def _grip_off_vertical(grip_offset: np.ndarray, config: KinematicsConfig) -> bool:
    """Whether a grasp point (`grip_offset`: minus the container point) lies at least
    `config.hanging_tip_offset` off the container's vertical, the condition of the tip-away rule
    (never, with the rule off)."""
    return config.hanging_tip_offset is not None and bool(np.hypot(grip_offset[0], grip_offset[1]) >= config.hanging_tip_offset)


def _tips_towards_grip(config: KinematicsConfig, axis: np.ndarray, angle_deg: float, grip_offset: np.ndarray) -> bool:
    """Whether pouring by `angle_deg` about `axis` tips the opening towards the side of the
    container its grasp point is on (`grip_offset`: grasp point minus container point, over the
    pit) when that point lies at least `config.hanging_tip_offset` off the container's vertical:
    a basket held by the side of its arch, or (`tip_away` "all") a mug or a bowl held by its
    handle. Tipped that way the balls roll towards the arch's foot or over the fingers (see the
    module's docstring)."""
    side = _horizontal_unit(grip_offset)
    if side is None or not _grip_off_vertical(grip_offset, config):
        return False
    return float(_tip_direction(axis, angle_deg) @ side) > 0.0


def hand_keyframes(
    grasp: np.ndarray,
    grasp_point: np.ndarray,
    container: np.ndarray,
    pit_position: np.ndarray,
    config: KinematicsConfig,
    hanging: bool = False,
    grip_half_turns: int = 0,
    reverse_pour: bool = False,
    aim: np.ndarray | None = None,
) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray, float]:
    """Hand keyframes by name, the pour pivot, the pour axis (world) and the grip turn (rad,
    about world z on the way to the pit), from the grasp pose (world_from_hand) and the world
    points of the grasp and of the container; `hanging` says whether the container hangs under
    the hand (`hangs_under_hand`), `grip_half_turns` and `reverse_pour` as in
    `build_pour_script`; `aim` (3,) moves the pivot by that much (`exit_aim`)."""
    lift = translation(np.array([0.0, 0.0, config.lift_height]))
    hands = {
        "pregrasp": grasp @ translation(np.array([0.0, 0.0, -config.pregrasp_distance])),
        "grasp": grasp,
        "lift": lift @ grasp,
    }
    above = pit_position + np.array([0.0, 0.0, config.pour_height])
    lifted = _apply(lift, container)
    turned = hanging and config.hanging_grip_deg is not None
    grip_turn = 0.0
    if turned:
        grip_turn = _grip_turn(config, _transport(lifted, above) @ lift @ grasp, above) + grip_half_turns * np.pi
    angle = pour_angle_deg(config, hanging)
    # The axis is read with the container above the pit; the pivot is then set back against
    # the way the opening tips, and the container poured about that same axis through it.
    over_pit = _transport(lifted, above, grip_turn) @ lift
    carried = _apply(over_pit, grasp_point)
    axis = _pour_axis(config, carried, above)
    if (hanging or config.tip_away == "all") and _tips_towards_grip(config, axis, angle, carried - above):
        axis = -axis
    if reverse_pour:
        axis = -axis
    lead = config.hanging_pour_lead if hanging and config.hanging_pour_lead is not None else config.pour_lead
    pivot = above - lead * _tip_direction(axis, angle)
    if aim is not None:
        pivot = pivot + aim
    if turned:
        # Turned for the bearing of `above`, not of the pivot set back from it, so that the
        # closing direction lies exactly along the axis read there.
        grip_turn -= _bearing(pivot) - _bearing(above)
    carry = _transport(lifted, pivot, grip_turn) @ lift
    hands["pit"] = carry @ grasp
    hands["pour"] = rotation_about(axis, np.deg2rad(angle), pivot) @ hands["pit"]
    hands["level"] = hands["pit"]
    return hands, pivot, axis, grip_turn


@dataclass(frozen=True, eq=False)
class PourVariant:
    """One equivalent way to do the pour: the grasp frame to use and the config to plan with.
    `label` is empty for the grasp and config as given."""

    label: str
    grasp: np.ndarray
    config: KinematicsConfig
    reverse_pour: bool = False  # the pour axis negated (`build_pour_script`)


def pour_variants(grasp_pose: np.ndarray, config: KinematicsConfig,
                  container_position: np.ndarray | None = None) -> list[PourVariant]:
    """The variants the stage tries, in order, until one plans without errors.

    The Panda's fingers are symmetric about the hand's z axis, so the grasp turned by 180 deg
    about it holds the handle the same way but can spare the wrist (joint 7) a limit; and the
    container empties just as well tipped the other way about the pour axis. Except when it is
    held by a handle off its vertical and the tip-away rule tips it away from it
    (`tips_away_from_grip`): tipped the other way it pours over the fingers. Such a container
    (`container_position` (3,), as in `build_pour_script`) is first poured about the axis turned
    90 deg about the vertical (`try_across_pour`; the rule picks that axis's sign too), and only
    then about the reversed one.
    """
    grasp = np.asarray(grasp_pose, dtype=np.float64)
    turned = turned_grasp(grasp)
    variants = [PourVariant("", grasp, config)]
    if config.try_turned_grasp:
        variants.append(PourVariant("grasp turned 180 deg about its approach axis", turned, config))
    across_axis = np.array([-config.pour_axis[1], config.pour_axis[0], config.pour_axis[2]])
    if (config.try_across_pour and np.hypot(*across_axis[:2]) > 1e-9
            and tips_away_from_grip(grasp, config, container_position)):
        across = config.model_copy(update={"pour_axis": tuple(float(v) for v in across_axis)})
        variants.append(PourVariant("pour axis turned 90 deg about the vertical", grasp, across))
        if config.try_turned_grasp:
            variants.append(PourVariant("grasp turned and pour axis turned 90 deg about the vertical", turned, across))
    if config.try_reversed_pour:
        variants.append(PourVariant("pour axis reversed", grasp, config, reverse_pour=True))
    if config.try_turned_grasp and config.try_reversed_pour:
        variants.append(PourVariant("grasp turned and pour axis reversed", turned, config, reverse_pour=True))
    return variants


def turned_grasp(grasp_pose: np.ndarray) -> np.ndarray:
    """The grasp (world_from_hand) turned 180 deg about the hand's approach axis: the symmetric
    fingers hold the same way (`pour_variants`)."""
    return np.asarray(grasp_pose, dtype=np.float64) @ rotation_about(np.array([0.0, 0.0, 1.0]), np.pi, np.zeros(3))


def tips_away_from_grip(grasp: np.ndarray, config: KinematicsConfig, container_position: np.ndarray | None) -> bool:
    """Whether the pour of a container that does not hang under the hand, held at `grasp`
    (world_from_hand) with its container point at `container_position`, is tipped away from its
    grip by `tip_away` "all": its grasp point lies `hanging_tip_offset` or more off its vertical
    (a handle). False without a container point."""
    if container_position is None or config.tip_away != "all":
        return False
    grasp_point = _apply(np.asarray(grasp, dtype=np.float64), -np.asarray(config.hand_offset, dtype=np.float64))
    container = np.asarray(container_position, dtype=np.float64)
    return not hangs_under_hand(grasp_point, container, config) and _grip_off_vertical(grasp_point - container, config)


def exit_point(hands: dict[str, np.ndarray], rim: np.ndarray) -> np.ndarray:
    """Where the balls leave the opening: its lowest rim point (`rim` (N, 3), world points of the
    rim at the grasp) at the deepest tilt, the container carried rigidly with the hand from the
    grasp keyframe to the pour keyframe."""
    moved = transformed(hands["pour"] @ np.linalg.inv(hands["grasp"]), rim)
    return moved[int(np.argmin(moved[:, 2]))]


def build_pour_script(
    grasp_pose: np.ndarray,
    ball_pit_position: np.ndarray,
    config: KinematicsConfig,
    container_position: np.ndarray | None = None,
    grip_half_turns: int = 0,
    reverse_pour: bool = False,
    rim: np.ndarray | None = None,
    pinch: np.ndarray | None = None,
    hold_turn: float = 0.0,
) -> PourScript:
    """The keyframes and segments of one pour.

    `grasp_pose` is world_from_hand (4, 4) at the grasp; `container_position` (3,) the point of
    the held container that is brought over the pit and pivoted about (its centre, e.g. from the
    point cloud), by default the grasp point; `ball_pit_position` (3,) the pit's base position.
    `grip_half_turns` adds that many half turns (pi) to the grip turn of a hanging container: the
    closing direction is a line, so each is as good an alignment, and the stage picks the one
    its wrist has room for. `reverse_pour` negates the pour axis the rules above choose (the
    "pour axis reversed" variant). `rim` (N, 3): world points of the container's rim at the grasp
    (`pour_point.rim_points`), for `config.exit_aim`: the pivot is then moved along the pour axis
    until the predicted exit point (`exit_point`) lies over the pit's centre line across it.
    `pinch` (4, 4): the world transform the closing fingers give the container (`pinch.Pinch`);
    when `config.pinch_turn` applies to it (a hanging container, or "all"), the container point
    and the rim are moved by it before the pour is planned. Whether the container hangs is
    judged before that move. `hold_turn` (rad): the container has turned by so much in the hand
    about its approach axis (the second look measured it): the hand is turned back by as much
    from the pit on (the keyframes pit, pour and level, and joint 7 in the transport's IK seed),
    so that the container is where the pour as planned for the grasp puts it.
    """
    grasp = np.asarray(grasp_pose, dtype=np.float64)
    grasp_point = _apply(grasp, -np.asarray(config.hand_offset, dtype=np.float64))
    container = grasp_point if container_position is None else np.asarray(container_position, dtype=np.float64)
    hanging = container_position is not None and hangs_under_hand(grasp_point, container, config)
    pinched = pinch is not None and (config.pinch_turn == "all" or (config.pinch_turn == "hanging" and hanging))
    if pinched:
        assert pinch is not None
        container = _apply(pinch, container)
        rim = None if rim is None else transformed(pinch, rim)
    pit = np.asarray(ball_pit_position, dtype=np.float64)
    hands, pivot, axis, grip_turn = hand_keyframes(grasp, grasp_point, container, pit, config, hanging,
                                                   grip_half_turns, reverse_pour)
    aim = np.zeros(3)
    along = _horizontal_unit(axis)
    aimed = config.exit_aim == "all" or (config.exit_aim == "hanging" and hanging)
    if aimed and rim is not None and len(rim) and along is not None:
        # The aim moves the pivot, which turns the transport a little (the bearing of the pivot):
        # two corrections bring the exit point within a fraction of a millimetre of the line.
        for _ in range(2):
            aim = aim - float((exit_point(hands, rim) - pit) @ along) * along
            hands, pivot, axis, grip_turn = hand_keyframes(grasp, grasp_point, container, pit, config, hanging,
                                                           grip_half_turns, reverse_pour, aim)
    segments = _segments(config, hands, pivot, axis, grip_turn, pour_angle_deg(config, hanging))
    if hold_turn:
        back = rotation_about(np.array([0.0, 0.0, 1.0]), -hold_turn, np.zeros(3))  # in the hand's frame
        hands = {name: pose @ back if name in ("pit", "pour", "level") else pose for name, pose in hands.items()}
        # joint 7 turns the hand about its own z: the transport's IK seed takes the turn back there
        segments = tuple(replace(seg, wrist_turn=seg.wrist_turn - hold_turn) if seg.state == "move_to_pit" else seg
                         for seg in segments)
    return PourScript(hands, segments, pivot, axis, hanging, grip_turn, aim, pinched)


def _segments(config: KinematicsConfig, hands: dict[str, np.ndarray], pivot: np.ndarray, axis: np.ndarray,
              grip_turn: float, angle_deg: float):
    d = config.durations
    # The transport is a pure turn about world z: R_pit = Rz(turn) R_lift; the grip turn is
    # left to the wrist (joint 7, whose axis is the hand's z) in the IK seed, the rest to the base.
    turn_matrix = hands["pit"][:3, :3] @ hands["lift"][:3, :3].T
    turn = float(np.arctan2(turn_matrix[1, 0], turn_matrix[0, 0]))
    wrist = grip_turn * float(hands["lift"][2, 2])
    opened, closed = config.gripper_open_width, config.gripper_closed_width
    angle = np.deg2rad(angle_deg)
    approach = RigidMotion.straight(hands["grasp"][:3, 3] - hands["pregrasp"][:3, 3])
    lift = RigidMotion.straight(np.array([0.0, 0.0, config.lift_height]))
    tilt = RigidMotion(np.zeros(3), axis, angle, pivot)
    untilt = RigidMotion(np.zeros(3), axis, -angle, pivot)
    return (
        Segment("initial", "hold", "initial", d.initial_s, opened, "gripper open"),
        Segment("settle", "hold", "initial", d.settle_s, opened, f"objects settled (waited {d.settle_s:g} s)"),
        Segment("pregrasp", "joint", "pregrasp", d.pregrasp_s, opened, "at the pre-grasp pose", seed_from_home=True),
        Segment("grasp", "cartesian", "grasp", d.grasp_s, opened, "at the grasp pose", approach),
        Segment("close", "hold", "grasp", d.close_s, closed, "gripper closed"),
        Segment("lift", "cartesian", "lift", d.lift_s, closed, f"lifted {config.lift_height:g} m", lift),
        Segment("move_to_pit", "joint", "pit", d.move_to_pit_s, closed, "over the ball pit",
                base_turn=turn - grip_turn, wrist_turn=wrist),
        Segment("pour", "cartesian", "pour", d.pour_s, closed, "tilted", tilt),
        Segment("pour", "hold", "pour", d.pour_hold_s, closed, f"poured (held {d.pour_hold_s:g} s)"),
        Segment("unpour", "cartesian", "level", d.unpour_s, closed, "tilted back", untilt),
        Segment("unpour", "hold", "level", d.unpour_hold_s, closed, f"level again (waited {d.unpour_hold_s:g} s)"),
        Segment("return", "joint", "return", d.return_s, closed, "back above the pick-up place"),
        Segment("home", "joint", "home", d.home_s, closed, "at the home joints"),
    )
