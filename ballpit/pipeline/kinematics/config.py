"""Config of the kinematics stage (differential IK and the pour state machine).

Frames and offsets (see `ballpit.pipeline.kinematics.planner` for the full story):
- the grasp pose is `world_from_hand`, the target of the commanded link `panda_hand` (fingers
  close along its y, approach along its +z), as the grasping stage outputs it;
- `hand_offset` is where `panda_hand` sits in the descriptor (end-effector) frame of L-NDF:
  world_from_hand = world_from_ee @ Translation(hand_offset). The paper's (0, 0, -0.1) puts the
  grasp point 10 cm ahead of the hand along the approach axis, about where the Panda's finger
  pads close (0.1034 m ahead of `panda_hand`). Kinematics only uses it to locate that point.
"""

import math
from typing import Literal

from pydantic import Field, field_validator

from ballpit.configbase import Section
from ballpit.pipeline.robot import READY, Joints7

Vec3 = tuple[float, float, float]


class StateDurations(Section):
    """Shortest time (s) of each part of the pour. Motions last longer when the joint, linear or
    angular speed limits demand it; holds last exactly this long."""

    initial_s: float = Field(0.5, ge=0.0)  # hold at the initial joints while the gripper opens
    settle_s: float = Field(1.0, ge=0.0)  # wait for the container and balls to settle
    pregrasp_s: float = Field(2.5, ge=0.0)  # joint-space move to the pre-grasp pose
    grasp_s: float = Field(1.5, ge=0.0)  # straight approach along the hand's +z
    close_s: float = Field(1.0, ge=0.0)  # gripper closing, arm still
    lift_s: float = Field(1.5, ge=0.0)  # straight up
    move_to_pit_s: float = Field(3.0, ge=0.0)  # joint-space move over the ball pit
    pour_s: float = Field(2.0, ge=0.0)  # tilt about the pour axis
    pour_hold_s: float = Field(2.0, ge=0.0)  # hold tilted while the balls fall out
    unpour_s: float = Field(2.0, ge=0.0)  # tilt back
    unpour_hold_s: float = Field(1.0, ge=0.0)  # wait until level and still
    return_s: float = Field(3.0, ge=0.0)  # joint-space back above the pick-up place
    home_s: float = Field(3.0, ge=0.0)  # joint-space to the home joints


class KinematicsConfig(Section):
    # Differential IK.
    damping: float = Field(0.05, gt=0.0)
    max_joint_velocity: float = Field(1.5, gt=0.0)  # rad/s, caps the URDF limit of every joint
    joint_limit_margin: float = Field(0.02, ge=0.0, le=0.2)  # rad kept clear of each URDF limit
    posture_gain: float = Field(0.05, ge=0.0, le=1.0)  # null-space pull per keyframe iteration
    tracking_posture_gain: float = Field(0.5, ge=0.0, le=10.0)  # 1/s, along Cartesian paths
    home_joints: Joints7 = READY  # the posture of the null-space term and the home state
    ik_position_tolerance_mm: float = Field(1.0, gt=0.0)
    ik_rotation_tolerance_deg: float = Field(1.0, gt=0.0)
    ik_max_iterations: int = Field(200, ge=1, le=10000)
    ik_max_step: float = Field(0.2, gt=0.0, le=1.0)  # rad per keyframe iteration
    ik_restarts: int = Field(8, ge=0, le=256)  # random initial guesses when the seed fails
    ik_seed: int = Field(0, ge=0)  # seeds those guesses
    tracking_iterations: int = Field(2, ge=1, le=20)  # IK steps per trajectory sample on paths
    manipulability_threshold: float = Field(0.01, ge=0.0)

    # Trajectory.
    # 40 Hz divides the world's 240 Hz, so every plan sample falls on a simulation step.
    trajectory_rate_hz: float = Field(40.0, ge=5.0, le=1000.0)
    max_linear_speed: float = Field(0.2, gt=0.0)  # m/s of the hand on Cartesian paths
    max_angular_speed: float = Field(1.0, gt=0.0)  # rad/s of the hand on Cartesian paths

    # Geometry of the pour (metres, world frame unless noted).
    hand_offset: Vec3 = (0.0, 0.0, -0.1)  # panda_hand in the end-effector (descriptor) frame
    pregrasp_distance: float = Field(0.10, ge=0.0, le=0.5)  # back-off along the approach axis
    lift_height: float = Field(0.20, ge=0.0, le=1.0)
    pour_height: float = Field(0.30, ge=0.0, le=1.5)  # container point above the ball pit
    # The pivot is set back this far (m) against the way the opening tips: balls roll out of a
    # tilting container with some speed and land ahead of where they left it.
    pour_lead: float = Field(0.08, ge=0.0, le=0.5)
    # The lead of a container that hangs under the hand (see `hanging_radius`: a basket held by its
    # arch); None: `pour_lead`. A big basket's lip lies far ahead of its opening's centre: with
    # the lead of 0.08 m, 9 of the 33 cm corpus basket's 24 missed pours (of 100) had dropped the
    # ball inside the pit's footprint and it did not stay; 10 fell beside the pit along the pour
    # axis, which the smaller lead did not mend. Chosen in session 23 on that
    # basket (corpus seed 7, 100 episodes, what-ifs from kinematics: 0.06 +7, 0.04 +16, 0.02 +15,
    # 0 +15 net of 100) and pre-registered; on fresh data: that basket at seed 12 54 -> 69 of 100
    # (18 fixed, 3 broken), real-size Table II at seed 2060 baskets 77 -> 81 (4 / 0), compact
    # Table II at 2061 baskets 99 -> 100 (1 / 0), the corpus at seed 13 baskets 25 -> 26 of 30
    # (1 / 0). Mugs and bowls held by a handle do not hang: their plans are the same bits.
    hanging_pour_lead: float | None = Field(0.04, ge=0.0, le=0.5)
    pour_angle_deg: float = Field(120.0, ge=0.0, le=180.0)
    # The tilt (deg) of a container that hangs under the hand (see `hanging_radius`); None:
    # `pour_angle_deg`. A basket held by its arch turns in the grip under its own weight as it
    # tips (the pads hold it by friction): at eval seed 2084 the real-size
    # baskets that kept their ball (9) had turned 30-106 deg in the hand by the end of the hold
    # (7 of them 40-61) and tipped 50-92 deg while the hand turned 120; those that poured had
    # tipped 94-139 by their end (9 in 10 over 112), turning a median 11 deg. 140 chosen
    # in session 33 on real-size baskets of the train split (seeds 3010-3011, what-ifs from
    # kinematics: 3 fixed, 0 broken of 160; 155 and 170 broke 2 each) and pre-registered: real-
    # size baskets at eval 2085 93 -> 95 (4 fixed, 2 broken), 2086 88 -> 89 (1 / 0), compact
    # baskets at 2087 100 -> 99 (0 / 1), the corpus at seed 27 the same on every mesh; mugs and
    # bowls do not hang, their plans are the same bits. Small: 5 fixed, 3 broken of 315 fresh
    # basket episodes. What it breaks: a ball that leaves at 143-154 deg can come to rest on the
    # hand. None: `pour_angle_deg`.
    hanging_pour_angle_deg: float | None = Field(140.0, ge=0.0, le=180.0)
    pour_axis: Vec3 = (1.0, 0.0, 0.0)
    pour_axis_frame: Literal["world", "base", "handle"] = "base"
    # A container hanging under the hand (its grasp point at least `hanging_height` m above the
    # container point and within `hanging_radius` m of it horizontally: a basket held by its arch,
    # at the top or on a side) leaves the whole turning load of the pour to the grip. It is turned about the vertical on the way to the pit
    # so that the fingers' closing direction lies `hanging_grip_deg` off the base frame's x (the
    # horizontal from the robot base to the pit), which is the pour axis by default; None leaves
    # it as it comes. Near 0 the grip holds best; exactly 0 rolls the balls out in the plane of
    # an arch over the opening, onto it (see `ballpit.pipeline.kinematics.planner`).
    # 0 m: nothing counts as hanging. Measured on logs: baskets' grasp points lie 38-89 mm above
    # the container point and up to 62 mm beside it (the grasp stage takes the arch's side as
    # often as its top); mugs' and bowls' lie 3-40 mm below it. 0.015 m (the arch's top only)
    # poured 69 of 80 train-split baskets, 0.08 m 73 of 80. Real-size baskets reach further: over
    # eval 2081, 2083-2086 the 69 of 500 held more than 8 cm beside the opening's centre (the side
    # of a big arch, 4-9 cm above the opening), so not hanging, poured 74 %, the hanging ones 93 %.
    # 0.12 (session 34): on runs already read (train 3010-3011, eval 2085, 2086, 2088, 2089) 10 fixed, 3 broken
    # of 560; pre-registered fresh, real-size baskets at eval 2091 94 -> 95 and 2092 92 -> 93
    # (2 fixed, 0 broken), compact baskets at 2093 and the corpus at seed 29 unchanged (0 / 0).
    # Small, as the counts say. Mugs' and bowls' grasp points lie below the opening: their plans
    # are the same bits.
    hanging_radius: float = Field(0.12, ge=0.0, le=0.2)
    hanging_height: float = Field(0.02, ge=0.0, le=0.5)
    hanging_grip_deg: float | None = Field(15.0, ge=-90.0, le=90.0)
    # A hanging container whose grasp point lies at least this far (m) off its vertical (horizontally
    # from the container point: a basket held by the side of its arch) is poured with the opening
    # tipped away from that side (the pour axis negated if need be). Tipped towards it, the balls roll
    # to the arch's foot under the fingers: on Table II's seed-1218 baskets, 9 of the 39 tipped
    # towards the grasp side failed, 1 of the 61 tipped away. None: the axis as configured.
    hanging_tip_offset: float | None = Field(0.015, ge=0.0, le=0.2)
    # Which containers that rule tips away from their grip: "hanging" ones only, or "all" (a mug
    # or a bowl held by its handle too, which lies beside the opening, well off its vertical).
    # Tipped towards its handle, a bowl's ball rolls out over the fingers and the arm: all 7 bowl
    # pours that missed the pit at seeds 2034 and 2035 were tipped within 26 degrees of the
    # handle's direction. "all" (session 11), as what-ifs from the recorded grasps: bowls of seeds
    # 2033-2035 8 fixed, 0 broken; mugs and baskets of 2034 0 fixed, 0 broken. A pour planned
    # with the reversed-axis variant (`try_reversed_pour`) would tip the other way again, so for a
    # container this rule tips away (and that does not hang) the across variants come first.
    tip_away: Literal["hanging", "all"] = "all"
    # Where the balls leave: the opening's lowest rim point at the deepest tilt (the cloud's rim
    # carried rigidly with the hand). The grip turn of a hanging container leaves its lip sloping
    # along the pour axis, so the balls roll to the lip's low end and leave there: on a 33 cm
    # basket 15 cm along the axis from the pivot, beside the pit (external-mesh corpus, session
    # 8). "hanging": the pivot of a hanging container is moved along the axis until that point
    # lies over the pit's centre line; "all": every container's; "off": the pivot as above.
    exit_aim: Literal["off", "hanging", "all"] = "hanging"
    # Closing fingers turn what they pinch into line with their pads (and centre it), and the
    # container turns with it once lifted (`ballpit.pipeline.kinematics.pinch`): "hanging"
    # plans the pour of a hanging container (its pivot and the rim the exit aim reads) with the
    # container moved so, predicted from the cloud between the pads; "all" every container's;
    # "off" (the default) takes it as carried rigidly from the grasp. Session 28: on the 33 cm
    # corpus basket (corpus seed 7, the dev set) "hanging" poured 77 of 100 against 69 (12
    # fixed, 4 broken); its pre-registered fresh tests: corpus seed 19 baskets 28 -> 29 of 30,
    # compact baskets at eval seed 2063 100 -> 100, real-size baskets at 2064 84 -> 83 (3 / 4);
    # a second round, corpus seed 21 24 -> 25, compact 2065 99 -> 99, real-size 2066 81 -> 78
    # (3 / 6): the real-size runs failed "fixed >= broken" both times, so it is not the default
    # (`grasping.align` turns the grasp instead, so that the container does not turn). The pads' half extent (m)
    # along the approach axis (the points read lie within that of the grasp point, and within
    # half the open width of the axis), and how many points with how clear a direction (the
    # ratio of the two principal spreads) a prediction needs.
    pinch_turn: Literal["off", "hanging", "all"] = "off"
    # What the re-planned pour does with the held container's move in the hand that the second
    # look measured (`held.enabled`, `stage.plan_held`): "turn" plans the pour for the container
    # turned about the approach axis by as much (the rest of the move is mostly its swing about
    # the pads' axis, a pendulum the hanging rules plan for, and the pour meets it swung
    # otherwise); "whole" for the whole measured move; "undo" keeps the first plan and turns the
    # hand back by the measured turn from the pit on, so that the container is poured where that
    # plan put it. Session 31, real-size baskets (paired what-ifs against the second look off):
    # "whole" at eval 2072 (dev) 89 -> 93 (7 fixed, 3 broken); "turn" at 2072 89 -> 94 (7 / 2),
    # compact baskets at 2068 98 -> 98, but at fresh 2077 90 -> 86 (2 / 6: pre-registered, failed).
    held_motion: Literal["turn", "whole", "undo"] = "turn"
    pinch_depth: float = Field(0.02, gt=0.0, le=0.1)
    pinch_min_points: int = Field(20, ge=3, le=100000)
    pinch_min_elongation: float = Field(2.0, ge=1.0, le=100.0)
    # The arm over the pit: tipping a container about its opening swings the hand around that
    # point, and a container held high above its opening (a big basket by its arch's top) takes
    # the wrist down with it, into the ball pit's walls or the floor (measured on real-size
    # baskets grasped at the arch's top: the arm 0.2 rad off its command, the joints at their
    # torque limits, panda_link5 and link6 pressed on the pit and the floor). With
    # `min_arm_height` set, a plan whose arm comes lower than that during the pour and back
    # (`arm_lowest`: the joint axes' line from joint 3 to the hand less `arm_radius`, and the
    # hand's two ends less `hand_radius`; world z, m) is planned again with the pour raised by
    # the shortfall (`pour_height`, by at most `max_pour_raise`), kept when it plans without
    # errors; a "pour_raised" info event says by how much. None: the pour height as given.
    # 0.12 (the pit's walls) is the default since session 30, by its pre-registered test on fresh
    # runs (what-ifs from kinematics, paired): real-size baskets at eval seed 2075 94 -> 95 / 100
    # (1 fixed, 0 broken; arm strikes on the pit 7 -> 0, 10 plans raised), compact baskets at 2076
    # 100 -> 100 (strikes 3 -> 0), real-size mugs and bowls of 2073 unchanged (200 episodes); dev:
    # real-size baskets at 2072 0 / 0, at 2073 86 -> 90 (5 / 1).
    min_arm_height: float | None = Field(0.12, ge=-1.0, le=1.5)
    max_pour_raise: float = Field(0.25, ge=0.0, le=1.0)
    arm_radius: float = Field(0.08, ge=0.0, le=0.3)
    hand_radius: float = Field(0.03, ge=0.0, le=0.3)
    # The move to the pit is a joint-space move (quintic in the joints), whose ends put the hand
    # where the script says and whose middle leaves its orientation free: when the pit's joints lie
    # far from the lift's (in eval 2088-0063's, joint 1 moves 1.4 rad, joints 2 and 3 about 3),
    # the hand tilts on the way: over the real-size baskets of eval 2088, 2089, 2091, 2092, 2094
    # and 2095 more than 40 deg in 19 of 600 transports, up to 167 (a basket hanging by its arch
    # swings under it), and 8 of those 19 failed (a ball spilled, the basket slipped, swung or
    # missed the pit); of the 13 between 10 and 40 deg none failed, of the 568 under 10 deg 26
    # (4.6 %). With `max_transport_tilt_deg` set, a move whose hand tilts more than that (world z
    # as the hand sees it, against the lift) is planned instead along a level path
    # near it (`stage.level_path`: each of `transport_waypoints` points of the joint line moved
    # until the hand is level and where the line puts it), kept when every point gets there
    # without a jump (where the arm turns over, 75-175 deg, none does); a "transport_levelled"
    # info event says which. None (the default): the joint move as it comes. Session 35, what-ifs
    # from kinematics, paired: dev (eval 2091, 2092, 2094, 2095 real-size baskets) 2 fixed, 0
    # broken of 400 at 45 and at 30, compact baskets (2096) and real-size mugs and bowls (2097)
    # 0 / 0; pre-registered fresh at 45: real-size baskets at eval 2098-2099 0 fixed, 1 broken of
    # 200 (2098-0099: levelled, the basket then slipped out of the hand on the way), compact
    # baskets (2100) and real-size mugs and bowls (2101) 0 / 0. Failed its rule (+2): not the
    # default. Of the transports over 45 deg in those 1200 episodes, the 16 levelled poured 11
    # without it, 12 with; the 10 where the arm turns over (no level path) poured 2: those are
    # what is left, and want another grasp or posture, not a path.
    max_transport_tilt_deg: float | None = Field(None, ge=0.0, le=180.0)
    transport_waypoints: int = Field(80, ge=2, le=1000)
    # Equivalent variants tried, in turn, when the pour as given does not plan without errors.
    try_turned_grasp: bool = True  # the grasp turned 180 deg about its approach axis
    try_reversed_pour: bool = True  # the pour axis negated
    # The pour axis turned 90 deg about the vertical (the tip-away rule then picks its sign), for
    # a container that does not hang under the hand and that `tip_away` tips away from its grip:
    # tried before the reversed axis, which would tip it towards its handle. Seed 2038's one bowl
    # miss was planned with the reversed axis (the pour as given and the turned grasp each had an
    # IK error), tipped towards the handle, its ball left on the arm.
    try_across_pour: bool = True
    gripper_open_width: float = Field(0.08, ge=0.0, le=0.08)
    gripper_closed_width: float = Field(0.0, ge=0.0, le=0.08)

    durations: StateDurations = Field(default_factory=StateDurations)

    @field_validator("pour_axis")
    @classmethod
    def _axis_has_a_direction(cls, axis: Vec3) -> Vec3:
        if math.hypot(*axis) < 1e-9:
            raise ValueError("the pour axis must not be the zero vector")
        return axis
