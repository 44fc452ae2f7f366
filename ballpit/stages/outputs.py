"""How each stage's outputs go into the log, and how a log's outputs come back as a result.

A stage result is logged on the topics of `ballpit.log.topics`; replay re-runs a stage and
writes its new outputs with the same functions, so a recorded and a re-run log read the same.
`read_perception` and `read_grasp` give back the result a log recorded, such that logging it
again writes the same messages bit for bit (a what-if evaluation reuses them instead of running
the stage again). A kinematics plan cannot be read back: the log keeps what it planned and what
the robot did, not the plan's per-sample states, so replay plans again (it is cheap and
deterministic) and compares.
"""

from __future__ import annotations

import json
import re

import numpy as np

from ballpit.log import events as ev
from ballpit.log import topics
from ballpit.log import types as t
from ballpit.log.protocol import EpisodeLog, EpisodeSource
from ballpit.log.reader import EpisodeReader
from ballpit.pipeline.grasping.stage import GraspResult
from ballpit.pipeline.held.stage import HeldEstimate
from ballpit.pipeline.kinematics.stage import HeldPlan, KinematicsPlan
from ballpit.pipeline.perception.crop import OutlierStats
from ballpit.pipeline.perception.stage import PerceptionResult


def log_perception(log: EpisodeLog, result: PerceptionResult, stamp: float) -> None:
    for dets in result.detections:
        log.write(topics.perception_detections(dets.camera), t.Detections(dets.camera, dets.detections, stamp))
    for mask in result.masks:
        log.write(topics.perception_mask(mask.camera), t.Mask(mask.camera, mask.labels, mask.ground_truth, stamp))
    # camera clouds come in the order of the cameras, like the masks
    for mask, cloud in zip(result.masks, result.camera_clouds):
        log.write(topics.perception_camera_cloud(mask.camera), _stamped(cloud, stamp))
    for stats in result.outliers:
        tensor = stats.as_tensor()
        log.write(topics.PERCEPTION_OUTLIERS, t.Tensor(tensor.name, tensor.data, stamp))
    log.write(topics.PERCEPTION_CLOUD, _stamped(result.cloud, stamp))
    log.write(topics.PERCEPTION_SAMPLE, _stamped(result.sample, stamp))


_PER_CAMERA = re.compile(r"^/perception/([^/]+)/(detections|mask|cloud)$")


def read_perception(log: EpisodeReader) -> PerceptionResult | None:
    """The perception stage's result as `log` recorded it (None when the stage raised or never
    ran): per camera its detections, mask and cloud in the order they were logged, the outlier
    statistics, the merged cloud and its sample, the warnings the recorder logged, and the
    status and reason of its record."""
    record = log.last(topics.stage("perception"))
    if record is None or record.status == "error":
        return None
    per_camera: dict[str, list] = {"detections": [], "mask": [], "cloud": []}
    wanted = [n for n in log.topic_names() if _PER_CAMERA.match(n)]
    for m in log.messages(wanted):  # in the order they were logged: the cameras'
        per_camera[_PER_CAMERA.match(m.topic).group(2)].append(m.value)  # type: ignore[union-attr]
    outliers = [_outlier_stats(tensor) for tensor in log.values(topics.PERCEPTION_OUTLIERS)]
    empty = t.PointCloud(np.zeros((0, 3), np.float32))
    config = json.loads(record.config_json).get("config", {})
    masks = per_camera["mask"]
    return PerceptionResult(
        backend=config.get("backend", ""),
        status="ok" if record.status == "ok" else "failed",
        reason=record.error if record.status != "ok" else "",
        ground_truth=bool(masks and masks[0].ground_truth),
        warnings=[e.message for e in log.values(topics.EVENTS) if e.kind == ev.PERCEPTION_WARNING],
        detections=per_camera["detections"],
        masks=masks,
        camera_clouds=per_camera["cloud"],
        outliers=outliers,
        cloud=log.last(topics.PERCEPTION_CLOUD, empty),
        sample=log.last(topics.PERCEPTION_SAMPLE, empty),
    )


def _outlier_stats(tensor: t.Tensor) -> OutlierStats:
    """The inverse of `OutlierStats.as_tensor`."""
    row = np.asarray(tensor.data, dtype=np.float64)
    mask_points, sor_input, sor_removed, crop_removed, kept = (int(x) for x in row[:5])
    return OutlierStats(tensor.name.removeprefix("outliers/"), mask_points, sor_input, sor_removed, crop_removed, kept,
                        row[5:8].copy(), row[8:11].copy())


def _stamped(cloud: t.PointCloud, stamp: float) -> t.PointCloud:
    return t.PointCloud(cloud.xyz, cloud.rgb, cloud.fields, cloud.frame_id, stamp)


def log_grasp(log: EpisodeLog, result: GraspResult, stamp: float) -> None:
    log.write(topics.GRASP_INITIAL_CANDIDATES, _restamp_set(result.initial_candidates, stamp))
    log.write(topics.GRASP_CANDIDATES, _restamp_set(result.candidates, stamp))
    log.write(topics.GRASP_ENERGIES, t.Tensor("energies", np.asarray(result.energies), stamp))
    log.write(topics.GRASP_DESCRIPTORS, t.Tensor("descriptors", np.asarray(result.descriptors), stamp))
    log.write(topics.GRASP_TARGET_DESCRIPTORS, t.Tensor("target_descriptors", np.asarray(result.target_descriptors), stamp))
    log.write(topics.GRASP_POSE, result.grasp_pose, stamp)


def _restamp_set(poses: t.PoseSet, stamp: float) -> t.PoseSet:
    return t.PoseSet(poses.name, poses.positions, poses.quaternions, poses.values, poses.frame_id, stamp)


def log_kinematics(log: EpisodeLog, plan: KinematicsPlan, stamp: float) -> None:
    """The plan, its keyframes and diagnostics. The plan starts at `stamp`: its times are shifted
    by it, so every logged time is sim time."""
    _log_plan(log, plan, stamp, (topics.KINEMATICS_PLAN, topics.KINEMATICS_KEYFRAMES, topics.KINEMATICS_DIAGNOSTICS,
                                 topics.EVENTS))


def log_repour(log: EpisodeLog, held: HeldPlan, stamp: float) -> None:
    """The re-planned pour as `log_kinematics` logs a plan, on the /repour topics; its times
    count from the first plan's start (`HeldPlan.start`), its events stamped so too."""
    _log_plan(log, held.plan, held.start, (topics.REPOUR_PLAN, topics.REPOUR_KEYFRAMES, topics.REPOUR_DIAGNOSTICS,
                                           topics.REPOUR_EVENTS), stamp)


def log_held(log: EpisodeLog, estimate: HeldEstimate, stamp: float) -> None:
    """The second look's points of the held container, and its measured motion with what says
    how far to trust it (`/held/estimate`)."""
    log.write(topics.HELD_CLOUD, estimate.cloud)
    log.write(topics.HELD_MOTION, t.Pose.from_matrix(estimate.motion), stamp)
    log.write(topics.HELD_HAND, t.Pose.from_matrix(estimate.hand), stamp)
    log.write(topics.HELD_CLOSED_HAND, t.Pose.from_matrix(estimate.closed_hand), stamp)
    for name, value in (("ok", float(estimate.ok)), ("fitness", estimate.fitness), ("rmse_m", estimate.rmse),
                        ("points", float(estimate.points)), ("turn_deg", estimate.turn_deg),
                        ("moved_m", estimate.moved_m)):
        log.write(topics.HELD_ESTIMATE, t.Tensor(name, np.asarray(value, dtype=np.float64), stamp))


def _log_plan(log: EpisodeLog, plan: KinematicsPlan, start: float, names: tuple[str, str, str, str],
              stamp: float | None = None) -> None:
    plan_topic, keyframes_topic, diagnostics_topic, events_topic = names
    stamp = start if stamp is None else stamp
    traj = plan.trajectory
    log.write(
        plan_topic,
        t.JointTrajectory("planned", traj.names, traj.times + start, traj.positions, traj.velocities, None, stamp),
    )
    keyframes = plan.keyframes
    log.write(
        keyframes_topic,
        t.PoseSet(
            "keyframes",
            np.array([k.hand_pose.position for k in keyframes]).reshape(-1, 3),
            np.array([k.hand_pose.quaternion for k in keyframes]).reshape(-1, 4),
            {
                "stamp": np.array([k.stamp + start for k in keyframes]),
                "position_error_mm": np.array([k.position_error_mm for k in keyframes]),
                "rotation_error_deg": np.array([k.rotation_error_deg for k in keyframes]),
                "converged": np.array([k.converged for k in keyframes], dtype=np.float64),
            },
            stamp=stamp,
        ),
    )
    for name in ("position_error_mm", "rotation_error_deg", "manipulability"):
        log.write(diagnostics_topic, t.Tensor(name, np.asarray(getattr(plan, name)), stamp))
    for event in plan.events:
        log.write(events_topic, t.Event(event.kind, event.message, event.severity, event.values, event.stamp + start))


def read_grasp(log: EpisodeSource) -> GraspResult | None:
    """The grasp stage's result as a log recorded it (None when it has none)."""
    pose = log.last(topics.GRASP_POSE)
    candidates = log.last(topics.GRASP_CANDIDATES)
    if pose is None or candidates is None:
        return None
    initial = log.last(topics.GRASP_INITIAL_CANDIDATES, candidates)
    energy = candidates.values.get("energy", np.zeros(len(candidates.positions)))
    chosen = t.chosen_candidate(candidates, pose)
    return GraspResult(
        grasp_pose=pose,
        candidates=candidates,
        initial_candidates=initial,
        energies=log.last(topics.GRASP_ENERGIES).data,
        descriptors=log.last(topics.GRASP_DESCRIPTORS).data,
        target_descriptors=log.last(topics.GRASP_TARGET_DESCRIPTORS).data,
        winner=chosen if chosen is not None else (int(np.nanargmin(energy)) if len(energy) else 0),
    )
