"""Lossless mapping between the typed values of `ballpit.log.types` and protobuf messages.

Each value type has exactly one schema: a Foxglove well-known schema where one fits (images,
calibration, clouds, transforms, poses, joint states), a project schema from `ballpit.proto`
otherwise. Arrays travel as raw bytes with dtype and shape. Decoding uses our compiled classes,
looked up by schema name; a schema we do not know is an error, not a guess.

A few details that a Foxglove schema cannot carry per message go in the channel's metadata:
the renderer's depth range of a camera calibration, and which joint fields a joint-state
channel carries (proto3 scalars have no presence).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, get_args

import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.JointStates_pb2 import JointStates
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud as FoxPointCloud
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from google.protobuf.message import DecodeError, Message

from ballpit.log import types as t
from ballpit.log.proto import ballpit_pb2 as pb

# --- time -------------------------------------------------------------------------------------


def to_ns(seconds: float) -> int:
    """Sim time in seconds to integer nanoseconds (the log's time base)."""
    return int(round(float(seconds) * 1e9))


def from_ns(ns: int) -> float:
    return ns / 1e9


def _set_stamp(msg: Message, seconds: float) -> None:
    ns = to_ns(seconds)
    msg.timestamp.seconds, msg.timestamp.nanos = divmod(ns, 1_000_000_000)


def _stamp(msg: Message) -> float:
    return from_ns(msg.timestamp.seconds * 1_000_000_000 + msg.timestamp.nanos)


# --- arrays -----------------------------------------------------------------------------------


def encode_array(arr: np.ndarray, out: pb.Array | None = None) -> pb.Array:
    arr = np.asarray(arr)
    if arr.dtype.hasobject:
        raise TypeError("object arrays cannot be logged")
    out = out if out is not None else pb.Array()
    out.dtype = arr.dtype.str
    out.shape[:] = arr.shape
    out.data = np.ascontiguousarray(arr).tobytes()
    return out


def decode_array(msg: pb.Array) -> np.ndarray:
    dtype = np.dtype(msg.dtype)
    shape = tuple(int(s) for s in msg.shape)
    # frombuffer gives a read-only view of the message's bytes: copy so values are ordinary arrays
    return np.frombuffer(msg.data, dtype=dtype).reshape(shape).copy()


def _opt_array(msg: Message, field: str) -> np.ndarray | None:
    return decode_array(getattr(msg, field)) if msg.HasField(field) else None


# --- images -----------------------------------------------------------------------------------

_IMAGE_ENCODINGS: dict[tuple[np.dtype[Any], int], str] = {  # (dtype, channels) -> foxglove encoding
    (np.dtype(np.uint8), 3): "rgb8",
    (np.dtype(np.uint8), 1): "mono8",
    (np.dtype(np.uint16), 1): "16UC1",
    (np.dtype(np.float32), 1): "32FC1",
}
_ENCODING_DTYPES = {enc: key for key, enc in _IMAGE_ENCODINGS.items()}


def _encode_image(v: t.Image, ctx: dict) -> RawImage:
    data = np.asarray(v.data)
    channels = 1 if data.ndim == 2 else data.shape[2]
    encoding = _IMAGE_ENCODINGS.get((data.dtype, channels))
    if data.ndim not in (2, 3) or encoding is None:
        raise TypeError(f"unsupported image: dtype {data.dtype}, shape {data.shape}")
    # foxglove images are little-endian; numpy's native order here is too
    data = np.ascontiguousarray(data.astype(data.dtype.newbyteorder("<"), copy=False))
    msg = RawImage(frame_id=v.frame_id, width=data.shape[1], height=data.shape[0], encoding=encoding)
    msg.step = data.shape[1] * channels * data.dtype.itemsize
    msg.data = data.tobytes()
    _set_stamp(msg, v.stamp)
    return msg


def _decode_image(msg: RawImage, meta: dict) -> t.Image:
    if msg.encoding not in _ENCODING_DTYPES:
        raise ValueError(f"unsupported image encoding {msg.encoding!r}")
    dtype, channels = _ENCODING_DTYPES[msg.encoding]
    shape = (msg.height, msg.width) if channels == 1 else (msg.height, msg.width, channels)
    data = np.frombuffer(msg.data, dtype=dtype.newbyteorder("<")).reshape(shape).astype(dtype)
    return t.Image(frame_id=msg.frame_id, data=data, stamp=_stamp(msg))


def _encode_calibration(v: t.CameraIntrinsics, ctx: dict) -> CameraCalibration:
    msg = CameraCalibration(width=v.width, height=v.height, distortion_model="plumb_bob")
    # "/camera/<name>/calibration" describes the optical frame "camera/<name>"
    msg.frame_id = ctx.get("topic", "").strip("/").rpartition("/")[0]
    msg.D[:] = [0.0] * 5
    msg.K[:] = [v.fx, 0.0, v.cx, 0.0, v.fy, v.cy, 0.0, 0.0, 1.0]
    msg.R[:] = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    msg.P[:] = [v.fx, 0.0, v.cx, 0.0, 0.0, v.fy, v.cy, 0.0, 0.0, 0.0, 1.0, 0.0]
    _set_stamp(msg, ctx.get("stamp", 0.0))
    return msg


def _calibration_meta(v: t.CameraIntrinsics) -> dict[str, str]:
    return {"near": repr(float(v.near)), "far": repr(float(v.far))}


def _decode_calibration(msg: CameraCalibration, meta: dict) -> t.CameraIntrinsics:
    return t.CameraIntrinsics(
        width=msg.width,
        height=msg.height,
        fx=msg.K[0],
        fy=msg.K[4],
        cx=msg.K[2],
        cy=msg.K[5],
        near=float(meta.get("near", 0.1)),
        far=float(meta.get("far", 10.0)),
    )


# --- poses and transforms ---------------------------------------------------------------------


def _fill_pose(dst: Any, pose: t.Pose) -> None:
    dst.position.x, dst.position.y, dst.position.z = (float(x) for x in pose.position)
    q = dst.orientation
    q.x, q.y, q.z, q.w = (float(x) for x in pose.quaternion)


def _read_pose(src: Any, frame_id: str) -> t.Pose:
    p, q = src.position, src.orientation
    return t.Pose(np.array([p.x, p.y, p.z]), np.array([q.x, q.y, q.z, q.w]), frame_id)


def _encode_pose(v: t.Pose, ctx: dict) -> PoseInFrame:
    msg = PoseInFrame(frame_id=v.frame_id)
    _fill_pose(msg.pose, v)
    _set_stamp(msg, ctx.get("stamp", 0.0))
    return msg


def _decode_pose(msg: PoseInFrame, meta: dict) -> t.Pose:
    return _read_pose(msg.pose, msg.frame_id)


def _encode_transforms(v: t.Transforms, ctx: dict) -> FrameTransforms:
    msg = FrameTransforms()
    ns = to_ns(v.stamp)
    for child, pose in zip(v.children, v.poses, strict=True):
        tf: FrameTransform = msg.transforms.add(parent_frame_id=pose.frame_id, child_frame_id=child)
        tf.timestamp.seconds, tf.timestamp.nanos = divmod(ns, 1_000_000_000)
        tf.translation.x, tf.translation.y, tf.translation.z = (float(x) for x in pose.position)
        r = tf.rotation
        r.x, r.y, r.z, r.w = (float(x) for x in pose.quaternion)
    return msg


def _decode_transforms(msg: FrameTransforms, meta: dict) -> t.Transforms:
    children, poses, stamp = [], [], 0.0
    for tf in msg.transforms:
        r, p = tf.rotation, tf.translation
        children.append(tf.child_frame_id)
        poses.append(t.Pose(np.array([p.x, p.y, p.z]), np.array([r.x, r.y, r.z, r.w]), tf.parent_frame_id))
        stamp = _stamp(tf)
    return t.Transforms(children=children, poses=poses, stamp=stamp)


# --- point clouds -----------------------------------------------------------------------------

_NUMERIC: dict[np.dtype[Any], int] = {
    np.dtype(np.uint8): PackedElementField.UINT8,
    np.dtype(np.int8): PackedElementField.INT8,
    np.dtype(np.uint16): PackedElementField.UINT16,
    np.dtype(np.int16): PackedElementField.INT16,
    np.dtype(np.uint32): PackedElementField.UINT32,
    np.dtype(np.int32): PackedElementField.INT32,
    np.dtype(np.float32): PackedElementField.FLOAT32,
    np.dtype(np.float64): PackedElementField.FLOAT64,
}
_NUMERIC_DTYPES = {v: k for k, v in _NUMERIC.items()}
_RGB_FIELDS = ("red", "green", "blue")


def _cloud_columns(v: t.PointCloud) -> list[tuple[str, np.ndarray]]:
    """The cloud as named 1-D columns; an (N, k) field `f` becomes columns `f[0]` .. `f[k-1]`."""
    n = len(v)
    xyz = np.asarray(v.xyz, dtype=np.float32).reshape(n, 3)
    cols: list[tuple[str, np.ndarray]] = [("x", xyz[:, 0]), ("y", xyz[:, 1]), ("z", xyz[:, 2])]
    if v.rgb is not None:
        rgb = np.asarray(v.rgb, dtype=np.uint8).reshape(n, 3)
        cols += [(name, rgb[:, i]) for i, name in enumerate(_RGB_FIELDS)]
    for name, arr in v.fields.items():
        arr = np.asarray(arr)
        if "[" in name or name in ("x", "y", "z", *_RGB_FIELDS):
            raise ValueError(f"point field name {name!r} is reserved")
        if arr.dtype.newbyteorder("=") not in _NUMERIC or arr.shape[0] != n or arr.ndim > 2:
            raise TypeError(f"point field {name!r}: need ({n},) or ({n}, k) of a numeric type, got {arr.dtype} {arr.shape}")
        if arr.ndim == 1:
            cols.append((name, arr))
        else:
            cols += [(f"{name}[{i}]", arr[:, i]) for i in range(arr.shape[1])]
    return cols


def _encode_cloud(v: t.PointCloud, ctx: dict) -> FoxPointCloud:
    cols = _cloud_columns(v)
    dtype = np.dtype([(name, col.dtype.newbyteorder("<")) for name, col in cols])
    packed = np.empty(len(v), dtype=dtype)
    for name, col in cols:
        packed[name] = col
    msg = FoxPointCloud(frame_id=v.frame_id, point_stride=dtype.itemsize)
    msg.pose.orientation.w = 1.0
    offsets: Mapping[str, tuple[Any, ...]] = dtype.fields or {}
    for name, _ in cols:
        msg.fields.add(name=name, offset=offsets[name][1], type=_NUMERIC[dtype[name].newbyteorder("=")])
    msg.data = packed.tobytes()
    _set_stamp(msg, v.stamp)
    return msg


def _decode_cloud(msg: FoxPointCloud, meta: dict) -> t.PointCloud:
    names = [f.name for f in msg.fields]
    layout = np.dtype({
        "names": names,
        "formats": [_NUMERIC_DTYPES[f.type].newbyteorder("<") for f in msg.fields],
        "offsets": [f.offset for f in msg.fields],
        "itemsize": msg.point_stride,
    })
    packed = np.frombuffer(msg.data, dtype=layout) if msg.point_stride else np.empty(0, layout)
    col = {name: packed[name].astype(layout[name].newbyteorder("=")) for name in names}
    xyz = np.stack([col.pop("x"), col.pop("y"), col.pop("z")], axis=1)
    rgb = np.stack([col.pop(c) for c in _RGB_FIELDS], axis=1) if "red" in col else None
    fields: dict[str, np.ndarray] = {}
    for name in list(col):
        if name not in col:
            continue
        if "[" not in name:
            fields[name] = col.pop(name)
            continue
        base = name[: name.index("[")]
        parts: list[np.ndarray] = []
        while f"{base}[{len(parts)}]" in col:
            parts.append(col.pop(f"{base}[{len(parts)}]"))
        fields[base] = np.stack(parts, axis=1)
    return t.PointCloud(xyz=xyz, rgb=rgb, fields=fields, frame_id=msg.frame_id, stamp=_stamp(msg))


# --- joints -----------------------------------------------------------------------------------

JOINT_FIELDS = ("velocity", "effort")


def _joint_meta(v: t.JointState) -> dict[str, str]:
    present = [name for name, arr in zip(JOINT_FIELDS, (v.velocities, v.efforts)) if arr is not None]
    return {"joint_fields": ",".join(["position", *present])}


def _encode_joint_state(v: t.JointState, ctx: dict) -> JointStates:
    msg = JointStates()
    n = len(v.names)
    vel = v.velocities if v.velocities is not None else np.zeros(n)
    eff = v.efforts if v.efforts is not None else np.zeros(n)
    for name, q, dq, tau in zip(v.names, v.positions, vel, eff, strict=True):
        msg.joints.add(name=name, position=float(q), velocity=float(dq), effort=float(tau))
    _set_stamp(msg, v.stamp)
    return msg


def _decode_joint_state(msg: JointStates, meta: dict) -> t.JointState:
    present = set(meta.get("joint_fields", "position,velocity,effort").split(","))
    joints = msg.joints
    vel = np.array([j.velocity for j in joints]) if "velocity" in present else None
    eff = np.array([j.effort for j in joints]) if "effort" in present else None
    return t.JointState(
        names=[j.name for j in joints],
        positions=np.array([j.position for j in joints], dtype=np.float64),
        velocities=vel,
        efforts=eff,
        stamp=_stamp(msg),
    )


def _encode_trajectory(v: t.JointTrajectory, ctx: dict) -> pb.JointTrajectory:
    msg = pb.JointTrajectory(kind=v.kind, names=list(v.names))
    encode_array(v.times, msg.times)
    encode_array(v.positions, msg.positions)
    if v.velocities is not None:
        encode_array(v.velocities, msg.velocities)
    if v.efforts is not None:
        encode_array(v.efforts, msg.efforts)
    _set_stamp(msg, v.stamp)
    return msg


def _decode_trajectory(msg: pb.JointTrajectory, meta: dict) -> t.JointTrajectory:
    return t.JointTrajectory(
        kind=msg.kind,
        names=list(msg.names),
        times=decode_array(msg.times),
        positions=decode_array(msg.positions),
        velocities=_opt_array(msg, "velocities"),
        efforts=_opt_array(msg, "efforts"),
        stamp=_stamp(msg),
    )


# --- project messages -------------------------------------------------------------------------


def _encode_tensor(v: t.Tensor, ctx: dict) -> pb.Tensor:
    msg = pb.Tensor(name=v.name)
    encode_array(v.data, msg.array)
    _set_stamp(msg, v.stamp)
    return msg


def _decode_tensor(msg: pb.Tensor, meta: dict) -> t.Tensor:
    return t.Tensor(name=msg.name, data=decode_array(msg.array), stamp=_stamp(msg))


def _encode_mask(v: t.Mask, ctx: dict) -> pb.Mask:
    msg = pb.Mask(camera=v.camera, ground_truth=v.ground_truth)
    encode_array(v.labels, msg.labels)
    _set_stamp(msg, v.stamp)
    return msg


def _decode_mask(msg: pb.Mask, meta: dict) -> t.Mask:
    return t.Mask(camera=msg.camera, labels=decode_array(msg.labels), ground_truth=msg.ground_truth, stamp=_stamp(msg))


def _encode_detections(v: t.Detections, ctx: dict) -> pb.Detections:
    msg = pb.Detections(camera=v.camera)
    for d in v.detections:
        x0, y0, x1, y1 = (float(x) for x in d.box)
        msg.detections.add(x_min=x0, y_min=y0, x_max=x1, y_max=y1, label=d.label, score=float(d.score), prompt=d.prompt)
    _set_stamp(msg, v.stamp)
    return msg


def _decode_detections(msg: pb.Detections, meta: dict) -> t.Detections:
    dets = [
        t.Detection(box=(d.x_min, d.y_min, d.x_max, d.y_max), label=d.label, score=d.score, prompt=d.prompt)
        for d in msg.detections
    ]
    return t.Detections(camera=msg.camera, detections=dets, stamp=_stamp(msg))


def _encode_pose_set(v: t.PoseSet, ctx: dict) -> pb.PoseSet:
    msg = pb.PoseSet(name=v.name, frame_id=v.frame_id)
    encode_array(np.asarray(v.positions, dtype=np.float64).reshape(-1, 3), msg.positions)
    encode_array(np.asarray(v.quaternions, dtype=np.float64).reshape(-1, 4), msg.quaternions)
    for name, arr in v.values.items():
        encode_array(arr, msg.values.add(name=name).array)
    _set_stamp(msg, v.stamp)
    return msg


def _decode_pose_set(msg: pb.PoseSet, meta: dict) -> t.PoseSet:
    return t.PoseSet(
        name=msg.name,
        positions=decode_array(msg.positions),
        quaternions=decode_array(msg.quaternions),
        values={nv.name: decode_array(nv.array) for nv in msg.values},
        frame_id=msg.frame_id,
        stamp=_stamp(msg),
    )


def _encode_transition(v: t.PlannerTransition, ctx: dict) -> pb.PlannerTransition:
    msg = pb.PlannerTransition(previous=v.previous, state=v.state, reason=v.reason)
    _set_stamp(msg, v.stamp)
    return msg


def _decode_transition(msg: pb.PlannerTransition, meta: dict) -> t.PlannerTransition:
    return t.PlannerTransition(previous=msg.previous, state=msg.state, reason=msg.reason, stamp=_stamp(msg))


def _encode_event(v: t.Event, ctx: dict) -> pb.Event:
    msg = pb.Event(kind=v.kind, message=v.message, severity=v.severity)
    for key, value in v.values:
        msg.values.add(key=key, value=float(value))
    _set_stamp(msg, v.stamp)
    return msg


def _one_of(value: str, allowed: tuple[str, ...], what: str) -> Any:
    if value not in allowed:
        raise ValueError(f"{what} {value!r} is not one of {', '.join(allowed)}")
    return value


def _decode_event(msg: pb.Event, meta: dict) -> t.Event:
    values = tuple((kv.key, kv.value) for kv in msg.values)
    severity = _one_of(msg.severity, get_args(t.Severity), "event severity")
    return t.Event(kind=msg.kind, message=msg.message, severity=severity, values=values, stamp=_stamp(msg))


def _encode_stage(v: t.StageRecord, ctx: dict) -> pb.StageRecord:
    msg = pb.StageRecord(
        stage=v.stage,
        status=v.status,
        inputs_digest=v.inputs_digest,
        config_json=v.config_json,
        wall_time_s=v.wall_time_s,
        error=v.error,
        code_version=v.code_version,
    )
    _set_stamp(msg, v.stamp)
    return msg


def _decode_stage(msg: pb.StageRecord, meta: dict) -> t.StageRecord:
    return t.StageRecord(
        stage=msg.stage,
        status=_one_of(msg.status, get_args(t.StageStatus), "stage status"),
        inputs_digest=msg.inputs_digest,
        config_json=msg.config_json,
        wall_time_s=msg.wall_time_s,
        error=msg.error,
        code_version=msg.code_version,
        stamp=_stamp(msg),
    )


def _encode_contacts(v: t.ContactSet, ctx: dict) -> pb.ContactSet:
    msg = pb.ContactSet(body_a=list(v.body_a), body_b=list(v.body_b))
    encode_array(np.asarray(v.positions, dtype=np.float64).reshape(-1, 3), msg.positions)
    encode_array(np.asarray(v.normal_forces, dtype=np.float64).reshape(-1), msg.normal_forces)
    _set_stamp(msg, v.stamp)
    return msg


def _decode_contacts(msg: pb.ContactSet, meta: dict) -> t.ContactSet:
    return t.ContactSet(
        body_a=list(msg.body_a),
        body_b=list(msg.body_b),
        positions=decode_array(msg.positions),
        normal_forces=decode_array(msg.normal_forces),
        stamp=_stamp(msg),
    )


def _encode_outcome(v: t.EpisodeOutcome, ctx: dict) -> pb.EpisodeOutcome:
    msg = pb.EpisodeOutcome(
        success=v.success,
        balls_total=v.balls_total,
        balls_in_pit=v.balls_in_pit,
        failure_mode=v.failure_mode,
        details=v.details,
    )
    _set_stamp(msg, v.stamp)
    return msg


def _decode_outcome(msg: pb.EpisodeOutcome, meta: dict) -> t.EpisodeOutcome:
    return t.EpisodeOutcome(
        success=msg.success,
        balls_total=msg.balls_total,
        balls_in_pit=msg.balls_in_pit,
        failure_mode=msg.failure_mode,
        details=msg.details,
        stamp=_stamp(msg),
    )


# --- the registry -----------------------------------------------------------------------------


@dataclass(frozen=True)
class Codec:
    """How one value type is logged: its protobuf class and the two directions."""

    value_type: type
    message_class: type[Message]
    encode: Callable[[Any, dict], Message]
    decode: Callable[[Message, dict], Any]
    channel_metadata: Callable[[Any], dict[str, str]] = lambda v: {}

    @property
    def schema_name(self) -> str:
        return self.message_class.DESCRIPTOR.full_name


CODECS: tuple[Codec, ...] = (
    Codec(t.Image, RawImage, _encode_image, _decode_image),
    Codec(t.CameraIntrinsics, CameraCalibration, _encode_calibration, _decode_calibration, _calibration_meta),
    Codec(t.Pose, PoseInFrame, _encode_pose, _decode_pose),
    Codec(t.Transforms, FrameTransforms, _encode_transforms, _decode_transforms),
    Codec(t.PointCloud, FoxPointCloud, _encode_cloud, _decode_cloud),
    Codec(t.JointState, JointStates, _encode_joint_state, _decode_joint_state, _joint_meta),
    Codec(t.JointTrajectory, pb.JointTrajectory, _encode_trajectory, _decode_trajectory),
    Codec(t.Tensor, pb.Tensor, _encode_tensor, _decode_tensor),
    Codec(t.Mask, pb.Mask, _encode_mask, _decode_mask),
    Codec(t.Detections, pb.Detections, _encode_detections, _decode_detections),
    Codec(t.PoseSet, pb.PoseSet, _encode_pose_set, _decode_pose_set),
    Codec(t.PlannerTransition, pb.PlannerTransition, _encode_transition, _decode_transition),
    Codec(t.Event, pb.Event, _encode_event, _decode_event),
    Codec(t.StageRecord, pb.StageRecord, _encode_stage, _decode_stage),
    Codec(t.ContactSet, pb.ContactSet, _encode_contacts, _decode_contacts),
    Codec(t.EpisodeOutcome, pb.EpisodeOutcome, _encode_outcome, _decode_outcome),
)
BY_TYPE: dict[type, Codec] = {c.value_type: c for c in CODECS}
BY_SCHEMA: dict[str, Codec] = {c.schema_name: c for c in CODECS}


def codec_for_value(value: Any) -> Codec:
    try:
        return BY_TYPE[type(value)]
    except KeyError:
        raise TypeError(f"{type(value).__name__} is not a loggable value type") from None


def decode(schema_name: str, data: bytes, channel_metadata: dict[str, str]) -> Any:
    """Decode one message's bytes. Raises KeyError for a schema that is not ours."""
    codec = BY_SCHEMA[schema_name]
    try:
        msg = codec.message_class.FromString(data)
    except DecodeError as err:
        raise ValueError(f"corrupt {schema_name} message: {err}") from None
    return codec.decode(msg, channel_metadata)
