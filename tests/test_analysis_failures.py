"""The failure-mode classifier on constructed episode logs: one per mode (and per rule).

`write_episode` writes a log the way the runner does (card, stage records, perception quality,
grasp candidates and ground truth, kinematics diagnostics, planner transitions as executed, the
monitor's events, final state and outcome), by default a successful one-ball pour; each case
changes what its failure changes. The table and report tests build their runs with it too.
"""

from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ballpit.analysis import failures as f
from ballpit.analysis.table import episode_row, read_topics, signals_of
from ballpit.log import events as ev
from ballpit.log import topics
from ballpit.log import types as t
from ballpit.log.reader import EpisodeReader
from ballpit.log.writer import EpisodeWriter

# The executed planner transitions of a real 40-s mug episode.
TIMELINE = (
    ("initial", 0.417), ("settle", 0.921), ("pregrasp", 1.921), ("grasp", 4.421), ("close", 5.921),
    ("lift", 6.921), ("move_to_pit", 8.796), ("pour", 11.796), ("unpour", 17.746), ("return", 22.696),
    ("home", 25.696),
)
HANDLE = np.array([0.6, 0.1, 0.12])
TOP_DOWN = Rotation.from_quat([1.0, 0.0, 0.0, 0.0])
WEIGHTS = "ab" * 32


def event(kind: str, stamp: float, severity: str = "warning", message: str = "") -> t.Event:
    return t.Event(kind, message or f"{kind} seen", severity, (), stamp)


POURED = (
    event(ev.CONTAINER_LIFTED, 8.82, "info"),
    event(ev.BALL_LEFT_CONTAINER, 14.78, "info"),
    event(ev.BALL_IN_PIT, 14.92, "info"),
)


@dataclass
class Episode:
    """What a constructed log says. Stages run in order until one is not `ok` (a kinematics
    plan that `failed` still executes, as in the runner); execution logs the transitions and
    events before `end`."""

    episode_id: str = "eval-mug-0000"
    object_class: str = "mug"
    statuses: dict[str, str] = field(default_factory=lambda: {"perception": "ok", "grasping": "ok", "kinematics": "ok"})
    error: str = ""  # the failed stage's error
    stage_times: dict[str, float] = field(default_factory=lambda: {"perception": 0.4, "grasping": 1.8, "kinematics": 2.5})
    mask_iou: tuple[float, ...] = (0.95, 0.93, np.nan)  # NaN: the container out of one camera's view
    cloud_precision: float = 0.98
    cloud_coverage: float = 0.97
    grasp_offset_mm: float = 5.0  # along x from the handle grasp
    grasp_turn_deg: float = 0.0  # about the approach axis
    ik_error_mm: tuple[float, ...] = (0.1, 3.5, 0.2)
    manipulability: tuple[float, ...] = (0.08, 0.03, 0.05)
    events: tuple[t.Event, ...] = POURED
    end: float = 40.0
    num_balls: int = 1
    balls_in_pit: int = 1
    crash: str = ""  # the episode raised after the stages (a `crash` event, like the runner's)
    killed: bool = False  # cut at the last stage boundary before the outcome, like a killed writer
    scene_invalid: str = ""  # the runner could not make the scene: no stages, its event and the outcome


def _ran(ep: Episode) -> list[str]:
    ran = []
    for stage in ("perception", "grasping", "kinematics"):
        ran.append(stage)
        status = ep.statuses[stage]
        if status == "error" or (status == "failed" and stage != "kinematics"):
            break
    return ran


def _write_stages(log: EpisodeWriter, ep: Episode, ran: list[str]) -> None:
    stamp = 0.417
    log.write(topics.GRASP_GROUND_TRUTH, t.PoseSet("ground_truth", np.stack([HANDLE, HANDLE]),
                                                   np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0]])), stamp)
    for stage in ran:
        if stage == "perception" and ep.statuses[stage] == "ok":
            for name, value in (("mask_iou", ep.mask_iou), ("cloud_precision", ep.cloud_precision), ("cloud_coverage", ep.cloud_coverage)):
                log.write(topics.PERCEPTION_QUALITY, t.Tensor(name, np.array(value, dtype=np.float64)), stamp)
        if stage == "grasping" and ep.statuses[stage] == "ok":
            chosen = HANDLE + [ep.grasp_offset_mm / 1000.0, 0.0, 0.0]
            turn = (TOP_DOWN * Rotation.from_euler("z", ep.grasp_turn_deg, degrees=True)).as_quat()
            # a pruned candidate with a lower energy than the chosen one: the table must not take the minimum
            positions = np.stack([chosen + 0.05, chosen, chosen - 0.05])
            log.write(topics.GRASP_CANDIDATES, t.PoseSet("grasp_candidates", positions, np.tile(turn, (3, 1)),
                                                         {"energy": np.array([0.05, 0.02, 0.01]),
                                                          "feasible": np.array([1.0, 1.0, 0.0])}), stamp)
            log.write(topics.GRASP_POSE, t.Pose(chosen, turn), stamp)
        if stage == "kinematics" and ep.statuses[stage] != "error":
            for name, values in (("position_error_mm", ep.ik_error_mm), ("rotation_error_deg", np.divide(ep.ik_error_mm, 10)),
                                 ("manipulability", ep.manipulability)):
                log.write(topics.KINEMATICS_DIAGNOSTICS, t.Tensor(name, np.array(values, dtype=np.float64)), stamp)
        status = ep.statuses[stage]
        error = ep.error if status != "ok" else ""
        log.write(topics.stage(stage), t.StageRecord(stage, status, "0" * 64, "{}", ep.stage_times[stage], error, "rev"), stamp)
        log.stage_boundary()


def _write_execution(log: EpisodeWriter, ep: Episode) -> None:
    previous = ""
    for state, stamp in TIMELINE:
        if stamp < ep.end:
            log.write(topics.PLANNER_STATE, t.PlannerTransition(previous, state, "constructed", stamp))
            previous = state
    for e in ep.events:
        if e.stamp < ep.end:
            log.write(topics.EVENTS, e)
    log.stage_boundary()


def _write_end(log: EpisodeWriter, ep: Episode, executed: bool) -> None:
    balls = [f"ball/{i}" for i in range(ep.num_balls)]
    in_pit = [t.Pose([0.1 + 0.01 * i, 0.5, 0.02], [0, 0, 0, 1.0]) for i in range(ep.num_balls)]
    log.write(topics.FINAL_STATE, t.Transforms(["object", *balls], [t.Pose(HANDLE, [0, 0, 0, 1.0]), *in_pit]), ep.end)
    if ep.crash:
        log.write(topics.EVENTS, t.Event(ev.CRASH, f"{ep.crash}\nTraceback ...", "error", (), ep.end))
    total = 0 if ep.crash else ep.num_balls
    in_pit_n = ep.balls_in_pit if executed and not ep.crash else 0
    success = total > 0 and in_pit_n == total
    log.write(topics.OUTCOME, t.EpisodeOutcome(success, total, in_pit_n, "", f"{in_pit_n} of {total} balls", ep.end))


def write_episode(path: Path, ep: Episode = Episode()) -> Path:
    """Write `ep` as an episode log at `path`."""
    card = t.EpisodeCard(ep.episode_id, "eval", ep.object_class, f"{ep.object_class}-7", 11, 0.35, ep.num_balls)
    log = EpisodeWriter(path, card, "{}")
    log.metadata("models", {"lndf_weights_sha256": WEIGHTS, "demos_sha256": "cd" * 32})
    if ep.scene_invalid:
        log.write(topics.EVENTS, t.Event(ev.SCENE_INVALID, ep.scene_invalid, "error", (), 0.0))
        log.write(topics.OUTCOME, t.EpisodeOutcome(False, ep.num_balls, 0, ev.SCENE_INVALID, "scene invalid", 0.0))
        log.close()
        return path
    ran = _ran(ep)
    _write_stages(log, ep, ran)
    executed = ran == ["perception", "grasping", "kinematics"] and ep.statuses["kinematics"] != "error" and not ep.crash
    if executed:
        _write_execution(log, ep)
    cut_at = path.stat().st_size  # everything before it is flushed: what a killed writer leaves
    _write_end(log, ep, executed)
    log.close()
    if ep.killed:
        with open(path, "r+b") as fh:
            fh.truncate(cut_at)
    return path


def case(**changes) -> Episode:
    return dataclasses.replace(Episode(), **changes)


def _lost_ball(stamp: float) -> t.Event:
    return event(ev.BALL_LEFT_CONTAINER, stamp, "warning")


# name: (episode, primary, secondary, a phrase the evidence must contain)
FAILURES = {
    "scene_invalid": (case(scene_invalid="mug-x: no place for a ball of radius 0.012 m in its opening or its cavity"),
                      f.SCENE_INVALID, (), "scene invalid: mug-x: no place for a ball"),
    "killed": (case(killed=True), f.TIMEOUT_OR_CRASH, (), "no outcome"),
    "stage_raised": (case(statuses={"perception": "ok", "grasping": "error", "kinematics": "ok"}, error="RuntimeError: boom\nTraceback"),
                     f.TIMEOUT_OR_CRASH, (), "grasping stage raised: RuntimeError: boom"),
    "crash_event": (case(crash="ValueError: bad scene"), f.TIMEOUT_OR_CRASH, (), "crashed: ValueError: bad scene"),
    "no_detection": (case(statuses={"perception": "failed", "grasping": "ok", "kinematics": "ok"}, error="no box for 'a coffee mug'"),
                     f.PERCEPTION, (), "perception failed: no box"),
    "bad_crop": (case(cloud_precision=0.6, events=(event(ev.GRASP_MISSED, 8.8, "error"),), balls_in_pit=0),
                 f.PERCEPTION, (f.GRASP_MISSED_HANDLE,), "cloud precision 0.60 < 0.9"),
    "low_mask_iou": (case(mask_iou=(0.3, 0.5, 0.6), events=(event(ev.GRASP_MISSED, 8.8, "error"),), balls_in_pit=0),
                     f.PERCEPTION, (f.GRASP_MISSED_HANDLE,), "mask IoU 0.47 < 0.7"),
    "grasp_beside_handle": (case(grasp_offset_mm=80.0, events=(event(ev.GRASP_MISSED, 8.8, "error"),), balls_in_pit=0),
                            f.GRASP_MISSED_HANDLE, (), "80 mm from the nearest handle grasp"),
    "joint_limit_in_pour": (
        case(statuses={"perception": "ok", "grasping": "ok", "kinematics": "failed"}, balls_in_pit=0,
             events=(POURED[0], event(ev.SINGULARITY, 14.1), event(ev.JOINT_LIMIT, 15.4),
                     event(ev.IK_NOT_CONVERGED, 15.74, "error", "IK did not reach the pour keyframe"))),
        f.SINGULARITY_OR_JOINT_LIMIT, (f.IK_NOT_CONVERGED, f.POUR_MISSED_PIT), "singularity seen (14.10 s), then IK did not reach the pour"),
    "ik_at_grasp": (
        # the singularity is in another state, and the IK error on the way home came after the failure
        case(statuses={"perception": "ok", "grasping": "ok", "kinematics": "failed"}, balls_in_pit=0,
             events=(event(ev.SINGULARITY, 3.0), event(ev.IK_NOT_CONVERGED, 5.917, "error", "IK did not reach the grasp keyframe"),
                     event(ev.GRASP_MISSED, 8.8, "error"), event(ev.IK_NOT_CONVERGED, 22.0, "error", "IK did not reach home"))),
        f.IK_NOT_CONVERGED, (f.GRASP_MISSED_HANDLE,), "grasp keyframe (5.92 s)"),
    "unreachable_and_pushed": (  # IK missed the grasp keyframe, so the hand pushed the container
        case(events=(event(ev.CONTAINER_DISPLACED, 5.5), event(ev.IK_NOT_CONVERGED, 5.917, "error"), event(ev.GRASP_MISSED, 8.8, "error")),
             balls_in_pit=0),
        f.IK_NOT_CONVERGED, (f.KINEMATIC_COLLISION, f.GRASP_MISSED_HANDLE), "ik_not_converged seen (5.92 s)"),
    "beside_handle_and_unreachable": (  # the grasp pose itself was wrong: the IK error follows from it
        case(grasp_offset_mm=80.0, events=(event(ev.IK_NOT_CONVERGED, 5.917, "error"), event(ev.GRASP_MISSED, 8.8, "error")), balls_in_pit=0),
        f.GRASP_MISSED_HANDLE, (f.IK_NOT_CONVERGED,), "80 mm"),
    "pushed_container": (case(events=(event(ev.CONTAINER_DISPLACED, 4.0), event(ev.GRASP_MISSED, 8.8, "error")), balls_in_pit=0),
                         f.KINEMATIC_COLLISION, (f.GRASP_MISSED_HANDLE,), "container_displaced seen (4.00 s)"),
    "bumped_then_slipped": (case(events=(event(ev.CONTACT_BEFORE_GRASP, 5.0), POURED[0], event(ev.GRASP_LOST, 9.5, "error")), balls_in_pit=0),
                            f.KINEMATIC_COLLISION, (f.GRASP_SLIPPED,), "contact_before_grasp seen (5.00 s), then grasp_lost"),
    "lift_failed": (case(events=(event(ev.GRASP_MISSED, 8.8, "error"),), balls_in_pit=0), f.GRASP_MISSED_HANDLE, (), "grasp_missed seen (8.80 s)"),
    "slipped": (case(events=(POURED[0], event(ev.GRASP_LOST, 9.5, "error"), _lost_ball(9.6)), balls_in_pit=0),
                f.GRASP_SLIPPED, (f.BALL_LOST_BEFORE_POUR,), "grasp_lost seen (9.50 s)"),
    "ball_jumped_out": (case(events=(POURED[0], _lost_ball(10.0)), balls_in_pit=0), f.BALL_LOST_BEFORE_POUR, (), "(10.00 s)"),
    "out_of_time": (case(end=8.0, events=(), balls_in_pit=0), f.TIMEOUT_OR_CRASH, (), "ended at 8.00 s during lift, before the pour"),
    "pour_missed": (case(balls_in_pit=0, events=POURED[:2]), f.POUR_MISSED_PIT, (), "0 of 1 balls in the pit after the pour (1 left"),
    "stayed_in_container": (case(num_balls=2, balls_in_pit=1, events=POURED), f.POUR_MISSED_PIT, (), "1 of 2 balls"),
    "no_balls": (case(num_balls=0, balls_in_pit=0, events=POURED[:1]), f.UNEXPLAINED, (), "no rule matched"),
}


def classify_log(path: Path) -> f.Classification:
    return f.classify(signals_of(read_topics(EpisodeReader(path, recover=True))))


@pytest.fixture(scope="module")
def failure_logs(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("failures")
    return {name: write_episode(root / f"{name}.mcap", ep) for name, (ep, *_) in FAILURES.items()}


@pytest.mark.parametrize("name", FAILURES)
def test_each_failure_gets_its_mode(name, failure_logs):
    _, primary, secondary, evidence = FAILURES[name]
    verdict = classify_log(failure_logs[name])
    assert (verdict.primary, verdict.secondary) == (primary, secondary)
    assert evidence in verdict.evidence


@pytest.mark.parametrize("name", FAILURES)
def test_a_failed_episode_has_exactly_one_primary_mode(name, failure_logs):
    row = episode_row(failure_logs[name])
    assert not row["success"]
    assert row["failure_mode"] in f.MODES and row["failure_mode"] not in row["secondary"].split(",")
    assert row["evidence"]


def test_every_mode_and_every_rule_is_proven_to_fire(failure_logs):
    assert {primary for _, primary, _, _ in FAILURES.values()} == set(f.MODES)
    first_rules = set()
    for path in failure_logs.values():
        signals = signals_of(read_topics(EpisodeReader(path, recover=True)))
        first_rules.add(next((i for i, rule in enumerate(f.RULES) if rule.check(signals, f.Thresholds()) is not None), None))
    assert first_rules == {*range(len(f.RULES)), None}


def test_a_success_has_no_mode_but_lists_its_near_misses(tmp_path):
    near_miss = event(ev.IK_NOT_CONVERGED, 15.74, "error", "IK did not reach the pour keyframe")
    clean = classify_log(write_episode(tmp_path / "clean.mcap"))
    shaky = classify_log(write_episode(tmp_path / "shaky.mcap", case(events=(*POURED, near_miss))))
    assert clean == f.Classification("", (), "")
    assert shaky == f.Classification("", (f.IK_NOT_CONVERGED,), "")


def test_irrelevant_kinematics_is_not_a_secondary_signal(tmp_path):
    home = event(ev.IK_NOT_CONVERGED, 23.0, "error", "IK did not reach home")
    verdict = classify_log(write_episode(tmp_path / "ep.mcap", case(balls_in_pit=0, events=(*POURED[:2], home))))
    assert verdict == f.Classification(f.POUR_MISSED_PIT, (), verdict.evidence)


def test_thresholds_decide_perception():
    signals = f.EpisodeSignals(has_outcome=True, success=False, balls_total=1, cloud_coverage=0.4)
    assert f.classify(signals).primary == f.PERCEPTION
    assert f.classify(signals, f.Thresholds(min_cloud_coverage=0.3)).primary == f.UNEXPLAINED


def test_state_at_follows_the_executed_transitions():
    previous = ("", *(state for state, _ in TIMELINE[:-1]))
    transitions = tuple(t.PlannerTransition(p, s, "", stamp) for p, (s, stamp) in zip(previous, TIMELINE))
    signals = f.EpisodeSignals(True, False, transitions=transitions)
    assert [signals.state_at(x) for x in (0.0, 5.917, 5.921, 40.0)] == ["", "grasp", "close", "home"]
    assert (signals.pour_start, signals.pour_end) == (11.796, 17.746)


def test_the_documented_rules_are_the_rules():
    rows = re.findall(r"^\| (\d+) \| `(\w+)` \|", f.__doc__, flags=re.M)
    assert [int(n) for n, _ in rows] == list(range(1, len(f.RULES) + 2))
    assert [mode for _, mode in rows] == [r.mode for r in f.RULES] + [f.UNEXPLAINED]
