"""The rules on the chosen grasp (`grasping.choice`): what they allow, and that the stage applies
them to its choice only, changing nothing where the winner meets them."""

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from ballpit.log.types import PointCloud
from ballpit.pipeline.grasping import choice
from ballpit.pipeline.grasping.config import ChoiceConfig, GraspingConfig
from ballpit.pipeline.grasping.optimize import torch_threads
from ballpit.pipeline.grasping.query_points import query_points_from_config
from ballpit.pipeline.grasping.stage import demo_targets, predict_grasp
from ballpit.pipeline.opening import opening_height
from tests.test_grasp_stage import _demos, _mug_cloud
from tests.test_grasp_stage import model as model  # noqa: F401 (the module's trained model fixture)

OFF = ChoiceConfig(max_approach_up=None, arch_height=None)  # no rule (the default has both since session 29)


@pytest.fixture(autouse=True)
def one_thread():
    with torch_threads(1):
        yield


def _box_cloud(half_x: float, half_y: float, height: float, rise: float | None, seed: int = 0) -> np.ndarray:
    """Points on an open box standing on z = 0 and, with `rise`, a 2 cm wide arch rising that far
    over its opening along y (a basket's handle)."""
    rng = np.random.default_rng(seed)
    a, b = rng.uniform(size=(2, 1200))
    parts = [np.column_stack([np.full(1200, s * half_x), half_y * (2 * a - 1), height * b]) for s in (-1, 1)]
    parts += [np.column_stack([half_x * (2 * a - 1), np.full(1200, s * half_y), height * b]) for s in (-1, 1)]
    parts.append(np.column_stack([half_x * (2 * a - 1), half_y * (2 * b - 1), np.zeros(1200)]))
    if rise is not None:
        theta = rng.uniform(0.0, np.pi, 2400)
        parts.append(np.column_stack([rng.uniform(-0.01, 0.01, 2400), -half_y * np.cos(theta),
                                      height + rise * np.sin(theta)]))
    return np.concatenate(parts) + [0.5, 0.0, 0.0]


def _approaching(up: np.ndarray) -> torch.Tensor:
    """(K, 3, 3) grasp rotations whose approach axis (z) rises by `up` (its world z), closing along world y."""
    rotations = []
    for u in up:
        z = np.array([np.sqrt(1.0 - u * u), 0.0, u])
        y = np.array([0.0, 1.0, 0.0])
        rotations.append(np.stack([np.cross(y, z), y, z], 1))
    return torch.tensor(np.array(rotations))


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])  # the stage's are float32
def test_the_approach_may_rise_only_as_far_as_the_limit(dtype):
    up = np.array([-1.0, 0.0, 0.19, 0.21, 0.5, 0.9])
    cloud = _box_cloud(0.06, 0.05, 0.08, None).astype(np.float32)
    translations = torch.tensor([[0.5, 0.0, 0.05]] * len(up), dtype=dtype)
    rotations = _approaching(up).to(dtype)
    allowed = choice.allowed(cloud, rotations, translations, ChoiceConfig(max_approach_up=0.2, arch_height=None))
    assert allowed.tolist() == [True, True, True, False, False, False]
    assert choice.allowed(cloud, rotations, translations, OFF).all()


@settings(max_examples=25, deadline=None)
@given(half_x=st.floats(0.04, 0.16), half_y=st.floats(0.04, 0.16), height=st.floats(0.05, 0.15),
       rise=st.one_of(st.none(), st.floats(0.05, 0.2), st.floats(0.005, 0.03)))
def test_a_container_with_an_arch_over_its_opening_is_held_above_the_opening(half_x, half_y, height, rise):
    """Grasps at the rim, below it and just above it are refused where an arch rises 5 cm or more
    over the opening (`arch_height` 4 cm), and the rule is off where none does (no arch, or one
    at most 3 cm high): a mug's handle lies below its rim."""
    cloud = _box_cloud(half_x, half_y, height, rise).astype(np.float32)  # as the stage's
    config = ChoiceConfig(max_approach_up=None, arch_height=0.04, min_above_opening=0.03)
    opening = opening_height(cloud.astype(np.float64))
    assert opening == pytest.approx(height, abs=0.006)  # the rim, not the arch's top
    heights = np.array([height - 0.03, height, opening + 0.028, opening + 0.032, height + 0.1])
    translations = torch.tensor([[0.5, 0.0, z] for z in heights], dtype=torch.float32)
    rotations = _approaching(np.full(len(heights), -1.0)).float()
    allowed = choice.allowed(cloud, rotations, translations, config).tolist()
    if rise is not None and rise >= 0.05:
        assert allowed == [False, False, False, True, True]
    else:
        assert allowed == [True] * 5


def _predict(model, config, seed=0):
    cloud = PointCloud(_mug_cloud(yaw=0.7))
    q = query_points_from_config(config)
    return predict_grasp(cloud, demo_targets(model, _demos(), q, config), q, model, config, seed)


# The descent of `test_grasp_stage`'s tests, with the gripper test down to the reach only (on the
# sparse synthetic mug the default criteria refuse every result).
BASE = GraspingConfig(num_inits=24, iterations=30, num_query_points=60, query_shape="box", prune_at=(), init_samples=0)
REACH_ONLY = BASE.model_copy(update={"feasibility": BASE.feasibility.model_copy(update={
    "max_collision_points": 10_000, "min_points_between": 0, "max_between_span": None, "min_area_between": None,
    "floor_tolerance": 1.0})})


def _approach_up(result, i: int) -> float:
    return float(result.candidates.pose(i).matrix()[2, 2])


def test_the_rules_judge_the_choice_only_and_change_nothing_where_the_winner_meets_them(model):  # noqa: F811
    free = _predict(model, REACH_ONLY.model_copy(update={"choice": OFF}))
    values = free.candidates.values
    assert not OFF.active and "choice_ok" not in values  # off: the log as before the rules
    feasible = values["feasible"] == 1.0
    assert 0 < feasible.sum() < 24
    ups = np.array([_approach_up(free, i) for i in range(24)])
    # A limit the winner meets: the same grasp, bit for bit.
    loose = ChoiceConfig(max_approach_up=float(ups[free.winner]) + 1e-6, arch_height=None)
    same = _predict(model, REACH_ONLY.model_copy(update={"choice": loose}))
    assert same.grasp_pose == free.grasp_pose and same.winner == free.winner
    assert same.candidates.values["choice_ok"][same.winner] == 1.0
    # A limit just below the winner's approach, which some other feasible result meets: the
    # descent is the same and the choice is the lowest-energy feasible result the rule allows.
    limit = float(ups[free.winner]) - 1e-6
    assert (feasible & (ups <= limit)).any(), "the test needs a feasible result under the limit"
    strict = _predict(model, REACH_ONLY.model_copy(update={"choice": ChoiceConfig(max_approach_up=limit, arch_height=None)}))
    np.testing.assert_array_equal(strict.energies, free.energies)
    ok = strict.candidates.values["choice_ok"] == 1.0
    np.testing.assert_array_equal(ok, ups <= limit)
    assert strict.winner != free.winner and ok[strict.winner] and feasible[strict.winner]
    assert values["energy"][strict.winner] == values["energy"][feasible & ok].min()
    # No feasible result allowed: the choice as without the rules, and the log says none was.
    none = _predict(model, REACH_ONLY.model_copy(update={"choice": ChoiceConfig(max_approach_up=-1.0, arch_height=None)}))
    assert none.grasp_pose == free.grasp_pose
    assert not none.candidates.values["choice_ok"].any()


def test_the_rules_hold_with_the_rerank_too(model):  # noqa: F811
    """With the re-rank on, the rules narrow the re-rank's choice the same way, and fall back to the
    re-rank's winner (not the descent's) when no feasible result meets them. The re-rank targets
    are the descriptors another feasible result has on the lattice, so the two winners differ."""
    from ballpit.pipeline.grasping.optimize import pose_descriptors
    from ballpit.pipeline.grasping.query_points import rerank_query_points

    config = REACH_ONLY.model_copy(update={"rerank": REACH_ONLY.rerank.model_copy(
        update={"enabled": True, "num_query_points": 120})})
    cloud = PointCloud(_mug_cloud(yaw=0.7))
    q, lattice = query_points_from_config(config), rerank_query_points(config)
    descent = _predict(model, REACH_ONLY.model_copy(update={"choice": OFF}))
    feasible = descent.candidates.values["feasible"] == 1.0
    j = int(np.flatnonzero(feasible & (np.arange(24) != descent.winner))[0])
    pose = descent.candidates.pose(j).matrix()
    with torch.no_grad():
        grid = model.encode(torch.from_numpy(cloud.xyz)[None])
        targets = pose_descriptors(model, grid, torch.from_numpy(lattice), torch.from_numpy(pose[None, :3, :3]).float(),
                                   torch.from_numpy(pose[None, :3, 3]).float())[0].numpy()

    def run(rules):
        ruled = config.model_copy(update={"choice": rules})
        return predict_grasp(cloud, demo_targets(model, _demos(), q, ruled), q, model, ruled, 0,
                             rerank_points=lattice, rerank_targets=targets)

    free = run(OFF)
    assert free.winner == j != descent.winner
    ups = np.array([_approach_up(free, i) for i in range(24)])
    # The re-rank's winner meets the rule: still chosen, bit for bit.
    same = run(ChoiceConfig(max_approach_up=float(ups[j]) + 1e-6, arch_height=None))
    assert same.grasp_pose == free.grasp_pose and same.candidates.values["choice_ok"][j] == 1.0
    # It does not, and another feasible result does: the allowed one with the lowest re-rank energy.
    limit = float(ups[j]) - 1e-6
    values = run(ChoiceConfig(max_approach_up=limit, arch_height=None)).candidates.values
    allowed = feasible & (values["choice_ok"] == 1.0)
    assert allowed.any(), "the test needs a feasible result under the limit"
    chosen = int(np.flatnonzero(values["chosen"] == 1.0)[0])
    assert chosen != j and allowed[chosen]
    assert values["rerank_energy"][chosen] == values["rerank_energy"][allowed].min()
    # None is allowed: the re-rank's winner, as without the rules (not the descent's).
    none = run(ChoiceConfig(max_approach_up=-1.0, arch_height=None))
    assert not none.candidates.values["choice_ok"].any() and none.grasp_pose == free.grasp_pose


def test_the_arch_rule_goes_through_the_stage(model):  # noqa: F811
    """The synthetic mug has no arch (its handle lies below the rim): with the rule set every
    result is allowed and the grasp is the one chosen without it; with an arch so low that the
    mug's own rim counts, none at the rim is."""
    free = _predict(model, REACH_ONLY.model_copy(update={"choice": OFF}))
    ruled = _predict(model, REACH_ONLY.model_copy(update={"choice": ChoiceConfig(max_approach_up=None, arch_height=0.04)}))
    assert ruled.candidates.values["choice_ok"].all() and ruled.grasp_pose == free.grasp_pose
    cloud = _mug_cloud(yaw=0.7).astype(np.float64)
    opening = opening_height(cloud)
    assert cloud[:, 2].max() - opening < 0.04
    low = ChoiceConfig(max_approach_up=None, arch_height=max(1e-4, float(cloud[:, 2].max() - opening) / 2),
                       min_above_opening=0.0)
    lowered = _predict(model, REACH_ONLY.model_copy(update={"choice": low}))
    np.testing.assert_array_equal(lowered.candidates.values["choice_ok"] == 1.0,
                                  lowered.candidates.positions[:, 2] >= opening)
