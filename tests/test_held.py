"""The second look (`held.enabled`): the held container measured at the end of the lift, and the
pour planned again for it. Real worlds, real renders, real logs; the registration and the
self-filter are checked against the simulator's ground truth."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from ballpit.analysis.table import episode_row
from ballpit.config import Config
from ballpit.errors import ConfigError
from ballpit.log import events as ev
from ballpit.log import topics
from ballpit.log.reader import EpisodeReader
from ballpit.pipeline.held.config import HeldConfig
from ballpit.pipeline.held.stage import held_points, in_hand_move, register, robot_surface_points
from ballpit.pipeline.robot import JOINTS, panda_model
from ballpit.record.cameras import capture
from ballpit.record.config import WorldConfig
from ballpit.record.run import eval_specs
from ballpit.record.runner import _agrees, run_episode
from ballpit.record.scene import container_for, plan_scene
from ballpit.record.world import World
from ballpit.replay.rerun import rerun_stage

from conftest import tiny_resources

# The true handle grasp and the oracle's masks: the episode reaches the lift every time, and
# the second look is what is under test. 12 s: the lift ends near 9 s.
BASE = ["episode.grasp=ground_truth", "perception.backend=oracle", "episode.duration_s=12"]


@pytest.fixture(scope="module")
def resources():
    return tiny_resources(0, BASE)


@pytest.fixture(scope="module")
def logs(tmp_path_factory, resources) -> dict[str, EpisodeReader]:
    """One basket episode (real sizes: big baskets turn in the hand) without the second look,
    with it, and with it never trusted."""
    root = tmp_path_factory.mktemp("held")
    spec = eval_specs("basket", 1, seed=2072)[0]
    out = {}
    for name, extra in (("off", []), ("on", ["held.enabled=true"]),
                        ("untrusted", ["held.enabled=true", "held.min_fitness=1.0"])):
        config = Config().override([*BASE, "world.object_sizes=real", *extra])
        run_episode(spec, config, resources, root / f"{name}.mcap")
        out[name] = EpisodeReader(root / f"{name}.mcap")
    return out


def _second_look(log: EpisodeReader):
    found = [e for e in log.values(topics.EVENTS) if e.kind == ev.SECOND_LOOK]
    assert len(found) == 1, found
    return found[0]


def _commands(log: EpisodeReader) -> tuple[np.ndarray, np.ndarray]:
    blocks = log.values(topics.JOINT_COMMAND)
    return np.concatenate([b.times for b in blocks]), np.concatenate([b.positions for b in blocks])


def test_the_second_look_measures_the_held_container_as_the_simulator_moved_it(logs):
    log = logs["on"]
    assert log.last(topics.stage("held")).status == "ok"
    estimate = {v.name: v.data for v in log.values(topics.HELD_ESTIMATE)}
    assert estimate["ok"] == 1.0 and estimate["fitness"] >= 0.8
    assert len(log.camera_frames("held")) == 3 and len(log.camera_frames()) == 3  # each look its own
    assert len(log.last(topics.HELD_CLOUD).xyz) >= 50
    # The truth: the container's pose on /sim/objects at the second look against its resting pose.
    look = log.last(topics.stage("held")).stamp
    objects = list(log.values(topics.OBJECTS))
    rest = objects[0].poses[0].matrix()
    now = min(objects, key=lambda m: abs(m.stamp - look))
    assert abs(now.stamp - look) < 0.02
    truth = now.poses[0].matrix() @ np.linalg.inv(rest)
    measured = log.last(topics.HELD_MOTION).matrix()
    cloud = log.last(topics.PERCEPTION_CLOUD).xyz.astype(np.float64)
    moved = lambda m: cloud @ m[:3, :3].T + m[:3, 3]  # noqa: E731
    assert np.median(np.linalg.norm(moved(measured) - moved(truth), axis=1)) < 0.004
    assert np.degrees(Rotation.from_matrix(measured[:3, :3].T @ truth[:3, :3]).magnitude()) < 1.5


def test_the_pour_is_replanned_and_followed_from_the_lift_on(logs):
    on, off = logs["on"], logs["off"]
    event = _second_look(on)
    assert dict(event.values)["used"] == 1.0 and event.severity == "info"
    assert on.last(topics.stage("repour")).status == "ok"
    # the re-plan is the first plan made again: its start joints and clock are that plan's record's
    from ballpit.stages.call import recorded_scalars

    first, again = (recorded_scalars(on.last(topics.stage(n))) for n in ("kinematics", "repour"))
    assert np.array_equal(again["initial_joints"], first["initial_joints"])
    assert again["plan_start"] == on.last(topics.stage("kinematics")).stamp
    assert any(e.kind == ev.HELD_MEASURED for e in on.values(topics.REPOUR_EVENTS))
    times, on_commands = _commands(on)
    off_times, off_commands = _commands(off)
    count = min(len(times), len(off_times))
    assert np.array_equal(times[:count], off_times[:count])
    before = times[:count] < event.stamp
    # Up to the look the same commands, bit for bit; from it the re-planned pour's.
    assert np.array_equal(on_commands[:count][before], off_commands[:count][before])
    assert not np.allclose(on_commands[:count][~before], off_commands[:count][~before], atol=1e-4)
    # The first plan is kept as it was planned: /repour holds the new one beside it.
    assert on.last(topics.KINEMATICS_PLAN).positions.shape == off.last(topics.KINEMATICS_PLAN).positions.shape
    assert np.array_equal(on.last(topics.KINEMATICS_PLAN).positions, off.last(topics.KINEMATICS_PLAN).positions)


def test_an_untrusted_look_leaves_the_first_plan_exactly_as_it_was(logs):
    untrusted, off = logs["untrusted"], logs["off"]
    event = _second_look(untrusted)
    assert dict(event.values)["used"] == 0.0 and event.severity == "warning"
    assert "fitness" in event.message and "first plan goes on" in event.message
    assert untrusted.last(topics.stage("held")).status == "failed"
    assert untrusted.last(topics.stage("repour")) is None
    for a, b in zip(_commands(untrusted), _commands(off), strict=True):
        assert np.array_equal(a, b)
    assert untrusted.last(topics.OUTCOME).balls_in_pit == off.last(topics.OUTCOME).balls_in_pit


@pytest.mark.parametrize("stage", ["held", "repour"])
def test_the_second_looks_stages_rerun_offline_bit_for_bit(logs, resources, tmp_path, stage):
    report = rerun_stage(logs["on"].path, stage, [], tmp_path / f"{stage}.mcap", resources=resources)
    assert report.inputs_match, report.warnings
    assert report.identical, [d.summary() for d in report.diffs if not d.identical]
    assert report.diffs and all(d.counts[0] > 0 for d in report.diffs)


def test_the_table_says_whether_the_second_look_was_used(logs):
    rows = {name: episode_row(log.path) for name, log in logs.items()}
    assert rows["on"]["second_look_used"] == 1.0 and rows["untrusted"]["second_look_used"] == 0.0
    assert np.isnan(rows["off"]["second_look_used"]) and np.isnan(rows["off"]["second_look_turn_deg"])
    measured = {v.name: v.data for v in logs["on"].values(topics.HELD_ESTIMATE)}
    assert rows["on"]["second_look_turn_deg"] == pytest.approx(float(measured["turn_deg"]))
    assert rows["untrusted"]["second_look_fitness"] < 1.0 and np.isnan(rows["untrusted"]["second_look_turn_deg"])
    assert rows["on"]["status_held"] == "ok" and rows["untrusted"]["status_held"] == "failed"
    assert rows["on"]["status_repour"] == "ok" and rows["untrusted"].get("status_repour", "") == ""


def test_a_rerun_with_another_setting_reports_the_change(logs, resources, tmp_path):
    report = rerun_stage(logs["on"].path, "held", ["min_fitness=1.0"], tmp_path / "strict.mcap", resources=resources)
    assert report.status == "failed" and report.recorded_status == "ok" and not report.identical


# -- the parts --------------------------------------------------------------------------------


def test_the_self_filter_keeps_the_container_and_drops_the_robot():
    """Rendered from a real world: of the points above the floor near the hand, those on the
    robot (the simulator's own mask says which) are dropped and the container's kept."""
    world_config = WorldConfig()
    container = container_for(world_config, 3)
    world = World(world_config, container, plan_scene(world_config, container, 3))
    try:
        world.settle()
        frames = capture(world, Config().cameras)
        joints = world.joint_state().positions
        links = {"panda_link0": np.eye(4), **{k: v[0] for k, v in panda_model().link_poses(JOINTS, joints[None]).items()}}
        hand = links["panda_hand"]
        config = HeldConfig(reach=2.0, voxel=0.0)
        surface = robot_surface_points(panda_model())
        kept = held_points(frames, links, hand, config, surface)
        unfiltered = held_points(frames, links, hand, config.model_copy(update={"self_margin": 0.0}), surface)
        labels = {}
        for frame in frames:
            from ballpit.pipeline.perception.geometry import deproject

            points, index = deproject(frame)
            for p, label in zip(points, frame.gt_mask.ravel()[index], strict=True):
                labels[tuple(np.round(p, 9))] = int(label)

        def share(points: np.ndarray, body: int) -> float:
            found = [labels.get(tuple(np.round(p, 9))) for p in points]
            return float(np.mean([f == body for f in found]))

        assert share(unfiltered, world.robot) > 0.3  # the robot is most of what is near the hand
        assert share(kept, world.robot) < 0.01
        on_container = sum(labels.get(tuple(np.round(p, 9))) == world.container_body for p in unfiltered)
        assert sum(labels.get(tuple(np.round(p, 9))) == world.container_body for p in kept) >= 0.95 * on_container
    finally:
        world.close()


@settings(max_examples=25, deadline=None)
@given(st.floats(-40, 40), st.floats(-0.02, 0.02), st.floats(-0.02, 0.02))
def test_registration_recovers_a_known_motion(turn_deg, dx, dy):
    rng = np.random.default_rng(0)
    # A box-like partial cloud (two walls and a floor), 12 cm: enough structure to register.
    u = rng.uniform(-0.06, 0.06, size=(3, 1500))
    source = np.concatenate([np.c_[u[0], u[1], np.zeros(1500)], np.c_[u[0], np.full(1500, 0.06), u[2] + 0.06],
                             np.c_[np.full(1500, 0.06), u[1], u[2] + 0.06]])
    truth = np.eye(4)
    truth[:3, :3] = Rotation.from_euler("z", turn_deg, degrees=True).as_matrix()
    truth[:3, 3] = [dx, dy, 0.2]
    target = source @ truth[:3, :3].T + truth[:3, 3]
    start = np.eye(4)
    start[:3, 3] = [0, 0, 0.2]
    if abs(turn_deg) > 10:  # ICP from far away is not the claim: start within 10 deg, as the rigid carry does
        start[:3, :3] = Rotation.from_euler("z", turn_deg - np.sign(turn_deg) * 10, degrees=True).as_matrix()
    found, fitness, rmse = register(source, target, start, HeldConfig())
    assert fitness > 0.99 and rmse < 1e-4
    assert np.abs(found - truth).max() < 1e-4


def test_the_move_in_the_hand_is_read_about_its_approach_axis():
    closed = np.eye(4)
    closed[:3, :3] = Rotation.from_euler("x", 180, degrees=True).as_matrix()  # approach pointing down
    closed[:3, 3] = [0.5, 0.1, 0.3]
    rigid = np.eye(4)
    rigid[2, 3] = 0.2  # the lift
    local = np.eye(4)
    local[:3, :3] = Rotation.from_euler("z", 25, degrees=True).as_matrix()
    local[1, 3] = 0.004
    motion = rigid @ closed @ local @ np.linalg.inv(closed)
    turn, moved = in_hand_move(motion, rigid, closed, closed[:3, 3])  # the hand's origin: moved by the shift alone
    assert turn == pytest.approx(25, abs=1e-9) and moved == pytest.approx(0.004, abs=1e-12)
    assert in_hand_move(rigid, rigid, closed, closed[:3, 3]) == (pytest.approx(0.0, abs=1e-12), pytest.approx(0.0, abs=1e-12))


def test_a_replanned_pour_is_used_only_when_it_is_what_was_executed(logs):
    from ballpit.pipeline.kinematics.stage import plan_episode
    from ballpit.stages.resources import KinematicsResources

    log = logs["off"]
    arm = KinematicsResources.load().arm
    record = log.last(topics.stage("kinematics"))
    from ballpit.stages.call import recorded_scalars

    scalars = recorded_scalars(record)
    config = Config().override(BASE).kinematics
    kwargs = {"grasp_pose": log.last(topics.GRASP_POSE), "cloud": log.last(topics.PERCEPTION_CLOUD),
                  "initial_joints": scalars["initial_joints"], "ball_pit_position": scalars["ball_pit_position"], "arm": arm}
    plan = plan_episode(**kwargs, config=config)
    lifted = plan.transitions[[tr.state for tr in plan.transitions].index("move_to_pit")].stamp
    assert _agrees(plan, plan, lifted) == ""
    slower = plan_episode(**kwargs, config=config.model_copy(update={"durations": config.durations.model_copy(
        update={"pregrasp_s": config.durations.pregrasp_s + 0.5})}))
    assert "differs from what was executed" in _agrees(plan, slower, lifted)
    later = plan_episode(**kwargs, config=config.model_copy(update={"durations": config.durations.model_copy(
        update={"pour_s": config.durations.pour_s + 1.0})}))
    assert _agrees(plan, later, lifted) == ""  # only after the look: as good as the same


def test_icp_distances_must_be_given_largest_first():
    with pytest.raises(ConfigError, match="held.icp_distances"):
        Config().override(["held.icp_distances=[0.01, 0.03]"])
    with pytest.raises(ConfigError, match="held.icp_distances"):
        Config().override(["held.icp_distances=[]"])


@settings(max_examples=50, deadline=None)
@given(st.floats(-179, 179), st.floats(-60, 60), st.floats(0, 2 * np.pi))
def test_the_twist_about_the_approach_axis_is_the_turn_without_the_swing(turn_deg, swing_deg, swing_dir):
    from ballpit.pipeline.kinematics.stage import twist_about_z

    swing = Rotation.from_rotvec(np.radians(swing_deg) * np.array([np.cos(swing_dir), np.sin(swing_dir), 0.0]))
    rotation = (swing * Rotation.from_euler("z", turn_deg, degrees=True)).as_matrix()
    assert np.degrees(twist_about_z(rotation)) == pytest.approx(turn_deg, abs=1e-6)


def test_the_view_shows_the_second_look(logs, tmp_path):
    from test_view import read_rrd

    from ballpit.replay.view.recording import build_view

    build_view([logs["on"].path], tmp_path / "on.rrd", cache_dir=tmp_path / "cache")
    rrd = read_rrd(tmp_path / "on.rrd")
    prefix = f"/{logs['on'].card.episode_id}/world"
    look = int(round(logs["on"].last(topics.stage("held")).stamp * 1e9))
    assert "Points3D:positions" in rrd.columns[f"{prefix}/perception/held/cloud"]
    assert "Points3D:positions" in rrd.columns[f"{prefix}/perception/held/first_cloud_moved"]
    for camera in ("left", "front", "right"):
        # two images on each camera: the first look's, and the second's at its moment
        times = [ts for ts, _ in rrd.timed(f"{prefix}/cameras/{camera}/rgb", "Image:buffer")]
        assert len(times) == 2 and abs(times[1] - look) < 1e6


def test_the_failure_analysis_reads_the_plan_that_was_executed(tmp_path):
    """Where the re-planned pour was followed, its planned events after the switch are what the
    classifier reads (its singularity), not the first plan's there (its joint limit); where it
    was not, the first plan's. Logs written by the real writer, with the events a run logs."""
    from ballpit.analysis.table import executed_events, read_topics
    from ballpit.log import types as t
    from ballpit.log.writer import EpisodeWriter

    from conftest import make_card

    def write(name: str, used: float) -> dict:
        with EpisodeWriter(tmp_path / f"{name}.mcap", make_card(), Config().to_json()) as log:
            log.write(topics.KINEMATICS_DIAGNOSTICS, t.Tensor("position_error_mm", np.zeros(3), 0.5))  # a plan was made
            log.write(topics.EVENTS, t.Event(ev.JOINT_LIMIT, "first plan: joint 4 at its limit in the pour", "warning", (), 14.0))
            log.write(topics.EVENTS, t.Event(ev.EXIT_AIM, "first plan: pivot moved", "info", (("shift_m", 0.01),), 0.5))
            log.write(topics.EVENTS, t.Event(ev.SECOND_LOOK, "second look", "info" if used else "warning",
                                             (("used", used),), 9.0))
            log.write(topics.REPOUR_EVENTS, t.Event(ev.EXIT_AIM, "re-plan: pivot moved", "info", (("shift_m", 0.03),), 0.5))
            log.write(topics.REPOUR_EVENTS, t.Event(ev.JOINT_LIMIT, "re-plan: joint 1 at its limit in the approach", "warning", (), 3.0))
            log.write(topics.REPOUR_EVENTS, t.Event(ev.SINGULARITY, "re-plan: near a singularity in the pour", "warning", (), 15.0))
            log.write(topics.EVENTS, t.Event(ev.BALL_LEFT_CONTAINER, "ball 0 left", "info", (), 16.0))
        return read_topics(EpisodeReader(tmp_path / f"{name}.mcap"))

    followed = [e.message for e in executed_events(write("followed", 1.0))]
    # the re-plan's exit aim (about its whole pour) and its events after the switch; before the
    # switch the first plan's (the two are the same there: a re-plan's joint limit before it is none)
    assert followed == ["re-plan: pivot moved", "re-plan: near a singularity in the pour", "second look", "ball 0 left"]
    kept = [e.message for e in executed_events(write("kept", 0.0))]
    assert kept == ["first plan: joint 4 at its limit in the pour", "first plan: pivot moved", "second look", "ball 0 left"]
    rows = {name: episode_row(tmp_path / f"{name}.mcap") for name in ("followed", "kept")}
    assert rows["followed"]["exit_aim_mm"] == pytest.approx(30.0) and rows["kept"]["exit_aim_mm"] == pytest.approx(10.0)


def test_undo_turns_the_hand_back_from_the_pit_on(logs, resources, tmp_path):
    """`kinematics.held_motion=undo` (re-run on the recorded log): the re-planned pour is the
    first plan with the hand turned back about its approach axis by the measured turn at the
    pit, in the pour and level again; its keyframes before are the first plan's."""
    log = logs["on"]
    report = rerun_stage(log.path, "repour", ["held_motion=undo"], tmp_path / "undo.mcap", resources=resources)
    assert report.status == "ok"
    undone = EpisodeReader(tmp_path / "undo.mcap")
    (event,) = [e for e in undone.values(topics.REPOUR_EVENTS) if e.kind == ev.HELD_MEASURED]
    turn = np.radians(dict(event.values)["turn_deg"])
    assert turn != 0.0 and "turned back" in event.message
    first, again = log.last(topics.KINEMATICS_KEYFRAMES), undone.last(topics.REPOUR_KEYFRAMES)
    assert len(first.positions) == len(again.positions)
    back = Rotation.from_rotvec([0.0, 0.0, -turn])
    moved = []
    for i in range(len(first.positions)):
        a, b = Rotation.from_quat(first.quaternions[i]), Rotation.from_quat(again.quaternions[i])
        np.testing.assert_allclose(first.positions[i], again.positions[i], atol=1e-6)
        if (a.inv() * b).magnitude() > 1e-6:
            assert (b.inv() * a * back).magnitude() < 1e-6  # b = a turned back in the hand's frame
            moved.append(i)
    assert len(moved) == 3  # pit, pour, level
