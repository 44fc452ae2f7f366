"""The grasp stage end to end, with a small occupancy network trained here for a few steps."""

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from ballpit.log.types import PointCloud, Pose
from ballpit.pipeline.grasping.config import GraspingConfig, LNDFConfig
from ballpit.pipeline.grasping.model import LNDF
from ballpit.pipeline.grasping.optimize import torch_threads
from ballpit.pipeline.grasping.query_points import box_query_points, grid_query_points, query_points_from_config
from ballpit.pipeline.grasping.stage import GraspDemo, demo_targets, demos_from_arrays, predict_grasp, rerank_inputs
from ballpit.training.lndf import TrainSettings, train
from ballpit.training.synthetic import make_dataset, mug, surface_points

# No screening (init_samples=0) unless a test asks for it: the descent from random starts.
CONFIG = GraspingConfig(num_inits=6, iterations=30, num_query_points=60, query_shape="box", prune_at=(), init_samples=0)


@pytest.fixture(autouse=True)
def one_thread():
    with torch_threads(1):
        yield


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    cfg = LNDFConfig(resolution=16, latent_dim=8, encoder_hidden=8, encoder_blocks=2, unet_levels=2,
                     unet_channels=8, decoder_hidden=16, decoder_blocks=3)
    with torch.random.fork_rng():
        torch.manual_seed(0)
        net = LNDF(cfg)
    data = make_dataset(6, seed=1, cloud_points=300, query_points=400)
    settings = TrainSettings(steps=15, batch_size=2, learning_rate=3e-3, progress=False, num_threads=1)
    train(net, data, settings, tmp_path_factory.mktemp("lndf"))
    return net


def _mug_cloud(yaw: float = 0.0, seed: int = 0) -> np.ndarray:
    points, _ = surface_points(mug(), 400, np.random.default_rng(seed))
    c, s = np.cos(yaw), np.sin(yaw)
    turn = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return (points @ turn.T + [0.5, 0.0, 0.0]).astype(np.float32)


def _handle_grasp() -> np.ndarray:
    """world_from_grasp: fingertips on the handle (x = 0.565 at mid-height), approaching along -x."""
    pose = np.eye(4)
    pose[:3, :3] = [[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]]  # grasp z = world -x
    pose[:3, 3] = [0.565, 0.0, 0.045]
    return pose


def _demos():
    return demos_from_arrays([_mug_cloud(seed=s) for s in (1, 2)], np.stack([_handle_grasp()] * 2))


def _predict(model, seed=0, config=CONFIG, cloud=None):
    cloud = PointCloud(_mug_cloud(yaw=0.7) if cloud is None else cloud)
    q = query_points_from_config(config)
    return predict_grasp(cloud, demo_targets(model, _demos(), q, config), q, model, config, seed)


def test_same_inputs_and_seed_give_the_same_grasp_bit_for_bit(model):
    a, b = _predict(model), _predict(model)
    assert a.grasp_pose == b.grasp_pose
    assert np.array_equal(a.energies, b.energies) and np.array_equal(a.descriptors, b.descriptors)
    assert not np.array_equal(_predict(model, seed=1).energies, a.energies)


def test_result_holds_every_candidate_at_every_iteration(model):
    result = _predict(model)
    k, q, d = CONFIG.num_inits, CONFIG.num_query_points, model.descriptor_dim
    assert result.energies.shape == (CONFIG.iterations + 1, k)
    assert len(result.candidates.positions) == len(result.initial_candidates.positions) == k
    assert result.descriptors.shape == result.target_descriptors.shape == (q, d)
    values = result.candidates.values
    # Each candidate's result is its best feasible pose at a check point, else its last: its
    # logged energy is the one at the logged iteration, and the winner is the best feasible.
    at = values["at"].astype(int)
    assert np.array_equal(values["energy"], result.energies[at, np.arange(k)].astype(np.float64))
    feasible = values["feasible"] == 1.0
    assert np.array_equal(at[~feasible], values["iterations"][~feasible].astype(int))
    ranked = np.where(feasible, values["energy"], np.inf) if feasible.any() else result.energies[-1]
    assert result.winner == int(np.nanargmin(ranked)) and values["chosen"][result.winner] == 1.0
    assert values["chosen"].sum() == 1.0
    # The grasp pose is the chosen candidate's, seated along its approach axis by the logged advance.
    advance = values["seat_advance"]
    assert np.count_nonzero(advance[np.arange(k) != result.winner]) == 0
    chosen = result.candidates.pose(result.winner)
    np.testing.assert_array_equal(result.grasp_pose.quaternion, chosen.quaternion)
    approach = chosen.matrix()[:3, 2]
    np.testing.assert_allclose(result.grasp_pose.position, chosen.position + advance[result.winner] * approach, atol=1e-6)
    unseated = _predict(model, config=CONFIG.model_copy(update={"seat": CONFIG.seat.model_copy(update={"enabled": False})}))
    assert unseated.grasp_pose == unseated.candidates.pose(unseated.winner)
    assert unseated.candidates.values["seat_advance"].max() == 0.0
    # Energy alone (the gripper check off): the results are the last poses, the lowest wins.
    plain = _predict(model, config=CONFIG.model_copy(update={"feasibility": CONFIG.feasibility.model_copy(
        update={"enabled": False})}))
    final = plain.candidates.values["energy"]
    assert plain.winner == int(np.argmin(final)) and np.array_equal(final, plain.energies[-1])
    assert final.min() < plain.energies[0].min()  # the descent lowered the best energy


def test_descriptors_at_the_chosen_pose_are_those_of_a_demo_made_there(model):
    """Demo grasps and results are the same frame: the one the query points live in."""
    cloud = _mug_cloud(yaw=0.7)
    result = _predict(model, cloud=cloud)
    q = query_points_from_config(CONFIG)
    again = demo_targets(model, [GraspDemo(cloud, result.grasp_pose.matrix())], q, CONFIG)
    np.testing.assert_allclose(again, result.descriptors, atol=2e-5)


def test_a_demo_on_the_same_cloud_has_zero_energy_at_its_own_pose(model):
    cloud = _mug_cloud()
    config = CONFIG.model_copy(update={"num_inits": 1, "iterations": 1, "learning_rate": 1e-9})
    demo = GraspDemo(cloud, _handle_grasp())
    grasp = Pose.from_matrix(_handle_grasp())
    q = query_points_from_config(config)
    result = predict_grasp(PointCloud(cloud), demo_targets(model, [demo], q, config), q, model, config, 0)
    assert result.energies[0, 0] > 1e-3  # a random start is far from the demo...
    at_demo = demo_targets(model, [GraspDemo(cloud, grasp.matrix())], q, config)
    assert np.abs(at_demo - result.target_descriptors).max() < 1e-6  # ...the demo pose is not


def test_successive_halving_and_early_stopping_are_honoured(model):
    config = CONFIG.model_copy(update={"prune_at": (10, 20), "iterations": 200, "early_stop_tol": 1e-3, "early_stop_patience": 5})
    result = _predict(model, config=config)
    last_step = result.energies.shape[0] - 2  # row k is the energy before step k; the last row after the last step
    assert last_step < 199  # stopped early
    # Every pruning iteration the descent reached halved the candidates (rounding up), none other did.
    expected = config.num_inits
    for step in config.prune_at:
        if step <= last_step:
            expected = math.ceil(expected / 2)
    alive = np.isfinite(result.energies).sum(axis=1)
    assert alive[-1] == expected
    assert list(np.flatnonzero(np.diff(alive))) == [s for s in config.prune_at if s <= last_step]
    assert np.isfinite(result.energies[-1, result.winner])


def test_the_model_comes_out_as_it_went_in(model):
    model.train()
    grads = [None if p.grad is None else p.grad.clone() for p in model.parameters()]
    _predict(model)
    assert model.training and all(p.requires_grad for p in model.parameters())
    for p, before in zip(model.parameters(), grads):  # autograd.grad left no gradient behind
        assert (p.grad is None and before is None) or torch.equal(p.grad, before)
    model.eval()


def test_inputs_are_checked(model):
    with pytest.raises(ValueError, match="2 demo clouds but 1 grasp poses"):
        demos_from_arrays([_mug_cloud(), _mug_cloud()], _handle_grasp()[None])
    q = query_points_from_config(CONFIG)
    with pytest.raises(ValueError, match="at least one demo"):
        demo_targets(model, [], q, CONFIG)
    with pytest.raises(ValueError, match="non-empty cloud"):
        predict_grasp(PointCloud(np.zeros((0, 3), np.float32)), demo_targets(model, _demos(), q, CONFIG), q, model, CONFIG, 0)
    with pytest.raises(ValueError, match="target descriptors for"):
        predict_grasp(PointCloud(_mug_cloud()), demo_targets(model, _demos(), q[:5], CONFIG), q, model, CONFIG, 0)


def test_query_points_fill_the_configured_box():
    lo, hi = (-0.04, -0.02, -0.05), (0.04, 0.02, 0.02)
    box = box_query_points(500, lo, hi, seed=3)
    assert box.shape == (500, 3) and box.dtype == np.float32
    assert (box >= lo).all() and (box <= hi).all()
    assert np.array_equal(box, box_query_points(500, lo, hi, seed=3))
    grid = grid_query_points(300, lo, hi)
    assert 0.7 * 300 < len(grid) < 1.3 * 300 and (grid >= lo).all() and (grid <= hi).all()
    np.testing.assert_allclose(grid.mean(0), np.add(lo, hi) / 2, atol=1e-6)


def test_query_points_live_in_the_grasp_frame(model):
    """The chosen pose maps the query points straight to where the descriptors were taken: no
    hand offset inside the stage (kinematics applies it)."""
    cloud = _mug_cloud(yaw=0.7)
    result = _predict(model, cloud=cloud)
    pose = result.grasp_pose.matrix()
    world = query_points_from_config(CONFIG) @ pose[:3, :3].T + pose[:3, 3]
    with torch.no_grad():
        grid = model.encode(torch.from_numpy(cloud)[None])
        expected = model.descriptors(grid, torch.from_numpy(world.astype(np.float32))[None])[0]
    np.testing.assert_allclose(expected.numpy(), result.descriptors, atol=2e-5)


def test_every_candidate_carries_the_gripper_verdict_and_the_winner_is_the_best_feasible(model):
    """The reach test alone decides here (the other criteria relaxed), so some candidates pass
    and some fail; on this sparse synthetic cloud, with the default criteria, none passes and
    the lowest energy wins."""
    reach_only = CONFIG.feasibility.model_copy(update={
        "max_collision_points": 10_000, "min_points_between": 0, "max_between_span": None, "min_area_between": None,
        "floor_tolerance": 1.0})
    result = _predict(model, config=CONFIG.model_copy(update={"num_inits": 24, "feasibility": reach_only}))
    values = result.candidates.values
    for key in ("feasible", "collision_points", "points_between", "between_span", "between_area", "points_beyond",
                "below_floor", "reachable"):
        assert values[key].shape == (24,)
    np.testing.assert_array_equal(values["feasible"], values["reachable"])
    assert 0 < values["feasible"].sum() < 24  # both kinds present: the ranking is exercised
    feasible = values["feasible"] == 1.0
    assert feasible[result.winner]
    assert values["energy"][result.winner] == values["energy"][feasible].min()
    assert values["energy"][result.winner] > values["energy"].min()  # a lower-energy one was out of reach

    strict = _predict(model, config=CONFIG.model_copy(update={"num_inits": 24}))
    assert not strict.candidates.values["feasible"].any()
    assert strict.winner == int(np.argmin(strict.candidates.values["energy"]))


def test_screening_starts_the_descent_from_the_best_feasible_of_many_samples(model):
    from ballpit.pipeline.grasping import feasibility
    from ballpit.pipeline.grasping.optimize import initial_poses

    reach_only = CONFIG.feasibility.model_copy(update={
        "max_collision_points": 10_000, "min_points_between": 0, "max_between_span": None, "min_area_between": None,
        "floor_tolerance": 1.0})
    config = CONFIG.model_copy(update={"num_inits": 8, "init_samples": 200, "feasibility": reach_only})
    result = _predict(model, config=config)
    start = result.initial_candidates
    rotations = torch.from_numpy(np.stack([Pose(p, q).matrix()[:3, :3] for p, q in zip(start.positions, start.quaternions)]))
    translations = torch.from_numpy(start.positions)
    assert feasibility.approach_ok(rotations, translations, reach_only).all()  # all 8 starts can be reached
    # ... while the first 8 of the same draws, unscreened (what the descent would start from
    # without screening), cannot all be.
    r, t = initial_poses(200, torch.from_numpy(_mug_cloud(yaw=0.7)), torch.Generator().manual_seed(0), "cloud")
    assert not feasibility.approach_ok(r[:8].double(), t[:8].double(), reach_only).all()
    # The starts are cloud points, and the screened run is as reproducible as any.
    assert torch.cdist(translations.float(), torch.from_numpy(_mug_cloud(yaw=0.7))).min(1).values.max() < 1e-6
    assert _predict(model, config=config).grasp_pose == result.grasp_pose


@pytest.mark.parametrize("rule", [{"max_points_beyond": 0}, {"max_fraction_beyond": 0.0}])
def test_the_points_beyond_rule_judges_results_not_the_screened_starts(model, rule):
    """With `max_points_beyond` (or `max_fraction_beyond`) the starts are screened as without it
    (a start's fingertips say little of where its descent ends), while every result is judged by
    it: the winner, when any result passes, has no points past the tips (both at 0)."""
    from ballpit.pipeline.grasping import feasibility

    reach_only = CONFIG.feasibility.model_copy(update={
        "max_collision_points": 10_000, "min_points_between": 0, "max_between_span": None, "min_area_between": None,
        "floor_tolerance": 1.0})
    plain = CONFIG.model_copy(update={"num_inits": 12, "init_samples": 300, "feasibility": reach_only})
    strict = plain.model_copy(update={"feasibility": reach_only.model_copy(update=rule)})
    a, b = _predict(model, config=plain), _predict(model, config=strict)
    starts = a.initial_candidates
    np.testing.assert_array_equal(starts.positions, b.initial_candidates.positions)
    np.testing.assert_array_equal(starts.quaternions, b.initial_candidates.quaternions)
    # ... though the rule would have refused some of those starts (so screening with it differs)
    rotations = torch.from_numpy(np.stack([Pose(p, q).matrix()[:3, :3] for p, q in zip(starts.positions, starts.quaternions)]))
    cloud = torch.from_numpy(_mug_cloud(yaw=0.7)).double()
    verdict = feasibility.check(cloud, rotations, torch.from_numpy(starts.positions), strict.feasibility)
    assert (verdict.beyond > 0).any()
    values = b.candidates.values
    assert np.array_equal(values["feasible"] == 1.0, (values["points_beyond"] == 0) & (values["reachable"] == 1.0))
    assert values["feasible"].any()  # some result passes, so the winner is judged by the rule
    assert values["points_beyond"][b.winner] == 0 and values["feasible"][b.winner] == 1.0


def test_the_paper_method_is_one_config_away(model):
    """L-NDF as published: no feasibility, unbounded translations, bounding-box initialisation."""
    paper = CONFIG.model_copy(update={"feasibility": CONFIG.feasibility.model_copy(update={"enabled": False}),
                                      "translation_margin": None, "init_translations": "bbox"})
    result = _predict(model, config=paper)
    energies = result.candidates.values["energy"]
    assert result.winner == int(np.argmin(energies))
    assert _predict(model, config=paper).grasp_pose == result.grasp_pose


def test_the_rerank_chooses_the_feasible_result_with_the_lowest_energy_on_its_lattice(model):
    """With `rerank` on, the winner is the feasible result whose L1 energy over the re-rank
    lattice (recomputed here from the logged result poses) is lowest; the descent is the same,
    and without it the stage is as it was (no `rerank_energy`, the descent's winner)."""
    from ballpit.pipeline.grasping.optimize import descriptor_energy
    from ballpit.pipeline.grasping.query_points import rerank_query_points

    reach_only = CONFIG.feasibility.model_copy(update={
        "max_collision_points": 10_000, "min_points_between": 0, "max_between_span": None, "min_area_between": None,
        "floor_tolerance": 1.0})
    plain = CONFIG.model_copy(update={"num_inits": 24, "feasibility": reach_only})
    config = plain.model_copy(update={"rerank": plain.rerank.model_copy(update={"enabled": True, "num_query_points": 200})})
    cloud = PointCloud(_mug_cloud(yaw=0.7))
    q, lattice = query_points_from_config(config), rerank_query_points(config)
    assert len(lattice) > 2 * len(q)
    demos = _demos()
    base = predict_grasp(cloud, demo_targets(model, demos, q, plain), q, model, plain, 0)
    targets = demo_targets(model, demos, lattice, config)
    result = predict_grasp(cloud, demo_targets(model, demos, q, config), q, model, config, 0,
                           rerank_points=lattice, rerank_targets=targets)
    assert "rerank_energy" not in base.candidates.values
    np.testing.assert_array_equal(result.energies, base.energies)  # the same descent
    feasible = result.candidates.values["feasible"] == 1.0
    assert 0 < feasible.sum() < 24
    # every result's re-rank energy, recomputed from the logged candidate poses
    rotations = torch.from_numpy(np.stack([result.candidates.pose(i).matrix()[:3, :3] for i in range(24)])).float()
    translations = torch.from_numpy(result.candidates.positions).float()
    with torch.no_grad():
        energy = descriptor_energy(model, model.encode(torch.from_numpy(cloud.xyz)[None]), torch.from_numpy(lattice),
                                   torch.from_numpy(targets), "l1")(rotations, translations).double().numpy()
    np.testing.assert_allclose(result.candidates.values["rerank_energy"], energy, rtol=1e-4)
    assert result.winner == int(np.flatnonzero(feasible)[np.argmin(result.candidates.values["rerank_energy"][feasible])])
    assert result.candidates.values["chosen"][result.winner] == 1.0
    # the stage follows the targets it is given: against the descriptors another feasible result
    # has on the lattice (its energy there is zero), that result wins
    from ballpit.pipeline.grasping.optimize import pose_descriptors

    j = int(np.flatnonzero(feasible & (np.arange(24) != result.winner))[0])
    with torch.no_grad():
        grid = model.encode(torch.from_numpy(cloud.xyz)[None])
        at_j = pose_descriptors(model, grid, torch.from_numpy(lattice), rotations[j:j + 1], translations[j:j + 1])[0]
    other = predict_grasp(cloud, demo_targets(model, demos, q, config), q, model, config, 0,
                          rerank_points=lattice, rerank_targets=at_j.numpy())
    assert other.winner == j != result.winner
    with pytest.raises(ValueError, match="rerank is enabled"):
        predict_grasp(cloud, demo_targets(model, demos, q, config), q, model, config, 0)
    # what callers pass: nothing when it is off, the lattice and the targets above when on
    assert rerank_inputs(model, demos, plain) == {}
    given = rerank_inputs(model, demos, config)
    np.testing.assert_array_equal(given["rerank_points"], lattice)
    np.testing.assert_array_equal(given["rerank_targets"], targets)


def _bar_points(angle_deg: float, n: int = 3000, seed: int = 0) -> torch.Tensor:
    """A round bar 20 cm long through the origin of the grasp frame, across its approach axis at
    `angle_deg` from the pads' axis (x), as a cloud in that frame (the identity pose)."""
    rng = np.random.default_rng(seed)
    a = np.deg2rad(angle_deg)
    along, around = rng.uniform(-0.1, 0.1, n), rng.uniform(0.0, 2 * np.pi, n)
    direction, side = np.array([np.cos(a), np.sin(a), 0.0]), np.array([-np.sin(a), np.cos(a), 0.0])
    points = (along[:, None] * direction + 0.006 * np.cos(around)[:, None] * side
              + 0.006 * np.sin(around)[:, None] * np.array([0.0, 0.0, 1.0]))
    return torch.from_numpy(points.astype(np.float32))


@pytest.mark.parametrize("angle", [-60.0, -20.0, 5.0, 35.0, 75.0])
def test_the_grasp_is_turned_into_line_with_what_its_pads_pinch(angle):
    from ballpit.pipeline.grasping.stage import _align_turn

    config = GraspingConfig(align={"enabled": True}, feasibility={"enabled": False})
    turn, slope = _align_turn(_bar_points(angle), torch.eye(3), torch.zeros(3), config)
    assert math.degrees(turn) == pytest.approx(angle, abs=1.5) and math.degrees(slope) < 1.5
    # nothing between the pads, or nothing with a direction: not turned, no slope
    for points in (_bar_points(angle) + torch.tensor([0.0, 0.0, 0.1]),
                   torch.from_numpy(np.random.default_rng(1).normal(scale=0.008, size=(500, 3)).astype(np.float32))):
        turn, slope = _align_turn(points, torch.eye(3), torch.zeros(3), config)
        assert turn == 0.0 and math.isnan(slope)


@pytest.mark.parametrize("tilt", [20.0, 45.0])
def test_a_turn_is_taken_only_where_what_the_pads_pinch_lies_level_enough(tilt):
    """The same bar across the pads at 30 deg, tilted `tilt` out of level (the world's z is the
    grasp frame's here): taken within `max_slope_deg`, not beyond it, and the slope is reported
    either way (a little under the bar's: the window cuts its ends aslant)."""
    from ballpit.pipeline.grasping.stage import _align_turn

    tilted = _bar_points(30.0) @ torch.from_numpy(Rotation.from_rotvec(
        np.deg2rad(tilt) * np.array([-np.sin(np.pi / 6), np.cos(np.pi / 6), 0.0])).as_matrix().T.astype(np.float32))
    for max_slope in (30.0, 90.0):
        config = GraspingConfig(align={"enabled": True, "max_slope_deg": max_slope}, feasibility={"enabled": False})
        turn, slope = _align_turn(tilted, torch.eye(3), torch.zeros(3), config)
        assert tilt * 0.9 - 1.0 <= math.degrees(slope) <= tilt + 1.0
        assert math.degrees(turn) == (pytest.approx(30.0, abs=1.5) if tilt <= max_slope else 0.0)


def test_a_turn_that_puts_a_finger_into_the_cloud_is_not_taken():
    """A bar at 30 deg across the pads, and a knob where the turned grasp's finger would be:
    the grasp as chosen passes the gripper check, the turned one has the knob inside a finger,
    so it is not turned; without the knob it is."""
    from ballpit.pipeline.grasping import feasibility
    from ballpit.pipeline.grasping.stage import _about_z, _align_turn

    config = GraspingConfig(align={"enabled": True})
    hand = torch.tensor([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])  # approaching straight down
    at = torch.tensor([0.5, 0.0, 0.1])
    floor = torch.from_numpy(np.random.default_rng(2).uniform([-0.15, -0.15, 0.059], [0.15, 0.15, 0.06], (800, 3)).astype(np.float32))
    bar = _bar_points(30.0)
    knob_at = _about_z(math.radians(30.0)) @ torch.tensor([0.0, 0.053, -0.01])
    knob = knob_at + 0.003 * torch.randn(40, 3, generator=torch.Generator().manual_seed(0))
    plain, knobbed = (torch.cat(parts) @ hand.T + at for parts in ([bar, floor], [bar, floor, knob]))
    assert bool(feasibility.feasible(plain, hand[None], at[None], config.feasibility)[0])
    assert bool(feasibility.feasible(knobbed, hand[None], at[None], config.feasibility)[0])
    turned = (hand @ _about_z(math.radians(30.0)))[None]
    assert int(feasibility.check(knobbed, turned, at[None], config.feasibility).collisions[0]) > 0
    assert math.degrees(_align_turn(plain, hand, at, config)[0]) == pytest.approx(30.0, abs=1.5)
    assert _align_turn(knobbed, hand, at, config)[0] == 0.0


def test_with_align_the_chosen_grasp_is_the_plain_one_turned_and_logged(model):
    assert CONFIG.align.enabled  # the default
    plain = _predict(model, config=CONFIG.model_copy(update={"align": CONFIG.align.model_copy(update={"enabled": False})}))
    # loose enough (a deep window, any slope) that the small model's grasp on the synthetic mug is turned
    loose = {"enabled": True, "depth": 0.1, "min_points": 3, "min_elongation": 1.0, "max_slope_deg": 90.0}
    aligned_config = CONFIG.model_copy(update={"align": CONFIG.align.model_copy(update=loose)})
    aligned = _predict(model, config=aligned_config)
    assert "align_turn" not in plain.candidates.values and "align_slope" not in plain.candidates.values
    slopes = aligned.candidates.values["align_slope"]
    assert np.isnan(np.delete(slopes, aligned.winner)).all()
    turns = aligned.candidates.values["align_turn"]
    assert np.count_nonzero(turns[np.arange(len(turns)) != aligned.winner]) == 0
    turn = float(turns[aligned.winner])
    assert turn != 0.0 and 0.0 <= slopes[aligned.winner] <= np.pi / 2  # a real turn, so the pose below is a test
    c, s = math.cos(turn), math.sin(turn)
    expected = plain.grasp_pose.matrix()[:3, :3] @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(aligned.grasp_pose.matrix()[:3, :3], expected, atol=1e-5)
    np.testing.assert_allclose(aligned.grasp_pose.position, plain.grasp_pose.position, atol=1e-7)
    assert aligned.winner == plain.winner
