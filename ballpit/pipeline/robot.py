"""The Franka Panda: the one description of the robot that the world, the kinematics stage, the
grasp feasibility check and the Rerun view all use.

    model = panda_model()                                  # the URDF of `pybullet_data`, parsed
    arm = PandaArm.load()                                  # the 7 arm joints up to panda_hand
    hand = arm.forward(q)                                  # (B, 4, 4) world_from_hand
    jac, hand = arm.jacobian(q)                            # (B, 6, 7) geometric Jacobian
    poses = model.link_poses(JOINTS, trajectory)           # every link, for a whole series

It holds the joint and link names, the "ready" pose, where the URDF is, one URDF parser (joints
with their limits, link visuals) and one forward kinematics: `SerialChain`, a chain from the
root to one link as numpy arrays, batched over a leading dimension, in float64. The IK calls it
thousands of times per plan on one or a few configurations, so it is a few numpy products per
joint (the joint's axis turned onto z once, so that turning about it mixes two columns); the
view evaluates one chain per link over every logged joint sample. No torch here: the view must
start fast. pytorch-kinematics is the reference the tests hold this to.

The commanded link is `panda_hand`: its fingers close along its y and it approaches along +z.
"""

from __future__ import annotations

import functools
import xml.etree.ElementTree as ElementTree
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import pybullet_data

Joints7 = tuple[float, float, float, float, float, float, float]

ARM_JOINTS = tuple(f"panda_joint{i}" for i in range(1, 8))
FINGER_JOINTS = ("panda_finger_joint1", "panda_finger_joint2")
JOINTS = ARM_JOINTS + FINGER_JOINTS  # the order of every joint vector of the toolkit
HAND_LINK = "panda_hand"
FINGER_LINKS = ("panda_leftfinger", "panda_rightfinger")

# The Panda's usual "ready" pose: hand 0.3 m in front of the base, 0.6 m up, pointing down,
# elbow up, mid-range joints. The world starts there and the kinematics stage returns to it.
READY: Joints7 = (0.0, -0.785398, 0.0, -2.356194, 0.0, 1.570796, 0.785398)

# The gripper, in the panda_hand frame (m), read off the URDF: each finger travels 0..0.04 m
# (so the opening between them is 0..0.08 m); the fingers' base (the palm's face) and their pads.
MAX_FINGER_TRAVEL = 0.04
MAX_GRIPPER_WIDTH = 2 * MAX_FINGER_TRAVEL
PALM_Z = 0.0584
FINGERTIP_Z = 0.1034

JointKind = Literal["revolute", "continuous", "prismatic", "fixed"]


def panda_urdf_path() -> Path:
    """The Panda URDF of `pybullet_data`: the robot every episode is simulated and planned with."""
    return Path(pybullet_data.getDataPath()) / "franka_panda" / "panda.urdf"


def gripper_width_to_fingers(width: np.ndarray) -> np.ndarray:
    """Finger joint positions (..., 2) for an opening `width` (...,): each finger moves half."""
    half = np.clip(np.asarray(width, dtype=np.float64), 0.0, MAX_GRIPPER_WIDTH) / 2.0
    return np.stack([half, half], axis=-1)


# -- rotations (numpy; the view cannot afford scipy's import) ----------------------------------


def rpy_matrix(rpy: Sequence[float]) -> np.ndarray:
    """URDF roll-pitch-yaw (fixed axes x, y, z) as a 3x3 rotation: Rz(yaw) Ry(pitch) Rx(roll)."""
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])


def matrix_to_quaternion(matrices: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotations -> (..., 4) unit quaternions (x, y, z, w).

    Shepperd's method: each rotation is read off through its largest of (w, x, y, z), which keeps
    the division well away from zero for every rotation.
    """
    m = np.asarray(matrices, dtype=np.float64)
    m00, m01, m02 = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    m10, m11, m12 = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    m20, m21, m22 = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    diagonal = np.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], axis=-1)
    candidates = np.stack([  # one row per largest component: w, x, y, z; columns x, y, z, w
        np.stack([m21 - m12, m02 - m20, m10 - m01, diagonal[..., 0]], axis=-1),
        np.stack([diagonal[..., 1], m01 + m10, m02 + m20, m21 - m12], axis=-1),
        np.stack([m01 + m10, diagonal[..., 2], m12 + m21, m02 - m20], axis=-1),
        np.stack([m02 + m20, m12 + m21, diagonal[..., 3], m10 - m01], axis=-1),
    ], axis=-2)
    best = np.argmax(diagonal, axis=-1)[..., None, None]
    q = np.take_along_axis(candidates, best, axis=-2)[..., 0, :]
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def quaternion_to_matrix(quaternions: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions (x, y, z, w), not necessarily unit -> (..., 3, 3) rotations."""
    q = np.asarray(quaternions, dtype=np.float64)
    x, y, z, w = np.moveaxis(q / np.linalg.norm(q, axis=-1, keepdims=True), -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], axis=-1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], axis=-1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], axis=-1),
    ], axis=-2)


# -- the URDF -----------------------------------------------------------------------------------


def _floats(text: str | None, default: str) -> list[float]:
    return [float(v) for v in (text if text is not None else default).split()]


def _origin(element: ElementTree.Element | None) -> np.ndarray:
    """The 4x4 transform of a URDF `<origin xyz rpy>` (identity where absent)."""
    out = np.eye(4)
    if element is not None:
        out[:3, :3] = rpy_matrix(_floats(element.get("rpy"), "0 0 0"))
        out[:3, 3] = _floats(element.get("xyz"), "0 0 0")
    return out


@dataclass(frozen=True, eq=False)
class Joint:
    """A URDF joint: `origin` is parent_from_joint at zero, `axis` the unit motion axis (zero for
    a fixed joint); limits as the URDF gives them (infinite where it gives none)."""

    name: str
    kind: JointKind
    parent: str
    child: str
    origin: np.ndarray
    axis: np.ndarray
    lower: float = -np.inf
    upper: float = np.inf
    velocity: float = np.inf
    effort: float = np.inf

    @staticmethod
    def from_element(element: ElementTree.Element) -> Joint:
        # URDF's default axis is x; fixed joints carry "0 0 0", which is kept as it is.
        axis_element = element.find("axis")
        axis = np.array(_floats(axis_element.get("xyz") if axis_element is not None else None, "1 0 0"))
        norm = np.linalg.norm(axis)
        limit = element.find("limit")
        limits = {}
        for key in ("lower", "upper", "velocity", "effort"):
            text = limit.get(key) if limit is not None else None
            if text is not None:
                limits[key] = float(text)
        return Joint(
            name=element.get("name", ""),
            kind=element.get("type", "fixed"),  # type: ignore[arg-type]
            parent=_child_text(element, "parent"),
            child=_child_text(element, "child"),
            origin=_origin(element.find("origin")),
            axis=axis / norm if norm > 0 else axis,
            **limits,
        )


def _child_text(element: ElementTree.Element, tag: str) -> str:
    found = element.find(tag)
    if found is None or found.get("link") is None:
        raise ValueError(f"URDF joint {element.get('name')!r} has no {tag} link")
    return str(found.get("link"))


@dataclass(frozen=True, eq=False)
class Visual:
    """A link's visual mesh file, its pose in the link frame and its scale."""

    link: str
    mesh_path: Path
    origin: np.ndarray
    scale: np.ndarray


def _visuals(link: ElementTree.Element, base: Path) -> list[Visual]:
    out = []
    for visual in link.findall("visual"):
        mesh = visual.find("geometry/mesh")
        if mesh is None or mesh.get("filename") is None:
            continue
        # pybullet resolves "package://" against the URDF's own folder, and so does the view.
        relative = str(mesh.get("filename")).removeprefix("package://")
        out.append(Visual(link.get("name", ""), base / relative, _origin(visual.find("origin")),
                          np.array(_floats(mesh.get("scale"), "1 1 1"))))
    return out


def _z_to(axis: np.ndarray) -> np.ndarray:
    """A 4x4 rotation taking the z axis to the unit vector `axis`."""
    z = np.array([0.0, 0.0, 1.0])
    v, c = np.cross(z, axis), float(z @ axis)
    out = np.eye(4)
    if np.linalg.norm(v) < 1e-12:
        out[:3, :3] = np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
        return out
    k = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    out[:3, :3] = np.eye(3) + k + k @ k / (1.0 + c)
    return out


@dataclass(frozen=True, eq=False)
class SerialChain:
    """The chain from the root to one link, as numpy arrays: the forward kinematics.

    `before[i]` (4, 4) is the fixed transform from the previous movable joint's frame to movable
    joint i's (its origin, fixed joints folded in), in which the joint moves along or about z (an
    axis given otherwise is turned onto z there, and back in the next transform); `tip` (4, 4)
    the fixed transform from the last movable joint to the end link. `joints` are the movable
    joints in order, with their limits.
    """

    end_link: str
    joints: tuple[Joint, ...]
    before: np.ndarray  # (J, 4, 4)
    tip: np.ndarray  # (4, 4)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(j.name for j in self.joints)

    @property
    def dof(self) -> int:
        return len(self.joints)

    def frames(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """For joints (B, J): the end pose (B, 4, 4), each joint's world axis (B, J, 3) and origin
        (B, J, 3)."""
        q = np.asarray(q, dtype=np.float64).reshape(-1, self.dof)
        batch, count = q.shape[0], self.dof
        axes, origins = np.empty((batch, count, 3)), np.empty((batch, count, 3))
        if count == 0:
            return np.repeat(self.tip[None], batch, axis=0), axes, origins
        cos, sin = np.cos(q), np.sin(q)
        pose = np.repeat(self.before[:1], batch, axis=0)
        for i, joint in enumerate(self.joints):
            if i:
                pose = pose @ self.before[i]
            axes[:, i], origins[:, i] = pose[:, :3, 2], pose[:, :3, 3]
            if joint.kind == "prismatic":
                pose[:, :3, 3] += q[:, i : i + 1] * pose[:, :3, 2]
                continue
            # Turning by q about the frame's z mixes its x and y columns.
            x, y = pose[:, :3, 0].copy(), pose[:, :3, 1].copy()
            c, s = cos[:, i : i + 1], sin[:, i : i + 1]
            pose[:, :3, 0] = c * x + s * y
            pose[:, :3, 1] = c * y - s * x
        return pose @ self.tip, axes, origins

    def forward(self, q: np.ndarray) -> np.ndarray:
        """root_from_end (4, 4) for joints (J,), or (B, 4, 4) for (B, J)."""
        q = np.asarray(q, dtype=np.float64)
        out, _, _ = self.frames(q)
        return out[0] if q.ndim == 1 else out

    def jacobian(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Geometric Jacobian (B, 6, J) in the root frame (linear velocity of the end link's
        origin first, then angular velocity) and the end pose (B, 4, 4), for joints (B, J) of a
        chain of revolute joints."""
        if any(j.kind not in ("revolute", "continuous") for j in self.joints):
            raise ValueError(f"the chain to {self.end_link} has non-revolute joints: no Jacobian modelled")
        pose, axes, origins = self.frames(q)
        arm = pose[:, None, :3, 3] - origins  # (B, J, 3), joint origins to the end link
        # The cross product written out: np.cross costs more than the rest of the chain here.
        linear = np.stack([
            axes[..., 1] * arm[..., 2] - axes[..., 2] * arm[..., 1],
            axes[..., 2] * arm[..., 0] - axes[..., 0] * arm[..., 2],
            axes[..., 0] * arm[..., 1] - axes[..., 1] * arm[..., 0],
        ], axis=2)
        return np.concatenate([linear, axes], axis=2).transpose(0, 2, 1), pose


@dataclass(frozen=True, eq=False)
class RobotModel:
    """A URDF's kinematic tree: `joints` in topological order (every parent before its
    children), and the links' visual meshes."""

    root: str
    joints: tuple[Joint, ...]
    visuals: tuple[Visual, ...]

    @staticmethod
    def from_urdf(text: bytes | str, base_dir: Path) -> RobotModel:
        """Parse URDF `text`; mesh files are resolved against `base_dir` (the URDF's folder)."""
        tree = ElementTree.fromstring(text)
        joints = [Joint.from_element(j) for j in tree.iter("joint")]
        children = {j.child for j in joints}
        root = next(str(link.get("name")) for link in tree.iter("link") if link.get("name") not in children)
        visuals = tuple(v for link in tree.iter("link") for v in _visuals(link, base_dir))
        return RobotModel(root, _topological(root, joints), visuals)

    @staticmethod
    def load(path: Path) -> RobotModel:
        return RobotModel.from_urdf(Path(path).read_bytes(), Path(path).parent)

    @property
    def links(self) -> list[str]:
        """Every link, the root first, then in the joints' order."""
        return [self.root] + [j.child for j in self.joints]

    def chain(self, end_link: str) -> SerialChain:
        """The serial chain from the root to `end_link`."""
        by_child = {j.child: j for j in self.joints}
        if end_link != self.root and end_link not in by_child:
            raise ValueError(f"the robot has no link {end_link!r}")
        path, link = [], end_link
        while link in by_child:
            path.append(by_child[link])
            link = by_child[link].parent
        movable, before, pending = [], [], np.eye(4)
        for joint in reversed(path):
            pending = pending @ joint.origin
            if joint.kind == "fixed":
                continue
            align = _z_to(joint.axis)
            before.append(pending @ align)
            movable.append(joint)
            pending = align.T
        return SerialChain(end_link, tuple(movable), np.array(before).reshape(-1, 4, 4), pending)

    def link_poses(self, names: Sequence[str], positions: np.ndarray) -> dict[str, np.ndarray]:
        """root_from_link (T, 4, 4) of every non-root link for joint `positions` (T, N) named
        `names`. Movable joints that are not named stay at zero."""
        positions = np.asarray(positions, dtype=np.float64)
        if positions.ndim != 2 or positions.shape[1] != len(names):
            raise ValueError(f"joint positions must be (T, {len(names)}), got {positions.shape}")
        column = {n: i for i, n in enumerate(names)}
        count = positions.shape[0]
        out = {}
        for link in self.links[1:]:
            chain = self.chain(link)
            q = np.column_stack([positions[:, column[n]] if n in column else np.zeros(count) for n in chain.names]
                                ) if chain.dof else np.zeros((count, 0))
            out[link] = chain.forward(q.reshape(count, chain.dof))
        return out


def _topological(root: str, joints: list[Joint]) -> tuple[Joint, ...]:
    ordered, frontier = [], [root]
    while frontier:
        link = frontier.pop(0)
        for joint in joints:
            if joint.parent == link:
                ordered.append(joint)
                frontier.append(joint.child)
    return tuple(ordered)


@functools.cache
def panda_model() -> RobotModel:
    """The Panda of `pybullet_data`, parsed once per process (it is a file of the installation)."""
    return RobotModel.load(panda_urdf_path())


@dataclass(frozen=True, eq=False)
class PandaArm:
    """The 7 arm joints of the Panda up to `panda_hand`, with the URDF's limits.

    `lower`/`upper` (7,) are the URDF position limits in rad, `max_velocity` (7,) the URDF
    velocity limits in rad/s; `chain` computes the hand's pose and Jacobian.
    """

    chain: SerialChain
    lower: np.ndarray
    upper: np.ndarray
    max_velocity: np.ndarray

    @staticmethod
    def load(model: RobotModel | None = None) -> PandaArm:
        """The arm of `model` (by default the Panda of `pybullet_data`)."""
        chain = (model or panda_model()).chain(HAND_LINK)
        if chain.names != ARM_JOINTS:
            raise ValueError(f"expected joints {ARM_JOINTS} up to {HAND_LINK}, got {chain.names}")
        lower, upper, velocity = (np.array([getattr(j, k) for j in chain.joints]) for k in ("lower", "upper", "velocity"))
        return PandaArm(chain, lower, upper, velocity)

    @property
    def dof(self) -> int:
        return self.chain.dof

    def forward(self, q: np.ndarray) -> np.ndarray:
        """world_from_hand (4, 4) for joints (7,), or (B, 4, 4) for (B, 7)."""
        return self.chain.forward(q)

    def jacobian(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Geometric Jacobian (B, 6, 7) in the world frame (linear velocity of the hand origin
        first, then angular velocity) and the hand pose (B, 4, 4), for joints (B, 7)."""
        return self.chain.jacobian(np.asarray(q, dtype=np.float64).reshape(-1, self.dof))
