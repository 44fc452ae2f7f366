"""Procedural containers: each instance is a deterministic function of (class, seed).

Classes: the three evaluation classes of the paper, `mug` (cylindrical body, C-shaped side
handle), `basket` (box or round body, arched handle over the opening) and `bowl` (wide shallow
flared body, flat side handle), plus three training extras without a handle (`cup`, `bottle`,
`box`) that add shape diversity to the occupancy data.

The object frame of every container: origin at the centre of the bottom face, z up, the handle
(where there is one) on the +x side (baskets: the arch spans the y axis over the opening).

Geometry is a union of convex pieces (`ballpit.datasets.shapes`): the simulator uses them as its
collision shapes (so the inside stays hollow and a ball dropped in stays in), and `occupancy` tests
points against the same pieces, so training labels and physics agree exactly.

Grasp frames are poses of the gripper's end-effector (EE) frame in the object frame, with the
axes of the Panda hand (`panda_hand`): y is the closing direction of the fingers, z the approach
direction, x = y cross z. The EE origin is the point between the finger pads that should sit on
the handle's centre line; the `panda_hand` link is at EE * translate(hand_offset), with
`hand_offset` = (0, 0, -0.1) as in `KinematicsConfig` (the finger pads reach 0.058-0.112 m along
the hand's z). Each frame lists its symmetries: the parallel-jaw gripper grasps the same way
turned by 180 degrees about its approach axis. Handles are strips at most 3 cm wide across the
closing direction, so they fit the Panda's 8 cm opening, and leave at least 5 mm between the
fingers and the body.
"""

from __future__ import annotations

import zlib
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import trimesh

from ballpit.datasets import shapes
from ballpit.datasets.cavity import Cavity
from ballpit.datasets.shapes import ConvexPiece

EVAL_CLASSES = ("mug", "basket", "bowl")
EXTRA_CLASSES = ("cup", "bottle", "box")
CLASSES = EVAL_CLASSES + EXTRA_CLASSES

WALL_SEGMENTS = 24
# Half the x extent of a Panda finger (0.0105 m) plus 5 mm of clearance to the body.
FINGER_CLEARANCE = 0.0155
# The size ranges an instance's dimensions are drawn from: the bounds (metres) of the uniform draws
# of each class's dimensions (the extras cup, bottle and box have one range, in their generators).
# "compact" is the library before it was widened (mugs up to 11.5 cm tall, bowls up to 17 cm,
# baskets up to 18 cm), what every log recorded before then was made with; "real" spans the sizes
# of real containers (mugs up to 15 cm tall and about 19 cm across with the handle, bowls up to
# 25 cm, baskets up to 33 cm). Both draw the same numbers in the same order onto ranges with the
# same low ends, so instance (class, seed) of one is the other's stretched where a range differs.
SIZE_RANGES: dict[str, dict[str, dict[str, tuple[float, float]]]] = {
    "compact": {
        "mug": {"radius": (0.036, 0.048), "height": (0.08, 0.115), "handle_depth": (0.028, 0.040),
                "handle_span": (0.045, 0.065)},
        "basket": {"height": (0.06, 0.10), "half_x": (0.055, 0.085), "half_y": (0.045, 0.07),
                   "radius": (0.05, 0.075), "rise": (0.07, 0.12)},
        "bowl": {"radius_top": (0.065, 0.085), "height": (0.045, 0.065)},
    },
    "real": {
        "mug": {"radius": (0.036, 0.065), "height": (0.08, 0.15), "handle_depth": (0.028, 0.045),
                "handle_span": (0.045, 0.085)},
        "basket": {"height": (0.06, 0.14), "half_x": (0.055, 0.16), "half_y": (0.045, 0.12),
                   "radius": (0.05, 0.12), "rise": (0.07, 0.15)},
        "bowl": {"radius_top": (0.065, 0.125), "height": (0.045, 0.085)},
    },
}

SIZES = tuple(SIZE_RANGES)

# A parallel-jaw grasp turned by 180 degrees about the approach axis is the same grasp.
FLIP_ABOUT_APPROACH = np.diag([-1.0, -1.0, 1.0, 1.0])


@dataclass(frozen=True, eq=False)
class GraspFrame:
    """A target pose of the EE frame in the object frame, and its symmetries.

    `symmetries` (K, 4, 4) are transforms `grasp_from_equivalent`, identity first, so that
    `object_from_grasp @ symmetries[k]` are all equally good grasps.
    """

    name: str
    object_from_grasp: np.ndarray
    symmetries: np.ndarray = field(default_factory=lambda: np.stack([np.eye(4), FLIP_ABOUT_APPROACH]))

    def equivalents(self) -> np.ndarray:
        """All equivalent EE poses in the object frame, (K, 4, 4)."""
        return self.object_from_grasp @ self.symmetries


@dataclass(frozen=True, eq=False)
class MassProperties:
    """Mass (kg), centre of mass (3,) and inertia tensor about it (3, 3), in the object frame."""

    mass: float
    com: np.ndarray
    inertia: np.ndarray

    def with_mass(self, mass: float) -> MassProperties:
        """The same body at another mass: the same centre of mass, the inertia scaled with it
        (a uniform change of density)."""
        return MassProperties(float(mass), self.com, self.inertia * (mass / self.mass))


@dataclass(frozen=True, eq=False)
class Container:
    """One container instance: geometry, mass, grasp frames and the cavity balls belong in.

    `pieces` are the convex collision pieces; `cavity` is the region a ball's centre must lie in
    to count as inside the container (a convex piece for procedural containers, voxels found by
    ray casts for meshes, `ballpit.datasets.cavity`); `grasps` maps a target name ("handle",
    "rim") to its grasp frames; `params` the sampled dimensions (metres), for logs; `info` what
    the episode card records about where the container came from (external meshes: the up axis,
    the decomposition).
    """

    object_class: str
    seed: int
    name: str
    pieces: tuple[ConvexPiece, ...]
    cavity: Cavity
    mass_properties: MassProperties
    grasps: dict[str, tuple[GraspFrame, ...]]
    params: dict[str, float]
    rgba: tuple[float, float, float, float] = (0.8, 0.8, 0.8, 1.0)
    visual: trimesh.Trimesh | None = None
    info: tuple[tuple[str, str], ...] = ()

    def visual_mesh(self) -> trimesh.Trimesh:
        """The mesh to render: the given one, else the union (concatenation) of the pieces."""
        if self.visual is not None:
            return self.visual
        return trimesh.util.concatenate([piece.mesh() for piece in self.pieces])

    def occupancy(self, points: np.ndarray) -> np.ndarray:
        """True for points (N, 3) in the object frame that lie inside the container's material."""
        return shapes.union_contains(self.pieces, points)

    def in_cavity(self, points: np.ndarray) -> np.ndarray:
        """True for points (N, 3) in the object frame inside the cavity."""
        return self.cavity.contains(points)

    @property
    def height(self) -> float:
        return float(max(piece.vertices[:, 2].max() for piece in self.pieces))

    @property
    def rim_height(self) -> float:
        """The top of the cavity."""
        return float(self.cavity.bounds[1][2])


@dataclass(frozen=True)
class _Shape:
    pieces: list[ConvexPiece]
    cavity: ConvexPiece
    grasps: dict[str, tuple[GraspFrame, ...]]
    params: dict[str, float]


# Densities (kg/m^3): glazed ceramic for mugs, bowls and cups, plastic for the rest.
_DENSITY = {"mug": 1800.0, "basket": 800.0, "bowl": 1800.0, "cup": 1800.0, "bottle": 1200.0, "box": 800.0}
_RGBA = {
    "mug": (0.85, 0.25, 0.2, 1.0),
    "basket": (0.75, 0.55, 0.3, 1.0),
    "bowl": (0.25, 0.45, 0.8, 1.0),
    "cup": (0.9, 0.85, 0.7, 1.0),
    "bottle": (0.3, 0.7, 0.4, 1.0),
    "box": (0.6, 0.6, 0.65, 1.0),
}


def top_down_frame(position: np.ndarray, closing: np.ndarray, name: str) -> GraspFrame:
    """A grasp approaching straight down (EE z = -z), fingers closing along the horizontal
    `closing` direction."""
    y = np.asarray(closing, dtype=np.float64)
    y = y / np.linalg.norm(y)
    z = np.array([0.0, 0.0, -1.0])
    frame = np.eye(4)
    frame[:3, :3] = np.column_stack([np.cross(y, z), y, z])
    frame[:3, 3] = position
    return GraspFrame(name, frame)


def round_rim_grasps(radius: float, top: float, avoid_x: bool, count: int = 8) -> tuple[GraspFrame, ...]:
    """Top-down grasps across a round wall at `radius` (its centre line), pads 12 mm below the
    rim; `avoid_x` leaves out those within 45 degrees of the +x handle."""
    frames = []
    for theta in np.arange(count) * 2.0 * np.pi / count + np.pi / count:
        if avoid_x and abs(np.angle(np.exp(1j * theta))) < np.pi / 4:
            continue
        radial = np.array([np.cos(theta), np.sin(theta), 0.0])
        frames.append(top_down_frame(radial * radius + [0.0, 0.0, top - 0.012], radial, "rim"))
    return tuple(frames)


def _round_body(rng: np.random.Generator, r_bottom: float, r_top: float, height: float) -> tuple:
    wall = rng.uniform(0.004, 0.006)
    floor = rng.uniform(0.006, 0.009)
    # The walls stand on the floor piece, which spans the whole footprint: resting, the container
    # touches the ground with that one piece, one contact manifold instead of one per wall sector
    # (the contact solver's cost grows with the contact points). The union, hence the occupancy,
    # is the same as with walls down to the ground.
    r_floor = r_bottom + (r_top - r_bottom) * floor / height
    pieces = shapes.ring((r_floor - wall, r_top - wall), (r_floor, r_top), (floor, height), WALL_SEGMENTS)
    pieces.append(shapes.frustum((r_bottom, r_floor), (0.0, floor), WALL_SEGMENTS))
    # The cavity's corners match the wall sectors' inner chords.
    cavity = shapes.frustum((r_floor - wall, r_top - wall), (floor, height), WALL_SEGMENTS)
    return pieces, cavity, wall, floor


def _c_handle_path(x0: float, depth: float, z_top: float, z_bottom: float) -> np.ndarray:
    """A C (rounded rectangle open towards -x) in the xz plane, from (x0, z_top) around to
    (x0, z_bottom), its outer bar at x0 + depth."""
    rc = min(0.6 * (depth - 0.005), 0.3 * (z_top - z_bottom))
    corner = np.linspace(0.0, np.pi / 2, 4)
    top = np.column_stack([x0 + depth - rc + rc * np.sin(corner), z_top - rc + rc * np.cos(corner)])
    bottom = np.column_stack([x0 + depth - rc + rc * np.cos(corner), z_bottom + rc - rc * np.sin(corner)])
    xz = np.vstack([[x0, z_top], top, bottom, [x0, z_bottom]])
    return np.column_stack([xz[:, 0], np.zeros(len(xz)), xz[:, 1]])


def _mug(rng: np.random.Generator, size: dict[str, tuple[float, float]]) -> _Shape:
    radius = rng.uniform(*size["radius"])
    height = rng.uniform(*size["height"])
    pieces, cavity, wall, floor = _round_body(rng, radius, radius, height)
    thick = rng.uniform(0.007, 0.010)
    width = rng.uniform(0.012, 0.020)
    depth = rng.uniform(*size["handle_depth"])
    z_top = height - rng.uniform(0.010, 0.022)
    z_bottom = max(z_top - rng.uniform(*size["handle_span"]), floor + 0.012)
    # Start inside the wall so the strip is welded to it, but stop short of the cavity.
    x0 = radius - wall / 2 + thick / 2
    pieces += shapes.strip_chain(_c_handle_path(x0, depth + wall / 2 - thick / 2, z_top, z_bottom),
                                 np.array([0.0, 1.0, 0.0]), thick, width)
    handle = top_down_frame(np.array([radius + FINGER_CLEARANCE, 0.0, z_top]), np.array([0.0, 1.0, 0.0]), "handle")
    params = {"radius": radius, "height": height, "wall": wall, "floor": floor, "handle_thickness": thick,
                  "handle_width": width, "handle_depth": depth, "handle_top": z_top, "handle_bottom": z_bottom}
    grasps = {"handle": (handle,), "rim": round_rim_grasps(radius - wall / 2, height, avoid_x=True)}
    return _Shape(pieces, cavity, grasps, params)


def _arch_path(half_span: float, base: float, rise: float, segments: int = 12) -> np.ndarray:
    """A half ellipse in the yz plane from (-half_span, base) over (0, base + rise)."""
    theta = np.linspace(np.pi, 0.0, segments + 1)
    return np.column_stack([np.zeros(segments + 1), half_span * np.cos(theta), base + rise * np.sin(theta)])


def arch_side_grasps(half_span: float, base: float, rise: float, segments: int = 12) -> tuple[GraspFrame, ...]:
    """Grasps across the sides of an arch (`_arch_path`'s half ellipse in the yz plane, the strip
    across x): at every vertex of the path but its top and the two at each foot (where the open
    hand would touch the rim), each approaching along the arch's inward normal there, the fingers
    closing across the strip (along x), as the top's grasp does straight down. A basket's handle
    is the whole arch: a grasp on its side holds it as one on its top does (a 33 cm basket's arch
    is half a metre long)."""
    theta = np.linspace(np.pi, 0.0, segments + 1)[2:-2]
    frames = []
    for k, angle in enumerate(theta):
        if 2 * k + 4 == segments:  # the top
            continue
        c, s = np.cos(angle), np.sin(angle)
        outward = np.array([0.0, c / half_span, s / rise])
        z = -outward / np.linalg.norm(outward)
        y = np.array([1.0, 0.0, 0.0])
        frame = np.eye(4)
        frame[:3, :3] = np.column_stack([np.cross(y, z), y, z])
        frame[:3, 3] = (0.0, half_span * c, base + rise * s)
        frames.append(GraspFrame("handle", frame))
    return tuple(frames)


def _box_body(rng: np.random.Generator, half_x: float, half_y: float, height: float) -> tuple:
    wall = rng.uniform(0.004, 0.006)
    floor = rng.uniform(0.006, 0.009)
    ox, oy = half_x + wall, half_y + wall
    # As for round bodies, the walls stand on the floor slab, the only piece touching the ground.
    z, hz = (floor + height) / 2, (height - floor) / 2
    pieces = [
        shapes.box((0.0, 0.0, floor / 2), (ox, oy, floor / 2)),
        shapes.box((half_x + wall / 2, 0.0, z), (wall / 2, oy, hz)),
        shapes.box((-half_x - wall / 2, 0.0, z), (wall / 2, oy, hz)),
        shapes.box((0.0, half_y + wall / 2, z), (half_x, wall / 2, hz)),
        shapes.box((0.0, -half_y - wall / 2, z), (half_x, wall / 2, hz)),
    ]
    cavity = shapes.box((0.0, 0.0, (floor + height) / 2), (half_x, half_y, (height - floor) / 2))
    return pieces, cavity, wall, floor


def _box_rim_grasps(half_x: float, half_y: float, wall: float, height: float) -> tuple[GraspFrame, ...]:
    """Top-down grasps across the middle of the two x walls and at the quarter points of the two
    y walls (the middle of a y wall carries the arch of a basket)."""
    z = height - 0.012
    frames = [top_down_frame(np.array([s * (half_x + wall / 2), 0.0, z]), np.array([1.0, 0.0, 0.0]), "rim")
              for s in (-1.0, 1.0)]
    frames += [
        top_down_frame(np.array([sx * half_x / 2, sy * (half_y + wall / 2), z]), np.array([0.0, 1.0, 0.0]), "rim")
        for sx in (-1.0, 1.0)
        for sy in (-1.0, 1.0)
    ]
    return tuple(frames)


def _basket(rng: np.random.Generator, size: dict[str, tuple[float, float]]) -> _Shape:
    height = rng.uniform(*size["height"])
    if rng.uniform() < 0.5:
        half_x, half_y = rng.uniform(*size["half_x"]), rng.uniform(*size["half_y"])
        pieces, cavity, wall, floor = _box_body(rng, half_x, half_y, height)
        rim = _box_rim_grasps(half_x, half_y, wall, height)
        params = {"round": 0.0, "half_x": half_x, "half_y": half_y}
    else:
        radius = rng.uniform(*size["radius"])
        pieces, cavity, wall, floor = _round_body(rng, radius, radius, height)
        half_y = radius - wall
        rim = round_rim_grasps(radius - wall / 2, height, avoid_x=False)
        params = {"round": 1.0, "radius": radius}
    thick = rng.uniform(0.006, 0.010)
    width = rng.uniform(0.015, 0.030)
    rise = rng.uniform(*size["rise"])
    # The arch's feet sink 8 mm into the wall tops, on the walls' centre lines.
    base = height - 0.008
    pieces += shapes.strip_chain(_arch_path(half_y + wall / 2, base, rise + 0.008), np.array([1.0, 0.0, 0.0]),
                                 thick, width)
    # The top's grasp first (`episode.grasp=ground_truth` takes the first), then the sides'.
    handle = (top_down_frame(np.array([0.0, 0.0, height + rise]), np.array([1.0, 0.0, 0.0]), "handle"),
              *arch_side_grasps(half_y + wall / 2, base, rise + 0.008))
    params.update(height=height, wall=wall, floor=floor, handle_thickness=thick, handle_width=width, handle_rise=rise)
    return _Shape(pieces, cavity, {"handle": handle, "rim": rim}, params)


def _bowl(rng: np.random.Generator, size: dict[str, tuple[float, float]]) -> _Shape:
    r_top = rng.uniform(*size["radius_top"])
    r_bottom = r_top * rng.uniform(0.55, 0.7)
    height = rng.uniform(*size["height"])
    pieces, cavity, wall, floor = _round_body(rng, r_bottom, r_top, height)
    thick = rng.uniform(0.008, 0.012)
    width = rng.uniform(0.02, 0.03)
    length = rng.uniform(0.055, 0.08)
    # A flat tab flush with the rim, starting inside the wall's top.
    z = height - thick / 2
    path = np.array([[r_top - wall / 2 + thick / 2, 0.0, z], [r_top + length, 0.0, z]])
    pieces += shapes.strip_chain(path, np.array([0.0, 1.0, 0.0]), thick, width)
    grasp_x = r_top + max(FINGER_CLEARANCE, 0.6 * length)
    handle = top_down_frame(np.array([grasp_x, 0.0, z]), np.array([0.0, 1.0, 0.0]), "handle")
    params = {"radius_top": r_top, "radius_bottom": r_bottom, "height": height, "wall": wall, "floor": floor,
                  "handle_thickness": thick, "handle_width": width, "handle_length": length}
    grasps = {"handle": (handle,), "rim": round_rim_grasps(r_top - wall / 2, height, avoid_x=True)}
    return _Shape(pieces, cavity, grasps, params)


def _cup(rng: np.random.Generator, size: dict[str, tuple[float, float]]) -> _Shape:
    r_bottom = rng.uniform(0.03, 0.045)
    r_top = r_bottom * rng.uniform(1.0, 1.25)
    height = rng.uniform(0.07, 0.13)
    pieces, cavity, wall, floor = _round_body(rng, r_bottom, r_top, height)
    params = {"radius_top": r_top, "radius_bottom": r_bottom, "height": height, "wall": wall, "floor": floor}
    return _Shape(pieces, cavity, {"rim": round_rim_grasps(r_top - wall / 2, height, avoid_x=False)}, params)


def _bottle(rng: np.random.Generator, size: dict[str, tuple[float, float]]) -> _Shape:
    radius = rng.uniform(0.03, 0.045)
    neck = rng.uniform(0.012, 0.018)
    shoulder = rng.uniform(0.09, 0.14)
    cone = rng.uniform(0.025, 0.04)
    top = shoulder + cone + rng.uniform(0.02, 0.04)
    pieces, cavity, wall, floor = _round_body(rng, radius, radius, shoulder)
    pieces += shapes.ring((radius - wall, neck - wall), (radius, neck), (shoulder, shoulder + cone), WALL_SEGMENTS)
    pieces += shapes.ring((neck - wall, neck - wall), (neck, neck), (shoulder + cone, top), WALL_SEGMENTS)
    params = {"radius": radius, "neck": neck, "shoulder": shoulder, "height": top, "wall": wall, "floor": floor}
    return _Shape(pieces, cavity, {"rim": round_rim_grasps(neck - wall / 2, top, avoid_x=False)}, params)


def _open_box(rng: np.random.Generator, size: dict[str, tuple[float, float]]) -> _Shape:
    half_x, half_y = rng.uniform(0.04, 0.08), rng.uniform(0.04, 0.08)
    height = rng.uniform(0.05, 0.10)
    pieces, cavity, wall, floor = _box_body(rng, half_x, half_y, height)
    params = {"half_x": half_x, "half_y": half_y, "height": height, "wall": wall, "floor": floor}
    return _Shape(pieces, cavity, {"rim": _box_rim_grasps(half_x, half_y, wall, height)}, params)


_GENERATORS: dict[str, Callable[[np.random.Generator, dict[str, tuple[float, float]]], _Shape]] = {
    "mug": _mug, "basket": _basket, "bowl": _bowl, "cup": _cup, "bottle": _bottle, "box": _open_box,
}


def mass_properties(pieces: list[ConvexPiece] | tuple[ConvexPiece, ...], density: float) -> MassProperties:
    """Mass, centre of mass and inertia of a union of pieces of uniform `density`.

    Pieces overlap a little where they are welded (handle feet); the overlap is counted twice,
    an error of well under 1 % of the mass.
    """
    meshes = [piece.mesh() for piece in pieces]
    masses = np.array([m.volume * density for m in meshes])
    centres = np.array([m.center_mass for m in meshes])
    com = masses @ centres / masses.sum()
    inertia = np.zeros((3, 3))
    for mesh, mass, centre in zip(meshes, masses, centres):
        d = centre - com
        # trimesh gives the inertia about the piece's own centre of mass for unit density.
        inertia += mesh.moment_inertia * density + mass * (d @ d * np.eye(3) - np.outer(d, d))
    return MassProperties(float(masses.sum()), com, inertia)


def class_rng(object_class: str, seed: int) -> np.random.Generator:
    """The generator of one instance: a function of the class name and the seed only."""
    return np.random.default_rng([seed, zlib.crc32(object_class.encode())])


def make_container(object_class: str, seed: int, sizes: str = "compact") -> Container:
    """The container of class `object_class` numbered `seed` (see `ballpit.datasets.splits`),
    its dimensions drawn from the `sizes` ranges (`SIZES`; the extras cup, bottle and box have
    one range)."""
    if sizes not in SIZE_RANGES:
        raise ValueError(f"unknown container sizes '{sizes}' (known: {', '.join(SIZES)})")
    if object_class not in _GENERATORS:
        raise ValueError(f"unknown container class '{object_class}' (known: {', '.join(CLASSES)})")
    if seed < 0:
        raise ValueError(f"container seed must be >= 0, got {seed}")
    shape = _GENERATORS[object_class](class_rng(object_class, seed), SIZE_RANGES[sizes].get(object_class, {}))
    return Container(
        object_class=object_class,
        seed=seed,
        name=f"{object_class}-{seed:07d}",
        pieces=tuple(shape.pieces),
        cavity=shape.cavity,
        mass_properties=mass_properties(shape.pieces, _DENSITY[object_class]),
        grasps=shape.grasps,
        params={k: float(v) for k, v in shape.params.items()},
        rgba=_RGBA[object_class],
    )
