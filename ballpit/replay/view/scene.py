"""The 3-D scene and the camera images of an episode: objects, contacts, ball pit, cameras, masks,
clouds and grasp candidates."""

from __future__ import annotations

import re
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path

import numpy as np
import rerun as rr

from ballpit.log import topics
from ballpit.log import types as t
from ballpit.log.reader import LoggedMessage
from ballpit.pipeline.robot import (
    FINGERTIP_Z,
    MAX_FINGER_TRAVEL,
    PALM_Z,
    quaternion_to_matrix,
)
from ballpit.record.config import ball_pit_boxes
from ballpit.replay.view.columns import PALETTE, at, energy_colors, scalars, sim_time

MESH_MEDIA_TYPES = {".obj": rr.MediaType.OBJ, ".stl": rr.MediaType.STL}

# Categorical colours for mask classes and joints; class 0 (background) is transparent.


def log_objects(rec: rr.RecordingStream, root: str, messages: list[LoggedMessage], attachments: dict[str, bytes],
                 config: dict) -> None:
    """Every frame on /sim/objects as its own entity; the object's mesh and the balls on them."""
    series: dict[str, list[tuple[float, t.Pose]]] = defaultdict(list)
    for m in messages:
        for child, pose in zip(m.value.children, m.value.poses):
            series[child].append((m.time, pose))
    # Poses on /sim/objects are world_from_child (the simulator's ground truth, parent "world").
    for child, samples in series.items():
        translations = np.array([p.position for _, p in samples])
        quaternions = np.array([p.quaternion for _, p in samples])
        rec.send_columns(f"{root}/{child}", indexes=[sim_time(s for s, _ in samples)],
                         columns=rr.Transform3D.columns(translation=translations, quaternion=quaternions))
    radius = float(config.get("world", {}).get("ball_radius", 0.012))
    for child in series:
        if child.startswith("ball/"):
            sphere = rr.Ellipsoids3D(half_sizes=[[radius] * 3], colors=[[230, 60, 40]], fill_mode="solid")
            rec.log(f"{root}/{child}/sphere", sphere, static=True)
    for name, data in attachments.items():
        suffix = Path(name).suffix.lower()
        if name.startswith("object/") and suffix in MESH_MEDIA_TYPES:
            mesh = rr.Asset3D(contents=data, media_type=MESH_MEDIA_TYPES[suffix], albedo_factor=[120, 170, 220])
            rec.log(f"{root}/object/mesh", mesh, static=True)


def log_contacts(rec: rr.RecordingStream, entity: str, plots: str, messages: list[LoggedMessage],
                 looks: list[float]) -> None:
    """Gripper-object contacts as points (radius growing with the normal force) and the largest
    normal force as a plot, at every instant the recorder looked (`looks`: the times of
    /sim/objects, which the recorder logs at every look; /sim/contacts only when something
    touched): a look without contacts is an empty row, so a contact shows only while it holds."""
    if not messages:
        return
    by_time = {m.time: m.value for m in messages}
    times = sorted(set(looks) | set(by_time))
    sets = [by_time.get(stamp) for stamp in times]
    forces = [np.asarray(c.normal_forces, dtype=np.float64) if c is not None else np.zeros(0) for c in sets]
    radii = 0.003 + 0.0005 * np.sqrt(np.concatenate(forces))
    labels = [f"{a} / {b}: {f:.1f} N" for c, f_set in zip(sets, forces) if c is not None for a, b, f in zip(c.body_a, c.body_b, f_set)]
    positions = [np.reshape(c.positions, (-1, 3)) for c in sets if c is not None]
    columns = rr.Points3D.columns(positions=np.concatenate(positions), radii=radii, labels=labels,
                                  colors=np.tile([255, 140, 0], (len(labels), 1)))
    index = sim_time(times)
    rec.send_columns(entity, indexes=[index], columns=columns.partition([len(f) for f in forces]))
    rec.log(entity, rr.Points3D.from_fields(show_labels=False), static=True)  # bodies and force on hover
    scalars(rec, f"{plots}/max_normal_force", index, np.array([f.max(initial=0.0) for f in forces]))


# An event is an instant; in the 3-D scene its label stays this long (sim s), then is cleared.
EVENT_HOLD_S = 1.5
SEVERITY_COLORS = {"info": [120, 200, 255], "warning": [255, 200, 0], "error": [255, 60, 60]}


def log_events(rec: rr.RecordingStream, entity: str, events: list[t.Event], anchor: Callable[[float], np.ndarray]) -> None:
    """Each event as a labelled point at `anchor(stamp)` (the container), from its stamp for
    `EVENT_HOLD_S`: at every instant an event starts or ends, the row lists those that hold then
    (an empty row once none does), so scrubbing shows only the events of that moment."""
    if not events:
        return
    changes = sorted({e.stamp for e in events} | {e.stamp + EVENT_HOLD_S for e in events})
    rows = [[e for e in events if e.stamp <= now < e.stamp + EVENT_HOLD_S] for now in changes]
    positions = [anchor(e.stamp) + [0.0, 0.0, 0.06 + 0.03 * k] for row in rows for k, e in enumerate(row)]
    columns = rr.Points3D.columns(
        positions=np.array(positions).reshape(-1, 3),
        labels=[f"{e.kind}: {e.message.splitlines()[0]}" for row in rows for e in row],
        colors=np.array([SEVERITY_COLORS.get(e.severity, [255, 255, 255]) for row in rows for e in row], dtype=np.uint8).reshape(-1, 3),
        radii=np.full(sum(len(r) for r in rows), 0.004),
    )
    rec.send_columns(entity, indexes=[sim_time(changes)], columns=columns.partition([len(r) for r in rows]))
    # Their words show on hover (and in the text logs): written out, they would cover the evidence.
    rec.log(entity, rr.Points3D.from_fields(show_labels=False), static=True)


def log_ball_pit(rec: rr.RecordingStream, entity: str, config: dict) -> None:
    world = config.get("world", {})
    if "ball_pit_size" not in world:
        return
    boxes = ball_pit_boxes(world["ball_pit_size"], world.get("ball_pit_wall", 0.01))
    rec.log(entity, rr.Transform3D(translation=world.get("ball_pit_position", (0, 0, 0))), static=True)
    rec.log(entity, rr.Boxes3D(centers=boxes[0], half_sizes=boxes[1], colors=[[77, 77, 90]], fill_mode="solid"), static=True)


def log_camera(rec: rr.RecordingStream, entity: str, camera: str, by_topic: dict[str, list[LoggedMessage]]) -> None:
    frame = topics.camera_frame_id(camera)
    for m in by_topic.get(topics.TF, []):
        for child, pose in zip(m.value.children, m.value.poses):
            if child == frame:
                at(rec, m.time)
                rec.log(entity, rr.Transform3D(translation=pose.position, quaternion=pose.quaternion))
    for m in by_topic.get(topics.camera_calibration(camera), []):
        k = m.value
        at(rec, m.time)
        rec.log(entity, rr.Pinhole(image_from_camera=k.matrix(), resolution=[k.width, k.height],
                                   camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=0.15))
    for look in topics.LOOKS:  # the first look, and the second (`held.enabled`) where the log has one
        for m in by_topic.get(topics.camera_rgb(camera, look), []):
            at(rec, m.time)
            rec.log(f"{entity}/rgb", rr.Image(m.value.data))
        for m in by_topic.get(topics.camera_depth(camera, look), []):
            at(rec, m.time)
            rec.log(f"{entity}/depth", rr.DepthImage(np.nan_to_num(m.value.data, nan=0.0), meter=1.0))  # 0 = no hit
    _log_masks(rec, f"{entity}/mask", by_topic.get(topics.perception_mask(camera), []), body_ids=False)
    _log_masks(rec, f"{entity}/gt_mask", by_topic.get(topics.camera_gt_mask(camera), []), body_ids=True)
    for m in by_topic.get(topics.perception_detections(camera), []):
        found = m.value.detections
        at(rec, m.time)
        rec.log(f"{entity}/detections", rr.Boxes2D(
            array=np.array([d.box for d in found], dtype=np.float64).reshape(-1, 4),
            array_format=rr.Box2DFormat.XYXY,
            labels=[f"{d.label} {d.score:.2f}" for d in found],
            colors=[[255, 220, 0]],
            show_labels=True,
        ))


def mask_class_ids(labels: np.ndarray, body_ids: bool) -> tuple[np.ndarray, int]:
    """Mask labels as class ids with background 0, and the offset added to the labels.

    Predicted masks are 0-background already; the simulator's ground truth (`body_ids`) holds
    body ids with -1 where a ray hit nothing, and body 0 (the floor) is a body like any other,
    so it is shifted up by one (whether or not any pixel is -1: with the floor in view, none is).
    """
    offset = 1 if body_ids else 0
    return (np.asarray(labels) + offset).astype(np.uint16), offset


def _log_masks(rec: rr.RecordingStream, entity: str, messages: list[LoggedMessage], *, body_ids: bool) -> None:
    if not messages:
        return
    names: dict[int, str] = {}
    kind = "body" if body_ids else "instance"
    for m in messages:
        ids, offset = mask_class_ids(m.value.labels, body_ids)
        names.update({c: f"{kind} {c - offset}" for c in np.unique(ids).tolist() if c != 0})
        at(rec, m.time)
        rec.log(entity, rr.SegmentationImage(ids, opacity=0.5))
    infos = [rr.AnnotationInfo(0, "background", (0, 0, 0, 0))] + [
        rr.AnnotationInfo(c, name, (*PALETTE[c % len(PALETTE)].tolist(), 255)) for c, name in sorted(names.items())
    ]
    rec.log(entity, rr.AnnotationContext(infos), static=True)


def _log_cloud(rec: rr.RecordingStream, entity: str, messages: list[LoggedMessage]) -> None:
    for m in messages:
        cloud = m.value
        at(rec, m.time)
        rec.log(entity, rr.Points3D(cloud.xyz, colors=cloud.rgb if cloud.rgb is not None else [[40, 120, 220]], radii=0.002))


def log_clouds(rec: rr.RecordingStream, root: str, by_topic: dict[str, list[LoggedMessage]]) -> None:
    _log_cloud(rec, f"{root}/cloud", by_topic.get(topics.PERCEPTION_CLOUD, []))
    # The second look: what it saw of the held container, and the first cloud moved as it measured.
    _log_cloud(rec, f"{root}/held/cloud", by_topic.get(topics.HELD_CLOUD, []))
    first = by_topic.get(topics.PERCEPTION_CLOUD, [])
    for m in by_topic.get(topics.HELD_MOTION, []) if first else []:
        motion, xyz = m.value.matrix(), np.asarray(first[-1].value.xyz, dtype=np.float64)
        at(rec, m.time)
        rec.log(f"{root}/held/first_cloud_moved", rr.Points3D(xyz @ motion[:3, :3].T + motion[:3, 3],
                                                              colors=[[240, 140, 30]], radii=0.002))
    per_camera = re.compile(r"^/perception/([^/]+)/cloud$")
    for topic, messages in by_topic.items():
        if match := per_camera.match(topic):
            _log_cloud(rec, f"{root}/camera_clouds/{match.group(1)}", messages)


def gripper_outlines(positions: np.ndarray, quaternions: np.ndarray, hand_offset=(0.0, 0.0, -0.1)) -> np.ndarray:
    """(N, 7, 3): for each world_from_grasp pose (the grasp stage's end-effector frame, with the
    panda_hand at `hand_offset` in it), one strip from the left fingertip down to the palm,
    along the stem to the hand origin and back, and out to the right fingertip."""
    y, palm, tip = MAX_FINGER_TRAVEL, PALM_Z, FINGERTIP_Z  # panda_hand frame, open gripper
    local = np.array([[0, y, tip], [0, y, palm], [0, 0, palm], [0, 0, 0], [0, 0, palm], [0, -y, palm], [0, -y, tip]])
    local = local + np.asarray(hand_offset, dtype=np.float64)
    rotations = quaternion_to_matrix(np.asarray(quaternions).reshape(-1, 4))
    return np.einsum("nij,kj->nki", rotations, local) + np.asarray(positions).reshape(-1, 1, 3)


def _log_pose_set(rec: rr.RecordingStream, entity: str, messages: list[LoggedMessage], *, colored_by: str | None,
                  hand_offset) -> None:
    for m in messages:
        poses = m.value
        energy = poses.values.get(colored_by) if colored_by else None
        colors = energy_colors(energy) if energy is not None else [[160, 160, 160]]
        labels = [f"#{i} {e:.4f}" for i, e in enumerate(energy)] if energy is not None else None
        feasible = poses.values.get("feasible")
        if labels is not None and feasible is not None:  # the open-gripper verdict (grasping.feasibility)
            labels = [label + ("" if ok == 1.0 else " infeasible") for label, ok in zip(labels, feasible)]
        at(rec, m.time)
        outlines = gripper_outlines(poses.positions, poses.quaternions, hand_offset)
        rec.log(entity, rr.LineStrips3D(outlines, colors=colors, labels=labels, radii=0.0015, show_labels=False))


def log_grasp(rec: rr.RecordingStream, root: str, by_topic: dict[str, list[LoggedMessage]], config: dict) -> None:
    hand_offset = config.get("kinematics", {}).get("hand_offset", (0.0, 0.0, -0.1))
    _log_pose_set(rec, f"{root}/candidates", by_topic.get(topics.GRASP_CANDIDATES, []), colored_by="energy", hand_offset=hand_offset)
    _log_pose_set(rec, f"{root}/ground_truth", by_topic.get(topics.GRASP_GROUND_TRUTH, []), colored_by=None, hand_offset=hand_offset)
    for m in by_topic.get(topics.GRASP_POSE, []):
        at(rec, m.time)
        rec.log(f"{root}/pose", rr.Transform3D(translation=m.value.position, quaternion=m.value.quaternion))
        outline = gripper_outlines(np.zeros(3), [0, 0, 0, 1], hand_offset)
        rec.log(f"{root}/pose/gripper", rr.LineStrips3D(outline, colors=[[40, 220, 90]], radii=0.003))
        # The query points live in the grasp frame itself.
        rec.log(f"{root}/pose/query_frame", rr.Transform3D(translation=(0.0, 0.0, 0.0)))
    for m in by_topic.get(topics.GRASP_QUERY_POINTS, []):
        entity = f"{root}/query_points" if m.value.frame_id == "world" else f"{root}/pose/query_frame/points"
        at(rec, m.time)
        rec.log(entity, rr.Points3D(m.value.xyz, colors=[[250, 80, 200]], radii=0.0015))
