"""The episode runner and runs: real worlds, real stages, real logs (short episodes).

The grasp model here is a small randomly initialised L-NDF: these tests check the plumbing
(every stage recorded, outputs on their topics, resumption), not grasp accuracy.
"""

from __future__ import annotations

import shutil
import struct

import numpy as np
import pytest

from ballpit.analysis.table import episode_table
from ballpit.config import Config
from ballpit.log import events as ev
from ballpit.log import topics
from ballpit.log import types as t
from ballpit.log.reader import EpisodeReader
from ballpit.pipeline.kinematics.pour_point import opening_height, pour_point
from ballpit.record.executors import SerialExecutor, record_episode
from ballpit.record.run import eval_specs, finished, record_run
from ballpit.record.runner import run_episode
from ballpit.stages.table import PIPELINE

from conftest import tiny_resources

SHORT = ["episode.duration_s=8", "grasping.iterations=20", "grasping.num_query_points=100"]


@pytest.fixture(scope="module")
def config() -> Config:
    return Config().override(SHORT)


@pytest.fixture(scope="module")
def resources():
    return tiny_resources(0, SHORT)


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory, config, resources):
    out = tmp_path_factory.mktemp("run") / "eval"
    record_run(out, config, eval_specs("mug", 2, seed=3), progress=False, resources=resources)
    return out


def test_every_stage_is_recorded(run_dir, config):
    log = EpisodeReader(next((run_dir / "episodes").glob("*.mcap")))
    names = set(log.topic_names())
    for stage in PIPELINE:
        record = log.last(topics.stage(stage))
        assert len(record.inputs_digest) == 64 and record.wall_time_s > 0
    assert log.last(topics.stage("perception")).status == "ok"
    assert log.last(topics.stage("grasping")).status == "ok"
    # The kinematics record is "failed" exactly when its plan had an error event.
    planned_errors = [e for e in log.values(topics.EVENTS) if e.kind in ev.PLANNED and e.severity == "error"]
    assert log.last(topics.stage("kinematics")).status == ("failed" if planned_errors else "ok")
    for topic in (topics.PERCEPTION_CLOUD, topics.PERCEPTION_SAMPLE, topics.GRASP_CANDIDATES, topics.GRASP_ENERGIES,
                  topics.GRASP_POSE, topics.KINEMATICS_PLAN, topics.JOINT_STATE, topics.JOINT_COMMAND,
                  topics.PLANNER_STATE, topics.OBJECTS, topics.FINAL_STATE, topics.OUTCOME, topics.GRASP_GROUND_TRUTH):
        assert topic in names, topic
    assert log.last(topics.OUTCOME).stamp == pytest.approx(config.episode.duration_s)
    assert set(log.metadata["models"]) >= {"lndf_weights_sha256", "demos_sha256"}
    assert "object/mesh.obj" in log.attachments and b"<robot" in log.attachments["robot/panda.urdf"]
    samples = sum(len(b.times) for b in log.values(topics.JOINT_STATE))
    steps = (config.episode.duration_s - log.last(topics.stage("kinematics")).stamp) * config.world.time_step_hz
    assert samples == pytest.approx(steps / config.episode.joint_log_decimation, abs=1)


def test_run_index_and_table(run_dir):
    import pandas as pd

    index = pd.read_parquet(run_dir / "index.parquet")
    assert len(index) == 2 and set(index["object_class"]) == {"mug"}
    table = episode_table(run_dir)
    assert list(table["episode_id"]) == list(index["episode_id"])
    assert table["mask_iou"].between(0, 1).all()


def test_same_spec_same_outcome(tmp_path, config, resources, run_dir):
    spec = eval_specs("mug", 1, seed=3)[0]
    summary = run_episode(spec, config, resources, tmp_path / "again.mcap")
    recorded = EpisodeReader(run_dir / "episodes" / f"{spec.episode_id}.mcap")
    again = EpisodeReader(tmp_path / "again.mcap")
    assert summary.outcome.balls_in_pit == recorded.last(topics.OUTCOME).balls_in_pit
    a = np.concatenate([b.positions for b in recorded.values(topics.JOINT_STATE)])
    b = np.concatenate([b.positions for b in again.values(topics.JOINT_STATE)])
    assert np.array_equal(a, b)
    assert recorded.last(topics.GRASP_POSE) == again.last(topics.GRASP_POSE)


def test_commands_made_ready_a_second_at_a_time_run_the_same_episode(tmp_path, config, resources, run_dir, monkeypatch):
    """The execution loop makes its commands ready in chunks of steps: chunks of one second
    (eight boundaries in an 8 s episode) log the same joints as the default's single chunk."""
    from ballpit.record import runner

    monkeypatch.setattr(runner, "_COMMAND_CHUNK_S", 1)
    spec = eval_specs("mug", 1, seed=3)[0]
    run_episode(spec, config, resources, tmp_path / "chunked.mcap")
    recorded = EpisodeReader(run_dir / "episodes" / f"{spec.episode_id}.mcap")
    chunked = EpisodeReader(tmp_path / "chunked.mcap")
    for topic in (topics.JOINT_COMMAND, topics.JOINT_STATE):
        a = np.concatenate([b.positions for b in recorded.values(topic)])
        b = np.concatenate([b.positions for b in chunked.values(topic)])
        assert len(a) > 2 * 240 and a.tobytes() == b.tobytes(), topic


def test_resume_skips_finished_and_redoes_the_cut_one(tmp_path, config, resources, run_dir):
    out = tmp_path / "eval"
    shutil.copytree(run_dir, out)
    paths = sorted((out / "episodes").glob("*.mcap"))
    cut = paths[1]
    data = cut.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    untouched = paths[0].stat().st_mtime_ns
    calls = []

    class Counting(SerialExecutor):
        def run(self, cfg, jobs, task=record_episode):
            calls.extend(spec.episode_id for spec, _ in jobs)
            yield from super().run(cfg, jobs, task)

    index = record_run(out, config, eval_specs("mug", 2, seed=3), progress=False, executor=Counting(resources))
    assert calls == [cut.stem]
    assert paths[0].stat().st_mtime_ns == untouched
    assert finished(cut) and len(index) == 2
    kept = list((out / "episodes").glob("*.broken-0.mcap"))
    assert len(kept) == 1 and EpisodeReader(kept[0]).complete  # what the cut log had is kept


def test_resume_keeps_a_damaged_logs_bytes_beside_what_it_recovered(tmp_path, config, resources, run_dir):
    """A finished log with a damaged chunk is recorded again; its recovery drops that chunk, so
    the original bytes are kept too (`.broken-0.raw`), not deleted."""
    from ballpit.log import integrity

    out = tmp_path / "eval"
    shutil.copytree(run_dir, out)
    path = sorted((out / "episodes").glob("*.mcap"))[0]
    chunk = max((u for u in integrity.scan(path).units if u.kind == "chunk"), key=lambda u: u.end - u.start)
    original = path.read_bytes()
    data = bytearray(original)
    middle = (chunk.start + chunk.end) // 2
    data[middle:middle + 64] = np.random.default_rng(0).bytes(64)
    path.write_bytes(bytes(data))
    assert not finished(path)
    record_run(out, config, eval_specs("mug", 2, seed=3), progress=False, resources=resources)
    assert finished(path)
    raw = path.with_name(f"{path.stem}.broken-0.raw")
    assert raw.read_bytes() == bytes(data)  # the damaged original, byte for byte
    recovered = EpisodeReader(path.with_name(f"{path.stem}.broken-0.mcap"))
    assert recovered.complete and recovered.recovered["state"] == "damaged"
    # A chunk's record length pointed past the end: the recovery reads the log as cut short
    # there and drops nothing it could frame, but the file was finished, so it is kept too.
    data = bytearray(original)
    struct.pack_into("<Q", data, chunk.start + 1, 1 << 40)
    path.write_bytes(bytes(data))
    record_run(out, config, eval_specs("mug", 2, seed=3), progress=False, resources=resources)
    assert EpisodeReader(path.with_name(f"{path.stem}.broken-1.mcap")).recovered["state"] == "cut short"
    assert path.with_name(f"{path.stem}.broken-1.raw").read_bytes() == bytes(data)


def test_a_run_dir_refuses_another_config(tmp_path, config, resources, run_dir):
    from ballpit.errors import UserError

    out = tmp_path / "eval"
    shutil.copytree(run_dir, out)
    with pytest.raises(UserError, match="another config"):
        record_run(out, config.override(["world.num_balls=2"]), eval_specs("mug", 2, seed=3), progress=False, resources=resources)


def test_a_run_made_before_a_config_key_existed_resumes_unless_the_key_changes_what_it_did(tmp_path, config, resources, run_dir):
    """A key this version added with a default that does what the run did (perception.device, as
    if the run predated it) does not stop the run resuming; one whose default differs from what
    the run ran with (`RECORDED_BEFORE`: kinematics.hanging_pour_lead was the common lead) does,
    naming it."""
    import json

    from ballpit.errors import UserError

    for key, refusal in ((("perception", "device"), None),
                         (("kinematics", "hanging_pour_lead"), "kinematics.hanging_pour_lead: None -> 0.04"),
                         # a whole section: what the run did in it cannot be told (RECORDED_BEFORE
                         # has max_points_beyond=None for runs without it)
                         (("grasping", "feasibility"), "grasping.feasibility")):
        out = tmp_path / key[-1]
        shutil.copytree(run_dir, out)
        record = json.loads((out / "run.json").read_text())
        del record["config"][key[0]][key[1]]
        (out / "run.json").write_text(json.dumps(record))
        specs = eval_specs("mug", 2, seed=3)
        if refusal is None:
            index = record_run(out, config, specs, progress=False, resources=resources)
            assert len(index) == 2 and key[1] in json.loads((out / "run.json").read_text())["config"][key[0]]
        else:
            with pytest.raises(UserError, match=refusal):
                record_run(out, config, specs, progress=False, resources=resources)


def _basket_cloud(arch: bool) -> np.ndarray:
    """Points on a 14 x 10 x 8 cm open box at (0.5, 0, 0), with (or without) a 2 cm wide arch
    rising 9 cm over its opening along y, turned 0.5 rad about the vertical."""
    rng = np.random.default_rng(0)
    a, b = rng.uniform(size=(2, 1500))
    x_walls = [np.column_stack([np.full(1500, s * 0.07), -0.05 + 0.1 * a, 0.08 * b]) for s in (-1, 1)]
    y_walls = [np.column_stack([-0.07 + 0.14 * a, np.full(1500, s * 0.05), 0.08 * b]) for s in (-1, 1)]
    floor = np.column_stack([-0.07 + 0.14 * a, -0.05 + 0.1 * b, np.zeros(1500)])
    parts = [*x_walls, *y_walls, floor]
    if arch:
        theta = rng.uniform(0.0, np.pi, 3000)
        across = rng.uniform(-0.01, 0.01, 3000)
        parts.append(np.column_stack([across, -0.05 * np.cos(theta), 0.08 + 0.09 * np.sin(theta)]))
    c, s = np.cos(0.5), np.sin(0.5)
    return np.concatenate(parts) @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]).T + [0.5, 0.0, 0.0]


def test_the_pour_point_is_at_the_opening_not_on_a_handle_over_it():
    for arch in (False, True):
        cloud = _basket_cloud(arch)
        assert cloud[:, 2].max() == pytest.approx(0.17 if arch else 0.08, abs=2e-3)
        assert opening_height(cloud) == pytest.approx(0.08, abs=6e-3)  # the rim, not the arch's top
        point = pour_point(t.PointCloud(cloud.astype(np.float32)))
        np.testing.assert_allclose(point[:2], [0.5, 0.0], atol=5e-3)


def _run_on_and_stopped(tmp_path, resources, object_class: str, stop: str, *others: str) -> tuple[EpisodeReader, EpisodeReader]:
    """The same episode (true grasp, oracle perception, 36 s, the `others` stops off) with
    `episode.<stop>` off and on: (the log that ran on, the log that stopped)."""
    base = Config().override(["episode.grasp=ground_truth", "perception.backend=oracle", "episode.duration_s=36",
                              *(f"episode.{other}=false" for other in others)])
    spec = eval_specs(object_class, 1, seed=5)[0]
    logs = []
    for on in ("false", "true"):
        run_episode(spec, base.override([f"episode.{stop}={on}"]), resources, tmp_path / f"{stop}-{on}.mcap")
        logs.append(EpisodeReader(tmp_path / f"{stop}-{on}.mcap"))
    return logs[0], logs[1]


@pytest.mark.slow
def test_an_episode_stopped_once_settled_ends_as_the_whole_duration_would(tmp_path, resources):
    """`episode.stop_when_settled`: the same episode (true grasp, oracle perception) run to its
    duration and stopped once the plan had ended and everything was at rest: the stop is logged,
    and the outcome and where the balls lie are those of the whole run."""
    full, stopped = _run_on_and_stopped(tmp_path, resources, "mug", "stop_when_settled", "stop_when_poured", "stop_when_landed")
    plan = stopped.last(topics.KINEMATICS_PLAN)
    settled = [e for e in stopped.values(topics.EVENTS) if e.kind == "settled"]
    would_have = [e for e in full.values(topics.EVENTS) if e.kind == "settled"]
    assert len(settled) == 1 and len(would_have) == 1 and settled[0].stamp == would_have[0].stamp
    values = dict(settled[0].values)
    assert plan.times[-1] <= values["plan_end_s"] <= values["at_rest_since_s"] <= settled[0].stamp < 36.0
    assert values["stopped"] == 1.0 and dict(would_have[0].values)["stopped"] == 0.0
    assert '"stop_when_settled": true' in stopped.last(topics.stage("execution")).config_json
    a, b = full.last(topics.OUTCOME), stopped.last(topics.OUTCOME)
    assert a.stamp == pytest.approx(36.0) and b.stamp == pytest.approx(settled[0].stamp)
    assert (a.success, a.balls_in_pit, a.balls_total) == (b.success, b.balls_in_pit, b.balls_total)
    # The balls lie where they would have (the container may still creep in the hand by a few
    # millimetres, below the rest speed: it cannot change what is in the pit).
    final = [np.array([p.position for c, p in zip(f.children, f.poses) if c.startswith("ball")])
             for f in (full.last(topics.FINAL_STATE), stopped.last(topics.FINAL_STATE))]
    assert len(final[0]) == 1 and np.abs(final[0] - final[1]).max() < 1e-3
    # Up to the stop, the two runs simulated the same steps: the same joint samples.
    n = sum(len(block.times) for block in stopped.values(topics.JOINT_STATE))
    joints = [np.concatenate([block.positions for block in log.values(topics.JOINT_STATE)]) for log in (full, stopped)]
    assert np.array_equal(joints[0][:n], joints[1])


@pytest.mark.slow
def test_an_episode_stopped_once_poured_ends_as_the_whole_duration_would(tmp_path, resources):
    """`episode.stop_when_poured`: the same episode run on to its end and stopped once the
    container was level again after the pour and the balls were still: the stop is logged at
    the same instant in both, inside the plan (in `return`), and the balls in the pit and
    every joint sample up to it are the whole run's."""
    full, stopped = _run_on_and_stopped(tmp_path, resources, "bowl", "stop_when_poured", "stop_when_settled", "stop_when_landed")
    poured = [[e for e in log.values(topics.EVENTS) if e.kind == ev.POURED] for log in (full, stopped)]
    assert len(poured[0]) == 1 and len(poured[1]) == 1 and poured[0][0].stamp == poured[1][0].stamp
    at = poured[1][0].stamp
    entered = {tr.state: tr.stamp for tr in full.values(topics.PLANNER_STATE)}
    assert entered["return"] <= at < entered["home"]  # still inside the plan, before the move home
    assert dict(poured[1][0].values)["stopped"] == 1.0 and dict(poured[0][0].values)["stopped"] == 0.0
    assert '"stop_when_poured": true' in stopped.last(topics.stage("execution")).config_json
    a, b = full.last(topics.OUTCOME), stopped.last(topics.OUTCOME)
    assert a.stamp == pytest.approx(36.0) and b.stamp == pytest.approx(at)
    assert a.success and (a.success, a.balls_in_pit, a.balls_total) == (b.success, b.balls_in_pit, b.balls_total)
    assert "home" not in [tr.state for tr in stopped.values(topics.PLANNER_STATE)]
    n = sum(len(block.times) for block in stopped.values(topics.JOINT_STATE))
    joints = [np.concatenate([block.positions for block in log.values(topics.JOINT_STATE)]) for log in (full, stopped)]
    assert np.array_equal(joints[0][:n], joints[1]) and len(joints[0]) > n + 240


@pytest.mark.slow
def test_an_episode_stopped_once_landed_ends_as_running_on_would(tmp_path, resources):
    """`episode.stop_when_landed`: the same episode run on (to the poured stop) and stopped once
    its ball had lain in the pit, out of the container and still: the stop is logged at the same
    instant in both, during the pour (before the container is level again), and the outcome, the
    ball's place and every joint sample up to it are those of the run that went on."""
    full, stopped = _run_on_and_stopped(tmp_path, resources, "mug", "stop_when_landed", "stop_when_settled")
    landed = [[e for e in log.values(topics.EVENTS) if e.kind == ev.LANDED] for log in (full, stopped)]
    assert len(landed[0]) == 1 and len(landed[1]) == 1 and landed[0][0].stamp == landed[1][0].stamp
    at = landed[1][0].stamp
    entered = {tr.state: tr.stamp for tr in full.values(topics.PLANNER_STATE)}
    assert entered["pour"] <= dict(landed[1][0].values)["balls_still_since_s"] < at < entered["return"]
    assert dict(landed[1][0].values)["stopped"] == 1.0 and dict(landed[0][0].values)["stopped"] == 0.0
    assert '"stop_when_landed": true' in stopped.last(topics.stage("execution")).config_json
    assert [e.kind for e in full.values(topics.EVENTS) if e.kind == ev.POURED] == [ev.POURED]  # it did run on
    assert ev.POURED not in [e.kind for e in stopped.values(topics.EVENTS)]
    # the pour's tilt: at the end of the pour when running on, at the stop (so far) when stopped
    tilts = [[e for e in log.values(topics.EVENTS) if e.kind == ev.POUR_TILT] for log in (full, stopped)]
    assert len(tilts[0]) == 1 and tilts[0][0].stamp > at and len(tilts[1]) == 1 and tilts[1][0].stamp == at
    assert 90.0 < dict(tilts[1][0].values)["max_tilt_deg"] <= dict(tilts[0][0].values)["max_tilt_deg"]
    a, b = full.last(topics.OUTCOME), stopped.last(topics.OUTCOME)
    assert b.stamp == pytest.approx(at) and a.stamp > at + 3.0
    assert a.success and (a.success, a.balls_in_pit, a.balls_total) == (b.success, b.balls_in_pit, b.balls_total)
    final = [np.array([p.position for c, p in zip(f.children, f.poses) if c.startswith("ball")])
             for f in (full.last(topics.FINAL_STATE), stopped.last(topics.FINAL_STATE))]
    assert len(final[0]) == 1 and np.abs(final[0] - final[1]).max() < 1e-3
    n = sum(len(block.times) for block in stopped.values(topics.JOINT_STATE))
    joints = [np.concatenate([block.positions for block in log.values(topics.JOINT_STATE)]) for log in (full, stopped)]
    assert np.array_equal(joints[0][:n], joints[1]) and len(joints[0]) > n + 240


def test_a_scene_that_cannot_be_made_is_that_episodes_logged_failure(tmp_path, config, resources):
    import trimesh

    brick = tmp_path / "brick.obj"  # solid: no cavity, so no place for a ball
    brick.write_text(trimesh.exchange.obj.export_obj(trimesh.creation.box(extents=(0.08, 0.08, 0.06))))
    bad = config.override([f"world.object_mesh={brick}", "world.decomposition=vhacd"])
    index = record_run(tmp_path / "run", bad, eval_specs("mug", 2, seed=3), progress=False, resources=resources)
    assert len(index) == 2 and not index["success"].any()
    table = episode_table(tmp_path / "run")
    assert (table["failure_mode"] == "scene_invalid").all()
    assert table["evidence"].str.contains("no cavity that holds a ball").all()
    log = EpisodeReader(tmp_path / "run" / index["path"][0])
    assert log.complete and log.last(topics.OUTCOME).failure_mode == "scene_invalid"
    assert [e.kind for e in log.values(topics.EVENTS)] == ["scene_invalid"]


def test_a_container_that_falls_over_or_loses_its_ball_while_settling_is_no_scene():
    import pybullet as p

    from ballpit.datasets.containers import make_container
    from ballpit.errors import SceneError
    from ballpit.record.config import WorldConfig
    from ballpit.record.runner import _check_settled
    from ballpit.record.world import World

    with World.build(WorldConfig(num_balls=1), make_container("mug", 2), 2) as world:
        world.settle()
        _check_settled(world)  # a procedural mug stands, its ball inside
        p.resetBasePositionAndOrientation(world.balls[0], (0.9, 0.3, 0.02), (0, 0, 0, 1), physicsClientId=world.client)
        with pytest.raises(SceneError, match="1 of 1 balls are not in the container"):
            _check_settled(world)
        position, _ = p.getBasePositionAndOrientation(world.container_body, physicsClientId=world.client)
        p.resetBasePositionAndOrientation(world.container_body, position, p.getQuaternionFromEuler((1.5, 0, 0)),
                                          physicsClientId=world.client)
        with pytest.raises(SceneError, match=r"fell over while settling: tilted \d+ deg"):
            _check_settled(world)


def test_train_split_runs_draw_instances_inside_the_split_and_keep_every_one_that_was_inside():
    from ballpit.datasets.splits import SPLIT_SEEDS, split_container

    size = SPLIT_SEEDS["train"][1] - SPLIT_SEEDS["train"][0]
    # seed 4242 of a basket run drew instance 999102 (beyond the train split's 999000) at
    # episode 8, which ended the whole run with a ValueError
    old = eval_specs("basket", 60, 4242)
    new = eval_specs("basket", 60, 4242, split="train")
    assert any(s.instance >= size for s in old)
    assert all(0 <= s.instance < size for s in new)
    for a, b in zip(old, new):
        assert (a.seed, a.episode_id) == (b.seed, b.episode_id)
        assert b.instance == (a.instance if a.instance < size else a.instance - size)
    split_container("train", "basket", max(s.instance for s in new))  # builds
    assert eval_specs("mug", 50, 7) == eval_specs("mug", 50, 7, split="eval")


def test_a_container_that_cannot_be_built_at_all_is_that_episodes_logged_failure(tmp_path, config, resources):
    import dataclasses

    # an instance number beyond the split: container_for raises a plain ValueError, not SceneError
    good = eval_specs("basket", 2, seed=3, split="train")
    bad = [dataclasses.replace(good[0], instance=999_500), good[1]]
    cfg = config.override(["world.object_split=train"])
    index = record_run(tmp_path / "run", cfg, bad, progress=False, resources=resources)
    assert len(index) == 2 and not index["success"][0]
    log = EpisodeReader(tmp_path / "run" / index["path"][0])
    assert log.complete and "crashed: ValueError" in log.last(topics.OUTCOME).details
    assert [e.kind for e in log.values(topics.EVENTS)] == [ev.CRASH]
    assert EpisodeReader(tmp_path / "run" / index["path"][1]).complete  # the run went on
