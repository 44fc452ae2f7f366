"""The failure-mode classifier, on real recorded failures and on logs built with the real logging code.

Every mode is tried on a real recorded failure (`failure_episodes`: the recorder, the world, the
stages, a setting that fails the way the mode says). The finer points of the rules (which of two
causes comes first, which kinematics events are relevant, near misses of a success) need
episodes the simulator does not produce on demand; those are built by `write_episode` with the
code the recorder uses: the stage wrapper (`stages.call.call_stage`) around a stage function
that returns a prepared result (so the stage records, their statuses and failure rules and the
outputs' topics are the recorder's), the outputs' log functions, a real kinematics plan (its
states, transitions, keyframes and diagnostics) with the case's planned events, the monitor
(`record.monitor.EpisodeMonitor`) watching a scripted course of the container and the balls (so
the events are the monitor's), and the runner's quality, crash and outcome records. The table's
and the report's tests build their runs with it too.
"""

from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ballpit.analysis import failures as f
from ballpit.analysis.table import episode_row, read_topics, signals_of
from ballpit.config import Config
from ballpit.errors import SceneError
from ballpit.log import events as ev
from ballpit.log import topics
from ballpit.log import types as t
from ballpit.log.reader import EpisodeReader
from ballpit.log.writer import EpisodeWriter
from ballpit.pipeline.grasping.stage import GraspResult
from ballpit.pipeline.kinematics.stage import KinematicsPlan, plan_pour
from ballpit.pipeline.perception.stage import PerceptionResult
from ballpit.record.config import PitFootprint
from ballpit.record.monitor import EpisodeMonitor, Observation
from ballpit.record.runner import OBJECTS_RATE_HZ, _crashed, _planned_tilt_deg, _scene_invalid, log_quality
from ballpit.stages.call import call_stage
from ballpit.stages.table import STAGES

from conftest import make_frame, tiny_resources
from failure_episodes import RECIPES

HANDLE = np.array([0.55, 0.05, 0.12])  # the container's handle grasp point
TOP_DOWN = Rotation.from_quat([1.0, 0.0, 0.0, 0.0])
REST = np.array([0.5, 0.0, 0.05])  # where the container stands
WEIGHTS = "ab" * 32
STAGE_STAMP = 0.417  # the stages run after the settle, at this sim time
LIFT_M = 0.2  # how far the container rises with the hand in a scripted lift


@dataclass(frozen=True)
class Planned:
    """A kinematics event, at the end of planner state `state` (as the planner stamps them)."""

    kind: str
    state: str
    severity: str = "warning"
    message: str = ""
    values: tuple[tuple[str, float], ...] = ()


@dataclass(frozen=True)
class Episode:
    """What a built log says. Stages run in order until one does not end `ok` (a kinematics
    plan that `failed` still executes, as in the runner); `statuses` "error" makes the stage
    raise. The course of the execution is scripted for the monitor: `touch` and `push_mm` in
    a state before the fingers close, whether the lift raises the container, the state it drops
    out of the hand in, and per ball where it goes (`balls`: "pit"; "outside", left beside the
    pit; "bounced", into the pit and out of it again; "late_in", left beside the pit and then
    into it; "back", into the pit, out of it and back; or "stays") and in which state it leaves
    the container (`ball_out`, default "pour")."""

    episode_id: str = "eval-mug-0000"
    object_class: str = "mug"
    statuses: dict[str, str] = field(default_factory=lambda: {"perception": "ok", "grasping": "ok", "kinematics": "ok"})
    error: str = ""  # the failed stage's reason, or what a raising stage raises
    mask_iou: tuple[float, ...] = (0.95, 0.93, np.nan)  # NaN: the container out of one camera's view
    cloud_precision: float = 0.98
    cloud_coverage: float = 0.97
    grasp_offset_mm: float = 5.0  # along x from the handle grasp
    grasp_turn_deg: float = 0.0  # about the approach axis
    planned: tuple[Planned, ...] = ()
    touch: str = ""
    push_mm: float = 0.0
    lift: bool = True
    drop_in: str = ""
    balls: tuple[str, ...] = ("pit",)
    ball_out: str = "pour"
    tilt_deg: float = 120.0  # the container's tilt, reached by the end of the pour's tipping
    end: float = 40.0
    crash: str = ""  # the episode raised after the stages (the runner's crash record)
    killed: bool = False  # cut at the last stage boundary before the outcome, like a killed writer
    scene_invalid: str = ""  # the runner could not make the scene: no stages, its event and the outcome
    monitor_pit: bool = True  # False: the monitor does not know the pit (logs made before it said where balls left)
    grasp_align_deg: float | None = None  # the grasp stage's turn into line with the pads (`grasping.align`; None: not enabled)
    pinch_slope_deg: float | None = None  # what the pads pinch, its slope from level (`grasping.align`; None: not logged)
    held_turn_deg: float | None = None  # the container's turn in the hand over the lift (None: the monitor not told the hand's pose)
    strike: str = ""  # the state in which panda_link6 presses on the ball pit with 300 N (`robot_struck`)


def case(**changes) -> Episode:
    return dataclasses.replace(Episode(), **changes)


@cache
def _resources():
    return tiny_resources(0, [])


@cache
def _plan() -> KinematicsPlan:
    """A real plan of the pour, from the handle grasp (its states, transitions, keyframes and
    diagnostics are the planner's); each case puts its own planned events on it."""
    config, resources = Config(), _resources()
    return plan_pour(t.Pose(HANDLE, TOP_DOWN.as_quat()), np.array(config.world.robot_home), np.asarray(config.world.ball_pit_position),
                     config.kinematics, arm=resources.kinematics.arm, container_position=REST)


def _state_end(plan: KinematicsPlan, state: str) -> float:
    """Plan time of the last sample of `state`."""
    return float(plan.trajectory.times[max(i for i, s in enumerate(plan.states) if s == state)])


def _perception(ep: Episode) -> PerceptionResult:
    rng = np.random.default_rng(0)
    cloud = t.PointCloud(rng.uniform(REST - 0.04, REST + 0.04, (600, 3)).astype(np.float32))
    status = ep.statuses["perception"]
    return PerceptionResult("geometric", status="failed" if status == "failed" else "ok", reason=ep.error if status == "failed" else "",
                            cloud=cloud, sample=cloud)


def _grasp(ep: Episode) -> GraspResult:
    chosen = HANDLE + [ep.grasp_offset_mm / 1000.0, 0.0, 0.0]
    turn = (TOP_DOWN * Rotation.from_euler("z", ep.grasp_turn_deg, degrees=True)).as_quat()
    # a pruned candidate with a lower energy than the chosen one: the table must not take the minimum
    positions = np.stack([chosen + 0.05, chosen, chosen - 0.05])
    candidates = t.PoseSet("grasp_candidates", positions, np.tile(turn, (3, 1)),
                           {"energy": np.array([0.05, 0.02, 0.01]), "feasible": np.array([1.0, 1.0, 0.0]),
                            "chosen": np.array([0.0, 1.0, 0.0]), "seat_advance": np.array([0.0, 0.007, 0.0]),
                            **({"align_turn": np.array([0.0, np.deg2rad(ep.grasp_align_deg), 0.0])} if ep.grasp_align_deg is not None else {}),
                            **({"align_slope": np.array([np.nan, np.deg2rad(ep.pinch_slope_deg), np.nan])} if ep.pinch_slope_deg is not None else {})})
    return GraspResult(t.Pose(chosen, turn), candidates, candidates, np.zeros((2, 3)), np.zeros((4, 8), np.float32),
                       np.zeros((4, 8), np.float32), 1)


def _kinematics(ep: Episode) -> KinematicsPlan:
    plan = _plan()
    events = [t.Event(p.kind, p.message or f"{p.kind} seen", p.severity, p.values, _state_end(plan, p.state)) for p in ep.planned]
    return dataclasses.replace(plan, events=events)


def _prepared(ep: Episode, stage: str, result):
    def function(**_):
        if ep.statuses[stage] == "error":
            raise RuntimeError(ep.error)
        return result

    return function


def _stages(log: EpisodeWriter, ep: Episode) -> KinematicsPlan | None:
    """Run the three stages through the stage wrapper; the plan when the episode executes."""
    config, resources = Config(), _resources()
    log.write(topics.GRASP_GROUND_TRUTH, t.PoseSet("ground_truth", np.stack([HANDLE, HANDLE]),
                                                   np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0]]), stamp=STAGE_STAMP))
    world = {"target_body_id": 3, "initial_joints": np.array(config.world.robot_home)}
    results = {"perception": _perception(ep), "grasping": _grasp(ep), "kinematics": _kinematics(ep)}
    run = None
    for name in ("perception", "grasping", "kinematics"):
        run = call_stage(log, STAGES[name], config, resources, world, stamp=STAGE_STAMP, function=_prepared(ep, name, results[name]))
        if name == "perception" and run.output is not None:
            log_quality(log, np.array(ep.mask_iou), ep.cloud_precision, ep.cloud_coverage, STAGE_STAMP)
        if run.output is None or (not run.ok and STAGES[name].stops_episode_on_failure):
            return None
    return run.output


def _turned_z(deg: float) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = Rotation.from_euler("z", deg, degrees=True).as_matrix()
    return out


def _execute(log: EpisodeWriter, ep: Episode, plan: KinematicsPlan) -> dict[int, bool]:
    """The execution as the runner logs it: planner transitions at sim rate, and what the monitor
    reports of the scripted course at its rate. Returns which balls ended in the pit."""
    world_hz = Config().world.time_step_hz
    steps = round(world_hz / OBJECTS_RATE_HZ)
    monitor = EpisodeMonitor(REST.copy(), planned_tilt_deg=_planned_tilt_deg(plan), pit=PitFootprint.of(Config().world) if ep.monitor_pit else None)
    pit = np.asarray(Config().world.ball_pit_position)
    reasons = {tr.state: tr.reason for tr in plan.transitions}
    spans = {s: (min(plan.trajectory.times[i] for i, x in enumerate(plan.states) if x == s), _state_end(plan, s)) for s in set(plan.states)}

    def mid(state: str) -> float:
        return STAGE_STAMP + sum(spans[state]) / 2 if state in spans else np.inf

    dropped, pushed = mid(ep.drop_in), mid(ep.touch or "grasp")
    pour_s = Config().kinematics.durations.pour_s
    leave = [mid(ep.ball_out) if fate != "stays" else np.inf for fate in ep.balls]
    state, k, in_pit = "", 0, {}
    while (now := STAGE_STAMP + k / world_hz) < ep.end - 1e-9:
        sample = plan.sample(now - STAGE_STAMP)
        if sample.state != state:
            log.write(topics.PLANNER_STATE, t.PlannerTransition(state, sample.state, reasons.get(sample.state, ""), now))
            state = sample.state
        k += 1
        if k % steps:
            continue
        start, stop = spans["lift"]
        progress = np.clip((now - STAGE_STAMP - start) / (stop - start), 0.0, 1.0)
        rise = LIFT_M * progress if ep.lift and now < dropped else 0.0
        position = REST + [ep.push_mm / 1000.0 if now >= pushed else 0.0, 0.0, rise]
        courses = [_course(fate, now - leave[i]) for i, fate in enumerate(ep.balls)]
        in_pit = {i: course[0] for i, course in enumerate(courses)}
        # Held, a ball rides with the container; out of it, it falls over the pit (or beside it)
        # and lies in it, or beside it.
        beside = [course[1] for course in courses]
        balls = np.array([position + [0.0, 0.0, 0.03] if now < leave[i] else pit + [0.25 if beside[i] else 0.0, 0.0, 0.03]
                          for i in range(len(ep.balls))]).reshape(-1, 3)
        tipping = np.clip((now - STAGE_STAMP - spans["pour"][0]) / (pour_s or 1.0), 0.0, 1.0) if state == "pour" else 0.0
        observation = Observation(now, state, position, state == ep.touch, np.array([now < x for x in leave], dtype=bool),
                                  np.array([in_pit[i] for i in range(len(ep.balls))], dtype=bool), 0.0,
                                  container_tilt_deg=ep.tilt_deg * tipping, ball_positions=balls,
                                  held_pose=None if ep.held_turn_deg is None else _turned_z(ep.held_turn_deg * progress),
                                  robot_struck=("panda_link6", "ball_pit", 300.0) if state == ep.strike else None)
        for event in monitor.observe(observation):
            log.write(topics.EVENTS, event)
    for event in monitor.close(now):
        log.write(topics.EVENTS, event)
    return in_pit


def _course(fate: str, since: float) -> tuple[bool, bool]:
    """Whether a ball of `fate` is in the pit, and whether it is beside it (off its footprint),
    `since` s after it left the container (see `Episode.balls`)."""
    if since < 0.0 or fate == "stays":
        return False, False
    spans = {  # (in the pit from, to), (beside it from, to), s after leaving
        "pit": [((0.2, np.inf), None)],
        "outside": [(None, (0.0, np.inf))],
        "bounced": [((0.2, 1.0), (1.0, np.inf))],
        "late_in": [((0.4, np.inf), (0.0, 0.4))],  # left it beside the pit, then rolled into it
        "back": [((0.2, 1.0), (1.0, 1.5)), ((1.5, np.inf), None)],  # bounced out and back in
    }[fate]
    inside = any(p is not None and p[0] <= since < p[1] for p, _ in spans)
    off = any(b is not None and b[0] <= since < b[1] for _, b in spans)
    return inside, off


def _write_end(log: EpisodeWriter, ep: Episode, in_pit: dict[int, bool]) -> None:
    if ep.crash:
        _crashed(log, ep.end, RuntimeError(ep.crash))
        return
    balls = [f"ball/{i}" for i in range(len(ep.balls))]
    poses = [t.Pose([0.0, 0.55 if in_pit.get(i) else 0.2, 0.02], [0, 0, 0, 1.0]) for i in range(len(ep.balls))]
    log.write(topics.FINAL_STATE, t.Transforms(["object", *balls], [t.Pose(REST, [0, 0, 0, 1.0]), *poses], ep.end))
    n, k = len(ep.balls), sum(in_pit.values())
    log.write(topics.OUTCOME, t.EpisodeOutcome(n > 0 and k == n, n, k, "", f"{k} of {n} balls in the ball pit", ep.end))


def write_episode(path: Path, ep: Episode = Episode(), config_json: str | None = None) -> Path:
    """Write `ep` as an episode log at `path` (recording `config_json`, default `Config()`'s)."""
    card = t.EpisodeCard(ep.episode_id, "eval", ep.object_class, f"{ep.object_class}-7", 11, 0.35, len(ep.balls))
    rng = np.random.default_rng(1)
    log = EpisodeWriter(path, card, Config().to_json() if config_json is None else config_json)
    log.metadata("models", {"lndf_weights_sha256": WEIGHTS, "demos_sha256": "cd" * 32})
    if ep.scene_invalid:  # the runner's record of a scene it could not make: no stages ran
        _scene_invalid(log, 0.0, SceneError(ep.scene_invalid), len(ep.balls))
        log.close()
        return path
    for camera in ("left", "front", "right"):
        log.camera_frame(make_frame(rng, camera, stamp=STAGE_STAMP))
    log.stage_boundary()
    plan = _stages(log, ep)
    in_pit = _execute(log, ep, plan) if plan is not None and not ep.crash else {}
    log.stage_boundary()
    cut_at = path.stat().st_size  # everything before it is flushed: what a killed writer leaves
    _write_end(log, ep, in_pit)
    log.close()
    if ep.killed:
        with open(path, "r+b") as fh:
            fh.truncate(cut_at)
    return path


MISSED = {"lift": False, "balls": ("stays",)}  # the lift leaves the container (and its ball) on the floor: grasp_missed
IK_POUR = Planned(ev.IK_NOT_CONVERGED, "pour", "error", "IK did not reach the pour keyframe")

# name: (episode, primary, secondary, a phrase the evidence must contain)
CASES = {
    "scene_invalid": (case(scene_invalid="mug-x: no place for a ball of radius 0.012 m in its opening or its cavity"),
                      f.SCENE_INVALID, (), "scene invalid: mug-x: no place for a ball"),
    "killed": (case(killed=True), f.TIMEOUT_OR_CRASH, (), "no outcome"),
    "stage_raised": (case(statuses={"perception": "ok", "grasping": "error", "kinematics": "ok"}, error="boom"),
                     f.TIMEOUT_OR_CRASH, (), "grasping stage raised: RuntimeError: boom"),
    "crash_event": (case(crash="bad scene", end=12.0), f.TIMEOUT_OR_CRASH, (), "crashed: RuntimeError: bad scene"),
    "no_detection": (case(statuses={"perception": "failed", "grasping": "ok", "kinematics": "ok"}, error="no box for 'a coffee mug'"),
                     f.PERCEPTION, (), "perception failed: no box"),
    "bad_crop": (case(cloud_precision=0.6, **MISSED), f.PERCEPTION, (f.GRASP_MISSED_HANDLE,), "cloud precision 0.60 < 0.9"),
    "low_mask_iou": (case(mask_iou=(0.3, 0.5, 0.6), **MISSED), f.PERCEPTION, (f.GRASP_MISSED_HANDLE,), "mask IoU 0.47 < 0.7"),
    "grasp_beside_handle": (case(grasp_offset_mm=80.0, **MISSED), f.GRASP_MISSED_HANDLE, (), "80 mm from the nearest handle grasp"),
    "joint_limit_in_pour": (
        case(statuses={"perception": "ok", "grasping": "ok", "kinematics": "failed"}, balls=("stays",),
             planned=(Planned(ev.SINGULARITY, "pour"), Planned(ev.JOINT_LIMIT, "pour"), IK_POUR)),
        f.SINGULARITY_OR_JOINT_LIMIT, (f.IK_NOT_CONVERGED, f.POUR_MISSED_PIT), "singularity seen"),
    "ik_at_grasp": (
        # the singularity is in another state, and the IK error on the way home came after the failure
        case(planned=(Planned(ev.SINGULARITY, "pregrasp"), Planned(ev.IK_NOT_CONVERGED, "grasp", "error", "IK did not reach the grasp keyframe"),
                      Planned(ev.IK_NOT_CONVERGED, "home", "error", "IK did not reach home")), **MISSED),
        f.IK_NOT_CONVERGED, (f.GRASP_MISSED_HANDLE,), "IK did not reach the grasp keyframe"),
    "unreachable_and_pushed": (  # IK missed the grasp keyframe, so the hand pushed the container
        case(push_mm=15.0, planned=(Planned(ev.IK_NOT_CONVERGED, "grasp", "error"),), **MISSED),
        f.IK_NOT_CONVERGED, (f.KINEMATIC_COLLISION, f.GRASP_MISSED_HANDLE), "ik_not_converged seen"),
    "beside_handle_and_unreachable": (  # the grasp pose itself was wrong: the IK error follows from it
        case(grasp_offset_mm=80.0, planned=(Planned(ev.IK_NOT_CONVERGED, "grasp", "error"),), **MISSED),
        f.GRASP_MISSED_HANDLE, (f.IK_NOT_CONVERGED,), "80 mm"),
    "pushed_container": (case(push_mm=15.0, **MISSED), f.KINEMATIC_COLLISION, (f.GRASP_MISSED_HANDLE,), "container moved 15 mm during grasp"),
    "bumped_then_slipped": (case(touch="grasp", drop_in="move_to_pit", balls=("stays",)),
                            f.KINEMATIC_COLLISION, (f.GRASP_SLIPPED,), "robot touched the container during grasp"),
    "arm_struck_the_pit": (case(strike="pour", balls=("stays",)), f.KINEMATIC_COLLISION, (f.POUR_MISSED_PIT,),
                           "panda_link6 pressed on the ball pit with 300 N during pour"),
    "struck_after_the_failure_showed": (case(strike="return", **MISSED), f.GRASP_MISSED_HANDLE, (),
                                        "the lift raised the container 0 mm only"),
    "lift_failed": (case(**MISSED), f.GRASP_MISSED_HANDLE, (), "the lift raised the container 0 mm only"),
    "slipped": (case(drop_in="move_to_pit", ball_out="move_to_pit", balls=("outside",)),
                f.GRASP_SLIPPED, (f.BALL_LOST_BEFORE_POUR,), "container fell out of the hand during move_to_pit"),
    "ball_jumped_out": (case(ball_out="move_to_pit", balls=("outside",)), f.BALL_LOST_BEFORE_POUR, (),
                        "ball 0 left the container during move_to_pit"),
    "out_of_time": (case(end=8.0), f.TIMEOUT_OR_CRASH, (), "ended at 8.00 s during lift, before the pour"),
    "pour_missed": (case(balls=("outside",)), f.POUR_MISSED_PIT, (),
                    "0 of 1 balls in the pit after the pour (1 left the container during it: 1 beside the pit, up to 110 mm off its edge)"),
    "bounced_out": (case(balls=("pit", "bounced")), f.POUR_MISSED_PIT, (),
                    "1 of 2 balls in the pit after the pour (2 left the container during it: 1 in the pit that bounced out of it)"),
    "stayed_in_container": (case(balls=("pit", "stays")), f.POUR_MISSED_PIT, (), "1 of 2 balls"),
    "turned_in_hand": (case(balls=("stays",), tilt_deg=62.0), f.POUR_MISSED_PIT, (),
                       ("0 of 1 balls in the pit after the pour (0 left the container during it); "
                        "the container tipped at most 62 deg of the 140 planned")),
    "no_balls": (case(balls=()), f.UNEXPLAINED, (), "no rule matched"),
}


def classify_log(path: Path) -> f.Classification:
    return f.classify(signals_of(read_topics(EpisodeReader(path, recover=True))))


@pytest.fixture(scope="module")
def built_logs(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("failures")
    return {name: write_episode(root / f"{name}.mcap", ep) for name, (ep, *_) in CASES.items()}


# -- real recorded failures ----------------------------------------------------------------------


@pytest.mark.slow
def test_a_link_that_struck_the_pit_is_logged_as_a_contact_with_it(failure_run):
    """The recorder logs the robot's contacts with the ball pit beside those with the container
    (`/sim/contacts`, `body_b`), and its monitor the moment one pressed hard (`robot_struck`)."""
    log = EpisodeReader(failure_run.paths["arm_into_the_pit"])
    struck = [e for e in log.values(topics.EVENTS) if e.kind == ev.ROBOT_STRUCK]
    assert len(struck) == 1
    at_pit = [(c.stamp, a, f) for c in log.values(topics.CONTACTS) for a, b, f in zip(c.body_a, c.body_b, c.normal_forces)
              if b == "ball_pit"]
    assert at_pit and min(stamp for stamp, *_ in at_pit) <= struck[0].stamp
    assert max(f for *_, f in at_pit) >= dict(struck[0].values)["force_n"] - 1e-6
    poured = [e for e in EpisodeReader(failure_run.paths["poured"]).values(topics.EVENTS) if e.kind == ev.ROBOT_STRUCK]
    assert poured == []


@pytest.mark.slow
@pytest.mark.parametrize("name", [n for n, r in RECIPES.items() if r.mode])
def test_a_real_failure_gets_its_mode(name, failure_run):
    recipe = RECIPES[name]
    verdict = classify_log(failure_run.paths[name])
    assert verdict.primary == recipe.mode and re.search(recipe.evidence, verdict.evidence), verdict.evidence
    assert verdict.primary not in verdict.secondary


@pytest.mark.slow
def test_every_mode_is_seen_on_a_real_failure_and_a_success_has_none(failure_run):
    assert {r.mode for r in RECIPES.values() if r.mode} == set(f.MODES)
    assert classify_log(failure_run.paths["poured"]) == f.Classification("", (), "")


@pytest.mark.slow
def test_the_moments_are_the_logs(failure_run):
    """A verdict's moment is its cause's: the event the rule cites, the stage record, the end of
    the pour; the failure shows at the first grasp or ball event."""
    def events(name: str, kind: str) -> list[t.Event]:
        return [e for e in EpisodeReader(failure_run.paths[name]).values(topics.EVENTS) if e.kind == kind]

    slipped = classify_log(failure_run.paths["weak_grip_fast_carry"])
    assert slipped.at == slipped.shown_at == events("weak_grip_fast_carry", ev.GRASP_LOST)[0].stamp
    assert dict(slipped.values)["rise_m"] == dict(events("weak_grip_fast_carry", ev.GRASP_LOST)[0].values)["rise_m"]
    above = classify_log(failure_run.paths["grasp_above_handle"])
    grasp_stage = EpisodeReader(failure_run.paths["grasp_above_handle"]).last(topics.stage("grasping"))
    assert above.at == grasp_stage.stamp and above.shown_at == events("grasp_above_handle", ev.GRASP_MISSED)[0].stamp
    assert dict(above.values)["grasp_distance_mm"] == pytest.approx(80.0, abs=0.01)
    stuck = classify_log(failure_run.paths["ik_cannot_step"])
    assert stuck.at == events("ik_cannot_step", ev.IK_NOT_CONVERGED)[0].stamp
    tipped = classify_log(failure_run.paths["pour_30_degrees"])
    transitions = EpisodeReader(failure_run.paths["pour_30_degrees"]).values(topics.PLANNER_STATE)
    assert tipped.at == next(tr.stamp for tr in transitions if tr.previous == "pour")


# -- the rules' finer points, on built logs ------------------------------------------------------------


@pytest.mark.parametrize("name", CASES)
def test_each_case_gets_its_mode(name, built_logs):
    _, primary, secondary, evidence = CASES[name]
    verdict = classify_log(built_logs[name])
    assert (verdict.primary, verdict.secondary) == (primary, secondary), verdict.evidence
    assert evidence in verdict.evidence


@pytest.mark.parametrize("name", CASES)
def test_a_failed_episode_has_exactly_one_primary_mode(name, built_logs):
    row = episode_row(built_logs[name])
    assert not row["success"]
    assert row["failure_mode"] in f.MODES and row["failure_mode"] not in row["secondary"].split(",")
    assert row["evidence"]


def test_every_mode_and_every_rule_is_proven_to_fire(built_logs):
    assert {primary for _, primary, _, _ in CASES.values()} == set(f.MODES)
    first_rules = set()
    for path in built_logs.values():
        signals = signals_of(read_topics(EpisodeReader(path, recover=True)))
        first_rules.add(next((i for i, rule in enumerate(f.RULES) if rule.check(signals, f.Thresholds()) is not None), None))
    assert first_rules == {*range(len(f.RULES)), None}


def test_a_success_has_no_mode_but_lists_its_near_misses(tmp_path):
    clean = classify_log(write_episode(tmp_path / "clean.mcap"))
    shaky = classify_log(write_episode(tmp_path / "shaky.mcap", case(planned=(IK_POUR,))))
    assert clean == f.Classification("", (), "")
    assert (shaky.primary, shaky.secondary, shaky.evidence) == ("", (f.IK_NOT_CONVERGED,), "")
    assert [mode for mode, _ in shaky.findings] == [f.IK_NOT_CONVERGED]


def test_irrelevant_kinematics_is_not_a_secondary_signal(tmp_path):
    home = Planned(ev.IK_NOT_CONVERGED, "home", "error", "IK did not reach home")
    verdict = classify_log(write_episode(tmp_path / "ep.mcap", case(balls=("outside",), planned=(home,))))
    assert (verdict.primary, verdict.secondary) == (f.POUR_MISSED_PIT, ())


def test_a_missed_pour_names_an_unplanned_turn_in_the_hand(tmp_path):
    """The recorder's `held_turn` in a missed pour's evidence when the container turned in the
    hand at least `held_turn_deg` more than the plan expected; not below that, nor for a pour
    that landed."""
    turned = classify_log(write_episode(tmp_path / "turned.mcap", case(balls=("outside",), held_turn_deg=25.0)))
    assert turned.primary == f.POUR_MISSED_PIT
    assert turned.evidence.endswith("; it had turned +25 deg in the hand about the approach axis before the pour "
                                    "(planned as carried rigidly)")
    assert dict(turned.values)["held_turn_deg"] == pytest.approx(25.0, abs=0.5)
    slight = classify_log(write_episode(tmp_path / "slight.mcap", case(balls=("outside",), held_turn_deg=6.0)))
    assert "in the hand" not in slight.evidence and "held_turn_deg" not in dict(slight.values)
    poured = classify_log(write_episode(tmp_path / "poured.mcap", case(held_turn_deg=25.0)))
    assert poured.primary == "" and "in the hand" not in poured.evidence


def test_thresholds_decide_perception():
    signals = f.EpisodeSignals(has_outcome=True, success=False, balls_total=1, cloud_coverage=0.4)
    assert f.classify(signals).primary == f.PERCEPTION
    assert dict(f.classify(signals).values) == {"cloud_coverage": 0.4, "min_cloud_coverage": 0.5}
    assert f.classify(signals, f.Thresholds(min_cloud_coverage=0.3)).primary == f.UNEXPLAINED


def test_state_at_follows_the_executed_transitions(built_logs):
    signals = signals_of(read_topics(EpisodeReader(built_logs["pour_missed"])))
    first = signals.transitions[0]
    close = next(tr for tr in signals.transitions if tr.state == "close")
    assert signals.state_at(first.stamp - 1e-3) == "" and signals.state_at(first.stamp) == first.state
    assert signals.state_at(close.stamp - 1e-3) == close.previous and signals.state_at(close.stamp) == "close"
    assert signals.state_at(1e6) == signals.transitions[-1].state
    assert signals.pour_start == next(tr.stamp for tr in signals.transitions if tr.state == f.POUR)
    assert signals.pour_end == next(tr.stamp for tr in signals.transitions if tr.previous == f.POUR)


def test_the_documented_rules_are_the_rules():
    rows = re.findall(r"^\| (\d+) \| `(\w+)` \|", f.__doc__, flags=re.M)
    assert [int(n) for n, _ in rows] == list(range(1, len(f.RULES) + 2))
    assert [mode for _, mode in rows] == [r.mode for r in f.RULES] + [f.UNEXPLAINED]
