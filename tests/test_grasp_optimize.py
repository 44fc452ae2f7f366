"""SO(3) helpers and the batched energy minimiser, on synthetic energies with known minima."""

import math

import numpy as np
import pytest
import torch
from hypothesis import example, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from ballpit.pipeline.grasping.optimize import Schedule, initial_poses, minimise, minimise_reference, torch_threads
from ballpit.pipeline.grasping.rotations import (
    axis_angle_to_matrix,
    matrix_to_axis_angle,
    matrix_to_quaternion,
    quaternion_to_matrix,
    random_rotations,
)


@pytest.fixture(autouse=True)
def one_thread():
    """One torch thread: reproducible, and fast on a busy machine (see GraspingConfig.num_threads)."""
    with torch_threads(1):
        yield


vectors = st.lists(st.floats(-1.0, 1.0, allow_nan=False), min_size=3, max_size=3).map(np.array)
angles = st.floats(0.0, math.pi - 1e-3)


def _axis_angle(direction: np.ndarray, angle: float) -> torch.Tensor:
    norm = np.linalg.norm(direction)
    axis = direction / norm if norm > 1e-6 else np.array([1.0, 0.0, 0.0])
    return torch.tensor(axis * angle, dtype=torch.float64)


@settings(max_examples=100, deadline=None)
@given(vectors, angles)
def test_axis_angle_matrix_round_trip(direction, angle):
    v = _axis_angle(direction, angle)
    r = axis_angle_to_matrix(v)
    torch.testing.assert_close(r @ r.T, torch.eye(3, dtype=torch.float64), atol=1e-12, rtol=0)
    assert abs(torch.linalg.det(r).item() - 1.0) < 1e-12
    torch.testing.assert_close(matrix_to_axis_angle(r), v, atol=1e-7, rtol=0)
    np.testing.assert_allclose(r.numpy(), Rotation.from_rotvec(v.numpy()).as_matrix(), atol=1e-12)


@settings(max_examples=100, deadline=None)
@given(st.lists(st.floats(-1.0, 1.0, allow_nan=False), min_size=4, max_size=4).filter(lambda q: np.linalg.norm(q) > 0.1))
def test_quaternion_matrix_round_trip(q):
    r = quaternion_to_matrix(torch.tensor(q, dtype=torch.float64))
    torch.testing.assert_close(quaternion_to_matrix(matrix_to_quaternion(r)), r, atol=1e-12, rtol=0)
    np.testing.assert_allclose(r.numpy(), Rotation.from_quat(q).as_matrix(), atol=1e-12)


def test_exp_gradient_at_zero_is_the_generators():
    v = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    jac = torch.autograd.functional.jacobian(axis_angle_to_matrix, v)
    for i, generator in enumerate(torch.eye(3, dtype=torch.float64)):
        cross = torch.linalg.cross(generator.expand(3, 3), torch.eye(3, dtype=torch.float64), dim=-1).T
        torch.testing.assert_close(jac[..., i], cross)


def test_random_rotations_are_haar_uniform_and_seeded():
    r = random_rotations(20000, torch.Generator().manual_seed(0))
    assert torch.allclose(torch.linalg.det(r), torch.ones(20000, dtype=torch.float64))
    assert r.mean(0).abs().max() < 0.02  # E[R] = 0 under the Haar measure
    again = random_rotations(20000, torch.Generator().manual_seed(0))
    assert torch.equal(r, again)


def _target(seed: int = 5):
    g = torch.Generator().manual_seed(seed)
    rotation = random_rotations(1, g)[0].float()
    return rotation, torch.tensor([0.1, -0.05, 0.2])


def _alignment_energy(points, rotation, translation):
    """Mean L1 distance between moved points and the target placement: minimum 0 at the target."""
    goal = points @ rotation.T + translation

    def energy(r, t):
        return (points @ r.transpose(1, 2) + t.unsqueeze(1) - goal).abs().mean(dim=(1, 2))

    return energy


def _problem(num=8, seed=0):
    g = torch.Generator().manual_seed(seed)
    points = torch.rand(40, 3, generator=g) * torch.tensor([0.08, 0.04, 0.07]) - torch.tensor([0.04, 0.02, 0.05])
    cloud = torch.rand(200, 3, generator=g) * 0.3
    r0, t0 = initial_poses(num, cloud, g)
    return points, r0, t0


def test_minimise_finds_a_known_minimum_and_lowers_every_energy():
    points, r0, t0 = _problem()
    rotation, translation = _target()
    trace = minimise(_alignment_energy(points, rotation, translation), r0, t0, Schedule(iterations=400))
    assert trace.energies.shape == (401, 8)
    assert (trace.energies[-1] < trace.energies[0]).all()
    w = trace.winner
    assert trace.energies[-1, w] == trace.energies[-1].min()
    assert (trace.translations[w] - translation).norm() < 0.01
    assert matrix_to_axis_angle(trace.rotations[w].T @ rotation).norm() < 0.1


def test_batched_descent_equals_one_candidate_at_a_time():
    points, r0, t0 = _problem(num=4)
    energy = _alignment_energy(points, *_target())
    fast = minimise(energy, r0, t0, Schedule(iterations=50))
    plain = minimise_reference(energy, r0, t0, iterations=50, learning_rate=1e-2)
    torch.testing.assert_close(fast.energies, plain.energies, atol=1e-5, rtol=0)
    torch.testing.assert_close(fast.translations, plain.translations, atol=1e-5, rtol=0)
    assert fast.winner == plain.winner


def test_successive_halving_keeps_the_better_half():
    points, r0, t0 = _problem(num=8)
    energy = _alignment_energy(points, *_target())
    trace = minimise(energy, r0, t0, Schedule(iterations=30, prune_at=(10, 20)))
    alive = torch.isfinite(trace.energies).sum(1)
    assert alive[:11].eq(8).all() and alive[11:21].eq(4).all() and alive[21:].eq(2).all()
    survivors = torch.isfinite(trace.energies[11])
    assert trace.energies[10][survivors].max() <= trace.energies[10][~survivors].min()
    assert torch.isfinite(trace.energies[-1, trace.winner])


def test_early_stopping_ends_a_converged_descent():
    points, r0, t0 = _problem(num=2)
    energy = _alignment_energy(points, *_target())
    trace = minimise(energy, r0, t0, Schedule(iterations=2000, early_stop_tol=1e-4, early_stop_patience=10))
    assert 10 < trace.iterations_run < 2000


def test_a_rotated_target_gives_a_correspondingly_rotated_optimum():
    points, r0, t0 = _problem()
    rotation, translation = _target()
    turn = torch.from_numpy(Rotation.from_euler("z", 1.2).as_matrix()).float()
    base = minimise(_alignment_energy(points, rotation, translation), r0, t0, Schedule(iterations=400))
    turned = minimise(_alignment_energy(points, turn @ rotation, turn @ translation), r0, t0, Schedule(iterations=400))
    a, b = base.winner, turned.winner
    assert (turn @ base.translations[a] - turned.translations[b]).norm() < 0.01
    assert matrix_to_axis_angle((turn @ base.rotations[a]).T @ turned.rotations[b]).norm() < 0.1


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), batch=st.integers(1, 6), points=st.integers(1, 9), tiny=st.booleans())
@example(seed=317436621, batch=3, points=1, tiny=False)  # CI 5cdbd60: one element 2.3e-9 off, 1e-7 of the largest
def test_the_l1_energy_is_autograds_to_the_bit_and_its_gradient_to_rounding(seed, batch, points, tiny):
    """The descent's L1 energy (a hand-written backward, `optimize._NormalisedL1`) against the
    same formula left to autograd: energies bit for bit, gradients within float32 rounding, also
    for descriptors so short that `normalize`'s epsilon clamps them (their norm carries no
    gradient there)."""
    from ballpit.pipeline.grasping.optimize import _NormalisedL1

    g = torch.Generator().manual_seed(seed)
    raw = torch.randn(batch, points, 16, generator=g)
    if tiny:
        raw[0, 0] = 1e-14  # norm below the epsilon of 1e-12
    target = torch.nn.functional.normalize(torch.randn(points, 16, generator=g), dim=-1)
    weights = torch.rand(batch, generator=g)
    a = raw.clone().requires_grad_(True)
    b = raw.clone().requires_grad_(True)
    expected = (torch.nn.functional.normalize(a, dim=-1) - target).abs().mean(dim=(1, 2))
    got = _NormalisedL1.apply(b, target)
    assert torch.equal(got, expected)
    (grad_expected,) = torch.autograd.grad(expected, a, weights)
    (grad_got,) = torch.autograd.grad(got, b, weights)
    # Rounding is relative to the sums an element's gradient is made of, not to the element: an
    # element near zero may carry an error of a few float32 ulps of the largest one.
    scale = float(grad_expected.abs().max())
    torch.testing.assert_close(grad_got, grad_expected, rtol=1e-5, atol=max(1e-9, 1e-6 * scale))


def test_the_l1_energys_gradient_passes_gradcheck_in_double_precision():
    from ballpit.pipeline.grasping.optimize import _NormalisedL1

    g = torch.Generator().manual_seed(3)
    raw = torch.randn(3, 5, 8, generator=g, dtype=torch.float64, requires_grad=True)
    target = torch.randn(5, 8, generator=g, dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda x: _NormalisedL1.apply(x, target), (raw,))


def test_the_descents_l1_energy_through_the_network_is_the_formula_it_replaced():
    """`descriptor_energy("l1")` on a small real network and random poses: the same energies bit
    for bit as L1 on `pose_descriptors` (the expression before the backward was written out),
    and the poses' gradients within float32 rounding of autograd's through that expression."""
    from ballpit.pipeline.grasping.config import LNDFConfig
    from ballpit.pipeline.grasping.model import LNDF
    from ballpit.pipeline.grasping.optimize import descriptor_energy, pose_descriptors

    with torch.random.fork_rng():
        torch.manual_seed(0)
        model = LNDF(LNDFConfig(resolution=16, latent_dim=8, encoder_hidden=8, encoder_blocks=2, unet_levels=2,
                                unet_channels=8, decoder_hidden=16, decoder_blocks=3,
                                descriptor_layers=(0, 1, 2))).eval().requires_grad_(False)
    g = torch.Generator().manual_seed(1)
    cloud = torch.randn(1, 300, 3, generator=g) * 0.05 + torch.tensor([0.5, 0.0, 0.1])
    with torch.no_grad():
        grid = model.encode(cloud)
    query = (torch.rand(20, 3, generator=g) - 0.5) * 0.06
    target = torch.nn.functional.normalize(torch.randn(20, model.descriptor_dim, generator=g), dim=-1)
    rotations = random_rotations(7, g, dtype=torch.float64).float()
    translations = cloud[0, :7].clone()
    energy = descriptor_energy(model, grid, query, target, "l1")
    results = []
    for fn in (energy, lambda r, t: (pose_descriptors(model, grid, query, r, t) - target).abs().mean(dim=(1, 2))):
        r, t = rotations.clone().requires_grad_(True), translations.clone().requires_grad_(True)
        value = fn(r, t)
        results.append((value, *torch.autograd.grad(value.sum(), [r, t])))
    (got, *got_grads), (expected, *expected_grads) = results
    assert torch.equal(got, expected)
    for a, b in zip(got_grads, expected_grads):
        assert b.abs().max() > 0
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-7)
