"""The occupancy network: scatter pooling, both feature grids, frames, weights files, training."""

import numpy as np
import pytest
import torch

from ballpit.pipeline.grasping.config import LNDFConfig
from ballpit.pipeline.grasping.model import LNDF, _local_max, _scatter_mean, content_hash, load_model, save_model
from ballpit.pipeline.grasping.optimize import torch_threads
from ballpit.training.lndf import (
    TrainSettings,
    learning_rate_at,
    make_batch,
    occupancy_loss,
    train,
    train_lndf,
)
from ballpit.training.synthetic import make_dataset


@pytest.fixture(autouse=True)
def one_thread():
    """One torch thread: reproducible, and fast on a busy machine (see GraspingConfig.num_threads)."""
    with torch_threads(1):
        yield


TINY = {"resolution": 16, "latent_dim": 8, "encoder_hidden": 8, "encoder_blocks": 2, "unet_levels": 2,
            "unet_channels": 8, "decoder_hidden": 16, "decoder_blocks": 3}


def _model(seed=0, **overrides) -> LNDF:
    with torch.random.fork_rng():  # weights from a seed, without touching the global RNG
        torch.manual_seed(seed)
        return LNDF(LNDFConfig(**{**TINY, **overrides})).eval()


def _cloud(seed=0, n=300) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(1, n, 3, generator=g) * 0.05 + torch.tensor([0.5, 0.0, 0.1])).float()


def test_scatter_mean_and_local_max_match_a_loop():
    g = torch.Generator().manual_seed(1)
    x = torch.randn(2, 50, 4, generator=g)
    idx = torch.randint(0, 6, (2, 50), generator=g)
    mean, local_max = _scatter_mean(x, idx, 6), _local_max(x, idx, 6)
    for b in range(2):
        for cell in range(6):
            members = idx[b] == cell
            expected = x[b, members].mean(0) if members.any() else torch.zeros(4)
            torch.testing.assert_close(mean[b, :, cell], expected)
            if members.any():
                torch.testing.assert_close(local_max[b, members], x[b, members].max(0).values.expand(int(members.sum()), 4))


@pytest.mark.parametrize("kind", ["triplane", "grid3d"])
def test_descriptors_are_unit_vectors_of_the_chosen_layers(kind):
    model = _model(feature_grid=kind, descriptor_layers=(0, -1))
    with torch.no_grad():
        grid = model.encode(_cloud())
        d = model.descriptors(grid, _cloud(seed=2, n=40))
        logits = model.occupancy_logits(grid, _cloud(seed=2, n=40))
    assert d.shape == (1, 40, 32) and model.descriptor_dim == 32
    assert logits.shape == (1, 40)
    torch.testing.assert_close(d.norm(dim=-1), torch.ones(1, 40))


def test_bad_descriptor_layer_is_refused():
    with pytest.raises(ValueError, match="descriptor layer 3"):
        _model(descriptor_layers=(3,))


@pytest.mark.parametrize("kind", ["triplane", "grid3d"])
def test_descriptors_follow_a_translated_cloud(kind):
    """Inputs are centred on the cloud mean, so moving cloud and queries together changes nothing."""
    model = _model(feature_grid=kind)
    cloud, queries, shift = _cloud(), _cloud(seed=3, n=30), torch.tensor([0.3, -0.2, 0.05])
    with torch.no_grad():
        d = model.descriptors(model.encode(cloud), queries)
        moved = model.descriptors(model.encode(cloud + shift), queries + shift)
    torch.testing.assert_close(d, moved, atol=1e-4, rtol=0)


def test_weights_file_round_trip_and_hash(tmp_path):
    model = _model(feature_grid="grid3d")
    first = save_model(model, tmp_path / "a.safetensors")
    assert save_model(model, tmp_path / "b.safetensors") == first  # the same weights, the same bytes
    loaded, digest = load_model(tmp_path / "a.safetensors")
    assert digest == first == content_hash(tmp_path / "a.safetensors")
    assert loaded.cfg == model.cfg
    with torch.no_grad():
        torch.testing.assert_close(
            loaded.descriptors(loaded.encode(_cloud()), _cloud(seed=4, n=20)),
            model.descriptors(model.encode(_cloud()), _cloud(seed=4, n=20)),
            rtol=0, atol=0,
        )
    with torch.no_grad():
        next(model.parameters()).add_(1.0)
    assert save_model(model, tmp_path / "c.safetensors") != first


@pytest.fixture(scope="module")
def shapes():
    return make_dataset(6, seed=0, cloud_points=300, query_points=400)


def test_training_lowers_the_occupancy_loss(shapes, tmp_path):
    model = _model()
    batch = make_batch(shapes)
    with torch.no_grad():
        before = occupancy_loss(model, batch).item()
    history = train(model, shapes, TrainSettings(steps=40, batch_size=4, learning_rate=3e-3, progress=False, num_threads=1), tmp_path)
    with torch.no_grad():
        after = occupancy_loss(model, batch).item()
    assert after < 0.8 * before
    assert all(np.isfinite(r["contrastive"]) and r["contrastive"] > 0 for r in history)
    assert (tmp_path / "losses.csv").read_text().count("\n") == 41


def test_resumed_training_equals_uninterrupted_training(shapes, tmp_path):
    settings = {"batch_size": 2, "learning_rate": 1e-3, "checkpoint_every": 3, "progress": False, "num_threads": 1}
    straight = _model()
    train(straight, shapes, TrainSettings(steps=6, **settings), tmp_path / "straight")
    resumed = _model()
    train(resumed, shapes, TrainSettings(steps=3, **settings), tmp_path / "resumed")
    fresh = _model(seed=9)  # a new process would start from other weights; the checkpoint wins
    history = train(fresh, shapes, TrainSettings(steps=6, **settings), tmp_path / "resumed")
    assert [r["step"] for r in history] == list(range(6))
    for a, b in zip(straight.state_dict().values(), fresh.state_dict().values()):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_the_cosine_schedule_decays_to_its_final_fraction():
    settings = TrainSettings(steps=100, learning_rate=1e-3, final_lr_fraction=0.1)
    rates = [learning_rate_at(settings, s) for s in range(100)]
    assert rates[0] == pytest.approx(1e-3) and rates[-1] == pytest.approx(1e-4, rel=0.01)
    assert all(a >= b for a, b in zip(rates, rates[1:]))
    assert learning_rate_at(TrainSettings(steps=100, learning_rate=1e-3), 60) == 1e-3  # constant by default


def test_train_lndf_writes_weights_that_load_and_a_loss_curve(tmp_path):
    from ballpit.training.shapes import ShapesSettings, build_shapes

    build_shapes(tmp_path / "data", count=4, seed=0, settings=ShapesSettings(cloud_points=200, query_points=200))
    settings = TrainSettings(steps=3, batch_size=2, learning_rate=1e-3, progress=False, num_threads=1)
    sha = train_lndf(tmp_path / "data", tmp_path / "run", settings, LNDFConfig(**TINY), query_points=100)
    model, loaded_sha = load_model(tmp_path / "run" / "lndf.safetensors")
    assert loaded_sha == sha and model.cfg == LNDFConfig(**TINY)
    assert (tmp_path / "run" / "losses.png").stat().st_size > 0
    rows = (tmp_path / "run" / "losses.csv").read_text().splitlines()
    assert rows[0].split(",") == ["step", "loss", "bce", "contrastive", "time_s"] and len(rows) == 4
    # Rerunning resumes from the finished checkpoint: no step again, the same weights.
    assert train_lndf(tmp_path / "data", tmp_path / "run", settings, LNDFConfig(**TINY), query_points=100) == sha
