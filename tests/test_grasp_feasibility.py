"""The open gripper against the observed cloud: collisions, floor, something to close on, reach;
and how the optimiser and the stage use the verdict."""

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from ballpit.pipeline.grasping import feasibility
from ballpit.pipeline.grasping.config import FeasibilityConfig
from ballpit.pipeline.grasping.optimize import Schedule, initial_poses, minimise, screen_initial_poses
from ballpit.pipeline.grasping.rotations import random_rotations

# The default criteria but the rules on the points past the tips: the test plate stands on the
# floor like a wall, so they (tested on their own below) refuse every grasp on it; these tests are
# of the others.
CFG = FeasibilityConfig(max_points_beyond=None, max_fraction_beyond=None)


def plate(x: float = 0.5, height: float = 0.12, thickness: float = 0.006, step: float = 0.003) -> torch.Tensor:
    """A thin vertical plate (normal along world y) standing on the floor at z = 0, centred on x."""
    xs = np.arange(x - 0.04, x + 0.04, step)
    zs = np.arange(0.0, height, step)
    ys = np.linspace(-thickness / 2, thickness / 2, 3)
    grid = np.stack(np.meshgrid(xs, ys, zs, indexing="ij"), -1).reshape(-1, 3)
    return torch.tensor(grid, dtype=torch.float32)


def top_down(position, closing=(0.0, 1.0, 0.0)) -> tuple[torch.Tensor, torch.Tensor]:
    """A grasp frame approaching straight down (z = world -z), closing along `closing`."""
    y = np.asarray(closing, dtype=float)
    z = np.array([0.0, 0.0, -1.0])
    x = np.cross(y, z)
    r = np.stack([x, y, z], 1)
    return torch.tensor(r, dtype=torch.float32)[None], torch.tensor([position], dtype=torch.float32)


def test_fingers_straddling_a_plate_are_feasible():
    r, t = top_down((0.5, 0.0, 0.10))
    v = feasibility.check(plate(), r, t, CFG)
    assert v.collisions.item() == 0 and v.between.item() >= CFG.min_points_between
    assert v.reachable.item() and v.feasible.item()


def test_a_finger_through_the_plate_is_a_collision():
    r, t = top_down((0.5, 0.05, 0.10))  # the right finger (y in [-0.066, -0.040]) cuts the plate
    v = feasibility.check(plate(), r, t, CFG)
    assert v.collisions.item() > 0 and not v.feasible.item()


def test_closing_on_air_is_infeasible():
    r, t = top_down((0.5, 0.0, 0.30))
    v = feasibility.check(plate(), r, t, CFG)
    assert v.between.item() == 0 and v.collisions.item() == 0 and not v.feasible.item()


def test_the_approach_must_be_clear_when_it_is_judged():
    """A top-down grasp straddling the plate with a sheet 16 cm above the grasp point: clear at
    the pose (the palm reaches 12.8 cm back), not with the approach swept back 10 cm, where the
    palm comes down through the sheet on its way in; the batched verdict agrees, and the sheet
    raised past the sweep's reach is clear again."""
    r, t = top_down((0.5, 0.0, 0.10))

    def sheet(z):
        xs, ys = np.meshgrid(np.arange(0.47, 0.53, 0.003), np.arange(-0.02, 0.02, 0.003))
        return torch.tensor(np.stack([xs.ravel(), ys.ravel(), np.full(xs.size, z)], 1), dtype=torch.float32)

    swept = CFG.model_copy(update={"approach_distance": 0.1})
    assert feasibility.check(plate(), r, t, swept).feasible.item()  # nothing in the way
    cloud = torch.cat([plate(), sheet(0.26)])
    assert feasibility.check(cloud, r, t, CFG.model_copy(update={"approach_distance": 0.0})).feasible.item()
    verdict = feasibility.check(cloud, r, t, swept)
    assert verdict.collisions.item() > 0 and not verdict.feasible.item()
    assert not feasibility.feasible(cloud, r, t, swept).item()
    assert feasibility.check(torch.cat([plate(), sheet(0.34)]), r, t, swept).feasible.item()


def test_the_swept_boxes_reach_back_by_the_approach_and_the_penalty_keeps_the_pose():
    """`checked_boxes` are `gripper_boxes` with each lower z moved back by `approach_distance`
    (the same boxes at 0), and the descent's penalty does not see the sweep."""
    at_pose = CFG.model_copy(update={"approach_distance": 0.0})
    assert feasibility.checked_boxes(at_pose) == feasibility.gripper_boxes(at_pose)
    swept = CFG.model_copy(update={"approach_distance": 0.07})
    for (lo, hi), (lo0, hi0) in zip(feasibility.checked_boxes(swept), feasibility.gripper_boxes(swept), strict=True):
        assert hi == hi0 and lo[:2] == lo0[:2] and lo[2] == pytest.approx(lo0[2] - 0.07)
    g = torch.Generator().manual_seed(1)
    cloud = plate()
    rotations = random_rotations(20, g).float()
    translations = cloud[torch.randint(len(cloud), (20,), generator=g)]
    assert torch.equal(feasibility.collision_penalty(cloud, rotations, translations, swept),
                       feasibility.collision_penalty(cloud, rotations, translations, at_pose))


@pytest.mark.parametrize("angle_deg, pinchable", [(0, True), (30, True), (60, False), (75, False)])
def test_a_plate_crossing_the_fingers_askew_spans_too_much_to_pinch(angle_deg, pinchable):
    """Closing at `angle_deg` from the plate's normal: across the fingers' 22 mm width the 6 mm
    plate spans about 22 tan(a) + 6 / cos(a) mm along the closing axis (6, 19, 50 and 105 mm,
    cut at the fingers' 80 mm); only the limit on that span tells the askew ones apart."""
    a = math.radians(angle_deg)
    r, t = top_down((0.5, 0.0, 0.10), closing=(math.sin(a), math.cos(a), 0.0))
    v = feasibility.check(plate(), r, t, CFG)
    assert v.collisions.item() == 0 and v.between.item() >= CFG.min_points_between and v.reachable.item()
    expected = min(2 * CFG.finger_half_width * math.tan(a) + 0.006 / math.cos(a), 2 * CFG.finger_y[0])
    assert v.span.item() == pytest.approx(expected, abs=0.008)  # the plate's 3 mm lattice
    assert v.feasible.item() == pinchable
    assert feasibility.check(plate(), r, t, CFG.model_copy(update={"max_between_span": None})).feasible.item()


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 40), st.integers(1, 6), st.floats(0.0, 1.0))
def test_the_span_is_the_rank_th_highest_minus_the_rank_th_lowest_point_between(seed, n, rank, fraction):
    rng = np.random.default_rng(seed)
    y = rng.normal(0.0, 0.02, (5, n)).astype(np.float32)
    inside = rng.random((5, n)) < fraction
    got = feasibility.between_span(torch.from_numpy(y), torch.from_numpy(inside), rank).numpy()
    for row in range(5):
        chosen = np.sort(y[row][inside[row]])
        k = min(rank, n)
        want = chosen[-k] - chosen[k - 1] if len(chosen) >= 2 * k else 0.0
        assert got[row] == np.float32(want)


def test_fingers_on_the_plates_edge_close_on_too_little_of_it():
    """Fingers centred 8 mm beyond the plate's end cover its last 3 mm of length: enough points
    between them for `min_points_between`, too little surface for `min_area_between` (off by
    default; here at the 10 cm^2 it was chosen at)."""
    cfg = CFG.model_copy(update={"min_area_between": 1.0e-3})
    cloud = plate()
    end = cloud[:, 0].max().item()
    r, t = top_down((end + 0.008, 0.0, 0.10))
    v = feasibility.check(cloud, r, t, cfg)
    assert v.collisions.item() == 0 and v.between.item() >= CFG.min_points_between and v.reachable.item()
    assert v.area.item() < cfg.min_area_between and not v.feasible.item()
    assert feasibility.check(cloud, r, t, CFG).feasible.item()  # the default: no area rule
    centred = feasibility.check(cloud, *top_down((0.5, 0.0, 0.10)), cfg)
    assert centred.area.item() >= cfg.min_area_between and centred.feasible.item()


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 500), st.floats(0.01, 3.0))
def test_the_area_between_is_the_points_between_times_each_points_share_of_the_box(seed, n, scale):
    """Each point stands for the bounding box's surface over the number of points: scaling the
    cloud by s scales the area by s^2, and so does nothing else."""
    g = torch.Generator().manual_seed(seed)
    cloud = torch.rand(n, 3, generator=g, dtype=torch.float64) * torch.tensor([0.3, 0.2, 0.1], dtype=torch.float64)
    between = torch.randint(0, n + 1, (7,), generator=g)
    ex, ey, ez = (cloud.max(0).values - cloud.min(0).values).tolist()
    want = between.double() * 2 * (ex * ey + ey * ez + ez * ex) / n
    assert torch.allclose(feasibility.between_area(cloud, between), want, rtol=1e-12, atol=0.0)
    scaled = feasibility.between_area(cloud * scale, between)
    assert torch.allclose(scaled, want * scale**2, rtol=1e-9, atol=0.0)
    assert torch.allclose(feasibility.between_area(torch.cat([cloud, cloud]), 2 * between), want, rtol=1e-12, atol=0.0)


def test_a_wall_goes_on_past_the_fingertips_and_a_handle_has_air_behind_it():
    """Fingers straddling the top of a 12 cm plate (a container's wall or rim) have its points
    in the slab past their tips; on a 3 cm bar hung in the air (a handle, an arch) that slab is
    empty. With `max_points_beyond` (10 here, 15 by default) the wall is refused and the bar kept;
    off, both are feasible."""
    cfg = CFG.model_copy(update={"max_points_beyond": 10})
    wall = plate()
    bar = plate(height=0.03) + torch.tensor([0.0, 0.0, 0.097])  # z in [0.097, 0.127)
    pose = top_down((0.5, 0.0, 0.11))  # fingertips at z = 0.096
    on_wall, on_bar = feasibility.check(wall, *pose, cfg), feasibility.check(bar, *pose, cfg)
    assert on_wall.beyond.item() > cfg.max_points_beyond and not on_wall.feasible.item()
    assert on_bar.beyond.item() == 0 and on_bar.feasible.item()
    assert min(on_wall.between.item(), on_bar.between.item()) >= CFG.min_points_between  # both a grip, told apart past the tips
    assert feasibility.check(wall, *pose, CFG).feasible.item() and feasibility.check(bar, *pose, CFG).feasible.item()
    default = FeasibilityConfig(max_fraction_beyond=None)  # the count on by default, on its own
    assert not feasibility.check(wall, *pose, default).feasible.item() and feasibility.check(bar, *pose, default).feasible.item()
    # the batched verdict applies the rule too
    assert not feasibility.feasible(wall, *pose, cfg).item() and feasibility.feasible(bar, *pose, cfg).item()


def test_the_fraction_past_the_tips_refuses_a_wall_however_densely_it_is_sampled():
    """A count past the tips depends on the cloud's density, the fraction of the points between
    does not: the plate sampled at a fifth of its points (a bigger container's sparser cloud)
    has a fraction of the points past the tips, so a count limit that refuses the dense wall
    keeps the sparse one, while the fraction rule refuses both; the bar is kept by both, at any
    density."""
    frac = CFG.model_copy(update={"max_fraction_beyond": 0.1})
    pose = top_down((0.5, 0.0, 0.11))
    bar = plate(height=0.03) + torch.tensor([0.0, 0.0, 0.097])
    g = torch.Generator().manual_seed(0)

    def sparse(points: torch.Tensor) -> torch.Tensor:  # a random fifth (a regular stride would alias the grid)
        return points[torch.randperm(len(points), generator=g)[: len(points) // 5]]

    dense, thin = plate(), sparse(plate())
    d, t = feasibility.check(dense, *pose, frac), feasibility.check(thin, *pose, frac)
    assert 2 * t.beyond.item() < d.beyond.item()
    count = CFG.model_copy(update={"max_points_beyond": t.beyond.item()})
    assert feasibility.check(thin, *pose, count).feasible.item() and not feasibility.check(dense, *pose, count).feasible.item()
    for v, wall in ((d, dense), (t, thin)):
        assert v.between.item() >= CFG.min_points_between  # a grip, refused for what lies past the tips
        assert v.beyond.item() > 0.1 * v.between.item() and not v.feasible.item()
        assert not feasibility.feasible(wall, *pose, frac).item()
    for b in (bar, sparse(bar)):
        assert feasibility.check(b, *pose, frac).feasible.item() and feasibility.feasible(b, *pose, frac).item()
    default = FeasibilityConfig(max_points_beyond=None)  # the fraction on by default, on its own
    assert not feasibility.check(dense, *pose, default).feasible.item() and feasibility.check(bar, *pose, default).feasible.item()


@pytest.mark.parametrize("beyond,between,limit,ok", [
    (0, 0, 0.0, True), (1, 0, 5.0, False), (2, 10, 0.2, True), (3, 10, 0.2, False), (1, 3, 1 / 3, True)])
def test_the_fraction_rule_compares_exactly(beyond, between, limit, ok):
    """`beyond <= limit * between`, in doubles: a fraction at the limit passes (1/3 of 3 is 1),
    and a point past the tips with none between never does."""
    got = feasibility._fraction_ok(torch.tensor([beyond]), torch.tensor([between]), limit)
    assert got.item() == ok


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 400), st.floats(0.002, 0.08))
def test_the_points_beyond_are_those_in_the_slab_past_the_tips(seed, n, depth):
    """Counted point by point in the grasp frame: |x| <= finger half width, |y| <= the fingers'
    inner face, tip < z <= tip + depth (random points never land on the slab's faces)."""
    g = torch.Generator().manual_seed(seed)
    cloud = (torch.rand(n, 3, generator=g, dtype=torch.float64) - 0.5) * 0.2
    rotations = random_rotations(5, g).double()
    translations = (torch.rand(5, 3, generator=g, dtype=torch.float64) - 0.5) * 0.05
    cfg = CFG.model_copy(update={"beyond_depth": depth})
    got = feasibility.check(cloud, rotations, translations, cfg).beyond
    w, y0, tip = cfg.finger_half_width, cfg.finger_y[0], cfg.finger_z[1]
    for b in range(5):
        local = ((cloud - translations[b]) @ rotations[b]).numpy()
        want = sum(abs(x) <= w and abs(y) <= y0 and tip < z <= tip + depth for x, y, z in local)
        assert got[b].item() == want


def test_fingers_below_the_floor_are_infeasible():
    r, t = top_down((0.5, 0.0, 0.005))  # fingertips 14 mm past the origin: under the floor
    v = feasibility.check(plate(), r, t, CFG)
    assert v.below_floor.item() < -CFG.floor_tolerance and not v.feasible.item()


def test_approaching_from_below_or_back_toward_the_base_is_out_of_reach():
    up = torch.eye(3)[None]  # z = world +z: the hand under the object
    toward_base = torch.tensor([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])[None]  # z = world -x
    away = torch.tensor([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])[None]  # z = world +x
    t = torch.tensor([[0.5, 0.0, 0.1]])
    assert not feasibility.approach_ok(up, t, CFG).item()
    assert not feasibility.approach_ok(toward_base, t, CFG).item()
    assert feasibility.approach_ok(away, t, CFG).item()
    moved_base = CFG.model_copy(update={"robot_base_xy": (1.0, 0.0)})  # now the base is beyond
    assert feasibility.approach_ok(toward_base, t, moved_base).item()
    assert not feasibility.approach_ok(away, t, moved_base).item()


def _random_rotation(a, b, c) -> torch.Tensor:
    from scipy.spatial.transform import Rotation

    return torch.tensor(Rotation.from_euler("zyx", [a, b, c]).as_matrix(), dtype=torch.float32)


def _boxes_grown(config, d: float):
    """`config` with the fingers' and the palm's boxes `d` (m) larger on every side."""
    (y0, y1), (z0, z1), (lo, hi) = config.finger_y, config.finger_z, config.palm_box
    return config.model_copy(update={
        "finger_half_width": config.finger_half_width + d, "finger_y": (y0 - d, y1 + d), "finger_z": (z0 - d, z1 + d),
        "palm_box": (tuple(v - d for v in lo), tuple(v + d for v in hi)),
    })


def _grown(config, d: float):
    """`config` with the box between the fingers `d` (m) larger on every side."""
    (y0, y1), (z0, z1) = config.finger_y, config.between_z
    return config.model_copy(update={"finger_half_width": config.finger_half_width + d, "finger_y": (y0 + d, y1),
                                     "between_z": (z0 - d, z1 + d)})


@settings(max_examples=40, deadline=None)
@given(
    st.floats(-math.pi, math.pi), st.floats(-1.5, 1.5), st.floats(-math.pi, math.pi),
    st.floats(0.42, 0.58), st.floats(-0.05, 0.05), st.floats(0.0, 0.2), st.floats(-math.pi, math.pi),
)
def test_the_verdict_does_not_change_when_robot_scene_and_grasp_turn_together(a, b, c, x, y, z, yaw):
    """Every criterion is stated in the grasp frame, against the floor, or relative to the base
    at the origin: turning cloud and pose together about the base's vertical axis changes none."""
    cloud = plate()
    r, t = _random_rotation(a, b, c)[None], torch.tensor([[x, y, z]])
    turn = _random_rotation(yaw, 0.0, 0.0)
    before = feasibility.check(cloud, r, t, CFG)
    after = feasibility.check(cloud @ turn.T, turn @ r, t @ turn.T, CFG)
    # The plate's grid points that lie on a finger's or the palm's box may also fall either side
    # of it after the turn's rounding (hypothesis found 1631 against 1640 at x = 0.5, z = 0.125):
    # the count must lie between those of the boxes 10 um smaller and 10 um larger, before the turn.
    fewer, more = (feasibility.check(cloud, r, t, _boxes_grown(CFG, d)).collisions.item() for d in (-1e-5, 1e-5))
    assert fewer <= after.collisions.item() <= more and fewer <= before.collisions.item() <= more
    # Points of the plate's grid that lie on the box between the fingers may fall either side of
    # it after the turn's rounding: the count must lie between those of the box 10 um smaller and
    # 10 um larger, evaluated before the turn.
    inner, outer = (feasibility.check(cloud, r, t, _grown(CFG, d)).between.item() for d in (-1e-5, 1e-5))
    assert inner <= after.between.item() <= outer and inner <= before.between.item() <= outer
    assert after.below_floor.item() == pytest.approx(before.below_floor.item(), abs=1e-5)
    # The reach test compares cosines with thresholds: allow disagreement only at the boundary.
    if after.reachable.item() != before.reachable.item():
        approach = r[0, :, 2]
        to_base = -t[0, :2] / t[0, :2].norm()
        margin = min(abs(approach[2].item() - CFG.max_approach_up),
                     abs((approach[:2] * to_base).sum().item() - CFG.max_approach_toward_base))
        assert margin < 1e-4


def test_the_collision_penalty_is_zero_when_clear_and_pushes_out_of_the_plate():
    cloud = plate()
    r, clear = top_down((0.5, 0.0, 0.10))
    assert feasibility.collision_penalty(cloud, r, clear, CFG).item() == 0.0
    t = torch.tensor([[0.5, 0.05, 0.10]], requires_grad=True)  # right finger inside the plate
    penalty = feasibility.collision_penalty(cloud, r, t, CFG)
    assert penalty.item() > 0
    (grad,) = torch.autograd.grad(penalty.sum(), [t])
    # Descending the penalty moves the hand so that the finger leaves the plate (along world y).
    assert abs(grad[0, 1].item()) > 0
    stepped = (t - 1e-3 * grad / grad.norm()).detach()
    assert feasibility.collision_penalty(cloud, r, stepped, CFG).item() < penalty.item()
    low = torch.tensor([[0.5, 0.0, 0.0]])
    assert feasibility.collision_penalty(cloud, r, low, CFG).item() > 0  # fingertips under the floor


def test_the_winner_is_the_best_feasible_candidate_and_infeasible_ones_are_pruned_first():
    target = torch.tensor([0.0, 0.0, 0.0])

    def energy(rotations, translations):
        return (translations - target).norm(dim=-1)

    def feasible(rotations, translations):
        return translations[:, 0] > 0.5  # the energy's minimum is infeasible

    r = torch.eye(3).repeat(4, 1, 1)
    t = torch.tensor([[0.1, 0, 0], [0.2, 0, 0], [0.9, 0, 0], [1.0, 0, 0]])
    trace = minimise(energy, r, t, Schedule(iterations=5, learning_rate=1e-3, prune_at=(1,)), feasible)
    assert trace.winner in (2, 3) and bool(trace.feasible[trace.winner])
    # At iteration 1 the two infeasible (lower-energy) candidates were the ones dropped.
    assert torch.isnan(trace.energies[-1, :2]).all() and torch.isfinite(trace.energies[-1, 2:]).all()
    plain = minimise(energy, r, t, Schedule(iterations=5, learning_rate=1e-3, prune_at=(1,)))
    assert plain.winner == 0  # without feasibility, energy alone decides


def test_a_descent_that_leaves_the_feasible_set_keeps_its_feasible_pose():
    # The energy pulls every candidate toward x = 0, but only x > 0.5 is feasible: the last poses
    # are all infeasible, so the chosen pose is the best feasible one taken at a check point
    # (start, pruning, end), not the lowest final energy.
    def energy(rotations, translations):
        return translations[:, 0].abs()

    def feasible(rotations, translations):
        return translations[:, 0] > 0.5

    r = torch.eye(3).repeat(3, 1, 1)
    t = torch.tensor([[0.58, 0, 0], [0.3, 0, 0], [0.9, 0, 0]])
    trace = minimise(energy, r, t, Schedule(iterations=45, learning_rate=1e-2, prune_at=(5,)), feasible)
    assert trace.winner == 0 and trace.at[0].item() == 5  # candidate 0 at the pruning iteration
    assert trace.translations[0, 0].item() == pytest.approx(0.53, abs=1e-4)
    assert trace.result_energies[0].item() == pytest.approx(trace.energies[5, 0].item())
    assert trace.energies[-1, 0].item() < 0.5 and trace.energies[-1, 2].item() < 0.5  # both slid out
    assert trace.feasible.tolist() == [True, False, True]  # 1 was never feasible, and was pruned
    assert trace.translations[1, 0].item() == pytest.approx(0.25, abs=1e-4) and trace.at[1].item() == 5
    # With no feasible pose at all, the lowest final energy wins (as without a check).
    never = minimise(energy, r, t, Schedule(iterations=45, learning_rate=1e-2), lambda r_, t_: t_[:, 0] > 5)
    assert never.winner == int(never.energies[-1].argmin()) and not never.feasible.any()
    assert (never.at == 45).all()


def test_screening_starts_from_the_best_feasible_samples_and_fills_up_in_drawn_order():
    r = torch.eye(3).repeat(6, 1, 1)
    t = torch.tensor([[0.1, 0, 0], [0.9, 0, 0], [0.7, 0, 0], [0.2, 0, 0], [0.6, 0, 0], [0.3, 0, 0]])
    calls = []

    def energy(rotations, translations):
        calls.append(len(translations))
        return translations[:, 0]

    def feasible(rotations, translations):
        return translations[:, 0] > 0.5

    _, picked = screen_initial_poses(2, r, t, energy, feasible)
    assert picked[:, 0].tolist() == pytest.approx([0.6, 0.7])  # feasible, lowest energy first
    assert sum(calls) == 3  # only the feasible samples were scored
    _, filled = screen_initial_poses(5, r, t, energy, feasible)
    assert filled[:, 0].tolist() == pytest.approx([0.6, 0.7, 0.9, 0.1, 0.2])
    _, plain = screen_initial_poses(2, r, t, energy)
    assert plain[:, 0].tolist() == pytest.approx([0.1, 0.2])


# `feasible` computes only the measures whose limits are set: every limit on or off.
VERDICT_CONFIGS = [
    CFG,
    FeasibilityConfig(),  # the rules on the points past the tips at their defaults
    FeasibilityConfig(max_points_beyond=0, max_fraction_beyond=None, min_area_between=2e-4),
    FeasibilityConfig(max_points_beyond=3, max_between_span=None, min_points_between=1),
    FeasibilityConfig(max_points_beyond=None, max_fraction_beyond=0.05),
    FeasibilityConfig(max_fraction_beyond=0.2, min_area_between=1e-4),
    CFG.model_copy(update={"approach_distance": 0.0}),  # the boxes at the pose alone
]


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 300), st.sampled_from(range(len(VERDICT_CONFIGS))))
def test_the_batched_verdict_equals_the_full_check(seed, num, which):
    config = VERDICT_CONFIGS[which]
    g = torch.Generator().manual_seed(seed)
    cloud = plate()
    rotations = random_rotations(num, g).float()
    translations = cloud[torch.randint(len(cloud), (num,), generator=g)] + 0.01 * torch.randn(num, 3, generator=g)
    full = feasibility.check(cloud, rotations, translations, config).feasible
    assert torch.equal(feasibility.feasible(cloud, rotations, translations, config, chunk=64), full)


@pytest.mark.parametrize("config", VERDICT_CONFIGS)
def test_the_batched_check_agrees_where_some_poses_pass_and_some_do_not(config):
    """Top-down grasps over the plate and random ones: the full check accepts some and refuses
    some under every config (so the equality above is not one of all-False verdicts), and the
    batched verdict agrees."""
    g = torch.Generator().manual_seed(7)
    cloud = plate()
    rotations = torch.cat([top_down((0.5, 0.0, 0.1))[0].expand(200, 3, 3), random_rotations(200, g).float()])
    translations = torch.tensor([0.5, 0.0, 0.1]) + 0.02 * torch.randn(400, 3, generator=g)
    full = feasibility.check(cloud, rotations, translations, config).feasible
    assert full.any() and not full.all()
    assert torch.equal(feasibility.feasible(cloud, rotations, translations, config, chunk=64), full)


def test_the_cascade_agrees_with_the_full_check_at_the_boxes_faces():
    """`feasible` drops poses on a subsample of the cloud before the full check; poses whose
    finger faces lie within a few roundings of cloud points are where a careless pre-check would
    disagree. Top-down grasps straddling the plate, each finger face swept across the plate's
    faces (|y| = 3 mm) in steps of 0.1 um, plus jittered ones: both verdicts occur."""
    cloud = plate()
    # A finger's inner face (|y| = finger_y[0] in the grasp frame) on the plate's near side.
    offsets = [sign * (CFG.finger_y[0] - 0.003 + k * 1e-7) for sign in (1, -1) for k in range(-30, 31)]
    g = torch.Generator().manual_seed(0)
    jitter = (0.01 * torch.randn(200, 3, generator=g)).tolist()
    positions = [(0.5, y, 0.10) for y in offsets] + [(0.5 + a, b, 0.10 + c) for a, b, c in jitter]
    r = torch.cat([top_down(pos)[0] for pos in positions])
    t = torch.tensor(positions, dtype=torch.float32)
    full = feasibility.check(cloud, r, t, CFG).feasible
    assert full.any() and not full.all()
    assert torch.equal(feasibility.feasible(cloud, r, t, CFG, chunk=64), full)
    assert torch.equal(feasibility.feasible(cloud, r, t, CFG, subsample=1), full)


def test_translations_are_kept_inside_the_bounds():
    def energy(rotations, translations):
        return -translations[:, 0]  # runs off to +x for ever

    r, t = torch.eye(3)[None], torch.zeros(1, 3)
    bounds = (torch.tensor([-0.1, -0.1, -0.1]), torch.tensor([0.05, 0.1, 0.1]))
    trace = minimise(energy, r, t, Schedule(iterations=50, learning_rate=1e-2, bounds=bounds))
    assert trace.translations[0, 0].item() == pytest.approx(0.05)
    free = minimise(energy, r, t, Schedule(iterations=50, learning_rate=1e-2))
    assert free.translations[0, 0].item() > 0.4


def test_initial_translations_at_cloud_points_are_cloud_points_and_seeded():
    cloud = plate()
    r1, t1 = initial_poses(16, cloud, torch.Generator().manual_seed(3), "cloud")
    r2, t2 = initial_poses(16, cloud, torch.Generator().manual_seed(3), "cloud")
    assert torch.equal(r1, r2) and torch.equal(t1, t2)
    distances = torch.cdist(t1, cloud).min(1).values
    assert distances.max().item() == 0.0
    _, t_box = initial_poses(16, cloud, torch.Generator().manual_seed(3), "bbox")
    assert torch.cdist(t_box, cloud).min(1).values.max().item() > 0.0
    with pytest.raises(ValueError, match="unknown initial translations"):
        initial_poses(4, cloud, torch.Generator(), "sphere")


def _penalty_left_to_autograd(cloud, rotations, translations, config):
    """The collision penalty as it was before its gradient was written out (`_BoxDepth`)."""
    local = (cloud.unsqueeze(0) - translations.unsqueeze(1)) @ rotations
    total = local.new_zeros(len(rotations))
    for lo, hi in feasibility.gripper_boxes(config):
        depth = torch.minimum(local - local.new_tensor(lo), local.new_tensor(hi) - local).min(-1).values
        total = total + depth.clamp(min=0.0).sum(-1)
    heights = feasibility._corner_heights(rotations, translations, config, feasibility.gripper_boxes)
    return total + (cloud[:, 2].min() - heights).clamp(min=0.0).sum(-1)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), candidates=st.integers(1, 12), spread=st.floats(0.02, 0.2))
def test_the_collision_penalty_and_its_gradient_are_autograds_bit_for_bit(seed, candidates, spread):
    """`collision_penalty` (a hand-written gradient) against the same formula left to autograd,
    over random clouds and poses, some deep inside the cloud: the penalty and its gradients with
    respect to rotations and translations, bit for bit."""
    g = torch.Generator().manual_seed(seed)
    cloud = (torch.rand(200, 3, generator=g) - 0.5) * spread
    rotations = random_rotations(candidates, g, dtype=torch.float64).float()
    translations = (torch.rand(candidates, 3, generator=g) - 0.5) * spread
    weights = torch.rand(candidates, generator=g)
    grads = []
    for penalty in (feasibility.collision_penalty, _penalty_left_to_autograd):
        r, t = rotations.clone().requires_grad_(True), translations.clone().requires_grad_(True)
        value = penalty(cloud, r, t, CFG)
        grads.append((value, *torch.autograd.grad(value, [r, t], weights)))
    for got, expected in zip(*grads):
        assert torch.equal(got, expected)
