"""The robot in the view: link meshes once, link poses by forward kinematics at every joint sample."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rerun as rr

from ballpit.log import topics
from ballpit.log.reader import LoggedMessage
from ballpit.pipeline.robot import (
    matrix_to_quaternion,
    panda_model,
    panda_urdf_path,
)
from ballpit.replay.view.columns import sim_time
from ballpit.replay.view.robot_meshes import LinkMesh, link_meshes


@dataclass(frozen=True, eq=False)
class JointSeries:
    """Joint samples gathered from trajectory blocks: times (T,), positions (T, J) by `names`
    (NaN where a block did not carry a joint)."""

    names: list[str]
    times: np.ndarray
    positions: np.ndarray


def joint_series(messages: list[LoggedMessage]) -> JointSeries | None:
    blocks = [m.value for m in messages]
    if not blocks:
        return None
    names = list(dict.fromkeys(n for b in blocks for n in b.names))
    column = {n: i for i, n in enumerate(names)}
    times = np.concatenate([b.times for b in blocks])
    positions = np.full((len(times), len(names)), np.nan)
    row = 0
    for b in blocks:
        positions[row : row + len(b.times), [column[n] for n in b.names]] = b.positions
        row += len(b.times)
    return JointSeries(names, times, positions)


def initial_state(by_topic: dict[str, list[LoggedMessage]]) -> JointSeries | None:
    found = by_topic.get(topics.INITIAL_STATE)
    if not found:
        return None
    state = found[-1].value
    return JointSeries(list(state.names), np.array([found[-1].time]), np.asarray(state.positions)[None])


def home_series(config: dict) -> JointSeries:
    """The configured home pose at time 0: where the robot stands when no joints were logged."""
    home = config.get("world", {}).get("robot_home", ())
    names = [f"panda_joint{i + 1}" for i in range(len(home))]
    return JointSeries(names, np.zeros(1), np.asarray(home, dtype=np.float64).reshape(1, -1))


def robot_meshes(cache_dir: Path | None) -> dict[str, LinkMesh]:
    """The Panda's link meshes (`robot_meshes.link_meshes`), loaded once per recording."""
    return link_meshes(panda_urdf_path(), cache_dir)


def log_robot(rec: rr.RecordingStream, root: str, joints: JointSeries, meshes: dict[str, LinkMesh]) -> None:
    """Link meshes once, static; link poses by FK at every joint sample."""
    for link, mesh in meshes.items():
        rec.log(f"{root}/{link}", rr.Mesh3D(vertex_positions=mesh.vertices, triangle_indices=mesh.triangles,
                                           vertex_normals=mesh.normals, vertex_colors=mesh.colors), static=True)
    # A joint some block did not carry is drawn at zero rather than leaving its link behind.
    poses = panda_model().link_poses(joints.names, np.nan_to_num(joints.positions))
    for link, matrices in poses.items():
        rotations = matrix_to_quaternion(matrices[:, :3, :3])
        rec.send_columns(f"{root}/{link}", indexes=[sim_time(joints.times)],
                         columns=rr.Transform3D.columns(translation=matrices[:, :3, 3], quaternion=rotations))
