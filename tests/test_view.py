"""The Rerun view: built from synthetic episodes, read back with `rerun.chunk.RrdReader`.

Row counts are checked against what the fixture wrote (`view_fixtures.ViewEpisode`), so a view
that drops, duplicates or misplaces samples fails here. The serve test starts Rerun's web viewer
on 127.0.0.1 at free ports and checks that it answers over HTTP.
"""

from __future__ import annotations

import shutil
import urllib.request
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pybullet as p
import pytest
from rerun.chunk import RrdReader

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
from ballpit.replay.view.scene import mask_class_ids
from ballpit.replay.view.server import free_port

from view_fixtures import CAMERAS, ViewEpisode, write_view_episode

LINKS_WITH_MESHES = [f"panda_link{i}" for i in range(8)] + ["panda_hand", "panda_leftfinger", "panda_rightfinger"]
TIMELINES = ("sim_time", "step")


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


def blueprint_views(path: Path) -> list[dict]:
    """The blueprint's views: class, name and origin of each."""
    reader = RrdReader(path)
    (store,) = reader.blueprints()
    views = []
    for chunk in reader.stream(store=store).to_chunks():
        rows = chunk.to_record_batch().to_pylist()
        views += [r for r in rows if "ViewBlueprint:space_origin" in r]
    return [{"class": r["ViewBlueprint:class_identifier"][0], "name": r["ViewBlueprint:display_name"][0],
             "origin": r["ViewBlueprint:space_origin"][0]} for r in views]


@pytest.fixture(scope="session")
def mesh_cache(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("mesh-cache")


@pytest.fixture(scope="module")
def episode(tmp_path_factory) -> ViewEpisode:
    return write_view_episode(tmp_path_factory.mktemp("ep") / "episode.mcap", np.random.default_rng(3))


@pytest.fixture(scope="module")
def view(episode, mesh_cache, tmp_path_factory) -> tuple[Rrd, str]:
    out = tmp_path_factory.mktemp("view") / "episode.rrd"
    result = build_view([episode.path], out, cache_dir=mesh_cache)
    assert result.rrd == out and [e.label for e in result.episodes] == [episode.episode_id]
    return read_rrd(out), f"/{episode.episode_id}"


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
    for child in ["object"] + [f"ball/{b}" for b in range(episode.balls)]:
        assert rrd.rows[f"{objects}/{child}"] == episode.object_messages, child
    assert "Asset3D:blob" in rrd.static[f"{objects}/object/mesh"]
    assert "Ellipsoids3D:half_sizes" in rrd.static[f"{objects}/ball/0/sphere"]
    assert {"Boxes3D:half_sizes", "Transform3D:translation"} <= rrd.static[f"{prefix}/world/ball_pit"]


def test_contacts_at_every_logged_instant(view, episode):
    rrd, prefix = view
    assert rrd.rows[f"{prefix}/world/contacts"] == rrd.rows[f"{prefix}/plots/contacts/max_normal_force"] == episode.object_messages
    counts = [len(row) for row in rrd.column(f"{prefix}/world/contacts", "Points3D:positions")]
    assert counts == [k % 3 for k in range(episode.object_messages)]


def test_cameras_images_masks_and_detections(view):
    rrd, prefix = view
    for cam in CAMERAS:
        entity = f"{prefix}/world/cameras/{cam}"
        assert {"Pinhole:image_from_camera", "Transform3D:translation"} <= rrd.columns[entity]
        assert "Image:buffer" in rrd.columns[f"{entity}/rgb"]
        assert "DepthImage:buffer" in rrd.columns[f"{entity}/depth"]
        for mask in ("mask", "gt_mask"):
            assert "SegmentationImage:buffer" in rrd.columns[f"{entity}/{mask}"]
            assert "AnnotationContext:context" in rrd.static[f"{entity}/{mask}"]
        (labels,) = rrd.column(f"{entity}/detections", "Boxes2D:labels")
        assert labels == ["mug 0.87", "mug 0.31"]


def test_mask_class_ids_keep_body_zero_apart_from_background(view):
    ids, offset = mask_class_ids(np.array([[-1, 0, 3]], dtype=np.int32))
    np.testing.assert_array_equal(ids, [[0, 1, 4]])
    assert offset == 1
    ids, offset = mask_class_ids(np.array([[0, 1, 2]], dtype=np.int32))
    np.testing.assert_array_equal(ids, [[0, 1, 2]])
    assert offset == 0
    rrd, prefix = view
    ((context,),) = rrd.column(f"{prefix}/world/cameras/left/gt_mask", "AnnotationContext:context")
    labels = {c["class_id"]: c["class_description"]["info"]["label"] for c in context}
    assert labels == {0: "background", 1: "body 0", 4: "body 3"}


def test_grasp_candidates_pose_and_query_points(view, episode):
    rrd, prefix = view
    grasp = f"{prefix}/world/grasp"
    (strips,) = rrd.column(f"{grasp}/candidates", "LineStrips3D:strips")
    assert len(strips) == episode.candidates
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
    for j in range(1, 8):
        for kind in ("commanded", "measured", "planned"):
            assert rrd.rows[f"{prefix}/plots/joints/panda_joint{j}/{kind}"] == episode.joint_samples
    assert rrd.rows[f"{prefix}/plots/joints/panda_finger_joint1/measured"] == episode.joint_samples
    assert f"{prefix}/plots/joints/panda_finger_joint1/commanded" not in rrd.columns


def test_event_values_and_tensors_are_plotted(view):
    rrd, prefix = view
    for path in ("ik_not_converged/position_error_mm", "ik_not_converged/rotation_error_deg", "singularity/manipulability"):
        assert rrd.rows[f"{prefix}/plots/events/{path}"] == 1
    assert rrd.rows[f"{prefix}/plots/perception/quality/0"] == rrd.rows[f"{prefix}/plots/perception/quality/1"] == 1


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
    assert rrd.rows[f"{prefix}/log/events"] == episode.events
    assert rrd.rows[f"{prefix}/log/stages"] == episode.stages
    assert rrd.column(f"{prefix}/log/events", "TextLog:level") == [["ERROR"], ["WARN"]]
    (document,) = rrd.column(f"{prefix}/outcome", "TextDocument:text")
    assert "failure mode: kinematics" in document[0] and "| grasping | ok |" in document[0]


def test_only_episode_timelines(view):
    rrd, _ = view
    everything = set().union(*rrd.columns.values())
    assert not everything & {"log_time", "log_tick"}


# -- failures, comparisons, serving ----------------------------------------------------------


def test_failed_episode_without_grasp_or_motion(tmp_path, mesh_cache):
    failed = write_view_episode(tmp_path / "failed.mcap", np.random.default_rng(4), failed_stage="grasping")
    build_view([failed.path], tmp_path / "failed.rrd", cache_dir=mesh_cache)
    rrd = read_rrd(tmp_path / "failed.rrd")
    prefix = f"/{failed.episode_id}"
    assert not [e for e in rrd.columns if e.startswith(f"{prefix}/world/grasp") or "grasp_energy" in e]
    assert rrd.rows[f"{prefix}/world/robot/panda_hand"] == 1  # the configured home pose
    assert "Image:buffer" in rrd.columns[f"{prefix}/world/cameras/left/rgb"]
    assert rrd.column(f"{prefix}/log/stages", "TextLog:level") == [["INFO"], ["ERROR"]]
    (document,) = rrd.column(f"{prefix}/outcome", "TextDocument:text")
    assert "failure mode: grasping" in document[0] and "- `/grasp/pose`" in document[0]


def test_truncated_log_is_viewed_and_says_so(tmp_path, episode, mesh_cache):
    cut = tmp_path / "cut.mcap"
    data = episode.path.read_bytes()
    cut.write_bytes(data[: len(data) * 2 // 3])  # a writer killed mid-episode leaves no footer
    build_view([cut], tmp_path / "cut.rrd", cache_dir=mesh_cache)
    rrd = read_rrd(tmp_path / "cut.rrd")
    (document,) = rrd.column(f"/{episode.episode_id}/outcome", "TextDocument:text")
    assert "TRUNCATED" in document[0]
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
    for v in views:  # every view belongs to one episode and says which
        label = next(e.label for e in result.episodes if v["origin"].startswith(e.prefix + "/"))
        assert v["name"].startswith(f"{label}: ")


def test_failed_episodes_of_a_run_in_one_recording(tmp_path, mesh_cache):
    paths = [write_view_episode(tmp_path / f"f{i}.mcap", np.random.default_rng(i), episode_id=f"ep-{i:04d}", failed_stage="grasping").path
             for i in range(3)]
    result = build_view(paths, tmp_path / "failures.rrd", cache_dir=mesh_cache)
    rrd = read_rrd(tmp_path / "failures.rrd")
    for i in range(3):
        assert "TextDocument:text" in rrd.columns[f"/ep-{i:04d}/outcome"]
    assert len([v for v in blueprint_views(tmp_path / "failures.rrd") if v["class"] == "3D"]) == len(result.episodes) == 3


def test_unique_labels(tmp_path, episode):
    other = tmp_path / "other.mcap"
    shutil.copy(episode.path, other)
    logs = [EpisodeReader(episode.path), EpisodeReader(other), EpisodeReader(other)]
    assert unique_labels(logs) == [f"{episode.episode_id}_episode", f"{episode.episode_id}_other_1", f"{episode.episode_id}_other_2"]


def test_serve_web_viewer_answers_on_localhost(tmp_path, episode, mesh_cache):
    web_port, grpc_port = free_port(), free_port()
    result = build_view([episode.path], None, mode="serve", web_port=web_port, grpc_port=grpc_port, cache_dir=mesh_cache)
    viewer = result.viewer
    try:
        assert viewer.url.startswith(f"http://127.0.0.1:{web_port}/")
        with urllib.request.urlopen(f"http://127.0.0.1:{web_port}/", timeout=10) as reply:
            assert reply.status == 200 and b"<html" in reply.read().lower()
        assert result.rrd.exists()
    finally:
        viewer.close()
    with pytest.raises(OSError):  # URLError and refused connections: the server is gone, not just its wrapper
        urllib.request.urlopen(f"http://127.0.0.1:{web_port}/", timeout=2)
    assert not result.rrd.exists()  # the temporary .rrd went with the viewer


def test_the_chosen_candidate_is_the_one_at_the_logged_pose_not_the_lowest_energy():
    from types import SimpleNamespace

    from ballpit.log import topics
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
