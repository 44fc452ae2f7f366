"""The Franka Panda as a batched kinematic chain: forward kinematics, Jacobian and limits.

The chain is built with pytorch-kinematics from the Panda URDF shipped in `pybullet_data`, so that
the planner and the simulator read the same robot description (their FK agrees to about 1e-7 m).
The commanded link is `panda_hand`; its frame has the fingers closing along y and approaching
along +z. Everything here is batched over a leading dimension and computed in float64.

The IK loop calls forward kinematics and the Jacobian thousands of times per plan on one or a few
configurations, where pytorch-kinematics' per-call overhead dominates; `forward_np` and
`jacobian_np` compute the same chain (the joint origins and axes of the same URDF, read once)
with a few numpy products instead, about ten times faster at that size. The torch methods are
the reference the tests hold them to.
"""

from __future__ import annotations

import contextlib
import io
import xml.etree.ElementTree as ElementTree
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pybullet_data
import pytorch_kinematics as pk
import torch

ARM_JOINTS = tuple(f"panda_joint{i}" for i in range(1, 8))
FINGER_JOINTS = ("panda_finger_joint1", "panda_finger_joint2")
HAND_LINK = "panda_hand"
# Each finger travels 0..0.04 m (URDF), so the opening between them is 0..0.08 m.
MAX_GRIPPER_WIDTH = 0.08


def panda_urdf_path() -> Path:
    """The Panda URDF of `pybullet_data` (the same file the PyBullet world loads)."""
    return Path(pybullet_data.getDataPath()) / "franka_panda" / "panda.urdf"


def gripper_width_to_fingers(width: np.ndarray) -> np.ndarray:
    """Finger joint positions (..., 2) for an opening `width` (...,): each finger moves half."""
    half = np.clip(np.asarray(width, dtype=np.float64), 0.0, MAX_GRIPPER_WIDTH) / 2.0
    return np.stack([half, half], axis=-1)


def _origin(joint: ElementTree.Element) -> np.ndarray:
    """A URDF joint's <origin> as a 4x4 transform (rpy: fixed-axis roll, pitch, yaw)."""
    origin = joint.find("origin")
    xyz = np.array([float(v) for v in (origin.get("xyz", "0 0 0") if origin is not None else "0 0 0").split()])
    r, p, y = (float(v) for v in (origin.get("rpy", "0 0 0") if origin is not None else "0 0 0").split())
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    out = np.eye(4)
    out[:3, :3] = np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])
    out[:3, 3] = xyz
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
class NumpyChain:
    """The serial chain as numpy arrays: `before[i]` (4, 4) the fixed transform from the previous
    joint's frame to revolute joint i's (its origin, fixed joints folded in), in which the joint
    turns about z (an axis given otherwise is turned onto z there, and back in the next
    transform); `tip` (4, 4) the fixed transform from the last joint to the end link."""

    before: np.ndarray  # (J, 4, 4)
    tip: np.ndarray  # (4, 4)

    @staticmethod
    def from_urdf(text: bytes, end_link: str) -> tuple[NumpyChain, list[str]]:
        """The chain from the URDF root to `end_link` and its revolute joints' names, in order."""
        joints = {j.find("child").get("link"): j for j in ElementTree.fromstring(text).iter("joint")}
        path, link = [], end_link
        while link in joints:
            path.append(joints[link])
            link = joints[link].find("parent").get("link")
        before, names, pending = [], [], np.eye(4)
        for joint in reversed(path):
            pending = pending @ _origin(joint)
            kind = joint.get("type")
            if kind == "fixed":
                continue
            if kind != "revolute":
                raise ValueError(f"joint {joint.get('name')}: only revolute and fixed joints are modelled")
            axis = np.array([float(v) for v in joint.find("axis").get("xyz").split()])
            align = _z_to(axis / np.linalg.norm(axis))
            before.append(pending @ align)
            names.append(joint.get("name"))
            pending = align.T
        return NumpyChain(np.array(before), pending), names

    def frames(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """For joints (B, J): the end pose (B, 4, 4), each joint's world axis (B, J, 3) and origin
        (B, J, 3)."""
        batch, count = q.shape[0], len(self.before)
        cos, sin = np.cos(q), np.sin(q)
        axes, origins = np.empty((batch, count, 3)), np.empty((batch, count, 3))
        pose = np.repeat(self.before[:1], batch, axis=0)
        for i in range(count):
            if i:
                pose = pose @ self.before[i]
            axes[:, i], origins[:, i] = pose[:, :3, 2], pose[:, :3, 3]
            # Turning by q about the frame's z mixes its x and y columns.
            x, y = pose[:, :3, 0].copy(), pose[:, :3, 1].copy()
            c, s = cos[:, i : i + 1], sin[:, i : i + 1]
            pose[:, :3, 0] = c * x + s * y
            pose[:, :3, 1] = c * y - s * x
        return pose @ self.tip, axes, origins


@dataclass(frozen=True, eq=False)
class PandaArm:
    """The 7 arm joints of the Panda up to `panda_hand`, with the URDF's limits.

    `lower`/`upper` (7,) are the URDF position limits in rad, `max_velocity` (7,) the URDF
    velocity limits in rad/s; `chain` the pytorch-kinematics chain, `fast` the same chain in numpy.
    """

    chain: pk.SerialChain
    lower: np.ndarray
    upper: np.ndarray
    max_velocity: np.ndarray
    fast: NumpyChain

    @staticmethod
    def load(urdf_path: Path | None = None) -> PandaArm:
        """Build the chain from the URDF (by default `panda_urdf_path()`)."""
        text = Path(urdf_path or panda_urdf_path()).read_bytes()
        # The URDF parser reports every tag it does not model (materials, contacts) on stderr;
        # those tags are irrelevant to kinematics, so the noise is swallowed here.
        with contextlib.redirect_stderr(io.StringIO()):
            chain = pk.build_serial_chain_from_urdf(text, HAND_LINK)
        chain = chain.to(dtype=torch.float64)
        fast, names = NumpyChain.from_urdf(text, HAND_LINK)
        if tuple(chain.get_joint_parameter_names()) != ARM_JOINTS or tuple(names) != ARM_JOINTS:
            raise ValueError(f"{urdf_path}: expected joints {ARM_JOINTS} up to {HAND_LINK}")
        lower, upper = (np.asarray(v, dtype=np.float64) for v in chain.get_joint_limits())
        # pytorch-kinematics gives velocity limits as a (-limit, +limit) pair, like positions.
        velocity = np.asarray(chain.get_joint_velocity_limits()[1], dtype=np.float64)
        return PandaArm(chain, lower, upper, velocity, fast)

    @property
    def dof(self) -> int:
        return len(ARM_JOINTS)

    def forward(self, q: torch.Tensor) -> torch.Tensor:
        """World-from-hand matrices (B, 4, 4) for joint positions (B, 7) (`forward_np`)."""
        return torch.from_numpy(self.forward_np(q.detach().cpu().numpy().reshape(-1, self.dof)))

    def jacobian(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Geometric Jacobian (B, 6, 7) in the world frame (linear velocity of the hand origin
        first, then angular velocity) and the hand pose (B, 4, 4), from one FK pass
        (`jacobian_np`)."""
        jac, pose = self.jacobian_np(q.detach().cpu().numpy())
        return torch.from_numpy(jac), torch.from_numpy(pose)

    def jacobian_reference(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """`jacobian` computed by pytorch-kinematics, the reference of the numpy chain."""
        jac, pose = self.chain.jacobian(q, ret_eef_pose=True)
        return jac, pose

    def forward_np(self, q: np.ndarray) -> np.ndarray:
        """`forward` in numpy, for (7,) or (B, 7); returns (4, 4) or (B, 4, 4)."""
        q = np.asarray(q, dtype=np.float64)
        out, _, _ = self.fast.frames(q.reshape(-1, self.dof))
        return out[0] if q.ndim == 1 else out

    def jacobian_np(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """`jacobian` in numpy, for joints (B, 7): (B, 6, 7) and the hand pose (B, 4, 4)."""
        pose, axes, origins = self.fast.frames(np.asarray(q, dtype=np.float64).reshape(-1, self.dof))
        arm = pose[:, None, :3, 3] - origins  # (B, J, 3), joint origins to the hand
        # The cross product written out: np.cross costs more than the rest of the chain here.
        linear = np.stack([
            axes[..., 1] * arm[..., 2] - axes[..., 2] * arm[..., 1],
            axes[..., 2] * arm[..., 0] - axes[..., 0] * arm[..., 2],
            axes[..., 0] * arm[..., 1] - axes[..., 1] * arm[..., 0],
        ], axis=2)
        return np.concatenate([linear, axes], axis=2).transpose(0, 2, 1), pose
