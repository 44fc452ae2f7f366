"""The Franka Panda as a batched kinematic chain: forward kinematics, Jacobian and limits.

The chain is built with pytorch-kinematics from the Panda URDF shipped in `pybullet_data`, so that
the planner and the simulator read the same robot description (their FK agrees to about 1e-7 m).
The commanded link is `panda_hand`; its frame has the fingers closing along y and approaching
along +z. Everything here is batched over a leading dimension and computed in float64.
"""

from __future__ import annotations

import contextlib
import io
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


@dataclass(frozen=True, eq=False)
class PandaArm:
    """The 7 arm joints of the Panda up to `panda_hand`, with the URDF's limits.

    `lower`/`upper` (7,) are the URDF position limits in rad, `max_velocity` (7,) the URDF
    velocity limits in rad/s.
    """

    chain: pk.SerialChain
    lower: np.ndarray
    upper: np.ndarray
    max_velocity: np.ndarray

    @staticmethod
    def load(urdf_path: Path | None = None) -> PandaArm:
        """Build the chain from the URDF (by default `panda_urdf_path()`)."""
        text = Path(urdf_path or panda_urdf_path()).read_bytes()
        # The URDF parser reports every tag it does not model (materials, contacts) on stderr;
        # those tags are irrelevant to kinematics, so the noise is swallowed here.
        with contextlib.redirect_stderr(io.StringIO()):
            chain = pk.build_serial_chain_from_urdf(text, HAND_LINK)
        chain = chain.to(dtype=torch.float64)
        if tuple(chain.get_joint_parameter_names()) != ARM_JOINTS:
            raise ValueError(f"{urdf_path}: expected joints {ARM_JOINTS} up to {HAND_LINK}")
        lower, upper = (np.asarray(v, dtype=np.float64) for v in chain.get_joint_limits())
        # pytorch-kinematics gives velocity limits as a (-limit, +limit) pair, like positions.
        velocity = np.asarray(chain.get_joint_velocity_limits()[1], dtype=np.float64)
        return PandaArm(chain, lower, upper, velocity)

    @property
    def dof(self) -> int:
        return len(ARM_JOINTS)

    def forward(self, q: torch.Tensor) -> torch.Tensor:
        """World-from-hand matrices (B, 4, 4) for joint positions (B, 7)."""
        return self.chain.forward_kinematics(q).get_matrix()

    def jacobian(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Geometric Jacobian (B, 6, 7) in the world frame (linear velocity of the hand origin
        first, then angular velocity) and the hand pose (B, 4, 4), from one FK pass."""
        jac, pose = self.chain.jacobian(q, ret_eef_pose=True)
        return jac, pose

    def forward_np(self, q: np.ndarray) -> np.ndarray:
        """`forward` for numpy input (7,) or (B, 7); returns (4, 4) or (B, 4, 4)."""
        q = np.asarray(q, dtype=np.float64)
        out = self.forward(torch.as_tensor(q.reshape(-1, self.dof))).numpy()
        return out[0] if q.ndim == 1 else out
