"""Building one Rerun recording of episode logs, with its blueprint (`build_view`)."""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import socket
import sys
import tempfile
import time
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import rerun as rr

from ballpit.errors import LogFormatError, UserError, first_line
from ballpit.log import topics
from ballpit.log.files import whole_file
from ballpit.log.reader import EpisodeReader, LoggedMessage
from ballpit.replay.view.blueprint import EpisodeEntities, Layout, view_blueprint
from ballpit.replay.view.columns import episode_id_of, safe_name
from ballpit.replay.view.plots import log_energies, log_event_plots, log_joint_plots, log_tensor_plots
from ballpit.replay.view.robot import home_series, initial_state, joint_series, log_robot, robot_meshes
from ballpit.replay.view.robot_meshes import LinkMesh
from ballpit.replay.view.scene import log_ball_pit, log_camera, log_clouds, log_contacts, log_events, log_grasp, log_objects
from ballpit.replay.view.server import WebViewer, rerun_binary, serve_web
from ballpit.replay.view.text import log_text, outcome_markdown
from ballpit.replay.view.verdict import Verdict, log_verdict, tracks, verdict_of

CONTAINER_FALLBACK = (0.5, 0.0, 0.05)  # where events are drawn when the log has no container poses

ViewMode = Literal["save", "serve", "spawn"]


# Seconds the recording may take to reach its file and viewer once every episode is logged.
FLUSH_TIMEOUT_S = 120.0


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
    web_port: int | None = None,
    grpc_port: int | None = None,
    cache_dir: Path | None = None,
) -> ViewResult:
    """Build one Rerun recording of the episode logs `paths`, with its blueprint.

    mode "save" writes `out_rrd` (required); "serve" also serves it with the web viewer on
    127.0.0.1 (`result.viewer.url`, at free ports unless `web_port` / `grpc_port` are given; a
    temporary .rrd when `out_rrd` is None, removed by `viewer.close()`); "spawn" streams to a
    native viewer started on `grpc_port` (default 9876, the native viewer's) and writes `out_rrd`
    when given. `labels` name the episodes' entity prefixes (default: episode ids, made
    unique). Logs cut short are read in recovery mode and say so in their outcome document.
    """
    if mode not in ("save", "serve", "spawn"):
        raise ValueError(f"mode must be save, serve or spawn, not {mode!r}")
    if mode == "save" and out_rrd is None:
        raise UserError("saving a view needs an output path (--save OUT.rrd)")
    start = time.perf_counter()
    logs = [EpisodeReader(p, recover=True) for p in paths]
    verdicts = [verdict_of(log) for log in logs]
    episodes = [EpisodeEntities(label, f"/{label}", _cameras(log), v.headline(), v.marker)
                for label, log, v in zip(_labels(logs, labels), logs, verdicts)]
    tmp = tempfile.TemporaryDirectory(prefix="ballpit-view-") if mode == "serve" and out_rrd is None else None
    rrd = Path(tmp.name) / "view.rrd" if tmp is not None else out_rrd
    # Written beside its place and renamed into it once complete (`whole_file`): a failure (a full
    # disk) leaves no half recording, and an older one at that path (`--force`) stays until the new
    # one is whole.
    try:
        with whole_file(rrd) if rrd is not None else contextlib.nullcontext(None) as partial:
            if partial is not None:
                _check_space(partial.parent, paths)
            rec = rr.RecordingStream("ballpit")
            # Wall-clock and call-count timelines say nothing about an episode: sim_time and step do.
            rec.set_log_time_enabled(False)
            rec.set_log_tick_enabled(False)
            try:
                rec.set_sinks(*_sinks(rec, mode, partial, grpc_port or 9876), default_blueprint=view_blueprint(episodes, layout))
            except RuntimeError as err:  # the SDK's file sink could not create its file
                raise UserError(f"cannot write the recording {rrd}: {first_line(err)}") from None
            rec.send_recording_name(", ".join(ep.label for ep in episodes))
            meshes = robot_meshes(cache_dir)
            for log, ep, verdict in zip(logs, episodes, verdicts):
                log_episode(rec, log, ep, verdict, meshes)
            try:
                # Bounded: a viewer that went away would otherwise hold the flush (and Ctrl-C) forever.
                rec.flush(timeout_sec=FLUSH_TIMEOUT_S)
            except RuntimeError as err:  # the file sink's writer stopped (e.g. no space left), or the viewer
                where = f"the recording {rrd}" if rrd is not None else "to the viewer"
                raise UserError(f"cannot write {where}: {first_line(err)}") from None
            rec.disconnect()
    except BaseException:
        if tmp is not None:
            tmp.cleanup()
        raise
    result = ViewResult(rrd, episodes, time.perf_counter() - start)
    if mode == "serve":
        result.viewer = serve_web(rrd, web_port=web_port, grpc_port=grpc_port, tmp=tmp)
    return result


def _sinks(rec: rr.RecordingStream, mode: ViewMode, rrd: Path | None, grpc_port: int) -> list:
    """A file sink for the .rrd; for "spawn" also a native viewer, started here, to stream to."""
    sinks: list = [rr.FileSink(str(rrd))] if rrd is not None else []
    if mode == "spawn":
        if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
            raise UserError("--spawn opens the native viewer, which needs a display (DISPLAY and WAYLAND_DISPLAY are "
                            "unset): use --serve-web, or --save OUT.rrd and open it elsewhere")
        # `recording`: without it the SDK looks for a global recording, finds none, and starts
        # nothing; the viewer binary is the one rerun-sdk ships (the venv's bin/ need not be on PATH).
        try:
            rr.spawn(port=grpc_port, connect=False, recording=rec, executable_path=rerun_binary())
        except RuntimeError as err:
            raise UserError(f"cannot start the native viewer: {first_line(err)}") from None
        if not _listening(grpc_port):  # it exited (no usable display, say): nothing would take the stream
            raise UserError(f"the native viewer did not start (nothing listens on port {grpc_port}; its messages are "
                            "above): use --serve-web, or --save OUT.rrd and open it elsewhere")
        sinks.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{grpc_port}/proxy"))
    return sinks


# A recording takes about this many bytes per byte of the episode logs it shows (4.3 measured for
# a default episode: its images and clouds go uncompressed into the .rrd).
RRD_BYTES_PER_LOG_BYTE = 4.5


def _check_space(folder: Path, logs: Sequence[Path]) -> None:
    """Refuse a recording the disk has clearly no room for: the SDK's file sink, refused the
    space from its first write, stops answering rather than failing (rerun-sdk 0.41)."""
    need = RRD_BYTES_PER_LOG_BYTE * sum(Path(p).stat().st_size for p in logs)
    free = shutil.disk_usage(folder).free
    if free < need:
        raise UserError(f"{folder} has {free / 1e6:.1f} MB free; a recording of these {len(logs)} log(s) takes about "
                        f"{need / 1e6:.0f} MB: free some space or save it elsewhere")


def _listening(port: int) -> bool:
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=2.0):
            return True
    except OSError:
        return False


def _labels(logs: Sequence[EpisodeReader], given: Sequence[str] | None) -> list[str]:
    if given is None:
        return unique_labels(logs)
    labels = [safe_name(label) for label in given]
    if len(labels) != len(logs) or len(set(labels)) != len(labels):
        raise UserError(f"need one distinct label per log: {len(logs)} logs, labels {list(given)}")
    return labels


def unique_labels(logs: Sequence[EpisodeReader]) -> list[str]:
    """Entity-path-safe labels: the episode id, or the file name where ids repeat (an episode
    and its re-run share an id), with a counter as a last resort."""
    ids = [safe_name(episode_id_of(log)) for log in logs]
    labels = [i if ids.count(i) == 1 else f"{i}_{safe_name(log.path.stem)}" for i, log in zip(ids, logs)]
    seen: dict[str, int] = defaultdict(int)
    out = []
    for label in labels:
        seen[label] += 1
        out.append(label if labels.count(label) == 1 else f"{label}_{seen[label]}")
    return out


def _cameras(log: EpisodeReader) -> tuple[str, ...]:
    rgb = re.compile(r"^/camera/([^/]+)/rgb$")
    return tuple(m.group(1) for name in log.topic_names() if (m := rgb.match(name)))


def log_episode(rec: rr.RecordingStream, log: EpisodeReader, ep: EpisodeEntities, verdict: Verdict,
                meshes: dict[str, LinkMesh]) -> None:
    """Log everything one episode log holds under `ep.prefix`, and the verdict on it."""
    by_topic: dict[str, list[LoggedMessage]] = defaultdict(list)
    for m in log.messages():
        by_topic[m.topic].append(m)
    config = _config(log)
    rec.log(ep.world, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    joints = {kind: joint_series(by_topic.get(topic, [])) for kind, topic in (
        ("commanded", topics.JOINT_COMMAND), ("measured", topics.JOINT_STATE), ("planned", topics.KINEMATICS_PLAN))}
    robot = joints["measured"] or joints["commanded"] or initial_state(by_topic) or home_series(config)
    log_robot(rec, ep.robot, robot, meshes)
    objects = by_topic.get(topics.OBJECTS, [])
    log_objects(rec, ep.objects, objects, log.attachments, config)
    looks = [m.time for m in objects]
    log_contacts(rec, ep.contacts, ep.plot("contacts"), by_topic.get(topics.CONTACTS, []), looks)
    container = tracks(by_topic).get("object")
    log_events(rec, ep.events, [m.value for m in by_topic.get(topics.EVENTS, [])],
               lambda stamp: container.positions[container.index(stamp)] if container else np.array(CONTAINER_FALLBACK))
    log_ball_pit(rec, ep.ball_pit, config)
    for camera in ep.cameras:
        log_camera(rec, ep.camera(camera), camera, by_topic)
    log_clouds(rec, ep.perception, by_topic)
    log_grasp(rec, ep.grasp, by_topic, config)
    log_joint_plots(rec, ep.plot("joints"), joints)
    log_tensor_plots(rec, ep.plots, by_topic, joints["planned"])  # under plots/kinematics, plots/perception
    log_event_plots(rec, ep.plot("events"), [m.value for m in by_topic.get(topics.EVENTS, [])])
    log_energies(rec, ep.plot("grasp_energy"), by_topic)
    log_text(rec, ep.log, by_topic, verdict)
    drawn = log_verdict(rec, ep, verdict, by_topic, config, joints)
    rec.log(ep.outcome, rr.TextDocument(outcome_markdown(log, by_topic, verdict, drawn), media_type=rr.MediaType.MARKDOWN),
            static=True)


def _config(log: EpisodeReader) -> dict:
    try:
        return log.config
    except LogFormatError:
        return {}
