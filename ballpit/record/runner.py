"""One recorded episode: build the world, settle, capture, perceive, grasp, plan, execute, judge.

    summary = run_episode(spec, config, resources, out=Path("runs/x/ep.mcap"))

The stages run in the order of `ballpit.stages.table.PIPELINE`, each through
`ballpit.stages.call.call_stage` (inputs gathered from what the log holds so far, inputs digest,
config, outputs, wall time, status, a chunk flushed after it). The simulation is the only impure part; what it
did (initial scene, joints at sim rate, object poses, contacts, what the monitor saw, the
outcome) is logged beside the stage outputs. A stage that fails ends the episode early with
the outcome it has (the balls are not in the pit), recorded as such.
"""

from __future__ import annotations

import json
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from ballpit.config import Config
from ballpit.datasets.containers import Container
from ballpit.errors import SceneError
from ballpit.log import events as ev
from ballpit.log import topics
from ballpit.log import types as t
from ballpit.log.codec import from_ns, to_ns
from ballpit.log.protocol import EpisodeLog
from ballpit.log.versions import code_revision
from ballpit.log.writer import EpisodeWriter
from ballpit.pipeline.kinematics.stage import KinematicsPlan, PlanSamples
from ballpit.pipeline.perception import quality
from ballpit.pipeline.perception.stage import PerceptionResult
from ballpit.pipeline.robot import FINGER_LINKS, JOINTS, panda_urdf_path
from ballpit.record.cameras import capture
from ballpit.record.config import PitFootprint
from ballpit.record.monitor import POUR, EpisodeMonitor, Observation
from ballpit.record.scene import Scene, container_for, plan_scene
from ballpit.record.world import MAX_SETTLED_TILT_DEG, Contact, PreparedCommands, World, tilt
from ballpit.stages.call import StageRun, call_stage
from ballpit.stages.names import PIPELINE, StageName
from ballpit.stages.resources import Resources
from ballpit.stages.table import stage_for

# The execution loop makes this many seconds of steps' commands ready at a time: a 40 s
# episode at 240 Hz in four calls, and no long one (600 s at 2000 Hz) all at once.
_COMMAND_CHUNK_S = 10
OBJECTS_RATE_HZ = 30.0  # object poses, contacts and the monitor: enough to see any event
SURFACE_SAMPLES = 60_000  # about 1 mm apart on a mug: well under the 5 mm precision tolerance


@dataclass(frozen=True)
class EpisodeSpec:
    """Which episode: its id and kind, the container instance, and the seed of its randomness
    (yaw, ball drops, the stages' seeds)."""

    episode_id: str
    kind: str
    object_class: str
    instance: int
    seed: int

    def config_for(self, config: Config) -> Config:
        """The episode's resolved config: the run's, with this episode's container."""
        return config.override([f"world.object_class={self.object_class}", f"world.object_instance={self.instance}"])


@dataclass
class EpisodeSummary:
    spec: EpisodeSpec
    outcome: t.EpisodeOutcome
    stage_times: dict[str, float] = field(default_factory=dict)
    wall_time_s: float = 0.0
    path: Path | None = None


def _card(spec: EpisodeSpec, instance: str, yaw: float, num_balls: int, ball_start: str = "drop",
          info: tuple[tuple[str, str], ...] = ()) -> t.EpisodeCard:
    return t.EpisodeCard(
        episode_id=spec.episode_id,
        kind=spec.kind,
        object_class=spec.object_class,
        object_instance=instance,
        seed=spec.seed,
        yaw=float(yaw),
        num_balls=num_balls,
        extra=(("instance_index", str(spec.instance)), ("ball_start", ball_start), *info),
    )


def ground_truth_grasps(container: Container, world_from_object: np.ndarray, target: str = "handle") -> t.PoseSet:
    """Every equivalent ground-truth grasp frame of `target`, in the world."""
    frames = container.grasps.get(target, ())
    poses = np.concatenate([world_from_object @ g.equivalents() for g in frames]) if frames else np.zeros((0, 4, 4))
    return t.PoseSet(
        "ground_truth",
        poses[:, :3, 3].reshape(-1, 3),
        Rotation.from_matrix(poses[:, :3, :3]).as_quat().reshape(-1, 4) if len(poses) else np.zeros((0, 4)),
        {},
    )


def log_quality(log: EpisodeLog, mask_iou: np.ndarray, cloud_precision: float, cloud_coverage: float, stamp: float) -> None:
    """Perception against the ground truth, on /perception/quality: mask IoU per camera (NaN
    where the container is out of view), cloud precision and coverage."""
    log.write(topics.PERCEPTION_QUALITY, t.Tensor("mask_iou", np.asarray(mask_iou), stamp))
    log.write(topics.PERCEPTION_QUALITY, t.Tensor("cloud_precision", np.array(cloud_precision), stamp))
    log.write(topics.PERCEPTION_QUALITY, t.Tensor("cloud_coverage", np.array(cloud_coverage), stamp))


def surface_samples(container: Container, world_from_object: np.ndarray, seed: int) -> np.ndarray:
    """(M, 3) points on the container's true surface, in the world: the truth of cloud precision."""
    mesh = container.visual_mesh()
    points, _ = trimesh.sample.sample_surface(mesh, SURFACE_SAMPLES, seed=seed)
    return points @ world_from_object[:3, :3].T + world_from_object[:3, 3]


@dataclass(frozen=True, eq=False)
class Recorded:
    """What a re-simulation takes from the log it replays instead of measuring it again: the
    camera captures (valid while the scene and the cameras are the recorded ones; rendering
    them does not touch the physics) and perception's quality against the ground truth (valid
    while perception's result is the recorded one)."""

    frames: list[t.CameraFrame] | None = None
    quality: list[t.Tensor] | None = None


class _Episode:
    """The state of one episode while it runs (one method per phase)."""

    def __init__(self, spec: EpisodeSpec, config: Config, container: Container, scene: Scene, resources: Resources,
                 log: EpisodeLog, replacements: dict[str, Callable[..., Any]], recorded: Recorded) -> None:
        self.spec, self.config, self.res, self.log = spec, config, resources, log
        self.replacements, self.recorded = replacements, recorded
        self.container, self.scene = container, scene
        self.world = World(config.world, container, scene)
        self.stage_times: dict[str, float] = {}

    def now(self) -> float:
        """Sim time as the log keeps it (whole nanoseconds), so that what a stage was given
        (a plan's start time, say) reads back from the log as exactly the same float."""
        return from_ns(to_ns(self.world.time))

    # -- phases -------------------------------------------------------------------------------

    def start(self) -> None:
        w = self.world
        self.log.attach("object/mesh.obj", self.container.visual_mesh().export(file_type="obj").encode(), "model/obj")
        # the robot description (its meshes are pybullet_data's, named in it)
        self.log.attach("robot/panda.urdf", panda_urdf_path().read_bytes(), "application/xml")
        self.log.write(topics.INITIAL_STATE, w.joint_state())
        w.settle()
        _check_settled(w)
        self.resting = w.container_pose()
        self.log.write(topics.OBJECTS, self._objects())
        self.log.write(topics.GRASP_GROUND_TRUTH, self._ground_truth())
        self.frames = self.recorded.frames if self.recorded.frames is not None else capture(w, self.config.cameras)
        for frame in self.frames:
            self.log.camera_frame(frame)
        self.log.stage_boundary()

    def _ground_truth(self) -> t.PoseSet:
        gt = ground_truth_grasps(self.container, self.resting.matrix())
        gt.stamp = self.world.time
        return gt

    def call(self, name: StageName, world_inputs: dict[str, Any] | None = None) -> StageRun:
        """Run pipeline stage `name` on what the log holds so far (`ballpit.stages.call`);
        `world_inputs`: the values the simulator gives it beyond the container's body and the
        joints now."""
        stage = stage_for(name, self.config)
        world = {"target_body_id": self.world.container_body, "initial_joints": self.world.joint_state().positions[:7],
                 **(world_inputs or {})}
        run = call_stage(self.log, stage, self.config, self.res, world, stamp=self.now(),
                         function=self.replacements.get(name))
        self.stage_times[name] = run.record.wall_time_s
        if name == "perception" and run.output is not None:
            if self.recorded.quality is not None:
                for tensor in self.recorded.quality:
                    self.log.write(topics.PERCEPTION_QUALITY, tensor)
            else:
                self._log_quality(run.output)
            for warning in run.output.warnings:
                self.log.write(topics.EVENTS, t.Event(ev.PERCEPTION_WARNING, warning, "warning", (), self.world.time))
        return run

    def _log_quality(self, result: PerceptionResult) -> None:
        body = self.world.container_body
        ious = quality.mask_ious(result.masks, self.frames, body)
        surface = surface_samples(self.container, self.resting.matrix(), self.spec.seed)
        visible = quality.visible_surface(self.frames, body)
        log_quality(self.log, np.array([ious.get(f.name, np.nan) for f in self.frames]),
                    quality.cloud_precision(result.cloud.xyz, surface), quality.cloud_coverage(result.cloud.xyz, visible),
                    self.world.time)

    def execute(self, plan: KinematicsPlan) -> None:
        """Run the plan in the world until the episode's duration, logging at sim rate; with
        `episode.stop_when_poured`, stop once the plan has reached `return` (the container level
        again after the pour) and every ball has been still for `episode.settled_window_s`; with
        `episode.stop_when_landed`, once the pour has begun and every ball has lain in the ball
        pit (out of the container), still, that long; with `episode.stop_when_settled`, once the
        plan has ended and everything has been at rest that long. Each moment is logged either
        way (a `landed`, a `poured` and a `settled` event); the execution record's config says
        which stops were on."""
        w, log, cfg = self.world, self.log, self.config
        start, end = self.now(), cfg.episode.duration_s
        steps_per_look = max(1, round(cfg.world.time_step_hz / OBJECTS_RATE_HZ))
        decimation = cfg.episode.joint_log_decimation
        monitor = EpisodeMonitor(self.resting.position, planned_tilt_deg=_planned_tilt_deg(plan),
                                 pit=PitFootprint.of(cfg.world), planned_held_turn_deg=_planned_held_turn_deg(plan))
        transitions = {tr.state: tr for tr in plan.transitions}
        plan_end, settled = start + plan.duration, _Settled(cfg.episode.settled_window_s)
        poured = _Window(cfg.episode.settled_window_s)  # every ball at rest (`World.at_rest`), wherever it lies
        after_pour = set(plan.states[plan.states.index(POUR_OVER):]) if POUR_OVER in plan.states else set()
        landed = _Window(cfg.episode.settled_window_s)  # every ball in the pit and at rest
        from_pour = set(plan.states[plan.states.index(POUR):]) if POUR in plan.states else set()
        state, k, t0 = "", 0, time.perf_counter()
        # The steps' commands come from one call per `chunk` steps (the plan at each step's start
        # time, as the world counts it), made ready for the simulator at once.
        first, chunk, names = w.step_count, _COMMAND_CHUNK_S * cfg.world.time_step_hz, list(JOINTS)
        commands, prepared = self._commands(plan, first, chunk, start)
        chunk_at = 0  # the step (counted from `first`) the commands in hand start at
        # The second look (`held.enabled`) at the end of the lift, once the fingers have closed.
        relook, closed_joints = cfg.held.enabled and SECOND_LOOK_AT in plan.states, None
        while w.time < end - 1e-9:
            i = k - chunk_at
            if i == chunk:
                commands, prepared = self._commands(plan, first + k, chunk, start)
                chunk_at, i = k, 0
            command, sample_state = commands.positions[i], commands.states[i]
            if sample_state != state and state == "close":
                closed_joints = w.joint_state().positions
            if sample_state != state and relook and sample_state == SECOND_LOOK_AT:
                relook = False
                replanned = self._second_look(plan, start, closed_joints) if closed_joints is not None else None
                if replanned is not None:
                    plan = replanned
                    monitor.planned_held_turn_deg = _planned_held_turn_deg(plan)
                    monitor.planned_tilt_deg = _planned_tilt_deg(plan)
                    transitions = {tr.state: tr for tr in plan.transitions}
                    plan_end = start + plan.duration
                    commands, prepared = self._commands(plan, first + k, chunk, start)
                    chunk_at, i = k, 0
                    command, sample_state = commands.positions[i], commands.states[i]
            if sample_state != state:
                reason = transitions[sample_state].reason if sample_state in transitions else ""
                log.write(topics.PLANNER_STATE, t.PlannerTransition(state, sample_state, reason, w.time))
                state = sample_state
            w.command_and_step(prepared, i)
            k += 1
            joints = None
            if k % decimation == 0:
                joints, now = w.joint_lists(), w.time
                log.joint_sample(topics.JOINT_COMMAND, names, now, command)
                log.joint_sample(topics.JOINT_STATE, names, now, *joints)
            if k % steps_per_look == 0:
                positions, velocities, efforts = joints or w.joint_lists()
                # In floats, as np.max(np.abs(measured - command)) over the arm joints gives it.
                error = max(abs(a - b) for a, b in zip(positions[:7], command[:7].tolist(), strict=True))
                contacts, look = self._look(monitor, state, error)
                if not landed.reported and state in from_pour and landed.held(
                        w.time, bool(len(w.balls)) and bool(np.all(look.balls_in_pit & ~look.balls_in_container))
                        and w.at_rest(w.balls)):
                    stop = self._moment(landed, ev.LANDED, cfg.episode.stop_when_landed, (
                            f"landed at {w.time:.3f} s: every ball has lain in the ball pit, out of the container and "
                            f"still, since {landed.since:.3f} s (plan state {state!r}); "), (("balls_still_since_s", landed.since),))
                    if stop:
                        break
                if not poured.reported and state in after_pour and poured.held(w.time, w.at_rest(w.balls)):
                    level = start + transitions[POUR_OVER].stamp if POUR_OVER in transitions else start
                    stop = self._moment(poured, ev.POURED, cfg.episode.stop_when_poured, (
                            f"poured at {w.time:.3f} s: the container has been level again since {level:.3f} s (plan "
                            f"state {state!r}) and every ball still since {poured.since:.3f} s; "),
                            (("level_since_s", level), ("balls_still_since_s", poured.since)))
                    if stop:
                        break
                if not settled.reported and w.time >= plan_end and settled.still(
                        w, t.JointState(names, np.array(positions), np.array(velocities), np.array(efforts), w.time), contacts):
                    # Logged whether or not the episode stops here: a full-length log says where
                    # it could have stopped (`scripts/settle_check.py` checks nothing changed after).
                    stop = self._moment(settled, ev.SETTLED, cfg.episode.stop_when_settled, (
                            f"settled at {w.time:.3f} s: the plan ended at {plan_end:.3f} s, and the arm, the balls "
                            f"and the container (at rest or held) have been still since {settled.since:.3f} s; "),
                            (("plan_end_s", plan_end), ("at_rest_since_s", settled.since)), f"running on to {end:g} s")
                    if stop:
                        break
        for event in monitor.close(w.time):
            log.write(topics.EVENTS, event)
        self.stage_times["execution"] = time.perf_counter() - t0
        # The simulation is not a pure stage (no inputs digest), but its wall time belongs with theirs.
        record_config = {"duration_s": end, "joint_log_decimation": decimation,
                         "stop_when_settled": cfg.episode.stop_when_settled, "stop_when_poured": cfg.episode.stop_when_poured,
                         "stop_when_landed": cfg.episode.stop_when_landed,
                         "settled_window_s": cfg.episode.settled_window_s}
        log.write(topics.stage("execution"), t.StageRecord(
            "execution", "ok", "", json.dumps(record_config),
            self.stage_times["execution"], code_version=code_revision()["revision"], stamp=self.now(),
        ))

    def _second_look(self, plan: KinematicsPlan, start: float, closed_joints: np.ndarray) -> KinematicsPlan | None:
        """At the end of the lift: capture again (the "held" look), measure the held container
        (the `held` stage), plan the pour again for it (the `repour` stage), and return that plan
        when it is the executed one up to now (it differs only from the lift on: otherwise the
        first plan goes on). Logs a `second_look` event saying which, and why."""
        w, log = self.world, self.log
        for frame in capture(w, self.config.cameras):
            log.camera_frame(replace(frame, gt_mask=None), "held")
        held = self.call("held", {"closed_joints": closed_joints, "joints": w.joint_state().positions})
        reason = held.reason if held.output is None or not held.ok else ""
        replanned = None
        if not reason:
            repour = self.call("repour")
            replanned = None if repour.output is None else repour.output.plan
            reason = repour.reason if repour.output is None or not repour.ok else _agrees(plan, replanned, w.time - start)
        if reason:
            measured = () if held.output is None else (("fitness", held.output.fitness),)
            log.write(topics.EVENTS, t.Event(ev.SECOND_LOOK, f"second look: the first plan goes on ({reason})",
                                             "warning", (("used", 0.0), *measured), w.time))
            return None
        estimate = held.output
        log.write(topics.EVENTS, t.Event(ev.SECOND_LOOK, (
            f"second look: the container had turned {estimate.turn_deg:+.1f} deg in the hand, its centre "
            f"{estimate.moved_m * 1000:.0f} mm from where a rigid carry puts it (fitness {estimate.fitness:.2f}); "
            "the pour re-planned for it"),
            "info", (("used", 1.0), ("turn_deg", estimate.turn_deg), ("moved_m", estimate.moved_m),
                     ("fitness", estimate.fitness)), w.time))
        return replanned

    def _commands(self, plan: KinematicsPlan, first: int, count: int, start: float) -> tuple[PlanSamples, PreparedCommands]:
        """The plan at the start of the `count` sim steps from step number `first` on (a plan
        started at sim time `start`), and those commands made ready for the simulator."""
        commands = plan.samples((first + np.arange(count)) * self.world.dt - start)
        return commands, self.world.prepare_commands(commands.positions, commands.velocities)

    def _moment(self, window: _Window, kind: str, stop: bool, message: str, values: tuple[tuple[str, float], ...],
                running_on: str = "running on") -> bool:
        """Log the moment a stop's condition has held (its event, whether or not it stops the
        episode there; `message` is finished with what happened next); True: stop."""
        window.reported = True
        self.log.write(topics.EVENTS, t.Event(kind, message + ("stopped" if stop else running_on), "info",
                                              (*values, ("stopped", float(stop))), self.world.time))
        return stop

    def _look(self, monitor: EpisodeMonitor, state: str, tracking_error: float) -> tuple[list[Contact], Observation]:
        """Ground truth at the look rate: one query of each body's pose serves the monitor and
        the log (`tracking_error`: the arm's largest joint error from its command, rad). Returns
        the gripper's contacts with the container, and what the monitor saw."""
        w, log = self.world, self.log
        contacts = w.gripper_contacts()
        struck = w.robot_world_contacts()
        container = w.container_pose()
        balls = w.ball_poses()
        obs = Observation(
            stamp=w.time,
            state=state,
            container_position=container.position,
            robot_touches_container=bool(contacts),
            balls_in_container=w.balls_in_container(container, balls.positions),
            balls_in_pit=w.balls_in_pit(balls.positions),
            tracking_error=tracking_error,
            container_tilt_deg=float(np.degrees(tilt(container))),
            ball_positions=balls.positions,
            held_pose=np.linalg.inv(w.hand_pose().matrix()) @ container.matrix(),
            robot_struck=max(((c.link, what, c.normal_force) for what, c in struck), key=lambda x: x[2], default=None),
        )
        for event in monitor.observe(obs):
            log.write(topics.EVENTS, event)
        log.write(topics.OBJECTS, self._objects(container, balls))
        touching = [("container", c) for c in contacts] + struck
        if touching:
            log.write(topics.CONTACTS, t.ContactSet(
                [c.link for _, c in touching], [what for what, _ in touching],
                np.array([c.position for _, c in touching]), np.array([c.normal_force for _, c in touching]), w.time,
            ))
        return contacts, obs

    def _objects(self, container: t.Pose | None = None, balls: t.PoseSet | None = None) -> t.Transforms:
        """Poses of the container and the balls now (queried unless the caller has them)."""
        container = container or self.world.container_pose()
        balls = balls or self.world.ball_poses()
        names = ["object", *(f"ball/{i}" for i in range(len(balls.positions)))]
        poses = [container, *(balls.pose(i) for i in range(len(balls.positions)))]
        return t.Transforms(names, poses, self.world.time)

    def finish(self, failure: str = "") -> t.EpisodeOutcome:
        w = self.world
        self.log.stage_boundary()
        final = self._objects()
        self.log.write(topics.FINAL_STATE, final)
        outcome = w.outcome()
        if failure:
            outcome = t.EpisodeOutcome(False, outcome.balls_total, outcome.balls_in_pit, "", f"{failure}; {outcome.details}", w.time)
        self.log.write(topics.OUTCOME, outcome)
        return outcome


class _Window:
    """Whether a condition judged at each look has held for `window_s` (`since`: from when);
    `reported` once its moment has been logged."""

    def __init__(self, window_s: float) -> None:
        self.window_s = window_s
        self.since: float | None = None
        self.reported = False

    def held(self, now: float, holds: bool) -> bool:
        if not holds:
            self.since = None
            return False
        if self.since is None:
            self.since = now
        return now - self.since >= self.window_s - 1e-9


class _Settled(_Window):
    """Whether the world has been settled for `window_s`, judged at each look; `since` is when
    it settled. Settled: the arm and every ball at rest, and the container at rest or held
    between both fingers. A container held in the closed gripper jitters in the solver's
    contacts (measured: up to 0.065 rad/s and 1.5 mm/s, above the rest speeds) without going
    anywhere while the arm is still; a ball in it jitters with it, and then the episode runs on."""

    def still(self, world: World, measured: t.JointState, contacts: list[Contact]) -> bool:
        held = {c.link for c in contacts} >= set(FINGER_LINKS)
        return self.held(world.time, world.arm_at_rest(measured) and world.at_rest(world.balls)
                         and (held or world.at_rest([world.container_body])))


# The state from which the pour is over: the container is level again over the pit.
POUR_OVER = "return"
# The state the second look comes before: the lift has ended, the container hangs in the hand.
SECOND_LOOK_AT = "move_to_pit"


# How far (rad, any joint) the re-planned pour may command the arm from where the executed plan
# does at the switch: the next sample is the re-planned motion's first (measured: under 1e-5).
_SWITCH_STEP = 1e-3


def _agrees(executed: KinematicsPlan, replanned: KinematicsPlan, until: float) -> str:
    """"" when `replanned` has every sample of `executed` up to `until` (s from the plans' start)
    and commands nearly the same there (`_SWITCH_STEP`), else why not."""
    old, new = executed.trajectory, replanned.trajectory
    count = int(np.searchsorted(old.times, until, side="right"))
    if len(new.times) <= count or len(old.times) <= count:
        return "the re-planned pour is shorter than what was executed"
    if not (np.array_equal(old.times[:count], new.times[:count])
            and np.array_equal(old.positions[:count], new.positions[:count])
            and executed.states[:count] == replanned.states[:count]):
        return "the re-planned pour differs from what was executed up to the lift (another grasp variant)"
    step = float(np.max(np.abs(executed.sample(until).positions[:7] - replanned.sample(until).positions[:7])))
    if step > _SWITCH_STEP:
        return f"the re-planned pour starts {step:.4f} rad from the executed one"
    return ""


def _planned_held_turn_deg(plan: KinematicsPlan) -> float:
    """The turn in the hand about the approach axis the plan expected the closing fingers to give
    the container (its `pinch_turn` event, deg); 0 for a plan that carries it rigidly."""
    turns = [dict(e.values)["turn_deg"] for e in plan.events if e.kind in (ev.PINCH_TURN, ev.HELD_MEASURED)]
    return float(turns[-1]) if turns else 0.0


def _planned_tilt_deg(plan: KinematicsPlan) -> float:
    """How far the plan turns the hand from over the pit to the pour (deg); NaN without a pour."""
    hands = {k.name: k.hand_pose for k in plan.keyframes}
    if "pit" not in hands or "pour" not in hands:
        return float("nan")
    turn = Rotation.from_quat(hands["pour"].quaternion) * Rotation.from_quat(hands["pit"].quaternion).inv()
    return float(np.degrees(turn.magnitude()))


def _check_settled(world: World) -> None:
    """Raise `SceneError` when the settled world is no pouring task: the container fell over, or
    a ball is not in it."""
    tilt = np.rad2deg(world.container_tilt())
    if tilt > MAX_SETTLED_TILT_DEG:
        raise SceneError(f"the container fell over while settling: tilted {tilt:.0f} deg")
    inside = world.balls_in_container()
    if not inside.all():
        raise SceneError(f"{int((~inside).sum())} of {len(inside)} balls are not in the container once settled")


def _run(ep: _Episode) -> t.EpisodeOutcome:
    ep.start()
    run = None
    for name in PIPELINE:
        run = ep.call(name)
        if run.output is None or (not run.ok and stage_for(name, ep.config).stops_episode_on_failure):
            return ep.finish(f"{name} {run.record.status}: {run.reason}")
    ep.execute(run.output)
    return ep.finish()


def _scene_invalid(log: EpisodeLog, stamp: float, err: SceneError, balls: int) -> t.EpisodeOutcome:
    log.write(topics.EVENTS, t.Event(ev.SCENE_INVALID, str(err), "error", (), stamp))
    outcome = t.EpisodeOutcome(False, balls, 0, ev.SCENE_INVALID, f"scene invalid: {err}", stamp)
    log.stage_boundary()
    log.write(topics.OUTCOME, outcome)
    return outcome


def _crashed(log: EpisodeLog, stamp: float, err: Exception) -> t.EpisodeOutcome:
    message = f"{type(err).__name__}: {err}"
    log.write(topics.EVENTS, t.Event(ev.CRASH, f"{message}\n{traceback.format_exc(limit=12)}", "error", (), stamp))
    outcome = t.EpisodeOutcome(False, 0, 0, "", f"crashed: {message}", stamp)
    log.stage_boundary()
    log.write(topics.OUTCOME, outcome)
    return outcome


def run_episode(
    spec: EpisodeSpec,
    config: Config,
    resources: Resources,
    out: Path | None,
    *,
    replacements: dict[str, Callable[..., Any]] | None = None,
    metadata: dict[str, dict[str, str]] | None = None,
    recorded: Recorded | None = None,
) -> EpisodeSummary:
    """Run and record one episode to `out` (None: run without a log, for benchmarks).

    `replacements` swap a stage's function (same signature) for another, e.g. one returning the
    grasp another log recorded (re-simulation); `metadata` adds records to the log; `recorded`
    gives the captures and quality a replayed log holds, to log instead of measuring again."""
    t0 = time.perf_counter()
    ep_config = spec.config_for(config)
    balls = ep_config.world.num_balls
    try:
        container = container_for(ep_config.world, spec.seed)
        scene = plan_scene(ep_config.world, container, spec.seed)
    except Exception as err:  # noqa: BLE001 (no scene is this episode's logged failure, never the run's end)
        with EpisodeWriter(out, _card(spec, _instance_name(ep_config, spec), 0.0, balls), ep_config.to_json()) as log:
            _write_metadata(log, resources, metadata)
            outcome = _scene_invalid(log, 0.0, err, balls) if isinstance(err, SceneError) else _crashed(log, 0.0, err)
        return EpisodeSummary(spec, outcome, {}, time.perf_counter() - t0, out)
    card = _card(spec, container.name, scene.container_yaw, balls, scene.ball_start, container.info)
    log = EpisodeWriter(out, card, ep_config.to_json())  # out None: logging off
    with log:
        _write_metadata(log, resources, metadata)
        ep: _Episode | None = None
        try:
            ep = _Episode(spec, ep_config, container, scene, resources, log, replacements or {}, recorded or Recorded())
            outcome = _run(ep)
        except SceneError as err:
            outcome = _scene_invalid(log, ep.world.time if ep else 0.0, err, balls)
        except Exception as err:  # noqa: BLE001 (one broken episode must not end a run: it is logged)
            outcome = _crashed(log, ep.world.time if ep else 0.0, err)
        finally:
            if ep is not None:
                ep.world.close()
    return EpisodeSummary(spec, outcome, ep.stage_times if ep else {}, time.perf_counter() - t0, out)


def _write_metadata(log: EpisodeLog, resources: Resources, metadata: dict[str, dict[str, str]] | None) -> None:
    log.metadata("models", resources.metadata())
    for name, record in (metadata or {}).items():
        log.metadata(name, record)


def _instance_name(config: Config, spec: EpisodeSpec) -> str:
    """What the card calls a container that could not be made."""
    mesh = config.world.object_mesh
    return f"{spec.object_class}-{Path(mesh).stem}" if mesh else f"{spec.object_class}-{spec.instance}"


