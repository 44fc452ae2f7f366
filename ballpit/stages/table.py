"""The stage table: everything the recorder and replay need to know about each pipeline stage.

    for name in PIPELINE:
        stage = stage_for(name, config)        # the grasping stage is the oracle's when configured
        run = call_stage(log, stage, config, resources, world, stamp=t)

Per stage: the pure function it calls; how its inputs are gathered from a log (the same way live,
from the log being written, and in replay, from the inputs copied out of a recorded log); which
of its scalar inputs the simulator supplies at call time; the resources it is passed (models,
named by hash); its failure rule; how its inputs and outputs are logged, and how a recorded
result is read back (`read_outputs`, for a what-if that reuses it); and which topics a derived
log copies in and which replay compares. Adding a stage is adding an entry here.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ballpit.config import Config
from ballpit.errors import UserError
from ballpit.log import events as ev
from ballpit.log import topics
from ballpit.log import types as t
from ballpit.log.protocol import EpisodeLog, EpisodeSource
from ballpit.log.reader import EpisodeReader
from ballpit.pipeline.grasping.ground_truth import ground_truth_grasp
from ballpit.pipeline.grasping.stage import predict_grasp
from ballpit.pipeline.held.stage import HeldEstimate, measure_held
from ballpit.pipeline.kinematics.stage import HeldPlan, KinematicsPlan, plan_episode, plan_held
from ballpit.pipeline.perception.stage import PerceptionResult, perceive
from ballpit.stages import outputs
from ballpit.stages.names import PIPELINE as PIPELINE  # re-exported: the table's order of its stages
from ballpit.stages.names import SECOND_LOOK as SECOND_LOOK  # re-exported
from ballpit.stages.names import StageName
from ballpit.stages.resources import Resources


class MissingInput(UserError):
    """A log lacks what a stage needs as input."""


@dataclass(frozen=True)
class Gathered:
    """A stage's inputs: `data` (arrays and typed values) and `scalars` (small values, also kept
    in the stage record). Both are digested and passed to the stage by keyword."""

    data: dict[str, Any]
    scalars: dict[str, Any] = field(default_factory=dict)


def _none(*_: Any) -> dict[str, Any]:
    return {}


def _no_inputs_logged(log: EpisodeLog, gathered: Gathered, stamp: float) -> None:
    return None


@dataclass(frozen=True)
class Stage:
    """One pipeline stage (see the module docstring)."""

    name: StageName
    section: str  # its config section, which it is passed as `config`
    function: Callable[..., Any]
    gather: Callable[[EpisodeSource, Resources, Config], Gathered]
    log_outputs: Callable[[EpisodeLog, Any, float], None]
    outputs: tuple[str, ...]  # topics (patterns with {name} for per-camera ones) replay compares
    input_topics: tuple[str, ...] = ()  # topics a derived log copies from its source
    reads_frames: str | None = None  # the captures of this look (`topics.LOOKS`) are an input too
    world_inputs: tuple[str, ...] = ()  # scalars the simulator supplies at call time
    references: Callable[[Resources], dict[str, str]] = _none
    extra: Callable[[Resources], dict[str, Any]] = _none  # passed, not digested (loaded models)
    failed: Callable[[Any], str] = lambda output: ""
    stops_episode_on_failure: bool = True
    log_inputs: Callable[[EpisodeLog, Gathered, float], None] = _no_inputs_logged
    compares: Callable[[str, Any], bool] = lambda topic, value: True  # which outputs replay diffs
    # The recorded result, such that logging it again writes the same messages (None: the log
    # cannot give it back, the stage must run again; and None when the log has no result).
    read_outputs: Callable[[EpisodeReader], Any] | None = None


def required(log: EpisodeSource, topic: str, stage: str) -> Any:
    value = log.last(topic)
    if value is None:
        raise MissingInput(f"no {topic} in the log: the {stage} stage has no input there")
    return value


# -- perception -------------------------------------------------------------------------------


def _gather_perception(log: EpisodeSource, resources: Resources, config: Config) -> Gathered:
    frames = log.camera_frames()
    if not frames:
        raise MissingInput("no camera frames in the log: the perception stage has no input there")
    card = log.card
    prompt = config.perception.prompts.get(card.object_class, card.object_class)
    return Gathered({"frames": frames}, {"prompt": prompt, "seed": card.seed})


def _perception_failed(result: PerceptionResult) -> str:
    return "" if result.ok else result.reason


PERCEPTION = Stage(
    name="perception",
    section="perception",
    function=perceive,
    gather=_gather_perception,
    reads_frames="camera",
    world_inputs=("target_body_id",),  # the oracle backend's container in the ground-truth masks
    references=lambda r: r.perception.references(),
    extra=lambda r: {"models": r.perception.models},
    failed=_perception_failed,
    log_outputs=outputs.log_perception,
    read_outputs=outputs.read_perception,
    outputs=(topics.PERCEPTION_CLOUD, topics.PERCEPTION_SAMPLE, topics.PERCEPTION_OUTLIERS,
             "/perception/{name}/mask", "/perception/{name}/detections", "/perception/{name}/cloud"),
)


# -- grasping ---------------------------------------------------------------------------------


def _gather_grasping(log: EpisodeSource, resources: Resources, config: Config) -> Gathered:
    grasp = resources.grasping
    data = {"cloud": required(log, topics.PERCEPTION_SAMPLE, "grasping"),
            "target_descriptors": grasp.targets(config.grasping),
            "query_points": grasp.query_points(config.grasping)}
    if config.grasping.rerank.enabled:  # (only then: the inputs, and their digest, stay as they were)
        data |= {"rerank_points": grasp.rerank_points(config.grasping),
                 "rerank_targets": grasp.rerank_targets(config.grasping)}
    return Gathered(data, {"seed": log.card.seed})


def _log_query_points(log: EpisodeLog, gathered: Gathered, stamp: float) -> None:
    log.write(topics.GRASP_QUERY_POINTS, t.PointCloud(gathered.data["query_points"], frame_id="grasp", stamp=stamp))


GRASP_OUTPUTS = (topics.GRASP_POSE, topics.GRASP_CANDIDATES, topics.GRASP_INITIAL_CANDIDATES, topics.GRASP_ENERGIES,
                 topics.GRASP_DESCRIPTORS, topics.GRASP_TARGET_DESCRIPTORS)

GRASPING = Stage(
    name="grasping",
    section="grasping",
    function=predict_grasp,
    gather=_gather_grasping,
    input_topics=(topics.PERCEPTION_SAMPLE,),
    references=lambda r: r.grasping.references(),
    extra=lambda r: {"model": r.grasping.model},
    log_inputs=_log_query_points,
    log_outputs=outputs.log_grasp,
    read_outputs=outputs.read_grasp,
    outputs=GRASP_OUTPUTS,
)

# The oracle in the grasping stage's place (`episode.grasp=ground_truth`): the container's true
# handle grasp, logged on /grasp/ground_truth before perception ran.
GROUND_TRUTH_GRASPING = Stage(
    name="grasping",
    section="grasping",
    function=ground_truth_grasp,
    gather=lambda log, resources, config: Gathered({"ground_truth": required(log, topics.GRASP_GROUND_TRUTH, "grasping")}),
    input_topics=(topics.GRASP_GROUND_TRUTH,),
    references=lambda r: {"method": "ground_truth"},
    log_outputs=outputs.log_grasp,
    read_outputs=outputs.read_grasp,
    outputs=GRASP_OUTPUTS,
)


# -- kinematics -------------------------------------------------------------------------------


def _gather_kinematics(log: EpisodeSource, resources: Resources, config: Config) -> Gathered:
    return Gathered(
        {"grasp_pose": required(log, topics.GRASP_POSE, "kinematics"),
         "cloud": required(log, topics.PERCEPTION_CLOUD, "kinematics")},
        {"ball_pit_position": np.asarray(config.world.ball_pit_position, dtype=np.float64)},
    )


def _kinematics_failed(plan: KinematicsPlan) -> str:
    return "" if plan.ok else "; ".join(e.message for e in plan.events if e.severity == "error")


KINEMATICS = Stage(
    name="kinematics",
    section="kinematics",
    function=plan_episode,
    gather=_gather_kinematics,
    input_topics=(topics.GRASP_POSE, topics.PERCEPTION_CLOUD),
    world_inputs=("initial_joints",),  # the arm's joints when the plan starts
    extra=lambda r: {"arm": r.kinematics.arm},
    failed=_kinematics_failed,
    # A plan with IK errors still runs: what the robot does with it is worth seeing in the log.
    stops_episode_on_failure=False,
    log_outputs=outputs.log_kinematics,
    # No read_outputs: the log keeps the plan and what the robot did, not the plan's per-sample
    # states that execution follows; a replay plans again (deterministic, 0.4 s) and compares.
    outputs=(topics.KINEMATICS_PLAN, topics.KINEMATICS_KEYFRAMES, topics.KINEMATICS_DIAGNOSTICS, topics.EVENTS),
    # On /events only the plan's own events are this stage's output (the rest are what the
    # monitor saw while the plan executed).
    compares=lambda topic, value: topic != topics.EVENTS or value.kind in ev.PLANNED,
)


# -- the second look (`held.enabled`): run during execution, at the end of the lift -----------------


def _gather_held(log: EpisodeSource, resources: Resources, config: Config) -> Gathered:
    frames = log.camera_frames("held")
    if not frames:
        raise MissingInput("no frames of the second look in the log: the held stage has no input there")
    return Gathered({"frames": frames, "cloud": required(log, topics.PERCEPTION_CLOUD, "held")})


def _held_failed(estimate: HeldEstimate) -> str:
    return "" if estimate.ok else estimate.reason


HELD = Stage(
    name="held",
    section="held",
    function=measure_held,
    gather=_gather_held,
    reads_frames="held",
    input_topics=(topics.PERCEPTION_CLOUD,),
    world_inputs=("closed_joints", "joints"),  # every joint, measured when the fingers closed and now
    extra=lambda r: {"robot": r.held.robot, "surface": r.held.surface},
    failed=_held_failed,
    stops_episode_on_failure=False,  # the episode goes on with the first plan
    log_outputs=outputs.log_held,
    outputs=(topics.HELD_CLOUD, topics.HELD_MOTION, topics.HELD_HAND, topics.HELD_CLOSED_HAND, topics.HELD_ESTIMATE),
)


def _gather_repour(log: EpisodeSource, resources: Resources, config: Config) -> Gathered:
    from ballpit.stages.call import recorded_scalars  # (call imports this table)

    # The first plan's start and initial joints, as its stage record kept them: the re-plan is that
    # plan made again, on one clock with it.
    first = required(log, topics.stage("kinematics"), "repour")
    initial = recorded_scalars(first).get("initial_joints")
    if initial is None:
        raise MissingInput("the kinematics stage record keeps no initial joints: the repour stage has no input there")
    return Gathered(
        {"grasp_pose": required(log, topics.GRASP_POSE, "repour"),
         "cloud": required(log, topics.PERCEPTION_CLOUD, "repour"),
         "held_motion": required(log, topics.HELD_MOTION, "repour").matrix(),
         "held_hand": required(log, topics.HELD_HAND, "repour").matrix(),
         "closed_hand": required(log, topics.HELD_CLOSED_HAND, "repour").matrix()},
        {"ball_pit_position": np.asarray(config.world.ball_pit_position, dtype=np.float64), "plan_start": first.stamp,
         "initial_joints": initial},
    )


def _repour_failed(held: HeldPlan) -> str:
    return _kinematics_failed(held.plan)


REPOUR = Stage(
    name="repour",
    section="kinematics",
    function=plan_held,
    gather=_gather_repour,
    input_topics=(topics.GRASP_POSE, topics.PERCEPTION_CLOUD, topics.HELD_MOTION, topics.HELD_HAND,
                  topics.HELD_CLOSED_HAND, topics.stage("kinematics")),
    extra=lambda r: {"arm": r.kinematics.arm},
    failed=_repour_failed,
    stops_episode_on_failure=False,  # the episode goes on with the first plan
    log_outputs=outputs.log_repour,
    outputs=(topics.REPOUR_PLAN, topics.REPOUR_KEYFRAMES, topics.REPOUR_DIAGNOSTICS, topics.REPOUR_EVENTS),
)


STAGES: dict[str, Stage] = {s.name: s for s in (PERCEPTION, GRASPING, KINEMATICS, HELD, REPOUR)}


def stage_for(name: str, config: Config) -> Stage:
    """The stage `name` as `config` runs it (the grasping stage is the oracle's with
    `episode.grasp=ground_truth`)."""
    if name not in STAGES:
        raise UserError(f"unknown stage {name!r}: one of {', '.join(STAGES)}")
    if name == "grasping" and config.episode.grasp == "ground_truth":
        return GROUND_TRUTH_GRASPING
    return STAGES[name]
