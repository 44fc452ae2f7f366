"""Real recorded failures, one (or more) per failure mode, for the classifier's and the view's tests.

Each recipe records one episode with the real recorder (`record.runner.run_episode`: the PyBullet
world, the stages through the stage table, the monitor, the writer) and a setting that makes it
fail the way its mode says: a pour tipped only 30 degrees leaves the ball in the mug, a grasp
80 mm above the handle closes on air, a ball pit 1.3 m away is out of reach, and so on. The grasp
comes from the ground-truth oracle (`episode.grasp=ground_truth`, shifted or turned where the
recipe says) and perception from the simulator's masks (`perception.backend=oracle`), so that
each failure is the recipe's and the episodes take seconds. Nothing is constructed by hand: the
logs are what the recorder writes, so they cannot drift from it.

    run = record_failure_run(tmp_dir / "run", resources)   # a run directory: episodes/, index.parquet
    run.paths["pour_30_degrees"]                           # recipe name -> log path

Each episode's id is `fail-<recipe>` (they share a container and seed, not an id). The run also
holds one success (`poured`), so that choosing its failures has something to leave out.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from ballpit.analysis import failures as f
from ballpit.config import Config
from ballpit.log import types as t
from ballpit.pipeline.grasping.ground_truth import ground_truth_grasp
from ballpit.record.run import eval_specs, index_row, write_index
from ballpit.record.runner import run_episode
from ballpit.stages.resources import Resources

ORACLES = ("episode.grasp=ground_truth", "perception.backend=oracle")


def moved_grasp(offset=(0.0, 0.0, 0.0), turn_deg: float = 0.0, axis: str = "z") -> Callable[..., object]:
    """The ground-truth grasp stage, its pose moved by `offset` (m, world) and turned `turn_deg`
    about its own `axis`: a grasp stage that chose wrong, in a known way."""

    def grasp(ground_truth, config):
        result = ground_truth_grasp(ground_truth, config)
        pose = result.grasp_pose
        turned = Rotation.from_quat(pose.quaternion) * Rotation.from_euler(axis, turn_deg, degrees=True)
        result.grasp_pose = t.Pose(pose.position + np.asarray(offset), turned.as_quat())
        return result

    return grasp


def raising_grasp(ground_truth, config):
    raise RuntimeError("the grasp stage crashed")


@dataclass(frozen=True)
class Recipe:
    mode: str  # the primary failure mode the episode must get
    evidence: str  # a regular expression its evidence must match (`re.search`; most are plain phrases)
    overrides: tuple[str, ...] = ()
    grasp: Callable[..., object] | None = None  # in place of the grasp stage
    object_class: str = "mug"
    index: int = 0
    mesh: Callable[[Path], Path] | None = None  # writes the container's mesh into a directory; world.object_mesh


def brick(directory: Path) -> Path:
    """A solid box 8 x 8 x 6 cm as a user's container mesh: no cavity, so no place for a ball."""
    import trimesh

    path = directory / "brick.obj"
    path.write_text(trimesh.exchange.obj.export_obj(trimesh.creation.box(extents=(0.08, 0.08, 0.06))))
    return path


RECIPES: dict[str, Recipe] = {
    "out_of_time": Recipe(f.TIMEOUT_OR_CRASH, "before the pour had finished", ("episode.duration_s=8",)),
    "grasp_stage_raised": Recipe(f.TIMEOUT_OR_CRASH, "the grasping stage raised: RuntimeError: the grasp stage crashed",
                                 ("episode.duration_s=8",), raising_grasp),
    "too_few_points": Recipe(f.PERCEPTION, "perception failed: too few points", ("perception.min_points=1000000", "episode.duration_s=8")),
    "grasp_above_handle": Recipe(f.GRASP_MISSED_HANDLE, "80 mm from the nearest handle grasp", ("episode.duration_s=12",),
                                 moved_grasp((0.0, 0.0, 0.08))),
    "pit_out_of_reach": Recipe(f.SINGULARITY_OR_JOINT_LIMIT, "then IK did not reach", ("world.ball_pit_position=[0,1.3,0]", "episode.duration_s=20")),
    "ik_cannot_step": Recipe(f.IK_NOT_CONVERGED, "IK did not reach the pregrasp keyframe",
                             ("kinematics.ik_max_iterations=1", "kinematics.ik_restarts=0", "kinematics.ik_max_step=0.001",
                              "kinematics.tracking_iterations=1", "episode.duration_s=12")),
    # 3 cm too low, the fingers touch the container on the way in; with a 1 N grip the lift then
    # fails. (With the full 40 N grip, a grasp 3 to 4 cm low is pushed aside and fails on one
    # machine, and lifts on another: session 6's AVX2-only machine lifted it, and the recipe is
    # about the classifier, not about how much a low grasp can take.) Whether the touch also
    # pushes the container past the displacement threshold depends on the machine too (session
    # 16's AVX512 machine: moved 12 mm), and either is this mode's evidence of the approach.
    "grasp_too_low": Recipe(f.KINEMATIC_COLLISION, r"(touched the container|container moved \d+ mm) during grasp",
                            ("episode.duration_s=12", "world.gripper_force=1"), moved_grasp((0.0, 0.0, -0.03))),
    # 2.3 N: the middle of the window where the lift holds and the fast carry shakes the mug out
    # (session 23's machine: 2.2-2.4 N; 2.0 N lifts nothing, at 2.5 N the ball leaves and the mug
    # stays; on sessions 16-22's, 2.5 N slipped).
    "weak_grip_fast_carry": Recipe(f.GRASP_SLIPPED, "fell out of the hand",
                                   ("world.gripper_force=2.3", "kinematics.durations.move_to_pit_s=0.5", "kinematics.max_joint_velocity=6",
                                    "episode.duration_s=14")),
    "held_on_its_side": Recipe(f.BALL_LOST_BEFORE_POUR, "ball 0 left the container during lift", ("episode.duration_s=14",),
                               moved_grasp(turn_deg=90.0, axis="x")),
    # Tipped 30 deg, the ball stays in: the evidence says how far the container tipped, and of how far planned.
    "pour_30_degrees": Recipe(f.POUR_MISSED_PIT, r"0 of 1 balls in the pit after the pour \(0 left the container during it\); "
                              r"the container tipped at most (2[5-9]|3[0-5]) deg of the 30 planned",
                              ("kinematics.pour_angle_deg=30", "episode.duration_s=20")),
    # Poured 30 cm behind the pit's centre, the ball leaves the mug beside the pit: the evidence
    # says so, and how far off its edge.
    "pour_far_back": Recipe(f.POUR_MISSED_PIT, r"\(1 left the container during it: 1 beside the pit, up to \d+ mm off its edge\)",
                            ("kinematics.pour_lead=0.3", "episode.duration_s=20")),
    # The pit's walls raised to 45 cm: the arm carrying the mug over them strikes them, at the
    # joints' torque limits (no other rule matches: the mug stays in the hand, the ball in it).
    "arm_into_the_pit": Recipe(f.KINEMATIC_COLLISION, r"panda_\w+ pressed on the ball pit with \d+ N during \w+",
                               ("world.ball_pit_size=[0.3,0.3,0.45]", "episode.duration_s=20")),
    "no_balls": Recipe(f.UNEXPLAINED, "no rule matched", ("world.num_balls=0", "episode.duration_s=20")),
    "solid_container": Recipe(f.SCENE_INVALID, "no cavity that holds a ball", ("world.decomposition=vhacd",), mesh=brick),
    "poured": Recipe("", "", ("episode.duration_s=20",)),  # a success: the same scene, nothing changed
}
# The first recipe of each mode: one real failure per mode.
ONE_PER_MODE: dict[str, str] = {}
for _name, _recipe in RECIPES.items():
    if _recipe.mode:
        ONE_PER_MODE.setdefault(_recipe.mode, _name)


def recipe_config(recipe: Recipe, directory: Path | None = None) -> Config:
    """The recipe's config; a recipe with a mesh writes it into `directory`."""
    mesh = [f"world.object_mesh={recipe.mesh(directory)}"] if recipe.mesh is not None and directory is not None else []
    return Config().override([*ORACLES, *recipe.overrides, *mesh])


def record_failure(path: Path, name: str, resources: Resources, recipe: Recipe | None = None) -> Path:
    """Record recipe `name` (or `recipe`, under that name) as episode `fail-<name>` at `path`."""
    recipe = recipe or RECIPES[name]
    spec = dataclasses.replace(eval_specs(recipe.object_class, recipe.index + 1, seed=5)[recipe.index], episode_id=f"fail-{name}")
    replacements = {"grasping": recipe.grasp} if recipe.grasp is not None else {}
    run_episode(spec, recipe_config(recipe, path.parent), resources, path, replacements=replacements)
    return path


@dataclass(frozen=True)
class FailureRun:
    root: Path
    paths: dict[str, Path]  # recipe name -> its log


def record_failure_run(root: Path, resources: Resources, names=None) -> FailureRun:
    """Record the recipes `names` (default: all) into a run directory: `episodes/fail-<name>.mcap`
    and the index the recorder writes (`record.run.write_index`)."""
    (root / "episodes").mkdir(parents=True, exist_ok=True)
    paths = {name: record_failure(root / "episodes" / f"fail-{name}.mcap", name, resources) for name in (names or RECIPES)}
    write_index(root, [index_row(p) for p in paths.values()])
    return FailureRun(root, paths)


def copy_as(source: Path, out: Path, episode_id: str) -> Path:
    """A copy of the log `source` as episode `episode_id`: every record as it is (raw, not
    decoded), the card's id changed."""
    import json

    from mcap.writer import CompressionType, Writer

    from ballpit.log.reader import EpisodeReader

    log = EpisodeReader(source)
    with open(out, "wb") as f:
        writer = Writer(f, compression=CompressionType.ZSTD)
        writer.start(profile=log.header.profile, library=log.header.library)
        for meta in log.metadata_records():
            card = {**meta.metadata, "episode_id": json.dumps(episode_id)} if meta.name == "episode" else dict(meta.metadata)
            writer.add_metadata(meta.name, card)  # the card's fields are JSON
        for att in log.attachment_records():
            writer.add_attachment(att.create_time, att.log_time, att.name, att.media_type, att.data)
        schemas = {sid: writer.register_schema(s.name, s.encoding, s.data) for sid, s in log.schemas.items()}
        channels = {cid: writer.register_channel(c.topic, c.message_encoding, schemas.get(c.schema_id, 0), dict(c.metadata))
                    for cid, c in log.channels.items()}
        for channel, msg in log.raw_messages():
            writer.add_message(channels[channel.id], msg.log_time, msg.data, msg.publish_time, msg.sequence)
        writer.finish()
    return out


def make_failed_run(root: Path, resources: Resources, size: int = 300) -> int:
    """A run directory of `size` episodes of which 12 failed, for the benchmarks: every failure
    recipe, and a second pour that missed (on another mug), recorded; the rest copies of one
    recorded success under their own ids (`copy_as`). run.json holds the default config (each
    episode's own is in its log). Returns the number of failures."""
    import json

    import pandas as pd

    from ballpit.config import Config

    episodes = root / "episodes"
    episodes.mkdir(parents=True)
    recipes = {name: r for name, r in RECIPES.items() if r.mode}
    recipes["pour_30_degrees_second"] = dataclasses.replace(RECIPES["pour_30_degrees"], index=1)
    rows = [index_row(record_failure(episodes / f"fail-{name}.mcap", name, resources, recipe)) for name, recipe in recipes.items()]
    poured = record_failure(root / "poured.mcap", "poured", resources)
    rows += [index_row(copy_as(poured, episodes / f"ok-{i:04d}.mcap", f"ok-{i:04d}")) for i in range(size - len(rows))]
    assert all(r["success"] for r in rows[len(recipes):]), "the recipe 'poured' must pour"
    write_index(root, rows)
    (root / "run.json").write_text(json.dumps({"config": json.loads(Config().to_json()), "episodes": []}))
    return int((~pd.read_parquet(root / "index.parquet")["success"]).sum())
