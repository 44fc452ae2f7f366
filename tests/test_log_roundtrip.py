"""Every loggable type survives a write and a read bit for bit (arrays) and exactly (the rest)."""

from __future__ import annotations

import dataclasses

import hypothesis.extra.numpy as hnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ballpit.config import Config
from ballpit.log import codec, topics
from ballpit.log import types as t
from ballpit.log.reader import EpisodeReader
from ballpit.log.writer import EpisodeWriter

from conftest import make_card, make_frame


def assert_same(a, b, path="value"):
    """Deep equality: arrays by dtype, shape and bytes (so NaN payloads count); stamps to 1 ns."""
    if isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray), path
        assert (a.dtype, a.shape) == (b.dtype, b.shape), path
        assert a.tobytes() == b.tobytes(), path
    elif dataclasses.is_dataclass(a):
        assert type(a) is type(b), path
        for f in dataclasses.fields(a):
            x, y = getattr(a, f.name), getattr(b, f.name)
            if f.name == "stamp":
                assert codec.to_ns(x) == codec.to_ns(y), f"{path}.stamp"
            else:
                assert_same(x, y, f"{path}.{f.name}")
    elif isinstance(a, dict):
        assert a.keys() == b.keys(), path
        for k in a:
            assert_same(a[k], b[k], f"{path}[{k!r}]")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            assert_same(x, y, f"{path}[{i}]")
    else:
        assert a == b, f"{path}: {a!r} != {b!r}"


def roundtrip(tmp_path, topic, value, stamp=None):
    path = tmp_path / f"rt-{np.random.default_rng().integers(1 << 62)}.mcap"
    with EpisodeWriter(path, make_card(), Config().to_json()) as w:
        w.write(topic, value, stamp)
    (msg,) = list(EpisodeReader(path).messages())
    assert msg.topic == topic
    return msg


stamps = st.integers(0, 10**11).map(lambda ns: ns / 1e9)
names = st.text("abcdefghij_-0123456789", min_size=1, max_size=12)
finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
unit_quat = hnp.arrays(np.float64, 4, elements=st.floats(-1, 1)).filter(lambda q: np.linalg.norm(q) > 0.1).map(lambda q: q / np.linalg.norm(q))
settings.register_profile("ballpit", deadline=None, max_examples=40, suppress_health_check=[HealthCheck.function_scoped_fixture])
settings.load_profile("ballpit")

numeric_dtypes = st.sampled_from([np.uint8, np.int8, np.uint16, np.int16, np.uint32, np.int32, np.float32, np.float64])
any_dtypes = st.sampled_from([np.uint8, np.int8, np.int16, np.uint32, np.int64, np.uint64, np.float16, np.float32, np.float64, np.bool_, np.complex64])


@given(arr=hnp.arrays(any_dtypes, hnp.array_shapes(min_dims=0, max_dims=4, min_side=0, max_side=6)), stamp=stamps)
def test_tensor_any_dtype_and_shape(tmp_path, arr, stamp):
    msg = roundtrip(tmp_path, topics.GRASP_DESCRIPTORS, t.Tensor("descriptors", arr, stamp))
    assert_same(t.Tensor("descriptors", arr, stamp), msg.value)
    assert codec.to_ns(msg.time) == codec.to_ns(stamp)


@given(
    n=st.integers(0, 300),
    with_rgb=st.booleans(),
    field_dtype=numeric_dtypes,
    k=st.integers(1, 4),
    data=st.data(),
)
def test_point_cloud_with_fields(tmp_path, n, with_rgb, field_dtype, k, data):
    xyz = data.draw(hnp.arrays(np.float32, (n, 3)))  # any float32, NaN and inf included
    rgb = data.draw(hnp.arrays(np.uint8, (n, 3))) if with_rgb else None
    scalar = data.draw(hnp.arrays(field_dtype, (n,)))
    vector = data.draw(hnp.arrays(np.float64, (n, k)))
    cloud = t.PointCloud(xyz, rgb, {"score": scalar, "normal": vector}, "world", 1.25)
    assert_same(cloud, roundtrip(tmp_path, topics.PERCEPTION_CLOUD, cloud).value)


@given(h=st.integers(1, 40), w=st.integers(1, 40), data=st.data())
def test_images_rgb_and_nan_depth(tmp_path, h, w, data):
    rgb = data.draw(hnp.arrays(np.uint8, (h, w, 3)))
    depth = data.draw(hnp.arrays(np.float32, (h, w), elements=st.one_of(st.just(np.nan), st.floats(0, 10, width=32))))
    for topic, img in ((topics.camera_rgb("left"), rgb), (topics.camera_depth("left"), depth)):
        value = t.Image("camera/left", img, 0.5)
        assert_same(value, roundtrip(tmp_path, topic, value).value)


def test_all_nan_depth_image(tmp_path):
    value = t.Image("camera/left", np.full((480, 640), np.nan, np.float32), 0.5)
    assert_same(value, roundtrip(tmp_path, topics.camera_depth("left"), value).value)


def test_camera_frame_reassembles(tmp_path, rng):
    frames = [make_frame(rng, name, stamp=0.5) for name in ("left", "front", "right")]
    path = tmp_path / "frames.mcap"
    with EpisodeWriter(path, make_card(), Config().to_json()) as w:
        for f in frames:
            w.camera_frame(f)
    back = {f.name: f for f in EpisodeReader(path).camera_frames()}
    for f in frames:
        assert_same(f, back[f.name])


@given(pos=hnp.arrays(np.float64, 3, elements=finite), quat=unit_quat, stamp=stamps)
def test_pose(tmp_path, pos, quat, stamp):
    pose = t.Pose(pos, quat, "world")
    msg = roundtrip(tmp_path, topics.GRASP_POSE, pose, stamp)
    assert msg.value == pose


@given(n=st.integers(0, 50), data=st.data())
def test_pose_set_with_values(tmp_path, n, data):
    value = t.PoseSet(
        "candidates",
        data.draw(hnp.arrays(np.float64, (n, 3), elements=finite)),
        data.draw(hnp.arrays(np.float64, (n, 4), elements=finite)),
        {"energy": data.draw(hnp.arrays(np.float64, (n,))), "rank": np.arange(n, dtype=np.int64)},
        "world",
        2.0,
    )
    assert_same(value, roundtrip(tmp_path, topics.GRASP_CANDIDATES, value).value)


@given(n=st.integers(0, 9), has_vel=st.booleans(), has_eff=st.booleans(), data=st.data())
def test_joint_state_presence(tmp_path, n, has_vel, has_eff, data):
    arr = hnp.arrays(np.float64, (n,), elements=finite)
    value = t.JointState(
        [f"j{i}" for i in range(n)],
        data.draw(arr),
        data.draw(arr) if has_vel else None,
        data.draw(arr) if has_eff else None,
        3.0,
    )
    assert_same(value, roundtrip(tmp_path, topics.INITIAL_STATE, value).value)


@given(steps=st.integers(0, 100), joints=st.integers(1, 9), with_vel=st.booleans(), data=st.data())
def test_joint_trajectory(tmp_path, steps, joints, with_vel, data):
    value = t.JointTrajectory(
        "planned",
        [f"j{i}" for i in range(joints)],
        np.arange(steps) / 240.0,
        data.draw(hnp.arrays(np.float64, (steps, joints))),
        data.draw(hnp.arrays(np.float32, (steps, joints))) if with_vel else None,
        data.draw(hnp.arrays(np.float64, (steps, joints))) if with_vel else None,
        0.0,
    )
    assert_same(value, roundtrip(tmp_path, topics.KINEMATICS_PLAN, value).value)


@given(labels=hnp.arrays(np.int32, hnp.array_shapes(min_dims=2, max_dims=2, max_side=30)), gt=st.booleans())
def test_mask(tmp_path, labels, gt):
    value = t.Mask("front", labels, gt, 0.5)
    assert_same(value, roundtrip(tmp_path, topics.perception_mask("front"), value).value)


@given(
    dets=st.lists(
        st.builds(
            t.Detection,
            box=st.tuples(finite, finite, finite, finite),
            label=names,
            score=st.floats(0, 1),
            prompt=st.text(max_size=30),
        ),
        max_size=5,
    )
)
def test_detections(tmp_path, dets):
    value = t.Detections("right", dets, 0.5)
    assert_same(value, roundtrip(tmp_path, topics.perception_detections("right"), value).value)


@pytest.mark.parametrize(
    "topic,value",
    [
        (topics.PLANNER_STATE, t.PlannerTransition("lift", "move_to_pit", "lift height reached", 12.5)),
        (topics.EVENTS, t.Event("joint_limit", "panda_joint4 at its lower limit", "error", (("joint", 4.0), ("q", -3.07)), 9.0)),
        (topics.stage("grasping"), t.StageRecord("grasping", "failed", "ab12", '{"iterations": 3}', 1.25, "too few points", "abc", 1.0)),
        (topics.OUTCOME, t.EpisodeOutcome(False, 3, 2, "ball_lost_before_pour", "ball 2 left at t=14 s", 40.0)),
        (topics.CONTACTS, t.ContactSet(["panda_leftfinger"], ["container"], np.array([[0.5, 0.0, 0.1]]), np.array([3.5]), 7.0)),
        (topics.TF, t.Transforms(["camera/left", "object"], [t.Pose([1, 2, 3], [0, 0, 0, 1]), t.Pose([0.5, 0, 0], [0, 0, 1, 0], "world")], 0.5)),
        (topics.camera_calibration("left"), t.CameraIntrinsics(640, 480, 579.4, 579.4, 320.0, 240.0, 0.05, 5.0)),
    ],
)
def test_project_messages(tmp_path, topic, value):
    msg = roundtrip(tmp_path, topic, value, getattr(value, "stamp", 0.5))
    assert_same(value, msg.value)


def test_order_card_config_and_attachments(episode_file):
    log = EpisodeReader(episode_file)
    assert log.complete and not log.truncated
    assert log.card == make_card()
    assert Config.from_json(log.config_json) == Config()
    assert log.attachments["object/mesh.obj"].startswith(b"v 0 0 0")
    assert set(log.metadata) >= {"episode", "config", "versions", "code"}
    written = [m.topic for m in log.messages()]
    assert written[:4] == [topics.camera_rgb("left"), topics.camera_depth("left"), topics.camera_calibration("left"), topics.TF]
    assert written[-1] == topics.OUTCOME
    counts = {i.topic: i.count for i in log.topics()}
    assert counts[topics.TF] == 3
    blocks = log.values(topics.JOINT_STATE)
    assert [len(b.times) for b in blocks] == [60, 60, 60, 20]  # JOINT_BLOCK_SIZE, then the rest at close
    times = np.concatenate([b.times for b in blocks])
    assert np.array_equal(times, 1 + np.arange(200) / 240)
    assert all(b.kind == "measured" and b.efforts is not None for b in blocks)
    assert all(b.kind == "commanded" and b.velocities is None for b in log.values(topics.JOINT_COMMAND))


def test_topic_filter_reads_only_those(episode_file):
    log = EpisodeReader(episode_file)
    got = list(log.messages([topics.OUTCOME, topics.GRASP_POSE]))
    assert [m.topic for m in got] == [topics.GRASP_POSE, topics.OUTCOME]


def test_writer_rejects_wrong_type_unknown_topic_and_clobbering(tmp_path, episode_file):
    with EpisodeWriter(tmp_path / "x.mcap", make_card(), "{}") as w:
        with pytest.raises(TypeError):
            w.write(topics.GRASP_POSE, t.Tensor("x", np.zeros(3)))
        with pytest.raises(ValueError, match="unknown topic"):
            w.write("/not/a/topic", t.Tensor("x", np.zeros(3)))
    before = episode_file.read_bytes()
    with pytest.raises(Exception, match="exists already"):
        EpisodeWriter(episode_file, make_card(), "{}")
    assert episode_file.read_bytes() == before


def test_joint_blocks_flush_at_stage_boundary_and_on_layout_change(tmp_path):
    path = tmp_path / "joints.mcap"
    names = ["a", "b"]
    with EpisodeWriter(path, make_card(), "{}", joint_block_size=10) as w:
        for k in range(5):
            w.joint_sample(topics.JOINT_COMMAND, names, k / 240, np.array([k, -k]))
        w.stage_boundary()
        w.joint_sample(topics.JOINT_COMMAND, names, 1.0, np.zeros(2), np.ones(2))
        with pytest.raises(ValueError):
            w.joint_sample(topics.GRASP_POSE, names, 1.0, np.zeros(2))
    blocks = EpisodeReader(path).values(topics.JOINT_COMMAND)
    assert [len(b.times) for b in blocks] == [5, 1]
    assert np.array_equal(blocks[0].positions[:, 1], -np.arange(5.0))
    assert blocks[0].velocities is None and np.array_equal(blocks[1].velocities, np.ones((1, 2)))


def test_joint_samples_given_as_lists_are_logged_as_the_same_arrays(tmp_path):
    """The execution loop hands the measured joints over as lists of floats, the command as a
    row of an array: the blocks written are the same bytes either way."""
    rng = np.random.default_rng(3)
    q = rng.normal(size=(30, 9))
    payloads = []
    for kind in ("arrays", "lists"):
        path = tmp_path / f"{kind}.mcap"
        with EpisodeWriter(path, make_card(), "{}", joint_block_size=12) as w:
            for k, row in enumerate(q):
                values = (row, row * 2, row * 3) if kind == "arrays" else (row.tolist(), (row * 2).tolist(), (row * 3).tolist())
                w.joint_sample(topics.JOINT_STATE, [f"j{i}" for i in range(9)], k / 240, *values)
        payloads.append([m.data for _, m in EpisodeReader(path).raw_messages({topics.JOINT_STATE})])
    assert len(payloads[0]) == 3 and payloads[0] == payloads[1]
