"""The kinematics stage: grasp pose + container cloud + initial joints -> a timed, executable pour plan.

`plan_episode` is a pure function (no simulator, no global state, deterministic): it scripts the
pour (`planner.build_pour_script`), solves the joint keyframes with damped-least-squares IK, tracks
the Cartesian paths (approach, lift, pour, unpour) with differential IK at the trajectory rate,
interpolates joint-space moves with a quintic (zero velocity and acceleration at both ends), and
reports what went wrong as events instead of raising: a keyframe or path IK did not converge, a
joint sat at its limit, the manipulability fell below the threshold.

The plan is meant to be executed open-loop by a position controller: `trajectory` holds, on a
uniform time grid, the 7 arm joints and the two finger joints (each half the gripper width), and
`states` the state machine's state at every sample; `sample(t)` interpolates between samples for
a controller that runs faster than the plan.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.spatial.transform import Rotation

from ballpit.log import events as kinds
from ballpit.log.types import Event, JointTrajectory, PlannerTransition, PointCloud, Pose
from ballpit.pipeline.kinematics.config import KinematicsConfig
from ballpit.pipeline.kinematics.ik import IKOptions, manipulability, solve_ik, solve_ik_restarts
from ballpit.pipeline.kinematics.pinch import Pinch, pinch_motion
from ballpit.pipeline.kinematics.planner import (
    PourScript,
    RigidMotion,
    Segment,
    build_pour_script,
    pour_variants,
    translation,
    turned_grasp,
)
from ballpit.pipeline.kinematics.pour_point import pour_point, rim_points
from ballpit.pipeline.robot import ARM_JOINTS, FINGER_JOINTS, PandaArm, gripper_width_to_fingers

# A joint is "at its limit" when it is this close (rad) to the bound IK clips to.
_AT_LIMIT = 1e-6


@dataclass(frozen=True, eq=False)
class Keyframe:
    """A pose the plan reaches at `stamp`, at the end of a motion of `state`.

    `hand_pose` is the commanded link's target (`panda_hand`, world_from_hand), or its forward
    kinematics for joint keyframes (initial, return, home); `joints` (7,) the arm joints planned
    there and the residual between the two.
    """

    name: str
    state: str
    stamp: float
    hand_pose: Pose
    joints: np.ndarray
    position_error_mm: float
    rotation_error_deg: float
    converged: bool


@dataclass(eq=False)
class KinematicsPlan:
    """The stage's output. Per-sample arrays share the time grid `trajectory.times` (T,).

    `trajectory.positions` (T, 9): ARM_JOINTS then FINGER_JOINTS; `gripper_width` (T,) m;
    `states` the state per sample; `position_error_mm`/`rotation_error_deg` (T,) the IK residual
    on Cartesian paths (NaN elsewhere); `manipulability` (T,) sqrt(det J J^T).
    A transition's stamp is the time of the last sample of the state it leaves. Keyframes are
    listed in the order reached: initial, pregrasp, grasp, lift, pit, pour, level, return, home.
    """

    keyframes: list[Keyframe]
    trajectory: JointTrajectory
    states: tuple[str, ...]
    gripper_width: np.ndarray
    position_error_mm: np.ndarray
    rotation_error_deg: np.ndarray
    manipulability: np.ndarray
    transitions: list[PlannerTransition]
    events: list[Event]
    pour_pivot: np.ndarray
    pour_axis: np.ndarray
    aim: np.ndarray = field(default_factory=lambda: np.zeros(3))  # the pivot's move (`exit_aim`)
    pinched: bool = False  # planned for the container moved by the closing fingers (`pinch_turn`)

    @property
    def ok(self) -> bool:
        """True when no event is an error (every keyframe was reached)."""
        return not any(e.severity == "error" for e in self.events)

    @property
    def duration(self) -> float:
        return float(self.trajectory.times[-1])

    @property
    def arm_positions(self) -> np.ndarray:
        return self.trajectory.positions[:, : len(ARM_JOINTS)]

    def keyframe(self, name: str) -> Keyframe:
        return next(k for k in self.keyframes if k.name == name)

    def sample(self, t: float) -> PlanSample:
        """The plan at time `t`, linearly interpolated between samples; before the start and
        after the end the first and last samples hold (with zero velocity)."""
        samples = self.samples(np.array([t], dtype=np.float64))
        return PlanSample(samples.positions[0], samples.velocities[0], samples.states[0])

    def samples(self, t: np.ndarray) -> PlanSamples:
        """The plan at each of the times `t` (n,), as `sample` gives it at one: the execution
        loop takes every sim step's command from one call. (The rows of a batched `matmul` are the
        bits of `weights @ pair` one at a time, as the single-sample code computed them before.)"""
        t = np.asarray(t, dtype=np.float64).reshape(-1)
        times, positions = self.trajectory.times, self.trajectory.positions
        velocities = self.trajectory.velocities
        assert velocities is not None  # a plan always carries them (`_finish`)
        out_p = np.empty((len(t), positions.shape[1]))
        out_v = np.zeros((len(t), positions.shape[1]))
        index = np.zeros(len(t), dtype=np.int64)
        if len(times) == 1:
            out_p[:] = positions[0]
        else:
            after = t >= times[-1]
            inner = (t > times[0]) & ~after
            out_p[~inner] = positions[0]
            out_p[after] = positions[-1]
            index[after] = len(times) - 1
            k = np.searchsorted(times, t[inner], side="right")
            w = (t[inner] - times[k - 1]) / (times[k] - times[k - 1])
            weights = np.stack([1.0 - w, w], axis=1)[:, None, :]  # (m, 1, 2)
            out_p[inner] = np.matmul(weights, np.stack([positions[k - 1], positions[k]], axis=1))[:, 0]
            out_v[inner] = np.matmul(weights, np.stack([velocities[k - 1], velocities[k]], axis=1))[:, 0]
            index[inner] = np.where(w > 0.0, k, k - 1)
        return PlanSamples(out_p, out_v, [self.states[i] for i in index])


@dataclass(frozen=True, eq=False)
class PlanSample:
    """What to command at one instant: joint positions and velocities (9,), in the order of
    `trajectory.names`, and the state. Passing the velocities to PyBullet's POSITION_CONTROL as
    `targetVelocities` cuts its tracking lag by more than an order of magnitude."""

    positions: np.ndarray
    velocities: np.ndarray
    state: str


@dataclass(frozen=True, eq=False)
class PlanSamples:
    """`PlanSample`s at n instants: positions and velocities (n, 9) and the states (n,)."""

    positions: np.ndarray
    velocities: np.ndarray
    states: list[str]


@dataclass(frozen=True, eq=False)
class _Samples:
    """The samples one segment adds (after its start): joints (n, 7), widths (n,), residuals."""

    joints: np.ndarray
    width: np.ndarray
    position_error_mm: np.ndarray
    rotation_error_deg: np.ndarray


@dataclass(frozen=True, eq=False)
class _Context:
    arm: PandaArm
    config: KinematicsConfig
    script: PourScript
    lower: np.ndarray
    upper: np.ndarray
    max_velocity: np.ndarray
    dt: float


def _quintic(tau: np.ndarray) -> np.ndarray:
    return tau**3 * (10.0 - 15.0 * tau + 6.0 * tau**2)


# Peak of d/dtau of the quintic: a move of D in time T peaks at 15/8 D/T.
_QUINTIC_PEAK = 1.875


def _sample_count(ctx: _Context, duration: float) -> int:
    # Durations are rounded up to whole samples so the time grid stays uniform.
    return math.ceil(duration / ctx.dt - 1e-9)


# IK iterates until the residual is this fraction of the tolerance, so that keyframes are reached
# with margin; the tolerance itself decides what counts as converged in the events.
_AIM = 0.1


def _ik_options(config: KinematicsConfig, posture_gain: float, max_iterations: int, max_step) -> IKOptions:
    return IKOptions(
        damping=config.damping,
        posture_gain=posture_gain,
        position_tolerance_mm=_AIM * config.ik_position_tolerance_mm,
        rotation_tolerance_deg=_AIM * config.ik_rotation_tolerance_deg,
        max_iterations=max_iterations,
        max_step=max_step,
    )


def _keyframe_options(config: KinematicsConfig) -> IKOptions:
    return _ik_options(config, config.posture_gain, config.ik_max_iterations, config.ik_max_step)


def _tracking_options(ctx: _Context) -> IKOptions:
    # Each of the iterations of one sample gets an equal share of the sample's velocity budget,
    # so the joints never move faster than the limit between two samples.
    n = ctx.config.tracking_iterations
    return _ik_options(ctx.config, ctx.config.tracking_posture_gain * ctx.dt / n, n, ctx.max_velocity * ctx.dt / n)


def _ramp(start: float, end: float, n: int) -> np.ndarray:
    return start + (end - start) * np.arange(1, n + 1) / max(n, 1)


def _hold(ctx: _Context, seg: Segment, q: np.ndarray, width: float) -> _Samples:
    n = _sample_count(ctx, seg.min_duration)
    nan = np.full(n, np.nan)
    return _Samples(np.tile(q, (n, 1)), _ramp(width, seg.gripper_width, n), nan, nan)


def _joint_goal(ctx: _Context, seg: Segment, q: np.ndarray, solved: dict[str, np.ndarray]) -> np.ndarray:
    if seg.goal == "home":
        return np.asarray(ctx.config.home_joints, dtype=np.float64)
    if seg.goal == "return":
        return solved["lift"]
    home = np.asarray(ctx.config.home_joints, dtype=np.float64)
    turns = np.zeros(len(q))
    turns[0], turns[6] = seg.base_turn, seg.wrist_turn
    start = home if seg.seed_from_home else q + turns
    return solve_ik_restarts(
        ctx.arm,
        ctx.script.hands[seg.goal],
        np.clip(start, ctx.lower, ctx.upper),
        home,
        _keyframe_options(ctx.config),
        ctx.config.ik_restarts,
        ctx.config.ik_seed,
        ctx.lower,
        ctx.upper,
    ).joints[0]


def _joint_move(ctx: _Context, seg: Segment, q: np.ndarray, width: float, solved: dict[str, np.ndarray]) -> _Samples:
    target = _joint_goal(ctx, seg, q, solved)
    fastest = _QUINTIC_PEAK * float(np.max(np.abs(target - q) / ctx.max_velocity))
    n = _sample_count(ctx, max(seg.min_duration, fastest))
    s = _quintic(np.arange(1, n + 1) / max(n, 1))[:, None]
    nan = np.full(n, np.nan)
    # (1 - s) q + s target, unlike q + s (target - q), ends exactly on the target.
    return _Samples((1.0 - s) * q + s * target, _ramp(width, seg.gripper_width, n), nan, nan)


def _path(seg: Segment) -> RigidMotion:
    if seg.path is None:
        raise ValueError(f"segment {seg.state} moves along a Cartesian path but has none")
    return seg.path


def _path_duration(ctx: _Context, seg: Segment, start: np.ndarray) -> float:
    length, angle = _path(seg).hand_travel(start)
    fastest = _QUINTIC_PEAK * max(length / ctx.config.max_linear_speed, angle / ctx.config.max_angular_speed)
    return max(seg.min_duration, fastest)


def _cartesian_move(ctx: _Context, seg: Segment, q: np.ndarray, width: float, start: np.ndarray) -> _Samples:
    n = _sample_count(ctx, _path_duration(ctx, seg, start))
    options = _tracking_options(ctx)
    posture = np.asarray(ctx.config.home_joints)
    joints, pos_err, rot_err = np.empty((n, len(q))), np.empty(n), np.empty(n)
    for k, s in enumerate(_quintic(np.arange(1, n + 1) / max(n, 1))):
        result = solve_ik(ctx.arm, _path(seg).at(s) @ start, q, posture, options, ctx.lower, ctx.upper)
        q = result.joints[0]
        joints[k], pos_err[k], rot_err[k] = q, result.position_error_mm[0], result.rotation_error_deg[0]
    return _Samples(joints, _ramp(width, seg.gripper_width, n), pos_err, rot_err)


def _run_segment(ctx: _Context, seg: Segment, previous_goal: str, q: np.ndarray, width: float, solved) -> _Samples:
    if seg.motion == "hold":
        return _hold(ctx, seg, q, width)
    if seg.motion == "joint":
        return _joint_move(ctx, seg, q, width, solved)
    return _cartesian_move(ctx, seg, q, width, ctx.script.hands[previous_goal])


def _hand_tilt_deg(ctx: _Context, start: np.ndarray, joints: np.ndarray) -> float:
    """The most the hand tilts (deg) over the (N, 7) `joints` from its orientation at `start`:
    the angle world z turns through as the hand sees it (a turn about the vertical is none)."""
    hands = ctx.arm.chain.frames(np.vstack([start[None], joints]))[0]
    up = hands[:, 2, :3]  # world z in the hand's axes: the third row of world_from_hand's rotation
    return float(np.degrees(np.arccos(np.clip(up[1:] @ up[0], -1.0, 1.0))).max())


def level_path(arm: PandaArm, start: np.ndarray, goal: np.ndarray, count: int, lower: np.ndarray, upper: np.ndarray,
               max_step: float, tolerance_mm: float, tolerance_deg: float) -> np.ndarray | None:
    """(count + 1, 7) joints from `start` to `goal` (7,) along which the hand stays level: each of
    the joint line's points (evenly spaced), moved by damped least squares until the hand sees world
    z where it does at the start (turned towards where it does at the goal by the same fraction)
    and sits where the joint line puts it; each point starts from the line's point plus the last
    one's move, fading to none at the goal. None when a point stays off by more than the
    tolerances, or when a joint would turn more than `max_step` (rad) between two points (the
    level path jumps: there the joint move turns the arm over, and no path near it stays level)."""
    up = np.array([0.0, 0.0, 1.0])
    ends = arm.forward(np.stack([start, goal]))
    u0, u1 = ends[0, :3, :3].T @ up, ends[1, :3, :3].T @ up  # world z in the hand's axes
    line = start[None] + np.linspace(0.0, 1.0, count + 1)[:, None] * (goal - start)[None]
    places = arm.forward(line)[:, :3, 3]
    path, offset = [np.asarray(start, dtype=np.float64)], np.zeros(len(start))
    for k in range(1, count + 1):
        f = k / count
        aim = (1.0 - f) * u0 + f * u1
        aim /= np.linalg.norm(aim)
        q = np.clip(line[k] + offset * (1.0 - f) / (1.0 - f + 1.0 / count), lower, upper)
        for _ in range(40):
            jac, pose = arm.jacobian(q)
            hand = pose[0, :3, :3] @ aim  # the hand's "up", in the world
            tilt_error = hand - up
            place_error = pose[0, :3, 3] - places[k]
            if (np.linalg.norm(place_error) * 1e3 <= tolerance_mm
                    and np.degrees(np.arccos(np.clip(hand @ up, -1.0, 1.0))) <= tolerance_deg):
                break
            # d(hand)/dt = omega x hand = -[hand]x omega
            skew = np.array([[0.0, -hand[2], hand[1]], [hand[2], 0.0, -hand[0]], [-hand[1], hand[0], 0.0]])
            task = np.vstack([-skew @ jac[0, 3:], jac[0, :3]])
            error = np.concatenate([tilt_error, place_error])
            q = np.clip(q - task.T @ np.linalg.solve(task @ task.T + 1e-4 * np.eye(6), error), lower, upper)
        else:
            return None
        if float(np.max(np.abs(q - path[-1]))) > max_step:
            return None
        offset = q - line[k]
        path.append(q)
    return np.asarray(path)


def _level_transport(ctx: _Context, seg: Segment, q: np.ndarray, width: float, goal: np.ndarray) -> _Samples | None:
    """The joint move from `q` to `goal` along `level_path` (`transport_waypoints` points), timed
    as a quintic along it within the joint speed limits; None where there is no such path."""
    config = ctx.config
    n = config.transport_waypoints
    path = level_path(ctx.arm, q, goal, n, ctx.lower, ctx.upper, config.ik_max_step,
                      config.ik_position_tolerance_mm, config.ik_rotation_tolerance_deg)
    if path is None:
        return None
    # u runs 0..n over the points; along the quintic u(t) a joint moves at most 15/8 n |dq| / T.
    fastest = _QUINTIC_PEAK * n * float(np.max(np.abs(np.diff(path, axis=0)) / ctx.max_velocity))
    count = _sample_count(ctx, max(seg.min_duration, fastest))
    u = _quintic(np.arange(1, count + 1) / max(count, 1)) * n
    k = np.minimum(np.floor(u).astype(np.int64), n - 1)
    f = (u - k)[:, None]
    joints = (1.0 - f) * path[k] + f * path[k + 1]
    joints[-1] = path[-1]
    nan = np.full(count, np.nan)
    return _Samples(joints, _ramp(width, seg.gripper_width, count), nan, nan)


def _levelled(ctx: _Context, seg: Segment, q: np.ndarray, width: float, samples: _Samples,
              stamp: float) -> tuple[_Samples, Event | None]:
    """The move to the pit (`samples`, a joint move from `q`) as it is, or along a level path
    (`_level_transport`) when the joint move tilts the hand more than `max_transport_tilt_deg`
    and the level path plans; a "transport_levelled" event says which."""
    limit = ctx.config.max_transport_tilt_deg
    if limit is None or seg.state != "move_to_pit" or seg.motion != "joint" or not len(samples.width):
        return samples, None
    tilt = _hand_tilt_deg(ctx, q, samples.joints)
    if tilt <= limit:
        return samples, None
    level = _level_transport(ctx, seg, q, width, samples.joints[-1])
    if level is None:
        message = (f"the move to the pit tilts the hand {tilt:.0f} deg (max_transport_tilt_deg {limit:g}) and no level "
                   "path near it reaches the pit (the arm turns over): kept")
        return samples, Event(kinds.TRANSPORT_LEVELLED, message, "info", (("joint_tilt_deg", tilt), ("tilt_deg", tilt)), stamp)
    now = _hand_tilt_deg(ctx, q, level.joints)
    message = (f"moved to the pit along a level path: the joint move tilted the hand {tilt:.0f} deg "
               f"(max_transport_tilt_deg {limit:g}), the path {now:.0f}")
    return level, Event(kinds.TRANSPORT_LEVELLED, message, "info", (("joint_tilt_deg", tilt), ("tilt_deg", now)), stamp)


def _keyframe(ctx: _Context, name: str, state: str, stamp: float, q: np.ndarray) -> Keyframe:
    reached = ctx.arm.forward(q)
    target = ctx.script.hands.get(name, reached)
    dp = np.linalg.norm(target[:3, 3] - reached[:3, 3]) * 1e3
    dr = float(np.rad2deg(Rotation.from_matrix(target[:3, :3] @ reached[:3, :3].T).magnitude()))
    converged = dp <= ctx.config.ik_position_tolerance_mm and dr <= ctx.config.ik_rotation_tolerance_deg
    return Keyframe(name, state, stamp, Pose.from_matrix(target), q.copy(), float(dp), dr, bool(converged))


def _transition_reason(ctx: _Context, seg: Segment, keyframe: Keyframe) -> str:
    # Motions to a Cartesian keyframe say how closely they reached it.
    if seg.motion == "hold" or seg.goal not in ctx.script.hands:
        return seg.done
    return f"{seg.done} ({keyframe.position_error_mm:.2f} mm, {keyframe.rotation_error_deg:.2f} deg)"


def _validate(arm: PandaArm, grasp_pose: Pose, initial_joints: np.ndarray) -> np.ndarray:
    q = np.asarray(initial_joints, dtype=np.float64)
    if q.shape != (arm.dof,) or not np.all(np.isfinite(q)):
        raise ValueError(f"initial_joints must be {arm.dof} finite arm joint positions, got shape {q.shape}")
    if np.any(q < arm.lower - _AT_LIMIT) or np.any(q > arm.upper + _AT_LIMIT):
        raise ValueError("initial_joints lie outside the Panda's joint limits")
    if grasp_pose.frame_id != "world":
        raise ValueError(f"grasp_pose must be in the world frame, got '{grasp_pose.frame_id}'")
    return q


def _context(arm: PandaArm, config: KinematicsConfig, script: PourScript) -> _Context:
    margin = config.joint_limit_margin
    return _Context(
        arm=arm,
        config=config,
        script=script,
        lower=arm.lower + margin,
        upper=arm.upper - margin,
        max_velocity=np.minimum(arm.max_velocity, config.max_joint_velocity),
        dt=1.0 / config.trajectory_rate_hz,
    )


def plan_episode(
    grasp_pose: Pose,
    cloud: PointCloud,
    initial_joints: np.ndarray,
    ball_pit_position: np.ndarray,
    config: KinematicsConfig,
    *,
    arm: PandaArm,
) -> KinematicsPlan:
    """The stage: plan the pour of the container seen as `cloud` (world frame), held at
    `grasp_pose`, pivoting about the centre of its opening (`pour_point.pour_point`); see
    `plan_pour` for the rest."""
    hand = grasp_pose.matrix() @ translation(np.asarray(config.hand_offset, dtype=np.float64))
    pinch = pinch_motion(cloud.xyz, hand, config) if config.pinch_turn != "off" else None
    return plan_pour(grasp_pose, initial_joints, ball_pit_position, config, arm=arm,
                     container_position=pour_point(cloud), rim=rim_points(cloud), pinch=pinch)


@dataclass(frozen=True, eq=False)
class HeldPlan:
    """The `repour` stage's result: the plan, and the sim time its times count from (the
    episode's first plan's start, so that both share one clock)."""

    plan: KinematicsPlan
    start: float


def plan_held(
    grasp_pose: Pose,
    cloud: PointCloud,
    held_motion: np.ndarray,
    held_hand: np.ndarray,
    closed_hand: np.ndarray,
    initial_joints: np.ndarray,
    ball_pit_position: np.ndarray,
    plan_start: float,
    config: KinematicsConfig,
    *,
    arm: PandaArm,
) -> HeldPlan:
    """The `repour` stage: the episode's plan (`plan_episode`) made again for the container as the
    second look measured it in the hand (`ballpit.pipeline.held`): `held_motion` (4, 4), the world
    transform from the first look's cloud to the container now, with the hand at `held_hand`
    (world_from_hand), and at `closed_hand` when the fingers had closed. The container is
    planned as moved in the hand by as much since the first look (`config.held_motion`: by its
    turn about the approach axis alone, or by all of it), with the hand back where it closed
    (`plan_pour`'s `pinch`, for every container whatever `config.pinch_turn` says), or ("undo")
    carried rigidly with the hand turned back by that turn from the pit on (`hold_turn`), and
    held as it is held: only the variants with the grasp frame (the grasp as given or turned 180
    deg, `pour_variants`) nearest the closed hand are tried. A "held_measured" info event says by
    how much it had moved. Everything up to the end of the lift depends on the grasp alone, so
    the runner can switch to this plan there when it equals the executed one so far.
    `initial_joints` and `plan_start`: those of the first plan."""
    closed = np.asarray(closed_hand, dtype=np.float64)
    motion = closed @ np.linalg.inv(np.asarray(held_hand, dtype=np.float64)) @ np.asarray(held_motion, dtype=np.float64)
    local = np.linalg.inv(closed) @ motion @ closed
    # The twist about the approach axis (a pure turn; the held stage's `turn_deg`, like the
    # monitor's `held_turn`, reads the rotation vector's z, which a swing about the pads' axis
    # also moves a little).
    turn = twist_about_z(local[:3, :3])
    hand = grasp_pose.matrix() @ translation(np.asarray(config.hand_offset, dtype=np.float64))
    held = min((hand, turned_grasp(hand)), key=lambda f: Rotation.from_matrix(f[:3, :3].T @ closed[:3, :3]).magnitude())
    if config.held_motion == "undo":
        # The first plan, carried rigidly, with the hand turned back by the turn from the pit on,
        # so that the container is poured where that plan put it.
        plan = plan_pour(grasp_pose, initial_joints, ball_pit_position, config, arm=arm,
                         container_position=pour_point(cloud), rim=rim_points(cloud), grasp_frame=held, hold_turn=turn)
        plan.events.insert(0, Event(kinds.HELD_MEASURED, f"the hand turned back {np.degrees(turn):+.0f} deg about the "
                                    "approach axis from the pit on: the second look measured the container turned so "
                                    "in the hand", "info", (("turn_deg", float(np.degrees(turn))), ("moved_m", 0.0))))
        return HeldPlan(plan, float(plan_start))
    if config.held_motion == "turn":
        # the turn alone, about the approach axis (the hand's z: the grasp point lies on it)
        local = np.eye(4)
        local[:3, :3] = Rotation.from_rotvec([0.0, 0.0, turn]).as_matrix()
        motion = closed @ local @ np.linalg.inv(closed)
    centre = np.asarray(cloud.xyz, dtype=np.float64).reshape(-1, 3).mean(axis=0)
    moved = float(np.linalg.norm(motion[:3, :3] @ centre + motion[:3, 3] - centre))
    pinch = Pinch(turn, float(local[1, 3]), motion, len(cloud.xyz), float("nan"))
    plan = plan_pour(grasp_pose, initial_joints, ball_pit_position, config.model_copy(update={"pinch_turn": "all"}),
                     arm=arm, container_position=pour_point(cloud), rim=rim_points(cloud), pinch=pinch, grasp_frame=held)
    for i, event in enumerate(plan.events):
        if event.kind == kinds.PINCH_TURN:
            plan.events[i] = Event(kinds.HELD_MEASURED, f"planned for the container as the second look measured it in the "
                                   f"hand: turned {np.degrees(turn):+.0f} deg about the approach axis, its centre "
                                   f"{moved * 1000:.0f} mm from where a rigid carry puts it", "info",
                                   (("turn_deg", float(np.degrees(turn))), ("moved_m", moved)))
    return HeldPlan(plan, float(plan_start))


def twist_about_z(rotation: np.ndarray) -> float:
    """The angle (rad) of a rotation's twist about z (its swing-twist decomposition: the
    rotation is a turn about z followed by one about an axis across it)."""
    quat = Rotation.from_matrix(rotation).as_quat()  # x, y, z, w
    if abs(quat[2]) < 1e-12 and abs(quat[3]) < 1e-12:
        return 0.0  # a half turn about an axis across z: no twist
    angle = 2.0 * np.arctan2(quat[2], quat[3])
    return float((angle + np.pi) % (2 * np.pi) - np.pi)


def plan_pour(
    grasp_pose: Pose,
    initial_joints: np.ndarray,
    ball_pit_position: np.ndarray,
    config: KinematicsConfig,
    *,
    arm: PandaArm,
    container_position: np.ndarray | None = None,
    rim: np.ndarray | None = None,
    pinch: Pinch | None = None,
    grasp_frame: np.ndarray | None = None,
    hold_turn: float = 0.0,
) -> KinematicsPlan:
    """Plan the whole pour for one episode.

    grasp_pose: world_from_grasp, the L-NDF end-effector (descriptor) frame the grasping stage
        outputs: the panda_hand axes (fingers close along y, approach along +z), origin at the
        grasp point between the finger pads. The commanded link goes to
        world_from_hand = grasp_pose @ Translation(config.hand_offset).
    initial_joints: (7,) arm joints at the start of the plan (inside the URDF limits).
    ball_pit_position: (3,) the pit's base; the container point is poured from
        `config.pour_height` above it.
    container_position: (3,) the held container's point brought over the pit and pivoted about
        (e.g. the centroid of its cloud, or its resting position); by default the grasp point.
    arm: the kinematic model (`PandaArm.load()`, loaded once by the caller).
    rim: (N, 3) world points of the container's rim, for `config.exit_aim` (`planner.exit_point`);
        an "exit_aim" info event says how far it moved the pivot.
    pinch: the motion the closing fingers give the container (`pinch.pinch_motion`), planned
        for where `config.pinch_turn` says; a "pinch_turn" info event says by how much.
    grasp_frame: (4, 4) world_from_hand: only the variants that grasp so (`plan_held`: the grasp
        already made) are tried.
    hold_turn: (rad) the container's turn in the hand about the approach axis, taken back by the
        hand from the pit on (`planner.build_pour_script`).

    The pour as given is planned first; if it has errors, the equivalent variants of
    `planner.pour_variants` (turned grasp, pour axis turned across or reversed) are tried in
    turn, and the first without errors is returned, with a "pour_variant" info event naming it.
    Variants whose pre-grasp IK converges straight from the home joints go first
    (`_reaches_from_home`): a first reach that needs the random restarts ends in a far, twisted
    posture, and the joint-space move there sweeps the hand well below the pre-grasp pose, into
    the container. The first plan without errors is planned once more with the pour raised
    when its arm comes below `config.min_arm_height` in the pour (`_clear_of_the_pit`; a
    "pour_raised" info event). Never raises for an unreachable pose: the plan with the fewest errors is
    still complete and executable (IK keeps its best effort), and each failure is an
    "ik_not_converged" error event.
    """
    q = _validate(arm, grasp_pose, initial_joints)
    best: KinematicsPlan | None = None
    world_from_hand = grasp_pose.matrix() @ translation(np.asarray(config.hand_offset, dtype=np.float64))
    variants = pour_variants(world_from_hand, config, container_position)
    if grasp_frame is not None:
        variants = [v for v in variants if np.array_equal(v.grasp, grasp_frame)]
        if not variants:
            raise ValueError("no pour variant grasps with the given grasp frame")
    # stable: the given order among those that reach from home, then among those that do not;
    # solved once per grasp frame (the pour axis does not change the pre-grasp pose)
    reaches: dict[bytes, bool] = {}
    for variant in variants:
        key = variant.grasp.tobytes()
        if key not in reaches:
            reaches[key] = _reaches_from_home(arm, variant)
    variants.sort(key=lambda variant: not reaches[variant.grasp.tobytes()])

    def assemble(variant, until_error: bool) -> KinematicsPlan | None:
        def rescript(half_turns: int) -> PourScript:
            return build_pour_script(variant.grasp, ball_pit_position, variant.config, container_position, half_turns,
                                     variant.reverse_pour, rim, None if pinch is None else pinch.motion, hold_turn)

        plan = _assemble(_context(arm, variant.config, rescript(0)), q, rescript, until_error)
        if plan is None:
            return None
        shift = float(np.linalg.norm(plan.aim))
        if shift > 0.0:
            plan.events.insert(0, Event(kinds.EXIT_AIM, f"pivot moved {shift * 1000:.0f} mm along the pour axis to put "
                                        "the exit point over the pit", "info", (("shift_m", shift),)))
        if pinch is not None and plan.pinched:
            plan.events.insert(0, Event(kinds.PINCH_TURN, f"planned for the container turned {np.degrees(pinch.turn):+.0f} deg "
                                        f"about the approach axis and moved {pinch.shift * 1000:+.0f} mm across by the "
                                        "closing fingers", "info",
                                        (("turn_deg", float(np.degrees(pinch.turn))), ("shift_m", pinch.shift))))
        if variant.label:
            plan.events.insert(0, Event(kinds.POUR_VARIANT, f"planned with the {variant.label}", "info"))
        return plan

    # A plan's only errors are keyframes its IK did not reach, so a variant is dropped at its
    # first such keyframe: the first variant without errors is the same plan, sooner.
    for variant in variants:
        plan = assemble(variant, until_error=True)
        if plan is not None and plan.ok:
            return _clear_of_the_pit(arm, plan, variant, assemble)
    # None without errors: the one with the fewest, each planned to its end (IK keeps its best effort).
    for variant in variants:
        plan = assemble(variant, until_error=False)
        assert plan is not None
        best = best if best is not None and _errors(best) <= _errors(plan) else plan
    assert best is not None  # pour_variants gives at least the pour as given
    return best


def arm_lowest(arm: PandaArm, joints: np.ndarray, config: KinematicsConfig) -> np.ndarray:
    """(B,) the lowest point (world z, m) of the arm at each of (B, 7) joint vectors: the line
    through the joint axes' origins from joint 3 to the hand less `arm_radius`, and the hand's two
    ends (10 cm either side of its origin along the closing direction) less `hand_radius`. A
    coarse stand-in for the links' meshes, for `min_arm_height`."""
    hand, _, origins = arm.chain.frames(np.asarray(joints, dtype=np.float64).reshape(-1, arm.dof))
    line = np.concatenate([origins[:, 2:], hand[:, None, :3, 3]], axis=1)  # (B, 6, 3)
    s = np.linspace(0.0, 1.0, 5)[None, None, :]
    z = line[:, :-1, 2, None] * (1.0 - s) + line[:, 1:, 2, None] * s  # (B, 5, 5): along each link
    ends = hand[:, 2, 3, None] + np.array([0.1, -0.1])[None, :] * hand[:, 2, 1, None]
    return np.minimum(z.min(axis=(1, 2)) - config.arm_radius, ends.min(axis=1) - config.hand_radius)


def _pour_lowest(arm: PandaArm, plan: KinematicsPlan, config: KinematicsConfig) -> float:
    """The arm's lowest point (`arm_lowest`) from the pour's start to the return's; +inf for a
    plan without a pour."""
    pouring = np.zeros(len(plan.states), dtype=bool)
    if "pour" in plan.states:
        end = plan.states.index("return") if "return" in plan.states else len(plan.states)
        pouring[plan.states.index("pour"):end] = True
    if not pouring.any():
        return math.inf
    return float(arm_lowest(arm, plan.arm_positions[pouring], config).min())


def _clear_of_the_pit(arm: PandaArm, plan: KinematicsPlan, variant, assemble) -> KinematicsPlan:
    """`plan` (of `variant`, without errors) as it is, or with `min_arm_height` set and the arm
    lower than that in the pour, planned again with the pour raised by the shortfall (at most
    `max_pour_raise`) when that plans without errors too (with a "pour_raised" event)."""
    config = variant.config
    if config.min_arm_height is None:
        return plan
    lowest = _pour_lowest(arm, plan, config)
    short = config.min_arm_height - lowest
    if short <= 0.0 or config.max_pour_raise <= 0.0:
        return plan
    lift = min(short, config.max_pour_raise)
    raised = assemble(replace(variant, config=config.model_copy(update={"pour_height": config.pour_height + lift})),
                      until_error=True)
    if raised is None or not raised.ok:
        return plan
    now = _pour_lowest(arm, raised, config)
    raised.events.insert(0, Event(kinds.POUR_RAISED, f"pour raised {lift * 1000:.0f} mm: the arm came down to "
                                  f"{lowest:.3f} m in it (now {now:.3f} m, min_arm_height {config.min_arm_height:g} m)",
                                  "info", (("raise_m", lift), ("lowest_m", lowest), ("lowest_after_m", now))))
    return raised


def _reaches_from_home(arm: PandaArm, variant) -> bool:
    """Whether the variant's pre-grasp pose is solved by IK from the home joints alone (seeded
    there, without restarts): the first reach then stays near the home posture."""
    config = variant.config
    pregrasp = variant.grasp @ translation(np.array([0.0, 0.0, -config.pregrasp_distance]))
    margin = config.joint_limit_margin
    home = np.asarray(config.home_joints, dtype=np.float64)
    result = solve_ik(arm, pregrasp, home, home, _keyframe_options(config), arm.lower + margin, arm.upper - margin)
    return bool(result.converged[0])


def _errors(plan: KinematicsPlan) -> int:
    return sum(e.severity == "error" for e in plan.events)


def _with_wrist_room(ctx: _Context, index: int, q: np.ndarray, rescript) -> _Context:
    """For a hanging container, the script whose grip turn (the plain one or a half turn more or
    less: equally good alignments) needs the least turn of the wrist left inside joint 7's limits
    by the seed of segment `index` (the move to the pit) from the joints `q`; `ctx` as it is when
    none is inside, or the container does not hang."""
    if not ctx.script.hanging or ctx.config.hanging_grip_deg is None:
        return ctx
    scripts = sorted((rescript(k) for k in (0, 1, -1)), key=lambda script: abs(script.grip_turn))
    for script in scripts:
        if ctx.lower[6] <= q[6] + script.segments[index].wrist_turn <= ctx.upper[6]:
            return replace(ctx, script=script)
    return ctx


def _assemble(ctx: _Context, q0: np.ndarray, rescript=None, until_error: bool = False) -> KinematicsPlan | None:
    """Run the script's segments in order from the initial joints, the first sample.
    `rescript(half_turns)` rebuilds the script with another grip turn (`_with_wrist_room`).
    With `until_error`, None as soon as a keyframe is not reached (the plan's only errors)."""
    width = ctx.config.gripper_open_width
    chunks = [_Samples(q0[None], np.array([width]), np.full(1, np.nan), np.full(1, np.nan))]
    states = ["initial"]
    transitions = [PlannerTransition("", "initial", "plan start", 0.0)]
    keyframes = [_keyframe(ctx, "initial", "initial", 0.0, q0)]
    solved = {"initial": q0}
    q, previous = q0, None
    notes: list[Event] = []  # what the plan did otherwise than the script, for its events
    for index in range(len(ctx.script.segments)):
        seg = ctx.script.segments[index]
        if seg.state == "move_to_pit" and rescript is not None:
            ctx = _with_wrist_room(ctx, index, q, rescript)
            seg = ctx.script.segments[index]
        if previous is not None and seg.state != previous.state:
            reason = _transition_reason(ctx, previous, keyframes[-1])
            transitions.append(PlannerTransition(previous.state, seg.state, reason, (len(states) - 1) * ctx.dt))
        start_goal = previous.goal if previous is not None else "initial"
        samples = _run_segment(ctx, seg, start_goal, q, width, solved)
        samples, levelled = _levelled(ctx, seg, q, width, samples, (len(states) - 1) * ctx.dt)
        if levelled is not None:
            notes.append(levelled)
        chunks.append(samples)
        states += [seg.state] * len(samples.width)
        if len(samples.width):
            q, width = samples.joints[-1], float(samples.width[-1])
        if seg.motion != "hold":
            keyframes.append(_keyframe(ctx, seg.goal, seg.state, (len(states) - 1) * ctx.dt, q))
            solved[seg.goal] = q
            if until_error and not keyframes[-1].converged:
                return None
        previous = seg
    return _finish(ctx, chunks, tuple(states), transitions, keyframes, notes)


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, end) index ranges where a boolean series is True."""
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1), strict=True))


def _span(times: np.ndarray, states: tuple[str, ...], start: int, end: int) -> str:
    return f"for {times[end - 1] - times[start]:.2f} s during {states[start]}"


def _limit_events(ctx: _Context, times: np.ndarray, joints: np.ndarray, states: tuple[str, ...]) -> list[Event]:
    events = []
    for j, name in enumerate(ARM_JOINTS):
        for side, bound in (("lower", ctx.lower[j]), ("upper", ctx.upper[j])):
            for start, end in _runs(np.abs(joints[:, j] - bound) <= _AT_LIMIT):
                message = f"{name} at its {side} limit ({bound:.3f} rad) {_span(times, states, start, end)}"
                values = (("joint_index", float(j)), ("limit", float(bound)))
                events.append(Event(kinds.JOINT_LIMIT, message, "warning", values, float(times[start])))
    return events


def _singularity_events(ctx: _Context, times: np.ndarray, manip: np.ndarray, states: tuple[str, ...]) -> list[Event]:
    threshold = ctx.config.manipulability_threshold
    events = []
    for start, end in _runs(manip < threshold):
        lowest = float(manip[start:end].min())
        message = f"manipulability {lowest:.4f} below {threshold:g} {_span(times, states, start, end)}"
        events.append(Event(kinds.SINGULARITY, message, "warning", (("manipulability", lowest),), float(times[start])))
    return events


def _residual_values(position_mm: float, rotation_deg: float) -> tuple[tuple[str, float], ...]:
    return (("position_error_mm", float(position_mm)), ("rotation_error_deg", float(rotation_deg)))


def _ik_events(ctx: _Context, keyframes: list[Keyframe], times, pos_err, rot_err, states) -> list[Event]:
    cfg = ctx.config
    events = [
        Event(
            kinds.IK_NOT_CONVERGED,
            f"IK did not reach the {kf.name} keyframe: "
            f"{kf.position_error_mm:.1f} mm, {kf.rotation_error_deg:.1f} deg off",
            "error",
            _residual_values(kf.position_error_mm, kf.rotation_error_deg),
            kf.stamp,
        )
        for kf in keyframes
        if not kf.converged
    ]
    # Cartesian paths may lag transiently (velocity limits) and still end on their keyframe.
    off = (pos_err > cfg.ik_position_tolerance_mm) | (rot_err > cfg.ik_rotation_tolerance_deg)
    for start, end in _runs(off):
        worst_mm, worst_deg = pos_err[start:end].max(), rot_err[start:end].max()
        message = f"path off by up to {worst_mm:.1f} mm, {worst_deg:.1f} deg {_span(times, states, start, end)}"
        values = _residual_values(worst_mm, worst_deg)
        events.append(Event(kinds.IK_NOT_CONVERGED, message, "warning", values, float(times[start])))
    return events


def _manipulability(arm: PandaArm, joints: np.ndarray) -> np.ndarray:
    jac, _ = arm.jacobian(joints)
    return manipulability(jac)[0]


def _finish(ctx: _Context, chunks: list[_Samples], states, transitions, keyframes, notes: list[Event]) -> KinematicsPlan:
    arm_joints = np.concatenate([c.joints for c in chunks])
    width = np.concatenate([c.width for c in chunks])
    pos_err = np.concatenate([c.position_error_mm for c in chunks])
    rot_err = np.concatenate([c.rotation_error_deg for c in chunks])
    times = np.arange(len(width)) * ctx.dt
    positions = np.hstack([arm_joints, gripper_width_to_fingers(width)])
    velocities = np.gradient(positions, times, axis=0) if len(times) > 1 else np.zeros_like(positions)
    manip = _manipulability(ctx.arm, arm_joints)
    ik = _ik_events(ctx, keyframes, times, pos_err, rot_err, states)
    events = [*ik, *_limit_events(ctx, times, arm_joints, states), *_singularity_events(ctx, times, manip, states), *notes]
    return KinematicsPlan(
        keyframes=keyframes,
        trajectory=JointTrajectory("planned", [*ARM_JOINTS, *FINGER_JOINTS], times, positions, velocities),
        states=states,
        gripper_width=width,
        position_error_mm=pos_err,
        rotation_error_deg=rot_err,
        manipulability=manip,
        transitions=transitions,
        events=sorted(events, key=lambda e: e.stamp),
        pour_pivot=ctx.script.pivot,
        pour_axis=ctx.script.pour_axis,
        aim=ctx.script.aim,
        pinched=ctx.script.pinched,
    )
