"""The Rerun view of episode logs (`ballpit replay view`): one recording, one blueprint.

    result = build_view([Path("ep.mcap")], Path("ep.rrd"))                  # save
    result = build_view([a, b], Path("cmp.rrd"), layout="side_by_side")      # an episode and its re-run
    result = build_view(failures, None, mode="serve")                        # web viewer on 127.0.0.1
    result.viewer.wait()

Each episode goes under its own entity prefix `/<label>` (the episode id, made unique), so any
number of logs share one recording. Under a prefix:

    world/robot/<link>                 Mesh3D (static) + Transform3D per joint sample (by FK)
    world/objects/<child>              Transform3D per /sim/objects message ("object", "ball/0"...)
    world/objects/object/mesh          Asset3D of the attached object mesh; balls get an Ellipsoids3D
    world/ball_pit                     Boxes3D from the resolved config
    world/contacts                     Points3D per /sim/contacts message (labelled bodies and force)
    world/cameras/<cam>                Transform3D (world_from_camera) + Pinhole, per capture
    world/cameras/<cam>/rgb|depth      Image, DepthImage
    world/cameras/<cam>/mask|gt_mask   SegmentationImage (predicted, ground truth) + AnnotationContext
    world/cameras/<cam>/detections     Boxes2D labelled with label and score
    world/perception/cloud             Points3D, the merged cloud (per camera: camera_clouds/<cam>)
    world/grasp/candidates             LineStrips3D, a gripper outline per candidate, coloured by energy,
                                       labelled with it and "infeasible" where the gripper check failed
    world/grasp/ground_truth           LineStrips3D of the ground-truth grasps
    world/grasp/pose[/gripper]         Transform3D of the chosen grasp and its gripper outline
    world/grasp/pose/query_frame/points  Points3D, the query points at the chosen grasp
    plots/joints/<joint>/<kind>        Scalars: commanded, measured, planned
    plots/kinematics/<name>, plots/perception/quality, plots/events/<kind>/<value>,
    plots/contacts/max_normal_force    Scalars
    plots/grasp_energy/<candidate>     Scalars on the `step` timeline (optimiser iteration)
    log/planner|events|stages|outcome  TextLog
    outcome                            TextDocument (markdown): outcome, failure mode, stages

Timelines: `sim_time` (a duration: every message's sim time) and `step` (optimiser iterations).
Bulk data (joint samples, link transforms, object poses, energies) goes through
`send_columns`, one call per entity; sparse data (captures, stage outputs) through `log`.
Topics absent from a log (a stage that failed, an episode cut short) leave their entities out.
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
from collections import defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Literal
from urllib.parse import quote

import numpy as np
import rerun as rr

from ballpit.errors import LogFormatError, UserError
from ballpit.log import topics
from ballpit.log import types as t
from ballpit.log.reader import EpisodeReader, LoggedMessage
from ballpit.pipeline.robot import (
    FINGERTIP_Z,
    MAX_FINGER_TRAVEL,
    PALM_Z,
    matrix_to_quaternion,
    panda_model,
    panda_urdf_path,
    quaternion_to_matrix,
)
from ballpit.record.config import ball_pit_boxes
from ballpit.replay.blueprint import EpisodeEntities, Layout, view_blueprint
from ballpit.replay.robot_meshes import link_meshes

ViewMode = Literal["save", "serve", "spawn"]
SIM_TIME = "sim_time"
STEP = "step"
MESH_MEDIA_TYPES = {".obj": rr.MediaType.OBJ, ".stl": rr.MediaType.STL}

# Categorical colours for mask classes and joints; class 0 (background) is transparent.
PALETTE = np.array([
    [31, 119, 180], [255, 127, 14], [44, 160, 44], [214, 39, 40], [148, 103, 189], [140, 86, 75],
    [227, 119, 194], [127, 127, 127], [188, 189, 34], [23, 190, 207],
], dtype=np.uint8)


@dataclass
class WebViewer:
    """A `rerun --serve-web` process serving one .rrd on 127.0.0.1."""

    process: subprocess.Popen
    url: str
    rrd: Path
    stderr: IO[bytes]
    _tmp: tempfile.TemporaryDirectory | None = None

    def wait(self) -> int:
        return self.process.wait()

    def error_tail(self) -> str:
        """The server's last line on stderr (why it exited)."""
        self.stderr.seek(0)
        lines = self.stderr.read().decode(errors="replace").strip().splitlines()
        return lines[-1] if lines else "no message"

    def close(self) -> None:
        """Stop the server and everything it started, then drop the temporary .rrd if any."""
        # `python -m rerun` runs the viewer binary as a child: stopping the wrapper alone would
        # leave the server running, so the whole process group (its own session) is signalled.
        for sig in (signal.SIGTERM, signal.SIGKILL):
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.process.pid, sig)
            try:
                self.process.wait(timeout=10)
                break
            except subprocess.TimeoutExpired:
                continue
        self.stderr.close()
        if self._tmp is not None:
            self._tmp.cleanup()


@dataclass
class ViewResult:
    """What `build_view` made: the .rrd, where each episode went, and how long it took."""

    rrd: Path | None
    episodes: list[EpisodeEntities]
    seconds: float
    viewer: WebViewer | None = None


def build_view(
    paths: Sequence[Path],
    out_rrd: Path | None = None,
    mode: ViewMode = "save",
    *,
    labels: Sequence[str] | None = None,
    layout: Layout = "auto",
    web_port: int = 9090,
    grpc_port: int = 9876,
    cache_dir: Path | None = None,
) -> ViewResult:
    """Build one Rerun recording of the episode logs `paths`, with its blueprint.

    mode "save" writes `out_rrd` (required); "serve" also serves it with the web viewer on
    127.0.0.1 (`result.viewer.url`; a temporary .rrd when `out_rrd` is None, removed by
    `viewer.close()`); "spawn" streams to a native viewer started on `grpc_port` (and writes
    `out_rrd` when given). `labels` name the episodes' entity prefixes (default: episode ids, made
    unique). Logs cut short are read in recovery mode and say so in their outcome document.
    """
    if mode not in ("save", "serve", "spawn"):
        raise ValueError(f"mode must be save, serve or spawn, not {mode!r}")
    if mode == "save" and out_rrd is None:
        raise UserError("saving a view needs an output path (--save OUT.rrd)")
    start = time.perf_counter()
    logs = [EpisodeReader(p, recover=True) for p in paths]
    episodes = [EpisodeEntities(label, f"/{label}", _cameras(log)) for label, log in zip(_labels(logs, labels), logs)]
    tmp = tempfile.TemporaryDirectory(prefix="ballpit-view-") if mode == "serve" and out_rrd is None else None
    rrd = Path(tmp.name) / "view.rrd" if tmp is not None else out_rrd
    rec = rr.RecordingStream("ballpit")
    # Wall-clock and call-count timelines say nothing about an episode: sim_time and step do.
    rec.set_log_time_enabled(False)
    rec.set_log_tick_enabled(False)
    rec.set_sinks(*_sinks(mode, rrd, grpc_port), default_blueprint=view_blueprint(episodes, layout))
    rec.send_recording_name(", ".join(ep.label for ep in episodes))
    for log, ep in zip(logs, episodes):
        log_episode(rec, log, ep, cache_dir=cache_dir)
    rec.flush()
    rec.disconnect()
    result = ViewResult(rrd, episodes, time.perf_counter() - start)
    if mode == "serve":
        result.viewer = serve_web(rrd, web_port=web_port, grpc_port=grpc_port, tmp=tmp)
    return result


def _sinks(mode: ViewMode, rrd: Path | None, grpc_port: int) -> list:
    """A file sink for the .rrd; for "spawn" also a native viewer, started here, to stream to."""
    sinks: list = [rr.FileSink(str(rrd))] if rrd is not None else []
    if mode == "spawn":
        rr.spawn(port=grpc_port, connect=False)
        sinks.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{grpc_port}/proxy"))
    return sinks


def _labels(logs: Sequence[EpisodeReader], given: Sequence[str] | None) -> list[str]:
    if given is None:
        return unique_labels(logs)
    labels = [_safe(label) for label in given]
    if len(labels) != len(logs) or len(set(labels)) != len(labels):
        raise UserError(f"need one distinct label per log: {len(logs)} logs, labels {list(given)}")
    return labels


def unique_labels(logs: Sequence[EpisodeReader]) -> list[str]:
    """Entity-path-safe labels: the episode id, or the file name where ids repeat (an episode
    and its re-run share an id), with a counter as a last resort."""
    ids = [_safe(_episode_id(log)) for log in logs]
    labels = [i if ids.count(i) == 1 else f"{i}_{_safe(log.path.stem)}" for i, log in zip(ids, logs)]
    seen: dict[str, int] = defaultdict(int)
    out = []
    for label in labels:
        seen[label] += 1
        out.append(label if labels.count(label) == 1 else f"{label}_{seen[label]}")
    return out


def _episode_id(log: EpisodeReader) -> str:
    try:
        return log.card.episode_id
    except LogFormatError:
        return log.path.stem


def _safe(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]", "_", text) or "episode"


def _cameras(log: EpisodeReader) -> tuple[str, ...]:
    rgb = re.compile(r"^/camera/([^/]+)/rgb$")
    return tuple(m.group(1) for name in log.topic_names() if (m := rgb.match(name)))


# -- one episode ------------------------------------------------------------------------------


def log_episode(rec: rr.RecordingStream, log: EpisodeReader, ep: EpisodeEntities, *, cache_dir: Path | None = None) -> None:
    """Log everything one episode log holds under `ep.prefix`."""
    by_topic: dict[str, list[LoggedMessage]] = defaultdict(list)
    for m in log.messages():
        by_topic[m.topic].append(m)
    config = _config(log)
    rec.log(ep.world, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    joints = {kind: _joint_series(by_topic.get(topic, [])) for kind, topic in (
        ("commanded", topics.JOINT_COMMAND), ("measured", topics.JOINT_STATE), ("planned", topics.KINEMATICS_PLAN))}
    robot = joints["measured"] or joints["commanded"] or _initial_state(by_topic) or _home(config)
    _log_robot(rec, f"{ep.world}/robot", robot, cache_dir)
    _log_objects(rec, f"{ep.world}/objects", by_topic.get(topics.OBJECTS, []), log.attachments, config)
    _log_contacts(rec, f"{ep.world}/contacts", f"{ep.plots}/contacts", by_topic.get(topics.CONTACTS, []))
    _log_ball_pit(rec, f"{ep.world}/ball_pit", config)
    for camera in ep.cameras:
        _log_camera(rec, ep.camera(camera), camera, by_topic)
    _log_clouds(rec, f"{ep.world}/perception", by_topic)
    _log_grasp(rec, f"{ep.world}/grasp", by_topic, config)
    _log_joint_plots(rec, f"{ep.plots}/joints", joints)
    _log_tensor_plots(rec, ep.plots, by_topic, joints["planned"])
    _log_event_plots(rec, f"{ep.plots}/events", [m.value for m in by_topic.get(topics.EVENTS, [])])
    _log_energies(rec, f"{ep.plots}/grasp_energy", by_topic)
    _log_text(rec, ep.log, by_topic)
    rec.log(ep.outcome, rr.TextDocument(outcome_markdown(log, by_topic), media_type=rr.MediaType.MARKDOWN), static=True)


def _config(log: EpisodeReader) -> dict:
    try:
        return log.config
    except LogFormatError:
        return {}


def _sim_time(seconds: Iterable[float]) -> rr.TimeColumn:
    return rr.TimeColumn(SIM_TIME, duration=np.fromiter(seconds, dtype=np.float64))


def _at(rec: rr.RecordingStream, seconds: float) -> None:
    rec.set_time(SIM_TIME, duration=seconds)


# -- robot ------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class JointSeries:
    """Joint samples gathered from trajectory blocks: times (T,), positions (T, J) by `names`
    (NaN where a block did not carry a joint)."""

    names: list[str]
    times: np.ndarray
    positions: np.ndarray


def _joint_series(messages: list[LoggedMessage]) -> JointSeries | None:
    blocks = [m.value for m in messages]
    if not blocks:
        return None
    names = list(dict.fromkeys(n for b in blocks for n in b.names))
    column = {n: i for i, n in enumerate(names)}
    times = np.concatenate([b.times for b in blocks])
    positions = np.full((len(times), len(names)), np.nan)
    row = 0
    for b in blocks:
        positions[row : row + len(b.times), [column[n] for n in b.names]] = b.positions
        row += len(b.times)
    return JointSeries(names, times, positions)


def _initial_state(by_topic: dict[str, list[LoggedMessage]]) -> JointSeries | None:
    found = by_topic.get(topics.INITIAL_STATE)
    if not found:
        return None
    state = found[-1].value
    return JointSeries(list(state.names), np.array([found[-1].time]), np.asarray(state.positions)[None])


def _home(config: dict) -> JointSeries:
    """The configured home pose at time 0: where the robot stands when no joints were logged."""
    home = config.get("world", {}).get("robot_home", ())
    names = [f"panda_joint{i + 1}" for i in range(len(home))]
    return JointSeries(names, np.zeros(1), np.asarray(home, dtype=np.float64).reshape(1, -1))


def _log_robot(rec: rr.RecordingStream, root: str, joints: JointSeries, cache_dir: Path | None) -> None:
    """Link meshes once, static; link poses by FK at every joint sample."""
    for link, mesh in link_meshes(panda_urdf_path(), cache_dir).items():
        rec.log(f"{root}/{link}", rr.Mesh3D(vertex_positions=mesh.vertices, triangle_indices=mesh.triangles,
                                           vertex_normals=mesh.normals, vertex_colors=mesh.colors), static=True)
    # A joint some block did not carry is drawn at zero rather than leaving its link behind.
    poses = panda_model().link_poses(joints.names, np.nan_to_num(joints.positions))
    for link, matrices in poses.items():
        rotations = matrix_to_quaternion(matrices[:, :3, :3])
        rec.send_columns(f"{root}/{link}", indexes=[_sim_time(joints.times)],
                         columns=rr.Transform3D.columns(translation=matrices[:, :3, 3], quaternion=rotations))


# -- objects, ball pit ------------------------------------------------------------------------


def _log_objects(rec: rr.RecordingStream, root: str, messages: list[LoggedMessage], attachments: dict[str, bytes],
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
        rec.send_columns(f"{root}/{child}", indexes=[_sim_time(s for s, _ in samples)],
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


def _log_contacts(rec: rr.RecordingStream, entity: str, plots: str, messages: list[LoggedMessage]) -> None:
    """Gripper-object contacts as points (radius growing with the normal force) at every logged
    instant, and the largest normal force as a plot: where the first bad contact shows."""
    if not messages:
        return
    sets = [m.value for m in messages]
    index = _sim_time(m.time for m in messages)
    forces = [np.asarray(c.normal_forces, dtype=np.float64) for c in sets]
    radii = 0.003 + 0.0005 * np.sqrt(np.concatenate(forces))
    labels = [f"{a} / {b}: {f:.1f} N" for c, f_set in zip(sets, forces) for a, b, f in zip(c.body_a, c.body_b, f_set)]
    columns = rr.Points3D.columns(positions=np.concatenate([np.reshape(c.positions, (-1, 3)) for c in sets]),
                                  radii=radii, labels=labels, colors=np.tile([255, 140, 0], (len(labels), 1)))
    rec.send_columns(entity, indexes=[index], columns=columns.partition([len(f) for f in forces]))
    _scalars(rec, f"{plots}/max_normal_force", index, np.array([f.max(initial=0.0) for f in forces]))


def _log_ball_pit(rec: rr.RecordingStream, entity: str, config: dict) -> None:
    world = config.get("world", {})
    if "ball_pit_size" not in world:
        return
    boxes = ball_pit_boxes(world["ball_pit_size"], world.get("ball_pit_wall", 0.01))
    rec.log(entity, rr.Transform3D(translation=world.get("ball_pit_position", (0, 0, 0))), static=True)
    rec.log(entity, rr.Boxes3D(centers=boxes[0], half_sizes=boxes[1], colors=[[77, 77, 90]], fill_mode="solid"), static=True)


# -- cameras and perception -------------------------------------------------------------------


def _log_camera(rec: rr.RecordingStream, entity: str, camera: str, by_topic: dict[str, list[LoggedMessage]]) -> None:
    frame = topics.camera_frame_id(camera)
    for m in by_topic.get(topics.TF, []):
        for child, pose in zip(m.value.children, m.value.poses):
            if child == frame:
                _at(rec, m.time)
                rec.log(entity, rr.Transform3D(translation=pose.position, quaternion=pose.quaternion))
    for m in by_topic.get(topics.camera_calibration(camera), []):
        k = m.value
        _at(rec, m.time)
        rec.log(entity, rr.Pinhole(image_from_camera=k.matrix(), resolution=[k.width, k.height],
                                   camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=0.15))
    for m in by_topic.get(topics.camera_rgb(camera), []):
        _at(rec, m.time)
        rec.log(f"{entity}/rgb", rr.Image(m.value.data))
    for m in by_topic.get(topics.camera_depth(camera), []):
        _at(rec, m.time)
        rec.log(f"{entity}/depth", rr.DepthImage(np.nan_to_num(m.value.data, nan=0.0), meter=1.0))  # 0 = no hit
    _log_masks(rec, f"{entity}/mask", by_topic.get(topics.perception_mask(camera), []))
    _log_masks(rec, f"{entity}/gt_mask", by_topic.get(topics.camera_gt_mask(camera), []))
    for m in by_topic.get(topics.perception_detections(camera), []):
        found = m.value.detections
        _at(rec, m.time)
        rec.log(f"{entity}/detections", rr.Boxes2D(
            array=np.array([d.box for d in found], dtype=np.float64).reshape(-1, 4),
            array_format=rr.Box2DFormat.XYXY,
            labels=[f"{d.label} {d.score:.2f}" for d in found],
            colors=[[255, 220, 0]],
            show_labels=True,
        ))


def mask_class_ids(labels: np.ndarray) -> tuple[np.ndarray, int]:
    """Mask labels as class ids with background 0, and the offset added to the labels.

    Predicted masks are 0-background already; the simulator's ground truth holds body ids with
    -1 for background (body 0 is real), so a mask with negative labels is shifted up by one.
    """
    labels = np.asarray(labels)
    offset = 1 if labels.min(initial=0) < 0 else 0
    return (labels + offset).astype(np.uint16), offset


def _log_masks(rec: rr.RecordingStream, entity: str, messages: list[LoggedMessage]) -> None:
    if not messages:
        return
    names: dict[int, str] = {}
    kind = "body" if messages[0].value.ground_truth else "instance"
    for m in messages:
        ids, offset = mask_class_ids(m.value.labels)
        names.update({c: f"{kind} {c - offset}" for c in np.unique(ids).tolist() if c != 0})
        _at(rec, m.time)
        rec.log(entity, rr.SegmentationImage(ids, opacity=0.5))
    infos = [rr.AnnotationInfo(0, "background", (0, 0, 0, 0))] + [
        rr.AnnotationInfo(c, name, (*PALETTE[c % len(PALETTE)].tolist(), 255)) for c, name in sorted(names.items())
    ]
    rec.log(entity, rr.AnnotationContext(infos), static=True)


def _log_cloud(rec: rr.RecordingStream, entity: str, messages: list[LoggedMessage]) -> None:
    for m in messages:
        cloud = m.value
        _at(rec, m.time)
        rec.log(entity, rr.Points3D(cloud.xyz, colors=cloud.rgb if cloud.rgb is not None else [[40, 120, 220]], radii=0.002))


def _log_clouds(rec: rr.RecordingStream, root: str, by_topic: dict[str, list[LoggedMessage]]) -> None:
    _log_cloud(rec, f"{root}/cloud", by_topic.get(topics.PERCEPTION_CLOUD, []))
    per_camera = re.compile(r"^/perception/([^/]+)/cloud$")
    for topic, messages in by_topic.items():
        if match := per_camera.match(topic):
            _log_cloud(rec, f"{root}/camera_clouds/{match.group(1)}", messages)


# -- grasp ------------------------------------------------------------------------------------


def gripper_outlines(positions: np.ndarray, quaternions: np.ndarray, hand_offset=(0.0, 0.0, -0.1)) -> np.ndarray:
    """(N, 7, 3): for each world_from_grasp pose (the grasp stage's end-effector frame, with the
    panda_hand at `hand_offset` in it), one strip from the left fingertip down to the palm,
    along the stem to the hand origin and back, and out to the right fingertip."""
    y, palm, tip = MAX_FINGER_TRAVEL, PALM_Z, FINGERTIP_Z  # panda_hand frame, open gripper
    local = np.array([[0, y, tip], [0, y, palm], [0, 0, palm], [0, 0, 0], [0, 0, palm], [0, -y, palm], [0, -y, tip]])
    local = local + np.asarray(hand_offset, dtype=np.float64)
    rotations = quaternion_to_matrix(np.asarray(quaternions).reshape(-1, 4))
    return np.einsum("nij,kj->nki", rotations, local) + np.asarray(positions).reshape(-1, 1, 3)


def energy_colors(energy: np.ndarray) -> np.ndarray:
    """(N, 3) uint8 from green (lowest energy: best) through yellow to red (highest)."""
    energy = np.asarray(energy, dtype=np.float64)
    finite = np.isfinite(energy)
    lo, hi = (energy[finite].min(), energy[finite].max()) if finite.any() else (0.0, 1.0)
    x = np.clip((np.where(finite, energy, hi) - lo) / (hi - lo if hi > lo else 1.0), 0.0, 1.0)
    ramp = np.stack([np.minimum(1.0, 2 * x), np.minimum(1.0, 2 * (1 - x)), np.zeros_like(x)], axis=1)
    return (230 * ramp).astype(np.uint8)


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
        _at(rec, m.time)
        outlines = gripper_outlines(poses.positions, poses.quaternions, hand_offset)
        rec.log(entity, rr.LineStrips3D(outlines, colors=colors, labels=labels, radii=0.0015, show_labels=False))


def _log_grasp(rec: rr.RecordingStream, root: str, by_topic: dict[str, list[LoggedMessage]], config: dict) -> None:
    hand_offset = config.get("kinematics", {}).get("hand_offset", (0.0, 0.0, -0.1))
    _log_pose_set(rec, f"{root}/candidates", by_topic.get(topics.GRASP_CANDIDATES, []), colored_by="energy", hand_offset=hand_offset)
    _log_pose_set(rec, f"{root}/ground_truth", by_topic.get(topics.GRASP_GROUND_TRUTH, []), colored_by=None, hand_offset=hand_offset)
    for m in by_topic.get(topics.GRASP_POSE, []):
        _at(rec, m.time)
        rec.log(f"{root}/pose", rr.Transform3D(translation=m.value.position, quaternion=m.value.quaternion))
        outline = gripper_outlines(np.zeros(3), [0, 0, 0, 1], hand_offset)
        rec.log(f"{root}/pose/gripper", rr.LineStrips3D(outline, colors=[[40, 220, 90]], radii=0.003))
        # The query points live in the grasp frame itself.
        rec.log(f"{root}/pose/query_frame", rr.Transform3D(translation=(0.0, 0.0, 0.0)))
    for m in by_topic.get(topics.GRASP_QUERY_POINTS, []):
        entity = f"{root}/query_points" if m.value.frame_id == "world" else f"{root}/pose/query_frame/points"
        _at(rec, m.time)
        rec.log(entity, rr.Points3D(m.value.xyz, colors=[[250, 80, 200]], radii=0.0015))


# -- plots ------------------------------------------------------------------------------------


def _scalars(rec: rr.RecordingStream, entity: str, index: rr.TimeColumn, values: np.ndarray) -> None:
    rec.send_columns(entity, indexes=[index], columns=rr.Scalars.columns(scalars=values))


def _log_joint_plots(rec: rr.RecordingStream, root: str, joints: dict[str, JointSeries | None]) -> None:
    """One entity per joint and kind, so each joint's commanded and measured curves share a colour."""
    widths = {"commanded": 1.0, "measured": 2.0, "planned": 1.0}
    for kind, series in joints.items():
        if series is None:
            continue
        for j, name in enumerate(series.names):
            entity = f"{root}/{name}/{kind}"
            color = PALETTE[_joint_index(name) % len(PALETTE)]
            rec.log(entity, rr.SeriesLines(names=f"{name} {kind}", colors=color, widths=widths[kind]), static=True)
            _scalars(rec, entity, _sim_time(series.times), series.positions[:, j])


def _joint_index(name: str) -> int:
    digits = re.findall(r"\d+", name)
    return int(digits[-1]) if digits else 0


def tensor_series(tensor: t.Tensor, stamp: float, plan_times: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """(times (T,), values (T, k)) of a Tensor to plot. A tensor whose first dimension matches
    the plan's samples is a per-sample series over the plan's times (the kinematics stage's
    residuals and manipulability); any other is one point per element at the message's time."""
    data = np.asarray(tensor.data, dtype=np.float64)
    if plan_times is not None and data.ndim >= 1 and data.shape[0] == len(plan_times):
        return plan_times, data.reshape(len(plan_times), -1)
    return np.array([stamp]), data.reshape(1, -1)


def _log_tensor_plots(rec: rr.RecordingStream, root: str, by_topic: dict[str, list[LoggedMessage]], plan: JointSeries | None) -> None:
    plotted = [name for name in by_topic if name.startswith("/kinematics/") or name == topics.PERCEPTION_QUALITY]
    for topic in plotted:
        for m in by_topic[topic]:
            if not isinstance(m.value, t.Tensor):
                continue
            times, values = tensor_series(m.value, m.time, plan.times if plan is not None else None)
            for k in range(values.shape[1]):
                suffix = f"/{k}" if values.shape[1] > 1 else ""
                _scalars(rec, f"{root}{topic}{suffix}", _sim_time(times), values[:, k])


def _log_event_plots(rec: rr.RecordingStream, root: str, events: list[t.Event]) -> None:
    """Each value an event carries (IK residual, manipulability, limits) as points at its time."""
    series: dict[str, list[tuple[float, float]]] = defaultdict(list)
    for e in events:
        for name, value in e.values:
            series[f"{_safe(e.kind)}/{_safe(name)}"].append((e.stamp, value))
    for path, samples in series.items():
        entity = f"{root}/{path}"
        rec.log(entity, rr.SeriesPoints(names=path, markers="diamond", marker_sizes=4.0), static=True)
        _scalars(rec, entity, _sim_time(s for s, _ in samples), np.array([v for _, v in samples]))


def _chosen_candidate(by_topic: dict[str, list[LoggedMessage]], last: np.ndarray) -> int:
    """Index of the chosen candidate: the one marked "chosen", else the one at the logged grasp
    pose (the stage ranks by energy among the candidates its gripper check passes), else the
    lowest final energy."""
    candidates, pose = by_topic.get(topics.GRASP_CANDIDATES), by_topic.get(topics.GRASP_POSE)
    if candidates and len(candidates[-1].value.positions) == len(last):
        chosen = t.chosen_candidate(candidates[-1].value, pose[-1].value if pose else None)
        if chosen is not None:
            return chosen
    return int(np.nanargmin(last)) if np.isfinite(last).any() else -1


def _log_energies(rec: rr.RecordingStream, root: str, by_topic: dict[str, list[LoggedMessage]]) -> None:
    """Each candidate's energy per optimiser iteration (iterations x candidates), on `step`;
    a pruned candidate's curve ends where its energies turn NaN."""
    found = by_topic.get(topics.GRASP_ENERGIES)
    if not found:
        return
    data = found[-1].value.data
    energies = np.asarray(data, dtype=np.float64).reshape(data.shape[0] if data.ndim else 1, -1)
    finite = np.isfinite(energies)
    last = np.array([energies[finite[:, k], k][-1] if finite[:, k].any() else np.nan for k in range(energies.shape[1])])
    colors = energy_colors(last)
    winner = _chosen_candidate(by_topic, last)
    for k in np.flatnonzero(finite.any(axis=0)):
        rows = np.flatnonzero(finite[:, k])
        entity = f"{root}/{k:02d}"
        name = f"candidate {k}" + (" (chosen)" if k == winner else "")
        rec.log(entity, rr.SeriesLines(names=name, colors=colors[k], widths=3.0 if k == winner else 1.0), static=True)
        _scalars(rec, entity, rr.TimeColumn(STEP, sequence=rows), energies[rows, k])


# -- text -------------------------------------------------------------------------------------


LEVELS = {"info": "INFO", "warning": "WARN", "error": "ERROR"}


def _text_log(rec: rr.RecordingStream, entity: str, rows: list[tuple[float, str, str]]) -> None:
    if rows:
        rec.send_columns(entity, indexes=[_sim_time(r[0] for r in rows)],
                         columns=rr.TextLog.columns(text=[r[1] for r in rows], level=[r[2] for r in rows]))


def _log_text(rec: rr.RecordingStream, root: str, by_topic: dict[str, list[LoggedMessage]]) -> None:
    planner = [(m.time, f"{m.value.previous or '-'} -> {m.value.state}: {m.value.reason}", "INFO")
               for m in by_topic.get(topics.PLANNER_STATE, [])]
    events = [(m.time, f"[{m.value.kind}] {m.value.message}", LEVELS.get(m.value.severity, "WARN"))
              for m in by_topic.get(topics.EVENTS, [])]
    stages = [(m.time, _stage_line(m.value), "INFO" if m.value.status == "ok" else "ERROR") for m in _stage_messages(by_topic)]
    outcome = [(m.time, _outcome_line(m.value), "INFO" if m.value.success else "ERROR") for m in by_topic.get(topics.OUTCOME, [])]
    for name, rows in (("planner", planner), ("events", events), ("stages", stages), ("outcome", outcome)):
        _text_log(rec, f"{root}/{name}", rows)


def _stage_messages(by_topic: dict[str, list[LoggedMessage]]) -> list[LoggedMessage]:
    return sorted((m for name, ms in by_topic.items() if name.startswith("/stage/") for m in ms), key=lambda m: m.log_time_ns)


def _stage_line(record: t.StageRecord) -> str:
    error = f": {record.error}" if record.error else ""
    return f"stage {record.stage} {record.status} in {record.wall_time_s:.3f} s (inputs {record.inputs_digest[:12]}){error}"


def _outcome_line(outcome: t.EpisodeOutcome) -> str:
    verdict = "success" if outcome.success else f"failure: {outcome.failure_mode or 'unclassified'}"
    return f"{verdict}, {outcome.balls_in_pit}/{outcome.balls_total} balls in the pit"


# The topics whose absence says which stage an episode never reached.
STAGE_OUTPUTS = (topics.PERCEPTION_CLOUD, topics.GRASP_CANDIDATES, topics.GRASP_POSE, topics.KINEMATICS_PLAN,
                 topics.JOINT_STATE, topics.OBJECTS, topics.OUTCOME)


def outcome_markdown(log: EpisodeReader, by_topic: dict[str, list[LoggedMessage]]) -> str:
    """The episode's card, outcome, failure mode, stage records and the stage outputs it lacks."""
    found = by_topic.get(topics.OUTCOME)
    outcome = found[-1].value if found else None
    title = f"# {_episode_id(log)}: {_outcome_line(outcome) if outcome else 'no outcome recorded'}"
    lines = [title, "", *_card_lines(log), *_outcome_lines(outcome), *_stage_table([m.value for m in _stage_messages(by_topic)])]
    missing = [name for name in STAGE_OUTPUTS if name not in by_topic]
    if missing:
        lines += ["", "## Not in this log", ""] + [f"- `{name}`" for name in missing]
    return "\n".join(lines) + "\n"


def _card_lines(log: EpisodeReader) -> list[str]:
    truncated = "" if log.complete else f" (TRUNCATED, recovered: {log.recovery_note})"
    try:
        card = log.card
    except LogFormatError:
        return ["- no episode card", f"- file: `{log.path}`{truncated}"]
    return [
        f"- object: {card.object_class} / {card.object_instance}, yaw {card.yaw:.3f} rad, {card.num_balls} ball(s)",
        f"- episode kind {card.kind}, seed {card.seed}",
        f"- file: `{log.path}`{truncated}",
    ]


def _outcome_lines(outcome: t.EpisodeOutcome | None) -> list[str]:
    if outcome is None:
        return []
    lines = ["", "## Outcome", "", f"- success: {outcome.success}", f"- failure mode: {outcome.failure_mode or '-'}",
             f"- balls in the pit: {outcome.balls_in_pit} of {outcome.balls_total}"]
    return lines + ([f"- details: {outcome.details}"] if outcome.details else [])


def _stage_table(stages: list[t.StageRecord]) -> list[str]:
    if not stages:
        return []
    rows = [f"| {s.stage} | {s.status} | {s.wall_time_s:.3f} | {s.error} |" for s in stages]
    return ["", "## Stages", "", "| stage | status | wall time s | error |", "|---|---|---|---|", *rows]


# -- serving ----------------------------------------------------------------------------------


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def serve_web(rrd: Path, *, web_port: int = 9090, grpc_port: int = 9876, timeout_s: float = 30.0,
              tmp: tempfile.TemporaryDirectory | None = None) -> WebViewer:
    """Serve `rrd` with Rerun's web viewer, bound to 127.0.0.1 only, and wait until it answers.

    Rerun's Python `serve_web_viewer` has no bind address, so this runs the `rerun` CLI, whose
    `--bind` keeps the viewer and its gRPC proxy off other interfaces.
    """
    command = [sys.executable, "-m", "rerun", "--serve-web", "--bind", "127.0.0.1",
               "--web-viewer-port", str(web_port), "--port", str(grpc_port), str(rrd)]
    # stderr goes to a file: a pipe nobody drains would fill up and stall a long-running server.
    stderr = tempfile.TemporaryFile()  # noqa: SIM115 (the viewer's lifetime: WebViewer.close closes it)
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=stderr, start_new_session=True)
    proxy = quote(f"rerun+http://127.0.0.1:{grpc_port}/proxy", safe="")
    viewer = WebViewer(process, f"http://127.0.0.1:{web_port}/?url={proxy}", rrd, stderr, tmp)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if process.poll() is not None:
            message = viewer.error_tail()
            viewer.close()
            raise UserError(f"the Rerun web viewer exited ({process.returncode}): {message}")
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{web_port}/", timeout=1.0):
                return viewer
        except (urllib.error.URLError, ConnectionError, TimeoutError):
            time.sleep(0.2)
    viewer.close()
    raise UserError(f"the Rerun web viewer did not answer on 127.0.0.1:{web_port} within {timeout_s:.0f} s")
