"""The verdict in the view: what the failure-mode classifier says about an episode, when on the
timeline it happened, and the evidence it is about, drawn in the scene.

    verdict = verdict_of(log)                    # `ballpit.analysis.failures.classify`, as the report's
    drawn = log_verdict(rec, ep, verdict, by_topic, config, measured)

The classifier is the analysis's own (the report, the table and the view call the same
`classify` on the same signals), so the view and the report cannot disagree, and an old log is
judged by today's rules. Entities, under the episode's prefix (`EpisodeEntities`):

    failure                       TextLog: the cause at its moment and the failure when it showed,
                                  the marked points of the timeline
    log/verdict                   TextLog: what went wrong, the warnings and errors, the stage
                                  records that failed, the planner states around the failure
    world/verdict/label           Points3D labelled with the verdict, from the failure on
    world/objects/object/verdict/{chosen_grasp, handle_grasp, grasp_offset}
                                  the chosen grasp and the nearest ground-truth handle grasp, in
                                  the container's frame (they move with it), and the offset
                                  between them labelled with its distance and angle
    world/verdict/ik/{target, reached, offset}       the keyframe IK did not reach
    world/verdict/displacement    how far the approach pushed the container
    world/verdict/{container_path, hand_path}        the lift or the carry that lost the container
    world/verdict/{ball_paths, pit_rim}              the balls' paths to where they landed
    world/verdict/perception_cloud                   the cloud perception handed on
    world/verdict/unfinished_plan                    the part of the plan the episode had no time for

`EVIDENCE` lists, per failure mode, the entities drawn for it (when the log holds their data).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import rerun as rr

from ballpit.analysis import failures as f
from ballpit.analysis.table import nearest_grasp, read_topics, signals_of
from ballpit.log import events as ev
from ballpit.log import topics
from ballpit.log import types as t
from ballpit.log.reader import EpisodeReader, LoggedMessage
from ballpit.pipeline.robot import panda_model
from ballpit.replay.view.blueprint import EpisodeEntities
from ballpit.replay.view.columns import at, sim_time
from ballpit.replay.view.robot import JointSeries
from ballpit.replay.view.scene import gripper_outlines

# A label is drawn in its entity's colour on a light grey plate: every colour here reads on it.
RED, GREEN, ORANGE, MAGENTA, BLUE = [230, 40, 40], [30, 160, 60], [230, 120, 0], [200, 40, 200], [30, 70, 200]
LABEL_HEIGHT = 0.35  # m above the container: the verdict's label clears the robot, the balls and the events' labels

# Relative to the episode's prefix: what each mode draws besides `world/verdict/label`.
_GRASP = ("world/objects/object/verdict/chosen_grasp", "world/objects/object/verdict/handle_grasp",
          "world/objects/object/verdict/grasp_offset")
_IK = ("world/verdict/ik/target", "world/verdict/ik/reached", "world/verdict/ik/offset")
_CARRY = ("world/verdict/container_path", "world/verdict/hand_path")
_BALLS = ("world/verdict/ball_paths", "world/verdict/pit_rim")
EVIDENCE: dict[str, tuple[str, ...]] = {
    f.TIMEOUT_OR_CRASH: ("world/verdict/unfinished_plan",),  # when it ran out of time; a crash: the label
    f.PERCEPTION: ("world/verdict/perception_cloud",),
    f.GRASP_MISSED_HANDLE: _GRASP + _CARRY,
    f.SINGULARITY_OR_JOINT_LIMIT: _IK,
    f.IK_NOT_CONVERGED: _IK,
    f.KINEMATIC_COLLISION: ("world/verdict/displacement",),
    f.GRASP_SLIPPED: _CARRY,
    f.BALL_LOST_BEFORE_POUR: _BALLS,
    f.POUR_MISSED_PIT: _BALLS,
    f.UNEXPLAINED: (),
    f.SCENE_INVALID: (),  # no scene was made: the verdict's label says why
}
LABEL = "world/verdict/label"


@dataclass(frozen=True)
class Verdict:
    """The classifier's verdict on one episode log, with the signals it read."""

    signals: f.EpisodeSignals
    classification: f.Classification
    last_time: float = 0.0  # the log's last message time: where a failure without a moment is marked

    @property
    def failed(self) -> bool:
        return not (self.signals.has_outcome and self.signals.success)

    @property
    def mode(self) -> str:
        return self.classification.primary

    @property
    def marker(self) -> float | None:
        """The moment of failure: the primary cause's (an event's time, the stage that went
        wrong), else when the failure showed, else the log's end (None for a success)."""
        if not self.failed:
            return None
        c = self.classification
        return next((x for x in (c.at, c.shown_at) if x is not None), self.last_time)

    def headline(self) -> str:
        """"success", or the primary mode and its moment."""
        if not self.failed:
            return "success"
        return f"{self.mode} at {self.marker:.2f} s"


def verdict_of(log: EpisodeReader) -> Verdict:
    """The classifier's verdict on `log`, from the small topics the analysis table reads."""
    signals = signals_of(read_topics(log))
    last = signals.end if signals.end is not None else max((i.end for i in log.topics()), default=0.0)
    return Verdict(signals, f.classify(signals), last)


# -- what the log says about bodies over time ----------------------------------------------------


@dataclass(frozen=True, eq=False)
class Track:
    """One body's poses on /sim/objects: times (N,), positions (N, 3), quaternions (N, 4)."""

    times: np.ndarray
    positions: np.ndarray
    quaternions: np.ndarray

    def index(self, stamp: float) -> int:
        """The last sample at or before `stamp` (the first when none is)."""
        return max(0, int(np.searchsorted(self.times, stamp + 1e-9)) - 1)

    def matrix(self, stamp: float) -> np.ndarray:
        k = self.index(stamp)
        return t.Pose(self.positions[k], self.quaternions[k]).matrix()

    def between(self, start: float, end: float) -> np.ndarray:
        keep = (self.times >= start - 1e-9) & (self.times <= end + 1e-9)
        return self.positions[keep]


def tracks(by_topic: dict[str, list[LoggedMessage]]) -> dict[str, Track]:
    samples: dict[str, list[tuple[float, t.Pose]]] = {}
    for m in by_topic.get(topics.OBJECTS, []):
        for child, pose in zip(m.value.children, m.value.poses):
            samples.setdefault(child, []).append((m.time, pose))
    return {child: Track(np.array([s for s, _ in rows]), np.array([p.position for _, p in rows]),
                         np.array([p.quaternion for _, p in rows])) for child, rows in samples.items()}


def hand_positions(joints: JointSeries | None, start: float, end: float) -> np.ndarray:
    """(K, 3) the panda_hand's positions by forward kinematics over [start, end]."""
    if joints is None:
        return np.zeros((0, 3))
    keep = (joints.times >= start - 1e-9) & (joints.times <= end + 1e-9)
    if not keep.any():
        return np.zeros((0, 3))
    return panda_model().link_poses(joints.names, np.nan_to_num(joints.positions[keep]))["panda_hand"][:, :3, 3]


def _last(by_topic: dict[str, list[LoggedMessage]], topic: str) -> LoggedMessage | None:
    found = by_topic.get(topic)
    return found[-1] if found else None


# -- the timeline ----------------------------------------------------------------------------------


def _shown_what(v: Verdict) -> str:
    """What showed the failure at `shown_at` (`failures.failure_time`)."""
    s = v.signals
    for e in s.events:
        if e.kind in (ev.GRASP_MISSED, ev.GRASP_LOST) and e.stamp == v.classification.shown_at:
            return e.message
        if e.kind == ev.BALL_LEFT_CONTAINER and e.stamp == v.classification.shown_at and s.state_at(e.stamp) != f.POUR:
            return e.message
    if s.pour_end is not None and s.pour_end == v.classification.shown_at:
        return f"the pour ended with {s.balls_in_pit} of {s.balls_total} balls in the pit"
    return "the episode ended" + (f" with {s.balls_in_pit} of {s.balls_total} balls in the pit" if s.has_outcome else "")


def marker_rows(v: Verdict) -> list[tuple[float, str, str]]:
    """The failure's marked points: the cause at its moment, the failure when it showed."""
    if not v.failed:
        return []
    c, rows = v.classification, []
    if c.at is not None:
        rows.append((c.at, f"CAUSE {c.primary}: {c.evidence}", "ERROR"))
    if c.shown_at is not None and (c.at is None or abs(c.shown_at - c.at) > 1e-6):
        rows.append((c.shown_at, f"FAILURE shows: {_shown_what(v)} ({c.primary})", "ERROR"))
    if not rows:  # no moment at all (a log cut short): the verdict is still on the timeline, at its end
        rows.append((v.last_time, f"FAILURE {c.primary}: {c.evidence}", "ERROR"))
    return rows


def verdict_rows(v: Verdict, by_topic: dict[str, list[LoggedMessage]]) -> list[tuple[float, str, str]]:
    """What went wrong, on one text log: the marked points, every warning and error, the stage
    records that did not end `ok`, and the planner's transitions around the failure."""
    rows = marker_rows(v)
    levels = {"warning": "WARN", "error": "ERROR"}
    rows += [(e.stamp, f"[{e.kind}] {e.message}", levels[e.severity]) for e in v.signals.events if e.severity in levels]
    for topic, messages in by_topic.items():
        if topic.startswith(topics.stage("")):
            rows += [(m.time, f"stage {m.value.stage} {m.value.status}: {m.value.error.splitlines()[0]}", "ERROR")
                     for m in messages if m.value.status != "ok" and m.value.error]
    moments = [r[0] for r in rows]
    if moments:
        lo, hi = min(moments), max(moments)
        entered = max((tr.stamp for tr in v.signals.transitions if tr.stamp <= lo), default=lo)
        rows += [(tr.stamp, f"planner {tr.previous or '-'} -> {tr.state}: {tr.reason}", "INFO")
                 for tr in v.signals.transitions if entered - 1e-9 <= tr.stamp <= hi + 0.5]
    return sorted(rows, key=lambda r: r[0])


def _text_log(rec: rr.RecordingStream, entity: str, rows: list[tuple[float, str, str]]) -> None:
    if rows:
        rec.send_columns(entity, indexes=[sim_time(r[0] for r in rows)],
                         columns=rr.TextLog.columns(text=[r[1] for r in rows], level=[r[2] for r in rows]))


# -- the evidence, drawn -----------------------------------------------------------------------------


@dataclass
class _Scene:
    """What the evidence loggers read, gathered once."""

    rec: rr.RecordingStream
    ep: EpisodeEntities
    verdict: Verdict
    by_topic: dict[str, list[LoggedMessage]]
    config: dict
    measured: JointSeries | None
    planned: JointSeries | None
    tracks: dict[str, Track]

    @property
    def hand_offset(self) -> tuple[float, float, float]:
        return tuple(self.config.get("kinematics", {}).get("hand_offset", (0.0, 0.0, -0.1)))

    def container_at(self, stamp: float) -> np.ndarray | None:
        track = self.tracks.get("object")
        return track.positions[track.index(stamp)] if track is not None else None

    def entity(self, relative: str) -> str:
        return f"{self.ep.prefix}/{relative}"


def _strips(scene: _Scene, relative: str, stamp: float, strips: list[np.ndarray], labels: list[str], colors) -> str | None:
    strips = [s for s in strips if len(s) >= 2]
    if not strips:
        return None
    at(scene.rec, stamp)
    scene.rec.log(scene.entity(relative), rr.LineStrips3D(strips, labels=labels[: len(strips)], colors=colors, radii=0.002,
                                                          show_labels=True))
    return relative


def _arrow(scene: _Scene, relative: str, stamp: float, origin: np.ndarray, tip: np.ndarray, label: str, color) -> str:
    at(scene.rec, stamp)
    scene.rec.log(scene.entity(relative), rr.Arrows3D(origins=[origin], vectors=[np.asarray(tip) - origin], labels=[label],
                                                      colors=[color], radii=0.002, show_labels=True))
    return relative


def _grasp_evidence(scene: _Scene) -> list[str]:
    pose_m, truth_m = _last(scene.by_topic, topics.GRASP_POSE), _last(scene.by_topic, topics.GRASP_GROUND_TRUTH)
    if pose_m is None or truth_m is None:
        return []
    pose, truth = pose_m.value, truth_m.value
    index, mm, deg = nearest_grasp(pose, truth)
    if index < 0:
        return []
    stamp = scene.verdict.signals.stage_stamp.get("grasping", pose_m.time)
    # In the container's frame as it stood when the grasp was chosen: the two grasps then move
    # with it, so that they stay true when the lift carries (or drops) it.
    track = scene.tracks.get("object")
    object_from_world = np.linalg.inv(track.matrix(stamp)) if track is not None else np.eye(4)
    chosen = object_from_world @ pose.matrix()
    handle = object_from_world @ truth.pose(index).matrix()
    root = "world/objects/object/verdict" if track is not None else "world/verdict"
    drawn = []
    # One label for the three (they lie within centimetres): the arrow's, naming the colours.
    for name, matrix, color in (("chosen_grasp", chosen, RED), ("handle_grasp", handle, GREEN)):
        outline = gripper_outlines(matrix[:3, 3], t.Pose.from_matrix(matrix).quaternion, scene.hand_offset)
        drawn.append(_strips(scene, f"{root}/{name}", stamp, list(outline), [], [color]))
    drawn.append(_arrow(scene, f"{root}/grasp_offset", stamp, chosen[:3, 3], handle[:3, 3],
                        f"chosen grasp (red) {mm:.0f} mm, {deg:.0f} deg from the handle grasp (green)", BLUE))
    return [d for d in drawn if d]


def _ik_evidence(scene: _Scene) -> list[str]:
    keyframes_m = _last(scene.by_topic, topics.KINEMATICS_KEYFRAMES)
    when = scene.verdict.classification.at
    if keyframes_m is None or when is None or not len(keyframes_m.value.positions):
        return []
    keys = keyframes_m.value
    stamps = np.asarray(keys.values.get("stamp", np.zeros(len(keys.positions))))
    missed = np.asarray(keys.values.get("converged", np.ones(len(stamps)))) < 1.0
    candidates = np.flatnonzero(missed) if missed.any() else np.arange(len(stamps))
    k = int(candidates[np.argmin(np.abs(stamps[candidates] - when))])
    target = keys.pose(k)
    stamp = float(stamps[k])
    reached = hand_positions(scene.measured or scene.planned, stamp - 0.05, stamp + 0.05)
    error = keys.values.get("position_error_mm", np.full(len(stamps), np.nan))[k]
    angle = keys.values.get("rotation_error_deg", np.full(len(stamps), np.nan))[k]
    drawn = [_strips(scene, "world/verdict/ik/target", stamp,
                     list(gripper_outlines(target.position, target.quaternion, (0.0, 0.0, 0.0))), [], [MAGENTA])]
    if len(reached):
        at(scene.rec, stamp)
        scene.rec.log(scene.entity("world/verdict/ik/reached"), rr.Points3D([reached[-1]], radii=0.008, colors=[ORANGE]))
        drawn.append("world/verdict/ik/reached")
        drawn.append(_arrow(scene, "world/verdict/ik/offset", stamp, reached[-1], target.position,
                            f"IK: the hand (orange) {error:.0f} mm, {angle:.0f} deg from the keyframe (magenta)", MAGENTA))
    return [d for d in drawn if d]


def _collision_evidence(scene: _Scene) -> list[str]:
    s = scene.verdict.signals
    event = next((e for e in s.events if e.kind == ev.CONTAINER_DISPLACED), None) or \
        next((e for e in s.events if e.kind == ev.CONTACT_BEFORE_GRASP), None)
    track = scene.tracks.get("object")
    if event is None or track is None:
        return []
    rest, moved = track.positions[0], track.positions[track.index(event.stamp)]
    return [_arrow(scene, "world/verdict/displacement", event.stamp, rest, moved, event.message, ORANGE)]


def _carry_evidence(scene: _Scene) -> list[str]:
    """The container's and the hand's paths from the lift to a second after the failure showed."""
    v = scene.verdict
    shown = v.classification.shown_at
    track = scene.tracks.get("object")
    if shown is None or track is None or not any(e.kind in (ev.GRASP_MISSED, ev.GRASP_LOST) for e in v.signals.events):
        return []
    start = next((tr.stamp for tr in v.signals.transitions if tr.state == "lift"), shown - 3.0)
    end = shown + 1.0
    return [d for d in (
        _strips(scene, "world/verdict/container_path", start, [track.between(start, end)], ["container"], [ORANGE]),
        _strips(scene, "world/verdict/hand_path", start, [hand_positions(scene.measured, start, end)], ["hand"], [MAGENTA]),
    ) if d]


def _pit_rim(config: dict) -> np.ndarray | None:
    world = config.get("world", {})
    if "ball_pit_size" not in world:
        return None
    (sx, sy, sz), (x, y, z) = world["ball_pit_size"], world.get("ball_pit_position", (0.0, 0.0, 0.0))
    corners = [(-sx / 2, -sy / 2), (sx / 2, -sy / 2), (sx / 2, sy / 2), (-sx / 2, sy / 2), (-sx / 2, -sy / 2)]
    return np.array([(x + cx, y + cy, z + sz) for cx, cy in corners])


def _where_it_landed(position: np.ndarray, config: dict, in_container: bool) -> str:
    world = config.get("world", {})
    (sx, sy, _), (x, y, _) = world.get("ball_pit_size", (0.3, 0.3, 0.12)), world.get("ball_pit_position", (0.0, 0.55, 0.0))
    dx, dy = max(0.0, abs(position[0] - x) - sx / 2), max(0.0, abs(position[1] - y) - sy / 2)
    if dx == dy == 0.0:
        return "in the pit"
    return "stayed in the container" if in_container else f"landed {100 * np.hypot(dx, dy):.0f} cm outside the pit"


def _ball_evidence(scene: _Scene) -> list[str]:
    """Each ball's path from where it left the container (or the pour began) to where it ended."""
    v = scene.verdict
    s = v.signals
    pour = s.pour_start
    left = {int(dict(e.values).get("ball", -1)): e.stamp for e in s.events if e.kind == ev.BALL_LEFT_CONTAINER}
    lost_only = v.mode == f.BALL_LOST_BEFORE_POUR
    container = scene.tracks.get("object")
    strips, labels, starts = [], [], []
    for name, track in sorted(scene.tracks.items()):
        if not name.startswith("ball/"):
            continue
        ball = int(name.split("/", 1)[1])
        start = left.get(ball, pour) if not lost_only else left.get(ball)
        if start is None or (lost_only and pour is not None and start >= pour):
            continue
        path = track.between(start, track.times[-1])
        stayed = ball not in left
        near_container = container is not None and np.linalg.norm(path[-1] - container.positions[-1]) < 0.15 if len(path) else False
        strips.append(path)
        labels.append(f"ball {ball}: {_where_it_landed(path[-1], scene.config, stayed and near_container)}" if len(path) else "")
        starts.append(start)
    if not starts:
        return []
    drawn = [_strips(scene, "world/verdict/ball_paths", min(starts), strips, labels, [RED])]
    rim = _pit_rim(scene.config)
    if rim is not None:
        drawn.append(_strips(scene, "world/verdict/pit_rim", min(starts), [rim], ["ball pit rim"], [GREEN]))
    return [d for d in drawn if d]


def _perception_evidence(scene: _Scene) -> list[str]:
    cloud = _last(scene.by_topic, topics.PERCEPTION_CLOUD)
    if cloud is None or not len(cloud.value.xyz):
        return []
    at(scene.rec, scene.verdict.signals.stage_stamp.get("perception", cloud.time))
    scene.rec.log(scene.entity("world/verdict/perception_cloud"), rr.Points3D(cloud.value.xyz, colors=[RED], radii=0.003))
    return ["world/verdict/perception_cloud"]


def _timeout_evidence(scene: _Scene) -> list[str]:
    """When the episode ran out of time: the rest of its plan, which the robot never executed."""
    s = scene.verdict.signals
    if s.end is None or scene.planned is None or s.pour_end is not None or not s.transitions:
        return []
    rest = hand_positions(scene.planned, s.end, float(scene.planned.times[-1]))
    label = f"the plan's rest, to {scene.planned.times[-1]:.1f} s: the episode ended at {s.end:.1f} s"
    drawn = _strips(scene, "world/verdict/unfinished_plan", s.end, [rest], [label], [MAGENTA])
    return [drawn] if drawn else []


DRAWERS = {
    f.TIMEOUT_OR_CRASH: (_timeout_evidence,),
    f.PERCEPTION: (_perception_evidence,),
    f.GRASP_MISSED_HANDLE: (_grasp_evidence, _carry_evidence),
    f.SINGULARITY_OR_JOINT_LIMIT: (_ik_evidence,),
    f.IK_NOT_CONVERGED: (_ik_evidence,),
    f.KINEMATIC_COLLISION: (_collision_evidence,),
    f.GRASP_SLIPPED: (_carry_evidence,),
    f.BALL_LOST_BEFORE_POUR: (_ball_evidence,),
    f.POUR_MISSED_PIT: (_ball_evidence,),
    f.UNEXPLAINED: (),
    f.SCENE_INVALID: (),
}


def _label(scene: _Scene) -> str | None:
    v = scene.verdict
    stamp = v.marker if v.marker is not None else v.last_time
    focus = scene.container_at(stamp)
    if focus is None:
        pose = _last(scene.by_topic, topics.GRASP_POSE)
        focus = pose.value.position if pose is not None else np.array(scene.config.get("world", {}).get("container_position", (0.5, 0, 0)))
    at(scene.rec, stamp)
    # Short: the evidence, with its numbers, is in the outcome panel beside the scene and on the
    # evidence drawn; a long label runs off the view.
    scene.rec.log(scene.entity(LABEL), rr.Points3D([np.asarray(focus) + [0.0, 0.0, LABEL_HEIGHT]], radii=0.006, colors=[RED],
                                                  labels=[f"FAILURE: {v.headline()}"], show_labels=True))
    return LABEL


def log_verdict(
    rec: rr.RecordingStream,
    ep: EpisodeEntities,
    verdict: Verdict,
    by_topic: dict[str, list[LoggedMessage]],
    config: dict,
    joints: dict[str, JointSeries | None],
) -> list[str]:
    """Log the failure's marked points, what went wrong, and the evidence of its mode; returns
    the evidence entities drawn (relative to the prefix). A success logs none of it."""
    if not verdict.failed:
        return []
    _text_log(rec, ep.failure, marker_rows(verdict))
    _text_log(rec, f"{ep.log}/verdict", verdict_rows(verdict, by_topic))
    scene = _Scene(rec, ep, verdict, by_topic, config, joints.get("measured"), joints.get("planned"), tracks(by_topic))
    drawn = [path for draw in DRAWERS.get(verdict.mode, ()) for path in draw(scene)]
    label = _label(scene)
    return [label, *drawn] if label else drawn
