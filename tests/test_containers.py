"""Procedural containers, splits and external meshes: determinism, geometry, grasp frames."""

import hashlib
import typing
from pathlib import Path

import numpy as np
import pybullet_data
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from ballpit.datasets import shapes
from ballpit.datasets.containers import CLASSES, EVAL_CLASSES, SIZE_RANGES, SIZES, WALL_SEGMENTS, make_container, mass_properties
from ballpit.datasets.external import ExternalMeshError, detect_up_axis, load_external, read_turned
from ballpit.datasets.splits import SPLIT_CLASSES, SPLIT_SEEDS, split_container, split_of, split_seed
from ballpit.record.config import WorldConfig

classes = st.sampled_from(CLASSES)
seeds = st.integers(0, 2_000_000)
sizes = st.sampled_from(SIZES)

# The Panda hand in the EE frame (EE = panda_hand shifted 0.1 m along its z): each finger spans
# x +-0.0105, y from the pad (at half the opening) 0.0264 outwards, z 0.0584-0.1122 of the hand;
# the palm's collision box spans x +-0.032, y +-0.104, z -0.026-0.066 of the hand.
FINGER_X, FINGER_DEPTH, FINGER_Z = 0.0105, 0.0264, (0.0584 - 0.1, 0.1122 - 0.1)
PALM = ((-0.032, 0.032), (-0.104, 0.104), (-0.026 - 0.1, 0.066 - 0.1))


def _grid(bounds, n=7) -> np.ndarray:
    axes = [np.linspace(lo, hi, n) for lo, hi in bounds]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)


def open_hand_points(half_opening: float = 0.04) -> np.ndarray:
    fingers = [_grid(((-FINGER_X, FINGER_X), (s * half_opening, s * (half_opening + FINGER_DEPTH)), FINGER_Z))
               for s in (-1, 1)]
    return np.concatenate([*fingers, _grid(PALM)])


# Instance 1000003 of each class as the library made it before its sizes were widened (code
# 6272bd8): sha256 of its pieces' vertices, first 16 hex digits. Every log recorded before then
# names its container by (class, seed) alone, so "compact" must rebuild these exactly.
BEFORE_WIDENING = {"mug": "c90963b0cdaa9ef5", "basket": "30e08612c195d051", "bowl": "295645a5ce3d6c81",
                   "cup": "697b5fd1b72a0206"}


def _vertex_digest(container) -> str:
    return hashlib.sha256(np.concatenate([p.vertices.ravel() for p in container.pieces]).tobytes()).hexdigest()[:16]


def test_compact_sizes_rebuild_the_containers_made_before_the_widening():
    for cls, digest in BEFORE_WIDENING.items():
        assert _vertex_digest(make_container(cls, 1000003, "compact")) == digest
    assert _vertex_digest(make_container("mug", 1000003)) == BEFORE_WIDENING["mug"]  # the default is "compact"
    assert _vertex_digest(make_container("mug", 1000003, "real")) != BEFORE_WIDENING["mug"]


@settings(max_examples=30, deadline=None)
@given(st.sampled_from(EVAL_CLASSES), seeds)
def test_real_sizes_stretch_each_instance_and_stay_in_their_ranges(cls, seed):
    real, compact = make_container(cls, seed, "real"), make_container(cls, seed, "compact")
    assert real.params.keys() == compact.params.keys()
    for key, value in compact.params.items():
        if key != "handle_bottom":  # the handle's top less its span: either may grow more
            assert real.params[key] >= value - 1e-12, key  # the same draw on a range with the same low end
    assert real.height >= compact.height - 1e-12
    lo, hi = np.min([p.vertices.min(0) for p in real.pieces], 0), np.max([p.vertices.max(0) for p in real.pieces], 0)
    across = hi - lo
    # the real sizes: mugs up to 15 cm tall and about 20 cm across with the handle,
    # bowls up to 25 cm across (tab handle out), baskets up to 33 cm across, arch included
    limit = {"mug": (0.20, 0.16), "bowl": (0.36, 0.09), "basket": (0.34, 0.30)}[cls]
    assert across[:2].max() <= limit[0] and across[2] <= limit[1]


def test_the_widened_library_reaches_real_sizes():
    extent = {cls: np.array([max(np.ptp(np.concatenate([p.vertices for p in make_container(cls, 1_000_000 + i, "real").pieces]), 0)[:2])
                             for i in range(60)]) for cls in EVAL_CLASSES}
    compact = {cls: max(max(np.ptp(np.concatenate([p.vertices for p in make_container(cls, 1_000_000 + i, "compact").pieces]), 0)[:2])
                        for i in range(60)) for cls in EVAL_CLASSES}
    assert extent["mug"].max() > 0.17 and compact["mug"] < 0.15
    assert extent["bowl"].max() > 0.30 and compact["bowl"] < 0.26   # a bowl of 23-25 cm with its tab
    assert extent["basket"].max() > 0.28 and compact["basket"] < 0.19
    # the world's config offers exactly the library's size ranges
    assert set(typing.get_args(WorldConfig.model_fields["object_sizes"].annotation)) == set(SIZES) == set(SIZE_RANGES)


def test_unknown_sizes_are_refused():
    with pytest.raises(ValueError, match="unknown container sizes 'huge'"):
        make_container("mug", 0, "huge")


def test_same_class_and_seed_give_the_same_instance():
    for cls in CLASSES:
        a, b = make_container(cls, 17), make_container(cls, 17)
        assert a.params == b.params and a.name == b.name
        assert all(np.array_equal(p.vertices, q.vertices) for p, q in zip(a.pieces, b.pieces))
        assert make_container(cls, 18).params != a.params


def test_unknown_class_and_negative_seed_are_refused():
    with pytest.raises(ValueError, match="unknown container class"):
        make_container("teapot", 0)
    with pytest.raises(ValueError, match=">= 0"):
        make_container("mug", -1)


@settings(max_examples=30, deadline=None)
@given(classes, seeds, sizes)
def test_cavity_is_empty_and_walls_are_solid(cls, seed, size):
    k = make_container(cls, seed, size)
    centre = k.cavity.vertices.mean(axis=0)
    assert k.in_cavity(centre[None])[0] and not k.occupancy(centre[None])[0]
    inner = np.array([piece.vertices.mean(axis=0) for piece in k.pieces])
    assert k.occupancy(inner).all()
    assert not k.in_cavity(np.array([[0.0, 0.0, -0.01], [0.0, 0.0, k.height + 0.05]])).any()
    # Plausible masses: the compact sizes up to about 0.42 kg (measured over 200 seeds per class),
    # the real ones, 33 cm baskets included, up to about 1.13 kg (2000 basket seeds; seed 514:
    # 1.009 kg, which a bound of 1 kg for every size failed on in CI).
    assert 0.05 < k.mass_properties.mass < (1.0 if size == "compact" else 2.0)


@settings(max_examples=40, deadline=None)
@given(st.sampled_from(EVAL_CLASSES), seeds, sizes)
def test_handle_grasp_fits_the_open_panda_hand(cls, seed, size):
    k = make_container(cls, seed, size)
    for frame in k.grasps["handle"]:
        for pose in frame.equivalents():
            origin = pose[:3, 3]
            assert k.occupancy(origin[None])[0], "the EE origin sits on the handle"
            hand = shapes.apply(pose, open_hand_points())
            assert not k.occupancy(hand).any(), "the open hand does not touch the container"
            # Closing along y from 4 cm on each side meets the handle before the middle.
            closing = shapes.apply(pose, np.array([[0.0, y, 0.0] for y in np.linspace(-0.04, 0.04, 81)]))
            hits = np.flatnonzero(k.occupancy(closing))
            assert 0.005 < 0.001 * (hits[-1] - hits[0]) < 0.04


@settings(max_examples=30, deadline=None)
@given(seeds, sizes)
def test_a_baskets_handle_grasps_run_along_its_whole_arch(seed, size):
    """The arch is the handle: its grasps are the top's (straight down, first: the oracle's) and
    one at each vertex of its side but the feet's, each across the strip (closing along x) and
    approaching along the arch's inward normal, none more than 6 cm along the arch from the next
    (`test_handle_grasp_fits_the_open_panda_hand` checks each holds the strip in an open hand
    that touches nothing else)."""
    k = make_container("basket", seed, size)
    frames = [f.object_from_grasp for f in k.grasps["handle"]]
    assert len(frames) == 9
    top = frames[0]
    assert np.allclose(top[:3, 2], [0.0, 0.0, -1.0]) and np.allclose(top[:3, 3], [0.0, 0.0, k.params["height"] + k.params["handle_rise"]])
    half_span = max(abs(f[1, 3]) for f in frames) / np.cos(np.radians(30.0))  # the outermost sit at 30 deg from the feet
    base = k.params["height"] - 0.008
    rise = top[2, 3] - base
    ys = sorted(f[1, 3] for f in frames)
    for f in frames:
        assert np.allclose(f[:3, 1], [1.0, 0.0, 0.0]) and abs(f[0, 3]) < 1e-12  # across the strip, on its plane
        _, y, z = f[:3, 3]
        assert (y / half_span) ** 2 + ((z - base) / rise) ** 2 == pytest.approx(1.0)  # on the arch's centre line
        normal = np.array([0.0, y / half_span**2, (z - base) / rise**2])
        assert np.allclose(-f[:3, 2], normal / np.linalg.norm(normal))  # along its inward normal
    along = np.array([[f[1, 3], f[2, 3]] for f in sorted(frames, key=lambda f: f[1, 3])])
    assert np.linalg.norm(np.diff(along, axis=0), axis=1).max() < 0.06 and len(set(np.round(ys, 9))) == 9


def test_grasp_frames_are_right_handed_with_a_flip_symmetry():
    for cls in CLASSES:
        k = make_container(cls, 3)
        for frames in k.grasps.values():
            for frame in frames:
                r = frame.object_from_grasp[:3, :3]
                assert np.allclose(r.T @ r, np.eye(3)) and np.isclose(np.linalg.det(r), 1.0)
                flipped = frame.equivalents()[1]
                assert np.allclose(flipped[:3, 2], r[:, 2]) and np.allclose(flipped[:3, 1], -r[:, 1])
        assert "rim" in k.grasps


def test_mass_properties_of_a_box_match_the_formula():
    a, b, c, rho = 0.1, 0.06, 0.02, 1000.0
    mp = mass_properties([shapes.box((0.3, 0.0, 0.0), (a / 2, b / 2, c / 2))], rho)
    m = a * b * c * rho
    assert np.isclose(mp.mass, m)
    assert np.allclose(mp.com, [0.3, 0.0, 0.0])
    assert np.allclose(np.diag(mp.inertia), m / 12 * np.array([b * b + c * c, a * a + c * c, a * a + b * b]))


def test_two_pieces_combine_by_parallel_axes():
    mp = mass_properties([shapes.box((-0.1, 0, 0), (0.01,) * 3), shapes.box((0.1, 0, 0), (0.01,) * 3)], 1000.0)
    single = 0.008 * 0.02 * 0.02 / 12 * 2  # one cube's Ixx: m (b^2 + c^2) / 12, m = 0.008 kg
    assert np.allclose(mp.com, 0.0, atol=1e-12)
    assert np.isclose(mp.inertia[1, 1], 2 * (single + 0.008 * 0.01))


@given(st.floats(-0.2, 0.2), st.floats(-0.2, 0.2), st.floats(-0.2, 0.2))
def test_convex_piece_contains_matches_the_box(x, y, z):
    piece = shapes.box((0.0, 0.0, 0.0), (0.1, 0.05, 0.02))
    expected = abs(x) <= 0.1 and abs(y) <= 0.05 and abs(z) <= 0.02
    near_face = min(abs(abs(x) - 0.1), abs(abs(y) - 0.05), abs(abs(z) - 0.02)) < 1e-9
    if not near_face:
        assert piece.contains(np.array([[x, y, z]]))[0] == expected


def test_splits_are_disjoint_and_hold_their_classes():
    ranges = sorted(SPLIT_SEEDS.values())
    assert all(a[1] <= b[0] for a, b in zip(ranges, ranges[1:]))
    assert SPLIT_CLASSES["demo"] == ("mug",)
    assert set(SPLIT_CLASSES["eval"]) == {"mug", "basket", "bowl"}
    for split in SPLIT_SEEDS:
        assert split_of(split_seed(split, 0)) == split
        assert split_of(split_seed(split, 999)) == split
    assert split_container("eval", "bowl", 4).seed == split_seed("eval", 4)
    with pytest.raises(ValueError, match="not in split"):
        split_container("demo", "bowl", 0)
    with pytest.raises(ValueError, match="out of range"):
        split_seed("demo", 1000)


MUG_URDF = Path(pybullet_data.getDataPath()) / "objects" / "mug.urdf"


def test_external_urdf_mug_is_decomposed_and_cached(tmp_path):
    # VHACD here for speed; CoACD, the default, in tests/test_external.py
    k = load_external(MUG_URDF, decomposition="vhacd", cache_dir=tmp_path)
    # one cache file for the mesh as read, one for the up axis, one for the pieces and the cavity
    assert len(k.pieces) > 3 and len(list((tmp_path / "external").glob("*.npz"))) == 3
    lo, hi = k.visual_mesh().bounds
    assert np.allclose([lo[2], (lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2], 0.0, atol=1e-9)
    again = load_external(MUG_URDF, decomposition="vhacd", cache_dir=tmp_path)
    assert all(np.array_equal(p.vertices, q.vertices) for p, q in zip(k.pieces, again.pieces))
    assert np.array_equal(k.mass_properties.inertia, again.mass_properties.inertia)
    # The mug stays hollow: its axis is free above the floor, its wall is solid.
    axis = np.array([[0.0, -0.02, z] for z in (0.03, 0.06, 0.09)])
    assert not k.occupancy(axis).any() and k.in_cavity(axis).all()


def test_external_scale_and_upright_rotation(tmp_path):
    mesh = read_turned(MUG_URDF, scale=2.0, upright_rpy_deg=(90.0, 0.0, 0.0))
    lo, hi = mesh.bounds
    # Rolled by 90 degrees about x, the mug's 0.1 m height lies along -y, doubled.
    assert np.isclose(hi[1] - lo[1], 0.2, atol=1e-6)
    # and the world turns it back up: its opening faces -y once rolled
    assert detect_up_axis(mesh, tmp_path)[0] == "-y"


def test_external_rejects_what_it_cannot_read(tmp_path):
    bad = tmp_path / "thing.ply"
    bad.write_text("ply")
    with pytest.raises(ExternalMeshError, match="OBJ, STL or URDF"):
        load_external(bad, cache_dir=tmp_path)
    with pytest.raises(ExternalMeshError):
        load_external(tmp_path / "missing.obj", cache_dir=tmp_path)


@pytest.mark.parametrize("cls", CLASSES)
def test_only_the_floor_piece_touches_the_ground(cls):
    # One piece on the ground means one contact manifold for a resting container: the solver's
    # cost grows with the number of contact points.
    for seed in range(3):
        k = make_container(cls, seed)
        bottoms = np.array([piece.vertices[:, 2].min() for piece in k.pieces])
        assert np.isclose(bottoms.min(), 0.0, atol=1e-12)
        assert np.sum(bottoms < 0.005) == 1


def test_boxes_are_recognised_in_any_orientation():
    mug = make_container("mug", 5)
    handle = mug.pieces[-1]
    frame, half = handle.as_box()
    assert np.allclose(frame[:3, :3].T @ frame[:3, :3], np.eye(3)) and np.isclose(np.linalg.det(frame[:3, :3]), 1.0)
    assert np.isclose(sorted(half)[0] * 2, mug.params["handle_thickness"])
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * half
    assert np.allclose(np.sort(shapes.apply(frame, corners), axis=0), np.sort(handle.vertices, axis=0))
    # Wall sectors and the floor are not boxes (their faces are not pairwise orthogonal); every
    # handle segment is.
    assert [piece.as_box() is None for piece in mug.pieces].count(True) == WALL_SEGMENTS + 1
    assert shapes.box((0.1, 0.2, 0.3), (0.01, 0.02, 0.03)).as_box() is not None


@settings(max_examples=20, deadline=None)
@given(st.sampled_from(EVAL_CLASSES), seeds, st.floats(0.0, 0.01), sizes)
def test_column_hits_agrees_with_points_along_the_column(cls, seed, margin, size):
    k = make_container(cls, seed, size)
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-0.12, 0.12, size=(300, 2))
    z_range = (0.02, k.height + 0.02)
    hits = shapes.column_hits(k.pieces, xy, z_range, margin)
    zs = np.linspace(*z_range, 400)
    sampled = np.zeros(len(xy), dtype=bool)
    for z in zs:
        sampled |= shapes.union_contains(k.pieces, np.column_stack([xy, np.full(len(xy), z)]), margin)
    # Sampling can only miss hits (between samples), never invent them.
    assert not (sampled & ~hits).any()
    assert (hits & ~sampled).sum() <= 0.02 * len(xy)


def _obj_text_line_by_line(meshes) -> str:
    """The OBJ text as `shapes.obj_text` wrote it before it formatted whole groups at once."""
    lines, offset = [], 1
    for k, mesh in enumerate(meshes):
        lines.append(f"o part{k}")
        lines += [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in np.asarray(mesh.vertices)]
        lines += [f"f {a + offset} {b + offset} {c + offset}" for a, b, c in np.asarray(mesh.faces)]
        offset += len(mesh.vertices)
    return "\n".join(lines) + "\n"


_coordinate = st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False) | st.sampled_from([0.0, -0.0, 1e-12, -3.5e-7, 0.1, 1 / 3])


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.lists(st.tuples(_coordinate, _coordinate, _coordinate), min_size=1, max_size=12),
                          st.integers(0, 12)), min_size=0, max_size=3))
def test_obj_text_is_the_line_by_line_text(groups):
    """PyBullet reads what `obj_text` writes: formatting a group's numbers at once writes the same
    bytes as a line at a time did, for any coordinates (signed zeros, tiny and huge ones), any
    number of groups (none too) and groups without faces."""
    meshes = []
    for vertices, count in groups:
        v = np.array(vertices, dtype=np.float64)
        faces = np.random.default_rng(count).integers(0, len(v), (count, 3))
        meshes.append(trimesh.Trimesh(v, faces, process=False))
    assert shapes.obj_text(meshes) == _obj_text_line_by_line(meshes)
