"""Configs of the L-NDF grasping stage (`GraspingConfig`) and of its occupancy network
(`LNDFConfig`, stored inside every weights file so that a file alone rebuilds its model)."""

from typing import Literal

from pydantic import Field, model_validator

from ballpit.configbase import Section
from ballpit.pipeline.robot import MAX_FINGER_TRAVEL


class LNDFConfig(Section):
    """Architecture of the local occupancy network (see `ballpit.pipeline.grasping.model`).

    The defaults are the shipped weights' architecture, their read-out aside (all decoder blocks:
    `train.SHIPPED_MODEL`; the default is L-NDF's last block). ConvONet's 64-cell planes, 4 U-Net
    levels and 5-block encoder / decoder took 5 s per batch of 8 on this shared 2-core machine,
    too slow to train within the 45-minute budget; 32 cells over a 0.3 m cube (1 cm cells,
    enough for every container of the library), 3 levels, 3 + 4 blocks took 0.9 s.
    """

    feature_grid: Literal["triplane", "grid3d"] = "triplane"
    resolution: int = Field(32, ge=4, le=256)  # cells per side of each plane / of the grid
    latent_dim: int = Field(32, ge=1)  # channels of the feature grid
    encoder_hidden: int = Field(32, ge=1)
    encoder_blocks: int = Field(3, ge=1)
    unet_levels: int = Field(3, ge=1, le=5)
    unet_channels: int = Field(16, ge=1)  # channels of the U-Net's first level, doubled per level
    decoder_hidden: int = Field(32, ge=1)
    decoder_blocks: int = Field(4, ge=1)
    # Decoder blocks whose activations, concatenated, form the descriptor (L-NDF: the last one).
    descriptor_layers: tuple[int, ...] = (-1,)
    # Side, in metres, of the cube around the cloud's mean that maps onto the unit cube; the
    # feature grid covers the unit cube plus `padding` so that a cloud whose mean is off its
    # centre still falls inside.
    extent: float = Field(0.3, gt=0.0)
    padding: float = Field(0.1, ge=0.0)


Vec3 = tuple[float, float, float]


class FeasibilityConfig(Section):
    """The open gripper against the observed cloud (`ballpit.pipeline.grasping.feasibility`).

    Boxes in the grasp frame (m), measured on the Panda URDF with the fingers open (finger AABB
    |x| <= 14.5 mm, |y| in [35.9, 70.4] mm, z in [-45.5, 16.3] mm; hand |x| <= 35.6 mm, |y| <= 108 mm,
    z in [-130, -30] mm), the fingers' inner faces at the open width (|y| = 40 mm), the rest shrunk
    by 2-4 mm for the AABBs' margin.

    Reach: the arm stands at `robot_base_xy` and cannot take grasps that approach from below or
    back toward its base (measured: such poses were the benchmark's `unreachable` failures), so
    the approach axis's upward component must be at most `max_approach_up` and its component
    toward the base (horizontal, from the grasp to the base) at most `max_approach_toward_base`.
    """

    enabled: bool = True
    finger_half_width: float = Field(0.011, gt=0.0)
    finger_y: tuple[float, float] = (MAX_FINGER_TRAVEL, 0.066)  # inner (open) and outer face of a finger, |y|
    finger_z: tuple[float, float] = (-0.044, 0.014)
    palm_box: tuple[Vec3, Vec3] = ((-0.033, -0.104, -0.128), (0.033, 0.104, -0.032))
    # Weight of `feasibility.collision_penalty` (per metre of summed depth) added to the
    # descriptor energy during the descent, so that candidates slide out of the cloud and the
    # floor; 0 leaves the energy L-NDF's alone (the verdict still ranks the candidates).
    collision_weight: float = Field(0.1, ge=0.0)
    penalty_points: int = Field(256, ge=1)  # cloud points the penalty looks at (every k-th)
    max_collision_points: int = Field(0, ge=0)
    floor_tolerance: float = Field(0.005, ge=0.0)  # m below the cloud's lowest point
    min_points_between: int = Field(20, ge=0)
    # What lies between the fingers must be pinchable: its extent along the closing axis (y),
    # from the `span_rank`-th lowest to the `span_rank`-th highest point between the fingers
    # (robust to a stray point), at most this (m); None: no limit. A thin band crossing the
    # fingers askew (a basket's arch held on its side) spans far more than it is thick and
    # can leave the fingers as they close. Chosen on seed 2032's eval baskets (its grasping input,
    # the 2048-point sample): 4 of the 6 failures' grasps spanned 39-45 mm (two of them closed
    # on nothing), against 5 of the 94 successes'; the chosen grasps of every mug (at most 21 mm)
    # and bowl (37 mm) there and on the train split (seed 3001) stay within it.
    max_between_span: float | None = Field(0.038, gt=0.0)
    span_rank: int = Field(2, ge=1, le=1000)
    # ... and there must be enough of it: the visible material between the fingers, estimated as
    # the points between times the area each cloud point stands for (the cloud's bounding-box
    # surface over its number of points, so that the estimate does not depend on the object's
    # size or the sample's), at least this (m^2); None: no limit. The mug grasps that missed their
    # handle had as few points between the fingers at a mug's density as a basket's thin arch
    # has at a basket's. Off by default since session 11: 1e-3 was chosen on seeds 3001 (train
    # split) and 2032 (every chosen grasp that missed a mug's handle below 0.9e-3, 2 of 2; every
    # success of any class above 1.18e-3), but it refused every handle grasp of the corpus's tall
    # mug (0.7-0.92e-3; 2 of 5 poured with it, 5 of 5 without, corpus seed 4), and re-run from
    # recorded perception it moved no Table II (seed 2033: 2 fixed, 1 broken; seed 2034: 2 fixed,
    # 2 broken).
    min_area_between: float | None = Field(None, gt=0.0)
    # What the fingers close on must have air behind it: at most this many cloud points in the
    # slab between the fingers from their tips to `beyond_depth` past them (m, along the
    # approach); None: no limit. A handle (or a basket's arch) is a bar with its opening behind
    # it; a container's wall or rim, which the descriptor field can rank as well as its handle,
    # goes on past the tips. Counted on the stage's input cloud (perception's 2048-point sample).
    # It judges the descent's results, not the screened starts (`stage.predict_grasp`). Chosen
    # (session 15) on the logged candidates of seeds 2033-2041's Table II runs: the chosen grasps
    # of the mugs that missed their handle had 12-76 points there, 99 % of mug successes at most
    # 10 (baskets' 21, bowls' 0); then what-ifs from recorded perception (the train split at
    # 3002, the corpus at seeds 4-6, Table II at 2042): see the README's figures.
    max_points_beyond: int | None = Field(15, ge=0)
    # ... and, relative to what the fingers close on: at most this fraction of the points between
    # the fingers (`between_z` long) lie in that slab; None: no limit. A count depends on how
    # densely the cloud samples the object (a big container's 2048 points are sparser), a
    # fraction does not: a wall that goes on past the tips puts about `beyond_depth` over the
    # fingers' length there (0.17), a handle or an arch with air behind it none. Judged like the
    # count: the descent's results, not the screened starts. Chosen (session 16) on the logged
    # candidates of seed 2043's Table II (dev) and the train split at 3003: the chosen grasps
    # of 7 of their 8 grasp failures had 0.23-0.48 there (the eighth, a basket held by the arch's
    # side, 0), mug successes at most 0.13; then what-ifs from recorded perception: see the
    # README's figures.
    max_fraction_beyond: float | None = Field(0.2, ge=0.0)
    beyond_depth: float = Field(0.01, gt=0.0, le=0.1)
    # The part of the fingers' length (grasp-frame z) that the points between must lie in.
    between_z: tuple[float, float] = (-0.044, 0.014)
    # The approach, judged too (m; 0: the grasp pose alone): the fingers' and the palm's boxes
    # are swept back along -z by this distance for every verdict (the cloud, the floor), so a
    # candidate is feasible only when the open gripper can also come in from the pre-grasp pose
    # along its approach axis without meeting the cloud (the kinematics stage backs off
    # `kinematics.pregrasp_distance`, 0.10 m, and moves in straight from there: the default is
    # that distance, set a priori; a config that sets that key and not this one takes that
    # distance here too, `ballpit.config.FOLLOWS`; a recorded config holds both and
    # keeps them). The descent's collision penalty keeps the unswept boxes.
    # Found on real-size baskets (train split, seeds 3010-3011): 6 of the 15 failures of 160
    # episodes were the hand (or link 7) pushing the basket on its way to the pre-grasp pose,
    # each with that pose itself in the cloud; there 145 -> 150 / 160 with it. Pre-registered
    # fresh tests (session 32, eval seeds 2081-2084, the corpus at seed 26): README's figures.
    approach_distance: float = Field(0.1, ge=0.0, le=0.5)
    robot_base_xy: tuple[float, float] = (0.0, 0.0)
    max_approach_up: float = Field(0.5, ge=-1.0, le=1.0)
    max_approach_toward_base: float = Field(0.5, ge=-1.0, le=1.0)
    # The descent judges its candidates at the start, at pruning, at the end and every this
    # many iterations (0: never in between); each keeps its best feasible pose, and the stage
    # returns the best of those (`optimize.minimise`).
    check_every: int = Field(25, ge=0)


class SeatConfig(Section):
    """Seating the chosen grasp along its approach axis (`ballpit.pipeline.grasping.seat`): a
    grasp whose facing surface (the `rank`-th lowest grasp-frame z among the cloud points between
    the open fingers) lies ahead of `max_surface_z` (m) is advanced so that it lands at
    `surface_z`, by at most `max_advance`, keeping the largest feasible advance in `step` steps.
    The shipped demos put it 4.0-5.9 mm behind the grasp origin."""

    enabled: bool = True
    max_surface_z: float = Field(0.0, ge=-0.05, le=0.05)
    surface_z: float = Field(-0.004, ge=-0.05, le=0.05)
    max_advance: float = Field(0.02, ge=0.0, le=0.1)
    step: float = Field(0.001, gt=0.0, le=0.01)
    rank: int = Field(3, ge=1, le=1000)  # robust to a stray point or two

    @model_validator(mode="after")
    def _target_behind_trigger(self) -> "SeatConfig":
        if self.surface_z > self.max_surface_z:
            raise ValueError(f"seat.surface_z ({self.surface_z}) must not lie ahead of seat.max_surface_z "
                             f"({self.max_surface_z}): a seated grasp would be seated again")
        return self


class RerankConfig(Section):
    """Choosing among the descent's results by a finer energy (`ballpit.pipeline.grasping.stage`):
    when enabled, the chosen candidate is the feasible result (every candidate's best feasible
    pose, `optimize.minimise`) whose L1 energy over a lattice of `num_query_points` in the same
    query box, against the demos' mean descriptors there, is lowest, rather than the one whose
    descent energy (`num_query_points` of the descent, plus the collision penalty) is. Off by
    default. The lead (session 12, offline over the dev seeds 2033-2035's recorded candidates):
    a 1000-point lattice brought 2 of 6 mug grasps that missed the handle within 40 mm of it and
    moved none of 36 mug successes beyond 40 mm; it did nothing for the baskets. Measured in
    session 14 as what-ifs from recorded perception (README, Current figures): 3 fixed and 1
    broken (by a 0.24 mm move: chaos) over 690 episodes of the train split 3002 and seeds 2039
    and 2040, at +0.1 s per grasp: left off."""

    enabled: bool = False
    num_query_points: int = Field(1000, ge=3, le=100000)


class ChoiceConfig(Section):
    """Rules on the grasp the stage chooses (on by default since session 29), judged on the
    descent's feasible results only (the screening, the pruning and the descent never see them): the chosen grasp is
    the best result (by descent energy, or the re-rank's) that meets them, or, when none does, the
    best feasible result as without them (with a rule set, each result's 1/0 verdict is logged as
    the candidates' "choice_ok"). When the grasp chosen without them meets them, it is still
    chosen, bit for bit. They judge each result as the descent left it, before the chosen one is
    seated (`seat`, up to `seat.max_advance` along its approach). With feasibility off, a
    candidate pruned early competes at the pose it was pruned at, as it does with feasibility on.

    - `max_approach_up`: the chosen grasp's approach axis rises at most this (the world z of its
      unit approach axis; the search's own limit is `feasibility.max_approach_up`). None: no limit.
    - `arch_height`, `min_above_opening`: a cloud that rises at least `arch_height` (m) above its
      opening (`ballpit.pipeline.opening.opening_height`: something arches over it, as a basket's
      handle does; the cloud's highest point counts, so one stray point can set it) is held above
      its opening: the chosen result's origin lies at least `min_above_opening` (m) above it. None:
      no such rule (and `min_above_opening` unused).

    Measured (session 22) with `max_approach_up=0.2 arch_height=0.04`, as what-ifs from recorded
    perception on real-size containers (`world.object_sizes=real`), where every chosen grasp they
    move is a basket's: the train split at seed 3007 (chosen on), baskets 43 -> 48 of 50 (5 fixed,
    0 broken: 3 rim grasps and 2 grasps on an arch's side approached from below); fresh Table II at
    seed 2058, baskets 82 -> 83 of 100 (3 fixed, 2 broken: two rim grasps that had poured became
    arch grasps that did not; three moved to within 50 mm of the true grasp and still failed, two of
    them with the arm falling behind its command in the pour). Not adopted: the rule written
    before was a net gain of at least 2 there. They move no chosen grasp of the compact library
    (1050 logged episodes). Adopted in session 29, on top of the aligned grasp (`align`), by its
    pre-registered test on fresh runs: real-size baskets at eval seed 2072 85 -> 89 / 100 (4
    fixed, none broken), compact baskets at 2068 and the mesh corpus at seed 25 unchanged."""

    max_approach_up: float | None = Field(0.2, ge=-1.0, le=1.0)
    arch_height: float | None = Field(0.04, gt=0.0)
    min_above_opening: float = Field(0.03, ge=-0.5, le=0.5)

    @property
    def active(self) -> bool:
        """Whether any rule is set."""
        return self.max_approach_up is not None or self.arch_height is not None


class AlignConfig(Section):
    """Turning the chosen grasp about its approach axis into line with what its pads will pinch
    (`ballpit.pipeline.pinch`): closing fingers turn an arch or a handle that crosses the pads
    at an angle into line with them, and once lifted the container turns with it, which the
    pour does not expect (the corpus's 33 cm basket: up to 50 deg, its exit point 5.8 cm off).
    The grasp is turned by the angle of the cloud's points between the open fingers (within
    `finger_y[0]` of the approach axis, `depth` of the grasp point along it; at least
    `min_points`, elongated at least `min_elongation`), so the container is not; a turn that
    would put the fingers or the palm into the cloud where the chosen grasp had none is not
    taken, nor one where those points do not lie within `max_slope_deg` of level (the cloud's
    frame's z is up): the pinch turns a bar lying across the pads, an arch's top; lower on an
    arch it slopes through them and the fingers slide along it instead (real-size baskets
    grasped 37-99 mm from the arch's top turned 0-60 % of the predicted angle). 30 deg was
    chosen on session 28's runs (the dev basket: 18 fixed 3 broken ungated, 17 / 3 at 30; the
    real-size baskets of eval seed 2066: 2 / 5 ungated, 1 / 1 at 30); 90 takes every turn.
    On by default since session 29, by its pre-registered test on fresh runs (the 33 cm corpus
    basket at corpus seed 23: 70 -> 85 / 100; 500 procedural episodes: 1 fixed, none broken)."""

    enabled: bool = True
    depth: float = Field(0.02, gt=0.0, le=0.1)
    min_points: int = Field(20, ge=3, le=100000)
    min_elongation: float = Field(2.0, ge=1.0, le=100.0)
    max_slope_deg: float = Field(30.0, ge=0.0, le=90.0)


class GraspingConfig(Section):
    """Energy minimisation over grasp poses (L-NDF), plus the query points' box.

    Defaults differ from the paper's 20 inits x 500 iterations x 1000 random points, each change
    measured (`benchmarks/grasp_accuracy.py --split train`, `benchmarks/grasp_speed.py`):
    2000 random poses at observed points are screened (one energy and gripper check each) and the
    40 best feasible ones descended for 100 iterations with successive halving (40 -> 20 -> 10 ->
    5 at iterations 10, 25, 50) on 150 lattice points; every candidate keeps its best feasible
    pose. Set `init_samples=0 num_inits=20 init_translations=bbox iterations=500
    num_query_points=1000 query_shape=box prune_at=[]` and `feasibility.enabled=false
    translation_margin=null seat.enabled=false align.enabled=false choice.max_approach_up=null
    choice.arch_height=null` for the paper's method. The grasp is chosen among the results by the
    `choice` rules, seated along its approach axis when it stops short of the handle (`seat`) and
    turned into line with what its pads pinch (`align`).
    """

    num_inits: int = Field(40, ge=1, le=1024)
    # Where candidates start: uniform in the cloud's bounding box (L-NDF) or at observed points.
    # Most of a container's bounding box is air, where the descriptor field is flat, so from
    # "bbox" most candidates never reach the surface (measured: 1-2 of 20 ended with anything
    # between the fingers); "cloud" starts every candidate on it.
    init_translations: Literal["bbox", "cloud"] = "cloud"
    # Screening: draw this many random poses (as above), score each once (energy, and the
    # gripper check when enabled) and start the descent from the `num_inits` best; 0 starts it
    # from `num_inits` random poses (L-NDF).
    init_samples: int = Field(2000, ge=0, le=100000)
    iterations: int = Field(100, ge=1, le=10000)
    learning_rate: float = Field(1e-2, gt=0.0)
    energy: Literal["l1", "cosine"] = "l1"
    num_query_points: int = Field(150, ge=3)
    query_box_min: tuple[float, float, float] = (-0.04, -0.02, -0.05)
    query_box_max: tuple[float, float, float] = (0.04, 0.02, 0.02)
    query_shape: Literal["box", "grid"] = "grid"  # a lattice in the box, or uniform random in it
    query_seed: int = 0  # of the random box points (they are fixed for a config, like demos)
    # Successive halving: the iterations at which the worse half of the candidates is dropped.
    prune_at: tuple[int, ...] = (10, 25, 50)
    # Early stopping: stop once no candidate improved by more than the tolerance (energy units)
    # over `early_stop_patience` iterations; 0 disables it.
    early_stop_tol: float = Field(0.0, ge=0.0)
    early_stop_patience: int = Field(20, ge=1)
    # Torch intra-op threads during the stage: part of what makes its result bit-exact. One,
    # because on a shared 2-core machine two threads made each kernel up to 100x slower.
    num_threads: int = Field(1, ge=1)
    # The optimiser keeps each candidate's grasp origin inside the cloud's bounding box grown by
    # this margin (m): the origin lies between the fingertips, so a grasp far from every
    # observed point cannot hold anything. None: unbounded (the paper's method).
    translation_margin: float | None = Field(0.02, ge=0.0)
    feasibility: FeasibilityConfig = FeasibilityConfig()
    seat: SeatConfig = SeatConfig()
    align: AlignConfig = AlignConfig()
    rerank: RerankConfig = RerankConfig()
    choice: ChoiceConfig = ChoiceConfig()
    weights: str = "default"
    demos: str = "default"
