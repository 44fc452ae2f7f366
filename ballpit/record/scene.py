"""Planning an episode's scene: everything random about its start, drawn from its seed.

    container = container_for(config.world, seed)
    scene = plan_scene(config.world, container, seed)

No simulator here: `plan_scene` draws the container's yaw and the balls' start positions from a
numpy Generator seeded with the episode seed (never a global RNG) into a `Scene`, which is
logged and is, with the config and the container, all that `ballpit.record.world.World` needs
to build the same world, bit for bit.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from ballpit.datasets import shapes
from ballpit.datasets.containers import Container
from ballpit.datasets.external import load_external
from ballpit.datasets.splits import split_container
from ballpit.errors import SceneError
from ballpit.log.types import Pose
from ballpit.record.config import WorldConfig

# PyBullet keeps convex hulls this far apart (their collision margin): a container set exactly on
# the floor starts 1 mm "inside" it and is pushed up; starting it 1 mm up, it starts touching.
# Primitive boxes have their margin inside: they collide at their true faces.
COLLISION_MARGIN = 0.001


@dataclass(frozen=True, eq=False)
class Scene:
    """Everything random about an episode's start: enough, with the config and the container,
    to rebuild the world exactly. Positions are in the world frame."""

    seed: int
    container_yaw: float
    container_position: np.ndarray
    ball_positions: np.ndarray  # (N, 3)
    # "drop": the balls fall from above the container into its opening; "inside": no fall from
    # above clears the handle (a narrow basket under a wide arch), so they start in the cavity.
    ball_start: str = "drop"

    def container_pose(self) -> Pose:
        quat = Rotation.from_euler("z", self.container_yaw).as_quat()
        return Pose(self.container_position, quat)


def _clear_spots(rng: np.random.Generator, container: Container, count: int, margin: float,
                 heights: tuple[float, ...], column: tuple[float, float]) -> np.ndarray:
    """`count` random xy (object frame) over the cavity's box, kept where a point at each of
    `heights` lies at least `margin` inside the cavity and the vertical `column` (z range) over
    it keeps `margin` from every piece."""
    lo, hi = container.cavity.bounds
    xy = rng.uniform(lo[:2], hi[:2], size=(count, 2))
    ok = np.ones(count, dtype=bool)
    for z in heights:
        ok &= container.cavity.contains(np.column_stack([xy, np.full(count, z)]), margin=-margin)
    ok &= ~shapes.column_hits(container.pieces, xy, column, margin)
    return xy[ok]


def _drop_candidates(rng: np.random.Generator, container: Container, radius: float, count: int) -> np.ndarray:
    """Ball centres (object frame, xy only) over the opening whose fall is clear of the walls
    and handle (from the rim up past the handle), and that land inside the cavity with a margin."""
    margin, rim = radius + 0.003, container.rim_height
    return _clear_spots(rng, container, count, margin, (rim - margin - 1e-4,),
                        (rim - radius, container.height + 2 * radius))


def _cavity_candidates(rng: np.random.Generator, container: Container, radius: float, count: int) -> np.ndarray:
    """Ball centres (object frame, xy only) where a ball fits in the cavity, clear of every
    piece from 2 mm above the cavity's floor up to the rim."""
    margin, floor, rim = radius + 0.001, float(container.cavity.bounds[0][2]), container.rim_height
    return _clear_spots(rng, container, count, margin, (floor + margin + 1e-4, rim - margin - 1e-4),
                        (floor + margin + 0.001, rim))


def _ball_starts(rng: np.random.Generator, config: WorldConfig, container: Container) -> tuple[np.ndarray, str]:
    """Start positions (object frame) of the balls and how they start: over the opening, at
    random heights above the container's top ("drop"), or, where no fall from above clears the
    handle, at random heights inside the cavity ("inside"); at least a diameter plus 2 mm apart."""
    r = config.ball_radius
    if config.num_balls == 0:
        return np.zeros((0, 3)), "drop"
    candidates = _drop_candidates(rng, container, r, 4096)
    lo, hi = config.ball_drop_height_range
    base = max(container.height, container.rim_height) + r
    start = "drop"
    if len(candidates) == 0:
        candidates = _cavity_candidates(rng, container, r, 4096)
        floor = float(container.cavity.bounds[0][2])
        # From just above the floor to just below the rim, raised as for drops when crowded.
        start, base, lo, hi = "inside", floor + r + 0.002, 0.0, max(0.0, container.rim_height - floor - 2 * r - 0.004)
    if len(candidates) == 0:
        raise SceneError(f"{container.name}: no place for a ball of radius {r} m in its opening or its cavity")
    placed: list[np.ndarray] = []
    for k in range(config.num_balls):
        # Raise the height window a little after each failed sweep, so many balls always fit.
        for attempt in range(10_000):
            lift = (attempt // 200) * 2 * r
            xy = candidates[rng.integers(len(candidates))]
            point = np.array([xy[0], xy[1], base + rng.uniform(lo, hi) + lift])
            if all(np.linalg.norm(point - q) >= 2 * r + 0.002 for q in placed):
                placed.append(point)
                break
        else:
            raise SceneError(f"{container.name}: no place for ball {k + 1} of {config.num_balls} in its opening or its cavity")
    return np.array(placed).reshape(-1, 3), start


def plan_scene(config: WorldConfig, container: Container, seed: int) -> Scene:
    """Draw the random start of an episode from `seed`: container yaw and ball drop points."""
    rng = np.random.default_rng(seed)
    yaw = float(np.deg2rad(rng.uniform(*config.yaw_range_deg)))
    # Stand the lowest collision surface on the floor (VHACD pieces may reach below the mesh).
    bottom = min(float(piece.vertices[:, 2].min()) - collision_margin(piece) for piece in container.pieces)
    position = np.array(config.container_position, dtype=np.float64) + [0.0, 0.0, -bottom]
    pose = Pose(position, Rotation.from_euler("z", yaw).as_quat()).matrix()
    starts, how = _ball_starts(rng, config, container)
    return Scene(seed=seed, container_yaw=yaw, container_position=position,
                 ball_positions=shapes.apply(pose, starts), ball_start=how)


def collision_margin(piece: shapes.ConvexPiece) -> float:
    """How far outside `piece` the simulator's collision surface lies (see `COLLISION_MARGIN`)."""
    return 0.0 if piece.as_box() is not None else COLLISION_MARGIN


def container_for(config: WorldConfig, episode_seed: int, cache_dir: Path | None = None) -> Container:
    """The container `config` names (see `WorldConfig`) for an episode of `episode_seed`, at
    `config.object_mass` when that is set."""
    if config.object_mesh:
        handle = config.object_handle_frame
        frame = None if handle is None else Pose(handle[:3], handle[3:]).matrix()
        container = load_external(config.object_mesh, config.object_scale, config.object_upright_rpy_deg,
                                  object_class=config.object_class, handle_frame=frame, up_axis=config.object_up_axis,
                                  decomposition=config.decomposition, coacd_threshold=config.coacd_threshold,
                                  vhacd_resolution=config.vhacd_resolution, cache_dir=cache_dir)
    else:
        index = episode_seed if config.object_instance is None else config.object_instance
        container = split_container(config.object_split, config.object_class, index, config.object_sizes)
    if config.object_mass is None:
        return container
    return replace(container, mass_properties=container.mass_properties.with_mass(config.object_mass))


