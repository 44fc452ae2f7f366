"""The Rerun view: built from real recorded episodes, read back with `rerun.chunk.RrdReader`.

Row counts are checked against what the log holds (`view_fixtures.ViewEpisode`), so a view that
drops, duplicates or misplaces samples fails here. Every failure mode is viewed on a real recorded
failure (`failure_episodes`): the recording must hold the verdict the report gives, the failure's
marked points on the timeline at the classifier's moments, and the evidence drawn for the mode.
A recording scrubbed to the end of an episode must show no contact, detection or event that no
longer holds. The serve tests start Rerun's web viewer on 127.0.0.1 at free ports, stop it by
every path (leaving a `with`, an exception, SIGTERM and SIGHUP to the command) and check that
nothing of it is left.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import time
import urllib.request
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pybullet as p
import pytest
from rerun.chunk import RrdReader

from ballpit.analysis import failures as f
from ballpit.analysis.table import episode_row
from ballpit.log import codec, topics
from ballpit.log import types as t
from ballpit.log.reader import EpisodeReader
from ballpit.pipeline.robot import (
    matrix_to_quaternion,
    panda_model,
    panda_urdf_path,
    quaternion_to_matrix,
)
from ballpit.replay.view import build_view
from ballpit.replay.view.columns import energy_colors
from ballpit.replay.view.plots import tensor_series
from ballpit.replay.view.recording import unique_labels
from ballpit.replay.view.robot_meshes import link_meshes
from ballpit.replay.view.scene import EVENT_HOLD_S, mask_class_ids
from ballpit.replay.view.server import serve_web
from ballpit.replay.view.verdict import EVIDENCE, LABEL

from conftest import tiny_resources
from failure_episodes import ONE_PER_MODE, RECIPES
from view_fixtures import CAMERAS, SHORT, ViewEpisode, record_view_episode

LINKS_WITH_MESHES = [f"panda_link{i}" for i in range(8)] + ["panda_hand", "panda_leftfinger", "panda_rightfinger"]
TIMELINES = ("sim_time", "step")
BALLPIT = str(Path(sys.executable).with_name("ballpit"))


@dataclass
class Rrd:
    """A read-back recording, per entity: its columns, its timed rows (static rows apart), and
    its record batches."""

    columns: dict[str, set[str]] = field(default_factory=lambda: defaultdict(set))
    static: dict[str, set[str]] = field(default_factory=lambda: defaultdict(set))
    rows: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    batches: dict[str, list] = field(default_factory=lambda: defaultdict(list))

    def column(self, entity: str, name: str) -> list:
        """Every row (a list: one component batch) of one column of an entity, in chunk order."""
        return [v for b in self.batches[entity] if name in b.schema.names for v in b.column(name).to_pylist()]

    def timed(self, entity: str, name: str) -> list[tuple[int, list]]:
        """(sim_time ns, value) of every timed row of one column, in time order."""
        rows = []
        for b in self.batches[entity]:
            if name in b.schema.names and "sim_time" in b.schema.names:
                times = b.column("sim_time").cast(pa.int64()).to_pylist()
                rows += [(ts, v) for ts, v in zip(times, b.column(name).to_pylist()) if ts is not None and v is not None]
        return sorted(rows, key=lambda r: r[0])

    def latest(self, entity: str, name: str, ns: int) -> list | None:
        """What the viewer shows of one column when scrubbed to `ns`: the last row at or before it."""
        rows = [v for ts, v in self.timed(entity, name) if ts <= ns]
        return rows[-1] if rows else None


def read_rrd(path: Path) -> Rrd:
    out = Rrd()
    for chunk in RrdReader(path).stream().to_chunks():
        batch = chunk.to_record_batch()
        names = {n for n in batch.schema.names if not n.startswith("rerun.controls")}
        out.columns[chunk.entity_path] |= names
        out.batches[chunk.entity_path].append(batch)
        if names & set(TIMELINES):
            out.rows[chunk.entity_path] += chunk.num_rows
        else:
            out.static[chunk.entity_path] |= names
    return out


def blueprint_rows(path: Path) -> list[dict]:
    reader = RrdReader(path)
    (store,) = reader.blueprints()
    return [r for chunk in reader.stream(store=store).to_chunks() for r in chunk.to_record_batch().to_pylist()]


def blueprint_views(path: Path) -> list[dict]:
    """The blueprint's views: class, name and origin of each."""
    views = [r for r in blueprint_rows(path) if "ViewBlueprint:space_origin" in r]
    return [{"class": r["ViewBlueprint:class_identifier"][0], "name": r["ViewBlueprint:display_name"][0],
             "origin": r["ViewBlueprint:space_origin"][0]} for r in views]


def blueprint_containers(path: Path) -> list[str]:
    """The names of the blueprint's containers (tabs, columns) that have one."""
    rows = [r for r in blueprint_rows(path) if r.get("ContainerBlueprint:display_name")]
    return [r["ContainerBlueprint:display_name"][0] for r in rows]


def document(rrd: Rrd, prefix: str) -> str:
    (text,) = rrd.column(f"{prefix}/outcome", "TextDocument:text")
    return text[0]


@pytest.fixture(scope="session")
def mesh_cache(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("mesh-cache")


@pytest.fixture(scope="module")
def episode(tmp_path_factory) -> ViewEpisode:
    return record_view_episode(tmp_path_factory.mktemp("ep") / "episode.mcap", tiny_resources(2, list(SHORT)))


@pytest.fixture(scope="module")
def view(episode, mesh_cache, tmp_path_factory) -> tuple[Rrd, str]:
    out = tmp_path_factory.mktemp("view") / "episode.rrd"
    result = build_view([episode.path], out, cache_dir=mesh_cache)
    assert result.rrd == out and [e.label for e in result.episodes] == [episode.episode_id]
    return read_rrd(out), f"/{episode.episode_id}"


@pytest.fixture(scope="module")
def failure_views(failure_run, mesh_cache, tmp_path_factory) -> dict[str, tuple[Rrd, str]]:
    """Each recorded failure's recording, alone: recipe name -> (read back, prefix)."""
    root = tmp_path_factory.mktemp("failure-views")
    out = {}
    for name, path in failure_run.paths.items():
        build_view([path], root / f"{name}.rrd", cache_dir=mesh_cache)
        out[name] = (read_rrd(root / f"{name}.rrd"), f"/fail-{name}")
    return out


# -- the robot ------------------------------------------------------------------------------


def test_fk_matches_pybullet():
    model = panda_model()
    names = [f"panda_joint{i}" for i in range(1, 8)] + ["panda_finger_joint1", "panda_finger_joint2"]
    q = np.random.default_rng(0).uniform(-1.5, 1.5, (4, 9))
    q[:, 7:] = 0.03
    poses = model.link_poses(names, q)
    client = p.connect(p.DIRECT)
    try:
        robot = p.loadURDF(str(panda_urdf_path()), useFixedBase=True, physicsClientId=client)
        info = [p.getJointInfo(robot, j, physicsClientId=client) for j in range(p.getNumJoints(robot, physicsClientId=client))]
        joint_index = {i[1].decode(): i[0] for i in info}
        for k in range(len(q)):
            for name, value in zip(names, q[k]):
                p.resetJointState(robot, joint_index[name], value, physicsClientId=client)
            for i in info:
                state = p.getLinkState(robot, i[0], computeForwardKinematics=True, physicsClientId=client)
                np.testing.assert_allclose(poses[i[12].decode()][k, :3, 3], state[4], atol=1e-6)
    finally:
        p.disconnect(client)


def test_quaternions_agree_with_scipy():
    from scipy.spatial.transform import Rotation

    rotations = Rotation.random(200, random_state=1)
    special = Rotation.from_rotvec([[np.pi, 0, 0], [0, np.pi, 0], [0, 0, np.pi], [0, 0, 0], [np.pi / 2, np.pi / 2, 0]])
    for r in (rotations, special):
        q = matrix_to_quaternion(r.as_matrix())
        np.testing.assert_allclose(np.abs(np.sum(q * r.as_quat(), axis=1)), 1.0, atol=1e-9)  # same up to sign
        np.testing.assert_allclose(quaternion_to_matrix(r.as_quat()), r.as_matrix(), atol=1e-12)


def test_link_meshes_are_coloured_and_cached(mesh_cache):
    meshes = link_meshes(panda_urdf_path(), mesh_cache)
    assert sorted(meshes) == sorted(LINKS_WITH_MESHES)
    for mesh in meshes.values():
        assert mesh.triangles.max() < len(mesh.vertices) == len(mesh.colors) == len(mesh.normals)
    assert len(np.unique(np.concatenate([m.colors for m in meshes.values()]), axis=0)) > 3  # textured, not flat grey
    assert list((mesh_cache / "robot").glob("links-*.npz"))


def test_robot_links_animated_by_every_joint_sample(view, episode):
    rrd, prefix = view
    for link in LINKS_WITH_MESHES:
        assert "Mesh3D:vertex_positions" in rrd.static[f"{prefix}/world/robot/{link}"]
    for link in panda_model().links[1:]:
        assert rrd.rows[f"{prefix}/world/robot/{link}"] == episode.joint_samples, link
    # the logged hand pose is FK of the logged measured joints, sample for sample
    blocks = EpisodeReader(episode.path).values("/robot/joint_state")
    q = np.concatenate([b.positions for b in blocks])
    expected = panda_model().link_poses(blocks[0].names, q)["panda_hand"][:, :3, 3]
    logged = np.array(rrd.column(f"{prefix}/world/robot/panda_hand", "Transform3D:translation")).reshape(-1, 3)
    np.testing.assert_allclose(logged, expected, atol=1e-5)


# -- the scene ------------------------------------------------------------------------------


def test_objects_balls_and_ball_pit(view, episode):
    rrd, prefix = view
    objects = f"{prefix}/world/objects"
    assert episode.balls == 1
    for child in ["object"] + [f"ball/{b}" for b in range(episode.balls)]:
        assert rrd.rows[f"{objects}/{child}"] == episode.object_messages, child
    assert "Asset3D:blob" in rrd.static[f"{objects}/object/mesh"]
    assert "Ellipsoids3D:half_sizes" in rrd.static[f"{objects}/ball/0/sphere"]
    assert {"Boxes3D:half_sizes", "Transform3D:translation"} <= rrd.static[f"{prefix}/world/ball_pit"]


def test_contacts_at_every_look_and_none_where_nothing_touched(view, episode):
    rrd, prefix = view
    log = EpisodeReader(episode.path)
    looks = [codec.to_ns(o.stamp) for o in log.values(topics.OBJECTS)]
    touching = {codec.to_ns(c.stamp): len(c.body_a) for c in log.values(topics.CONTACTS)}
    assert 0 < episode.contact_sets < episode.object_messages  # some looks saw contacts, some none
    rows = rrd.timed(f"{prefix}/world/contacts", "Points3D:positions")
    assert [ts for ts, _ in rows] == looks
    assert [len(v) for _, v in rows] == [touching.get(ts, 0) for ts in looks]
    assert rrd.rows[f"{prefix}/plots/contacts/max_normal_force"] == episode.object_messages


def test_cameras_images_masks_and_detections(view, episode):
    rrd, prefix = view
    log = EpisodeReader(episode.path)
    for cam in CAMERAS:
        entity = f"{prefix}/world/cameras/{cam}"
        assert {"Pinhole:image_from_camera", "Transform3D:translation"} <= rrd.columns[entity]
        assert "Image:buffer" in rrd.columns[f"{entity}/rgb"]
        assert "DepthImage:buffer" in rrd.columns[f"{entity}/depth"]
        for mask in ("mask", "gt_mask"):
            assert "SegmentationImage:buffer" in rrd.columns[f"{entity}/{mask}"]
            assert "AnnotationContext:context" in rrd.static[f"{entity}/{mask}"]
        (labels,) = rrd.column(f"{entity}/detections", "Boxes2D:labels")
        found = log.last(topics.perception_detections(cam)).detections
        assert labels == [f"{d.label} {d.score:.2f}" for d in found]


def test_mask_class_ids_keep_body_zero_apart_from_background(view, episode):
    ids, offset = mask_class_ids(np.array([[-1, 0, 3]], dtype=np.int32), body_ids=True)
    np.testing.assert_array_equal(ids, [[0, 1, 4]])
    assert offset == 1
    ids, offset = mask_class_ids(np.array([[0, 1, 2]], dtype=np.int32), body_ids=True)  # the floor everywhere: no -1
    np.testing.assert_array_equal(ids, [[1, 2, 3]])
    ids, offset = mask_class_ids(np.array([[0, 1, 2]], dtype=np.int32), body_ids=False)
    np.testing.assert_array_equal(ids, [[0, 1, 2]])
    assert offset == 0
    rrd, prefix = view
    ((context,),) = rrd.column(f"{prefix}/world/cameras/left/gt_mask", "AnnotationContext:context")
    labels = {c["class_id"]: c["class_description"]["info"]["label"] for c in context}
    bodies = np.unique(EpisodeReader(episode.path).last(topics.camera_gt_mask("left")).labels)
    assert labels == {0: "background", **{int(b) + 1: f"body {int(b)}" for b in bodies if b >= 0}}


def test_grasp_candidates_pose_and_query_points(view, episode):
    rrd, prefix = view
    grasp = f"{prefix}/world/grasp"
    (strips,) = rrd.column(f"{grasp}/candidates", "LineStrips3D:strips")
    assert len(strips) == episode.candidates > 1
    (colors,) = rrd.column(f"{grasp}/candidates", "LineStrips3D:colors")
    assert len(set(colors)) > 1  # coloured by energy, not one colour for all
    assert rrd.rows[f"{grasp}/pose"] == 1
    assert "Points3D:positions" in rrd.columns[f"{grasp}/pose/query_frame/points"]
    assert "LineStrips3D:strips" in rrd.columns[f"{grasp}/ground_truth"]
    assert "Points3D:positions" in rrd.columns[f"{prefix}/world/perception/cloud"]


def test_energy_colors_run_from_green_to_red():
    colors = energy_colors(np.array([0.2, np.nan, 0.9, 0.55]))
    assert colors[0, 1] > colors[0, 0] and colors[2, 0] > colors[2, 1]  # best green, worst red
    np.testing.assert_array_equal(colors[1], colors[2])  # a NaN energy counts as the worst


# -- plots and text -------------------------------------------------------------------------


def test_energy_per_candidate_on_the_step_timeline(view, episode):
    rrd, prefix = view
    for k, finite in enumerate(episode.finite_energies):
        entity = f"{prefix}/plots/grasp_energy/{k:02d}"
        assert rrd.rows[entity] == finite
        assert "step" in rrd.columns[entity] and "sim_time" not in rrd.columns[entity]


def test_joint_plots_commanded_measured_planned(view, episode):
    rrd, prefix = view
    plan = EpisodeReader(episode.path).last(topics.KINEMATICS_PLAN)
    for j in range(1, 8):
        for kind in ("commanded", "measured"):
            assert rrd.rows[f"{prefix}/plots/joints/panda_joint{j}/{kind}"] == episode.joint_samples
        assert rrd.rows[f"{prefix}/plots/joints/panda_joint{j}/planned"] == len(plan.times)
    assert rrd.rows[f"{prefix}/plots/joints/panda_finger_joint1/measured"] == episode.joint_samples


def test_event_values_and_tensors_are_plotted(failure_views, failure_run):
    rrd, prefix = failure_views["pit_out_of_reach"]
    events = EpisodeReader(failure_run.paths["pit_out_of_reach"]).values(topics.EVENTS)
    for kind, name in (("ik_not_converged", "position_error_mm"), ("singularity", "manipulability")):
        with_value = [e for e in events if e.kind == kind and name in dict(e.values)]
        assert with_value and rrd.rows[f"{prefix}/plots/events/{kind}/{name}"] == len(with_value)
    assert rrd.rows[f"{prefix}/plots/perception/quality/0"] == 1


def test_tensor_series_follows_the_plan_time_grid():
    plan_times = np.linspace(1.0, 2.0, 5)
    times, values = tensor_series(t.Tensor("manipulability", np.arange(5.0)), 0.5, plan_times)
    np.testing.assert_array_equal(times, plan_times)
    assert values.shape == (5, 1)
    times, values = tensor_series(t.Tensor("quality", np.array([0.9, 0.8])), 0.5, plan_times)
    np.testing.assert_array_equal(times, [0.5])
    assert values.shape == (1, 2)


def test_text_log_and_outcome_document(view, episode):
    rrd, prefix = view
    assert rrd.rows[f"{prefix}/log/planner"] == episode.transitions
    assert rrd.rows[f"{prefix}/log/stages"] == episode.stages == 4  # perception, grasping, kinematics, execution
    text = document(rrd, prefix)
    row = episode_row(episode.path)
    assert f"**Verdict: {row['failure_mode']}**: {row['evidence']}" in text and "| grasping | ok |" in text


def test_only_episode_timelines(view):
    rrd, _ = view
    everything = set().union(*rrd.columns.values())
    assert not everything & {"log_time", "log_tick"}


# -- the verdict: one real failure per mode ------------------------------------------------------


def test_every_failure_mode_has_a_real_recorded_failure():
    assert set(ONE_PER_MODE) == set(f.MODES)
    assert set(EVIDENCE) == set(f.MODES)


@pytest.mark.slow
@pytest.mark.parametrize("mode", f.MODES)
def test_the_recording_holds_the_reports_verdict_its_moment_and_its_evidence(mode, failure_run, failure_views):
    name = ONE_PER_MODE[mode]
    path = failure_run.paths[name]
    row = episode_row(path)  # what the table and the report say
    assert row["failure_mode"] == mode and re.search(RECIPES[name].evidence, row["evidence"]), row["evidence"]
    rrd, prefix = failure_views[name]
    # the verdict, in the outcome document and the view's title
    text = document(rrd, prefix)
    assert f"**Verdict: {mode}**: {row['evidence']}" in text
    for secondary in filter(None, row["secondary"].split(",")):
        assert f"- also: {secondary}: " in text
    # the marked points on the timeline, at the classifier's moments
    marks = rrd.timed(f"{prefix}/failure", "TextLog:text")
    moments = {codec.to_ns(x) for x in (row["cause_time_s"], row["failure_time_s"]) if np.isfinite(x)}
    assert {ts for ts, _ in marks} == moments
    assert any(v[0].startswith(f"CAUSE {mode}: {row['evidence']}") for _, v in marks)
    # what went wrong: the marks, and every warning and error of the log
    explained = [v[0] for _, v in rrd.timed(f"{prefix}/log/verdict", "TextLog:text")]
    warned = [e for e in EpisodeReader(path).values(topics.EVENTS) if e.severity in ("warning", "error")]
    assert all(any(e.message in line for line in explained) for e in warned)
    # the evidence drawn, and the verdict labelled in the scene from its moment on
    for entity in (LABEL, *EVIDENCE[mode]):
        assert rrd.rows[f"{prefix}/{entity}"] >= 1, entity
    ((label,),) = [v for _, v in rrd.timed(f"{prefix}/{LABEL}", "Points3D:labels")]
    moment = row["cause_time_s"] if np.isfinite(row["cause_time_s"]) else row["failure_time_s"]
    assert label == f"FAILURE: {mode} at {moment:.2f} s"


EVIDENCE_LABELS = {  # recipe -> (entity, a phrase its label must hold, or a pattern it must match)
    "out_of_time": ("world/verdict/unfinished_plan", "the episode ended at 8.0 s"),
    "grasp_above_handle": ("world/objects/object/verdict/grasp_offset", "chosen grasp (red) 80 mm, 0 deg from the handle grasp"),
    "pit_out_of_reach": ("world/verdict/ik/offset", "IK: the hand (orange) "),
    "ik_cannot_step": ("world/verdict/ik/offset", "IK: the hand (orange) "),
    # touched, or pushed past the displacement threshold, by machine (`failure_episodes.RECIPES`)
    "grasp_too_low": ("world/verdict/displacement", re.compile(r"(robot touched the container|container moved \d+ mm) during grasp")),
    "held_on_its_side": ("world/verdict/ball_paths", "ball 0: "),
    "pour_30_degrees": ("world/verdict/ball_paths", "ball 0: stayed in the container"),
}


@pytest.mark.slow
@pytest.mark.parametrize("name", EVIDENCE_LABELS)
def test_the_evidence_says_what_it_shows(name, failure_views):
    rrd, prefix = failure_views[name]
    entity, phrase = EVIDENCE_LABELS[name]
    column = next(c for c in rrd.columns[f"{prefix}/{entity}"] if c.endswith(":labels"))
    labels = [label for _, v in rrd.timed(f"{prefix}/{entity}", column) for label in v]
    assert any(phrase.search(label) if isinstance(phrase, re.Pattern) else phrase in label for label in labels), labels


@pytest.mark.slow
def test_the_grasp_evidence_is_the_chosen_and_the_nearest_handle_grasp(failure_run, failure_views):
    rrd, prefix = failure_views["grasp_above_handle"]
    log = EpisodeReader(failure_run.paths["grasp_above_handle"])
    ((origin,),) = [v for _, v in rrd.timed(f"{prefix}/world/objects/object/verdict/grasp_offset", "Arrows3D:origins")]
    ((vector,),) = [v for _, v in rrd.timed(f"{prefix}/world/objects/object/verdict/grasp_offset", "Arrows3D:vectors")]
    # in the container's frame: 80 mm straight down from the chosen grasp to the handle's
    assert np.linalg.norm(vector) == pytest.approx(0.08, abs=1e-4)
    rest = log.values(topics.OBJECTS)[0].poses[0].matrix()
    chosen = log.last(topics.GRASP_POSE).position
    np.testing.assert_allclose(rest[:3, :3] @ origin + rest[:3, 3], chosen, atol=1e-4)


@pytest.mark.slow
def test_one_failure_alone_gets_its_moment_selected_on_the_time_panel(failure_run, failure_views, tmp_path, mesh_cache):
    path = failure_run.paths["weak_grip_fast_carry"]
    build_view([path], tmp_path / "one.rrd", cache_dir=mesh_cache)
    (panel,) = [r for r in blueprint_rows(tmp_path / "one.rrd") if r.get("TimePanelBlueprint:time_selection")]
    window = panel["TimePanelBlueprint:time_selection"][0]
    moment = codec.to_ns(episode_row(path)["cause_time_s"])
    assert window["min"] < moment < window["max"]


# -- stale state --------------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("name", ["weak_grip_fast_carry", "poured", "grasp_too_low"])
def test_scrubbed_to_the_end_nothing_stale_is_shown(name, failure_run, failure_views):
    """At the episode's last instant the scene shows the contacts of the last look (none, when
    nothing touched then), only the events of the last `EVENT_HOLD_S`, and the detections of the
    capture whose image it shows."""
    rrd, prefix = failure_views[name]
    log = EpisodeReader(failure_run.paths[name])
    end = codec.to_ns(log.last(topics.OUTCOME).stamp)
    last_look = codec.to_ns(log.values(topics.OBJECTS)[-1].stamp)
    contacts = {codec.to_ns(c.stamp): c for c in log.values(topics.CONTACTS)}
    shown = rrd.latest(f"{prefix}/world/contacts", "Points3D:positions", end)
    assert len(shown) == (len(contacts[last_look].body_a) if last_look in contacts else 0)
    if name == "weak_grip_fast_carry":  # the container fell out of the hand: the last contact was long before the end
        assert max(contacts) < last_look and shown == []
    holding = [e for e in log.values(topics.EVENTS) if codec.to_ns(e.stamp) <= end < codec.to_ns(e.stamp + EVENT_HOLD_S)]
    events = rrd.latest(f"{prefix}/world/events", "Points3D:labels", end)
    assert events is not None and len(events) == len(holding)
    for cam in CAMERAS:
        detections = rrd.timed(f"{prefix}/world/cameras/{cam}/detections", "Boxes2D:array")
        images = rrd.timed(f"{prefix}/world/cameras/{cam}/rgb", "Image:buffer")
        assert not detections or max(ts for ts, _ in detections) == max(ts for ts, _ in images)


@pytest.mark.slow
def test_an_event_shows_while_it_holds(failure_run, failure_views):
    rrd, prefix = failure_views["weak_grip_fast_carry"]
    lost = next(e for e in EpisodeReader(failure_run.paths["weak_grip_fast_carry"]).values(topics.EVENTS) if e.kind == "grasp_lost")
    entity = f"{prefix}/world/events"
    assert any(label.startswith("grasp_lost: ") for label in rrd.latest(entity, "Points3D:labels", codec.to_ns(lost.stamp)))
    after = rrd.latest(entity, "Points3D:labels", codec.to_ns(lost.stamp + EVENT_HOLD_S + 0.01))
    assert not any(label.startswith("grasp_lost: ") for label in after)


# -- failures, comparisons, runs -----------------------------------------------------------------


@pytest.mark.slow
def test_failed_episode_without_grasp_or_motion(failure_views):
    rrd, prefix = failure_views["too_few_points"]
    grasp = [e for e in rrd.columns if e.startswith(f"{prefix}/world/grasp") or "grasp_energy" in e]
    assert grasp == [f"{prefix}/world/grasp/ground_truth"]  # the true handle grasps: logged before perception ran
    assert rrd.rows[f"{prefix}/world/robot/panda_hand"] == 1  # the initial joint state
    assert "Image:buffer" in rrd.columns[f"{prefix}/world/cameras/left/rgb"]
    assert rrd.column(f"{prefix}/log/stages", "TextLog:level") == [["ERROR"]]
    text = document(rrd, prefix)
    assert "**Verdict: perception**: perception failed: too few points" in text and "- `/grasp/pose`" in text


def test_truncated_log_is_viewed_and_says_so(tmp_path, episode, mesh_cache):
    cut = tmp_path / "cut.mcap"
    data = episode.path.read_bytes()
    cut.write_bytes(data[: len(data) * 2 // 3])  # a writer killed mid-episode leaves no footer
    build_view([cut], tmp_path / "cut.rrd", cache_dir=mesh_cache)
    rrd = read_rrd(tmp_path / "cut.rrd")
    text = document(rrd, f"/{episode.episode_id}")
    assert "TRUNCATED" in text and f"**Verdict: {f.TIMEOUT_OR_CRASH}**: no outcome logged" in text
    assert "Image:buffer" in rrd.columns[f"/{episode.episode_id}/world/cameras/front/rgb"]


def test_episode_and_its_rerun_side_by_side(tmp_path, episode, mesh_cache):
    rerun = tmp_path / "rerun.mcap"
    shutil.copy(episode.path, rerun)  # same episode id: the labels must still differ
    result = build_view([episode.path, rerun], tmp_path / "pair.rrd", cache_dir=mesh_cache)
    prefixes = [e.prefix for e in result.episodes]
    assert prefixes == [f"/{episode.episode_id}_episode", f"/{episode.episode_id}_rerun"]
    rrd = read_rrd(tmp_path / "pair.rrd")
    for prefix in prefixes:
        assert rrd.rows[f"{prefix}/world/robot/panda_hand"] == episode.joint_samples
    views = blueprint_views(tmp_path / "pair.rrd")
    assert sorted(v["origin"] for v in views if v["class"] == "3D") == sorted(f"{p}/world" for p in prefixes)
    for v in views:  # every view belongs to one episode and says which, with its verdict
        ep = next(e for e in result.episodes if (v["origin"] + "/").startswith(e.prefix + "/"))
        assert v["name"].startswith(f"{ep.label}: {ep.verdict}: ")


def run_cli(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([BALLPIT, *args], capture_output=True, text=True, timeout=timeout)


@pytest.mark.slow
def test_a_runs_failures_in_one_recording_a_tab_each_titled_with_the_verdict(failure_run, tmp_path):
    out = tmp_path / "failed.rrd"
    proc = run_cli("replay", "view", str(failure_run.root), "--failed", "--save", str(out))
    assert proc.returncode == 0, proc.stderr
    failed = [name for name, recipe in RECIPES.items() if recipe.mode]
    assert f"viewing {len(failed)} episode(s): failed of {failure_run.root}" in proc.stdout
    tabs = blueprint_containers(out)
    for name in failed:
        row = episode_row(failure_run.paths[name])
        assert f"fail-{name}: {row['failure_mode']} at {row['cause_time_s']:.2f} s" in tabs
    assert not any(title.startswith("fail-poured") for title in tabs)
    rrd = read_rrd(out)
    assert {e.split("/")[1] for e in rrd.columns if e.endswith("/outcome")} == {f"fail-{name}" for name in failed}


@pytest.mark.slow
def test_choosing_by_mode_class_and_id(failure_run, tmp_path):
    out = tmp_path / "mode.rrd"
    proc = run_cli("replay", "view", str(failure_run.root), "--mode", f.TIMEOUT_OR_CRASH, "--save", str(out))
    assert proc.returncode == 0, proc.stderr
    timeouts = {f"fail-{n}" for n, r in RECIPES.items() if r.mode == f.TIMEOUT_OR_CRASH}
    assert {e.split("/")[1] for e in read_rrd(out).columns if e.endswith("/outcome")} == timeouts
    out = tmp_path / "ids.rrd"
    proc = run_cli("replay", "view", str(failure_run.root), "--episodes", "fail-poured,fail-no_balls", "--save", str(out))
    assert proc.returncode == 0, proc.stderr
    assert {e.split("/")[1] for e in read_rrd(out).columns if e.endswith("/outcome")} == {"fail-poured", "fail-no_balls"}
    for args, message in (
        (["--class", "basket", "--failed"], "--class basket: the run has no such class (it has mug)"),
        (["--mode", "nosuch"], "--mode nosuch: not a failure mode"),
        (["--episodes", "fail-poured,nosuch"], "no episode nosuch in this run"),
        (["--failed", "--max-episodes", "3"], (f"{len([r for r in RECIPES.values() if r.mode])} episodes of {failure_run.root} "
                                                "selected (failed): one recording shows at most 3 (--max-episodes)")),
        ([], "say which episodes: --failed, --all, --episodes"),
    ):
        proc = run_cli("replay", "view", str(failure_run.root), *args, "--save", str(tmp_path / "x.rrd"))
        assert proc.returncode == 2 and message in proc.stderr and "Traceback" not in proc.stderr, (args, proc.stderr)
        assert not (tmp_path / "x.rrd").exists()


def test_unique_labels(tmp_path, episode):
    other = tmp_path / "other.mcap"
    shutil.copy(episode.path, other)
    logs = [EpisodeReader(episode.path), EpisodeReader(other), EpisodeReader(other)]
    assert unique_labels(logs) == [f"{episode.episode_id}_episode", f"{episode.episode_id}_other_1", f"{episode.episode_id}_other_2"]


# -- serving -------------------------------------------------------------------------------------


def _refused(port: int) -> bool:
    try:
        urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=2)
    except OSError:  # URLError and refused connections: the server is gone, not just its wrapper
        return True
    return False


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return Path(f"/proc/{pid}").exists() and "zombie" not in Path(f"/proc/{pid}/status").read_text().lower()


def test_two_web_viewers_at_once_on_free_ports(tmp_path, episode, mesh_cache):
    first = build_view([episode.path], None, mode="serve", cache_dir=mesh_cache).viewer
    with first:
        with build_view([episode.path], None, mode="serve", cache_dir=mesh_cache).viewer as second:
            assert {first.web_port, first.grpc_port}.isdisjoint({second.web_port, second.grpc_port})
            for viewer in (first, second):
                assert viewer.url.startswith(f"http://127.0.0.1:{viewer.web_port}/?url=")
                with urllib.request.urlopen(f"http://127.0.0.1:{viewer.web_port}/", timeout=10) as reply:
                    assert reply.status == 200 and b"<html" in reply.read().lower()
            assert second.rrd.exists()
        assert _refused(second.web_port) and not second.rrd.exists()  # the temporary .rrd went with the viewer
    assert _refused(first.web_port) and not _alive(first.process.pid)


def test_an_exception_while_serving_stops_the_server(tmp_path, episode, mesh_cache):
    rrd = tmp_path / "ep.rrd"
    build_view([episode.path], rrd, cache_dir=mesh_cache)
    with pytest.raises(RuntimeError, match="boom"), serve_web(rrd) as viewer:
        assert not _refused(viewer.web_port)
        raise RuntimeError("boom")
    assert _refused(viewer.web_port) and _refused(viewer.grpc_port) and not _alive(viewer.process.pid)
    assert rrd.exists()  # the user's recording is theirs: only a temporary one is removed


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP])
def test_the_command_stopped_by_a_signal_leaves_nothing_behind(sig, tmp_path, episode):
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    proc = subprocess.Popen([BALLPIT, "replay", "view", str(episode.path), "--serve-web"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env={**os.environ, "TMPDIR": str(tmp)})
    try:
        deadline = time.monotonic() + 120
        line = ""
        while "web viewer at" not in line and time.monotonic() < deadline:
            line = proc.stdout.readline()
            assert line or proc.poll() is None, proc.stderr.read()
        web_port = int(re.search(r"127\.0\.0\.1:(\d+)/", line).group(1))
        grpc_port = int(re.search(r"127\.0\.0\.1%3A(\d+)%2Fproxy", line).group(1))
        assert not _refused(web_port)
        server = _children(proc.pid)
        assert server, "the web viewer runs as a child process"
        proc.send_signal(sig)
        assert proc.wait(timeout=30) == 128 + sig
    finally:
        if proc.poll() is None:
            proc.kill()
    assert _refused(web_port) and _refused(grpc_port)
    assert not [pid for pid in server if _alive(pid)]
    assert not list(tmp.glob("ballpit-view-*"))  # the temporary recording's directory is gone


def _children(pid: int) -> list[int]:
    out = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        children = (task / "children").read_text().split()
        out += [int(c) for c in children]
    return out


def test_the_chosen_candidate_is_the_one_at_the_logged_pose_not_the_lowest_energy():
    from types import SimpleNamespace

    from ballpit.replay.view.plots import _chosen_candidate

    positions = np.array([[0.5, 0.0, 0.1], [0.6, 0.0, 0.1], [0.7, 0.0, 0.1]])
    candidates = t.PoseSet("grasp_candidates", positions, np.tile([0, 0, 0, 1.0], (3, 1)),
                           {"energy": np.array([0.01, 0.02, 0.03]), "feasible": np.array([0.0, 1.0, 1.0])})
    by_topic = {topics.GRASP_CANDIDATES: [SimpleNamespace(value=candidates)],
                topics.GRASP_POSE: [SimpleNamespace(value=t.Pose(positions[1], [0, 0, 0, 1.0]))]}
    last = candidates.values["energy"]
    assert _chosen_candidate(by_topic, last) == 1  # the lowest energy was infeasible
    assert _chosen_candidate({}, last) == 0  # an old log without the pose: the lowest energy
    # Since candidates are marked, the mark decides (a kept pose need not be the nearest).
    marked = t.PoseSet("grasp_candidates", positions, candidates.quaternions,
                       {**candidates.values, "chosen": np.array([0.0, 0.0, 1.0])})
    assert _chosen_candidate({**by_topic, topics.GRASP_CANDIDATES: [SimpleNamespace(value=marked)]}, last) == 2
