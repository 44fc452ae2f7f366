"""The occupancy network's training set: deterministic samples, true labels, camera-like clouds."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree

from ballpit.datasets.containers import CLASSES
from ballpit.datasets.splits import split_container
from ballpit.training.shapes import (
    ShapesSettings,
    balanced_queries,
    build_shapes,
    load_shapes,
    make_sample,
    random_pose,
    sample_instance,
    surface_samples,
    transform,
)

SMALL = ShapesSettings(cloud_points=300, query_points=400, shard_size=2)


def test_a_sample_is_a_function_of_seed_and_index():
    a, b = make_sample(3, 5, SMALL), make_sample(3, 5, SMALL)
    for x, y in zip((a.cloud, a.points, a.occupancy), (b.cloud, b.points, b.occupancy)):
        assert np.array_equal(x, y)
    assert a.cloud.shape == (300, 3) and a.points.shape == (400, 3) and a.occupancy.shape == (400,)
    assert a.cloud.dtype == a.points.dtype == np.float32 and a.occupancy.dtype == bool
    assert not np.array_equal(make_sample(4, 5, SMALL).cloud, a.cloud)


def test_samples_cycle_through_every_class_of_the_train_split():
    instances = [sample_instance(0, i, SMALL) for i in range(2 * len(CLASSES) * SMALL.views_per_instance)]
    assert {c for c, _ in instances} == set(CLASSES)
    assert instances[0] == instances[len(CLASSES)]  # a second view of the same instance
    assert instances[0] != instances[2 * len(CLASSES)]


def _object_frame(seed: int, i: int, settings: ShapesSettings):
    """The container, its pose and the sample, recomputed the way make_sample draws them."""
    object_class, index = sample_instance(seed, i, settings)
    container = split_container("train", object_class, index, settings.object_sizes)
    pose = random_pose(container, np.random.default_rng([seed, i]), settings.max_tilt_deg)
    return container, pose, make_sample(seed, i, settings)


@pytest.mark.parametrize("i", [0, 1, 2])
def test_labels_are_the_containers_occupancy_and_clouds_lie_on_its_seen_surface(i):
    container, pose, sample = _object_frame(0, i, SMALL)
    inverse = np.linalg.inv(pose)
    assert np.array_equal(container.occupancy(transform(inverse, sample.points.astype(np.float64))), sample.occupancy)
    assert 0.05 < sample.occupancy.mean() < 0.6  # near-surface samples make the classes balanced enough
    surface = surface_samples(container, 30_000, np.random.default_rng(0))
    cloud = transform(inverse, sample.cloud.astype(np.float64))
    distance, _ = cKDTree(surface).query(cloud)
    assert np.quantile(distance, 0.95) < 0.003
    # Cameras above see no bottom face (z = 0 in the object frame), only the walls down to it.
    assert (np.abs(cloud[:, 2]) < 0.0005).mean() < 0.02


def test_poses_rest_on_the_floor_at_the_world_container_position():
    container = split_container("train", "mug", 0)
    pose = random_pose(container, np.random.default_rng(0), max_tilt_deg=5.0)
    corners = transform(pose, np.concatenate([p.vertices for p in container.pieces]))
    assert abs(corners[:, 2].min()) < 1e-9
    assert np.degrees(np.arccos(pose[2, 2])) <= 5.0 + 1e-9
    np.testing.assert_allclose(pose[:2, 3], [0.5, 0.0])


def test_shards_round_trip_and_rebuild_identically(tmp_path):
    paths = build_shapes(tmp_path / "a", count=3, seed=1, workers=1, settings=SMALL)
    assert [p.name for p in paths] == ["shard-00000.npz", "shard-00001.npz"]
    loaded = load_shapes(tmp_path / "a")
    assert len(loaded) == 3
    for i, sample in enumerate(loaded):
        assert np.array_equal(sample.cloud, make_sample(1, i, SMALL).cloud)
    again = build_shapes(tmp_path / "b", count=3, seed=1, workers=2, settings=SMALL)
    assert [p.read_bytes() for p in paths] == [p.read_bytes() for p in again]
    with pytest.raises(ValueError, match="different data set"):
        build_shapes(tmp_path / "a", count=4, seed=1, settings=SMALL)


def test_loading_fewer_points_keeps_both_query_halves(tmp_path):
    build_shapes(tmp_path, count=1, seed=0, settings=SMALL)
    full, cut = load_shapes(tmp_path)[0], load_shapes(tmp_path, cloud_points=100, query_points=50)[0]
    assert cut.cloud.shape == (100, 3) and np.array_equal(cut.cloud, full.cloud[:100])
    assert np.array_equal(cut.points[:25], full.points[:25])  # near the surface
    assert np.array_equal(cut.points[25:], full.points[200:225])  # uniform in the box


@settings(max_examples=100, deadline=None)
@given(st.integers(2, 300).flatmap(lambda m: st.tuples(
    st.lists(st.booleans(), min_size=m, max_size=m), st.integers(1, m))))
def test_balanced_queries_take_up_to_half_occupied_then_empty(case):
    labels, count = case
    occupancy = np.array(labels, dtype=np.float32)
    rows = balanced_queries(occupancy, count)
    assert len(rows) == count and len(np.unique(rows)) == count and np.all(np.diff(rows) > 0)
    occupied, empty = int(occupancy.sum()), int(len(occupancy) - occupancy.sum())
    taken = int(occupancy[rows].sum())
    # Half occupied when the sample has enough of both; otherwise as many as possible of the
    # scarcer kind and the rest of the other.
    want = min(occupied, count // 2)
    assert taken == max(want, count - empty)


def test_balanced_loading_raises_the_occupied_share(tmp_path):
    build_shapes(tmp_path, count=2, seed=0, settings=SMALL)
    plain = load_shapes(tmp_path, query_points=200)
    balanced = load_shapes(tmp_path, query_points=200, balanced=True)
    for a, b in zip(plain, balanced):
        assert b.points.shape == (200, 3) and np.array_equal(a.cloud, b.cloud)
        assert b.occupancy.mean() > a.occupancy.mean()
        assert set(map(tuple, b.points.tolist())) <= set(map(tuple, np.concatenate([s.points for s in load_shapes(tmp_path)]).tolist()))


def test_an_empty_directory_is_refused(tmp_path):
    from ballpit.errors import UserError

    with pytest.raises(UserError, match="no shards"):
        load_shapes(tmp_path)


def test_shards_are_the_same_bytes_whenever_they_are_built(tmp_path, monkeypatch):
    """Zip members carry no build time (numpy's savez stamps the clock's), so the data set's hash
    names its samples: a build "a day later" gives the same hash."""
    import time
    import zipfile

    from ballpit.training.shapes import shapes_sha256

    build_shapes(tmp_path / "now", count=2, seed=0, settings=SMALL)
    later = time.time() + 86_400
    monkeypatch.setattr(time, "time", lambda: later)
    build_shapes(tmp_path / "later", count=2, seed=0, settings=SMALL)
    assert shapes_sha256(tmp_path / "now") == shapes_sha256(tmp_path / "later")
    with zipfile.ZipFile(tmp_path / "now" / "shard-00000.npz") as archive:
        assert {info.date_time for info in archive.infolist()} == {(1980, 1, 1, 0, 0, 0)}
    build_shapes(tmp_path / "other", count=2, seed=1, settings=SMALL)
    assert shapes_sha256(tmp_path / "other") != shapes_sha256(tmp_path / "now")
