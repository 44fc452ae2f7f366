"""Typed values that flow between the stages and through the episode log.

Every stage input and output is one of these dataclasses of numpy arrays. The log codec
(`ballpit.log.codec`) maps each one to exactly one protobuf message and back, losslessly, so
that a value read from a log is equal (bit for bit in its arrays) to the value written.

Conventions, used everywhere in the project:
- lengths in metres, angles in radians, times in seconds of simulation time;
- a `Pose` is `parent_from_child`: position (3,) and quaternion (x, y, z, w), like PyBullet;
- camera frames follow the optical (OpenCV) convention: x right, y down, z forward;
- `CameraFrame.extrinsics` is `world_from_camera`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from ballpit.log import quaternion

# How a stage call ended: its result is usable, its result says it failed, or it raised.
StageStatus = Literal["ok", "failed", "error"]
# How much an event matters: for the record, worth a look, or the episode cannot succeed.
Severity = Literal["info", "warning", "error"]


def _f64(x, shape: tuple[int, ...]) -> np.ndarray:
    arr = np.asarray(x, dtype=np.float64).reshape(shape)
    return arr


@dataclass(frozen=True)
class Pose:
    """A rigid transform `parent_from_child` in `frame_id` (the parent frame)."""

    position: np.ndarray
    quaternion: np.ndarray  # x, y, z, w
    frame_id: str = "world"

    def __post_init__(self) -> None:
        object.__setattr__(self, "position", _f64(self.position, (3,)))
        object.__setattr__(self, "quaternion", _f64(self.quaternion, (4,)))

    @staticmethod
    def identity(frame_id: str = "world") -> Pose:
        return Pose(np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0]), frame_id)

    @staticmethod
    def from_matrix(matrix: np.ndarray, frame_id: str = "world") -> Pose:
        from scipy.spatial.transform import Rotation

        matrix = np.asarray(matrix, dtype=np.float64)
        quat = Rotation.from_matrix(matrix[:3, :3]).as_quat()
        return Pose(matrix[:3, 3].copy(), quat, frame_id)

    def matrix(self) -> np.ndarray:
        """The 4x4 matrix (SciPy's `Rotation.from_quat(q).as_matrix()` rotation, bit for bit,
        at a tenth of its cost: `quaternion`)."""
        out = np.eye(4)
        out[:3, :3] = quaternion.matrix(quaternion.normalised(self.quaternion))
        out[:3, 3] = self.position
        return out

    def __eq__(self, other: object) -> bool:
        return (
            isinstance(other, Pose)
            and self.frame_id == other.frame_id
            and np.array_equal(self.position, other.position)
            and np.array_equal(self.quaternion, other.quaternion)
        )

    __hash__ = None  # type: ignore[assignment]


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics of a `width` x `height` image, plus the renderer's depth range."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    near: float = 0.1
    far: float = 10.0

    def matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


@dataclass(eq=False)
class CameraFrame:
    """One RGB-D capture. `depth` is metric z in metres (float32, NaN where nothing was hit).

    `gt_mask` is the simulator's instance mask (int32 body ids, -1 for background): ground
    truth, logged as such, and never read by the default pipeline.
    """

    name: str
    rgb: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (H, W) float32 metres
    intrinsics: CameraIntrinsics
    extrinsics: Pose  # world_from_camera, optical convention
    stamp: float = 0.0
    gt_mask: np.ndarray | None = None  # (H, W) int32

    def body_mask(self, body_id: int) -> np.ndarray:
        """(H, W) bool: where the ground-truth mask shows body `body_id`."""
        if self.gt_mask is None:
            raise ValueError(f"camera {self.name} has no ground-truth mask")
        return np.asarray(self.gt_mask == body_id)


@dataclass(eq=False)
class Image:
    """One image of a camera: (H, W, 3) uint8 RGB, (H, W) float32 depth in metres, or an
    (H, W) uint8 / uint16 single-channel image. `frame_id` names the camera's optical frame."""

    frame_id: str
    data: np.ndarray
    stamp: float = 0.0


@dataclass(eq=False)
class Transforms:
    """Poses of named frames at one instant: `poses[i]` is `parent_from_child[i]`
    (the parent is `poses[i].frame_id`)."""

    children: list[str]
    poses: list[Pose]
    stamp: float = 0.0


@dataclass(eq=False)
class Mask:
    """A per-camera segmentation: `labels` (H, W) int32, 0 background, k > 0 instance k."""

    camera: str
    labels: np.ndarray
    ground_truth: bool = False
    stamp: float = 0.0


@dataclass(frozen=True)
class Detection:
    """A box in pixel coordinates (x_min, y_min, x_max, y_max) with its label and score."""

    box: tuple[float, float, float, float]
    label: str
    score: float
    prompt: str = ""


@dataclass(eq=False)
class Detections:
    camera: str
    detections: list[Detection]
    stamp: float = 0.0


@dataclass(eq=False)
class PointCloud:
    """Points in `frame_id`: xyz (N, 3) float32, optional rgb (N, 3) uint8, and named per-point
    fields (each an (N,) or (N, k) array of any dtype)."""

    xyz: np.ndarray
    rgb: np.ndarray | None = None
    fields: dict[str, np.ndarray] = field(default_factory=dict)
    frame_id: str = "world"
    stamp: float = 0.0

    def __len__(self) -> int:
        return int(self.xyz.shape[0])


@dataclass(eq=False)
class Tensor:
    """Any named array: descriptors, energies, raw buffers. dtype and shape travel with it."""

    name: str
    data: np.ndarray
    stamp: float = 0.0


@dataclass(eq=False)
class PoseSet:
    """A set of poses with named per-pose values, e.g. grasp candidates with their energies.

    `positions` (N, 3), `quaternions` (N, 4) xyzw, `values` name -> (N,) float64.
    """

    name: str
    positions: np.ndarray
    quaternions: np.ndarray
    values: dict[str, np.ndarray] = field(default_factory=dict)
    frame_id: str = "world"
    stamp: float = 0.0

    def pose(self, i: int) -> Pose:
        return Pose(self.positions[i], self.quaternions[i], self.frame_id)


def chosen_candidate(candidates: PoseSet, pose: Pose | None = None) -> int | None:
    """Index of the grasp candidate the stage chose: the one its "chosen" value marks, or, in
    logs made before candidates were marked, the one at the logged grasp `pose` (the chosen pose
    is a candidate's, bit for bit); None when neither tells."""
    marked = np.asarray(candidates.values.get("chosen", []))
    if len(marked) and len(marked) == len(candidates.positions) and marked.max() == 1.0:
        return int(np.argmax(marked))
    if pose is not None and len(candidates.positions):
        return int(np.argmin(np.linalg.norm(candidates.positions - pose.position, axis=1)))
    return None


@dataclass(eq=False)
class JointState:
    """Joint names and their positions, velocities and efforts at one instant."""

    names: list[str]
    positions: np.ndarray
    velocities: np.ndarray | None = None
    efforts: np.ndarray | None = None
    stamp: float = 0.0


@dataclass(eq=False)
class JointTrajectory:
    """A time series of joints: `times` (T,), `positions` (T, J), optional velocities and
    efforts (T, J). `kind` says what it is ("planned", "commanded", "measured").

    At sim rate the commanded and measured joints are logged as consecutive blocks of this
    type (`EpisodeWriter.joint_sample`), one message per block rather than per step.
    """

    kind: str
    names: list[str]
    times: np.ndarray
    positions: np.ndarray
    velocities: np.ndarray | None = None
    efforts: np.ndarray | None = None
    stamp: float = 0.0


@dataclass(frozen=True)
class PlannerTransition:
    """The pour state machine entered `state` from `previous` at `stamp`, for `reason`."""

    previous: str
    state: str
    reason: str
    stamp: float = 0.0


@dataclass(frozen=True)
class Event:
    """Something worth finding later: an IK failure, a joint limit, an unexpected contact."""

    kind: str
    message: str
    severity: Severity = "warning"
    values: tuple[tuple[str, float], ...] = ()
    stamp: float = 0.0


@dataclass(eq=False)
class ContactSet:
    """Ground-truth contacts at one instant: body names per pair, points (N, 3), forces (N,)."""

    body_a: list[str]
    body_b: list[str]
    positions: np.ndarray
    normal_forces: np.ndarray
    stamp: float = 0.0


@dataclass(frozen=True)
class StageRecord:
    """What a stage did: its config, a digest of its inputs, its wall time and its status."""

    stage: str
    status: StageStatus
    inputs_digest: str
    config_json: str
    wall_time_s: float
    error: str = ""
    code_version: str = ""
    stamp: float = 0.0


@dataclass(frozen=True)
class EpisodeOutcome:
    """How an episode ended. `failure_mode` is empty on success."""

    success: bool
    balls_total: int
    balls_in_pit: int
    failure_mode: str = ""
    details: str = ""
    stamp: float = 0.0


@dataclass(frozen=True)
class EpisodeCard:
    """Who an episode is: written as metadata at the start of the file."""

    episode_id: str
    kind: str  # "eval" | "demo" | "test" | ...
    object_class: str
    object_instance: str
    seed: int
    yaw: float = 0.0
    num_balls: int = 1
    extra: tuple[tuple[str, str], ...] = ()


LoggedValue = (
    Image
    | Transforms
    | CameraIntrinsics
    | Pose
    | Mask
    | Detections
    | PointCloud
    | Tensor
    | PoseSet
    | JointState
    | JointTrajectory
    | PlannerTransition
    | Event
    | ContactSet
    | StageRecord
    | EpisodeOutcome
)
