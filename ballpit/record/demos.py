"""`ballpit record demos`: scripted demonstrations, one episode log each, and the demo set.

Each attempt's log holds its camera frames, the partial cloud the demo set keeps (deprojected
with the simulator's mask, as the demonstrator sees it), the grasp in the world and in the
object frame, the query points, and whether the lift held (the outcome). The kept attempts
make the demo set the grasping stage loads.
"""

from __future__ import annotations

from pathlib import Path

from tqdm import tqdm

from ballpit.config import Config
from ballpit.datasets.containers import EVAL_CLASSES
from ballpit.datasets.splits import SPLIT_SEEDS
from ballpit.errors import UserError
from ballpit.log import topics
from ballpit.log import types as t
from ballpit.log.writer import EpisodeWriter
from ballpit.record.demonstrator import DemoResult, attempt_demos, demo_split, make_demo_set


def log_demo(path: Path, result: DemoResult, config: Config) -> None:
    card = t.EpisodeCard(f"demo-{result.container.name}", "demo", result.container.object_class, result.container.name,
                         result.seed, num_balls=config.demo.num_balls)
    with EpisodeWriter(path, card, config.to_json()) as log:
        log.attach("object/mesh.obj", result.container.visual_mesh().export(file_type="obj").encode(), "model/obj")
        for frame in result.frames:
            log.camera_frame(frame)
        stamp = result.frames[0].stamp if result.frames else 0.0
        log.write(topics.PERCEPTION_CLOUD, t.PointCloud(result.cloud.xyz, result.cloud.rgb, result.cloud.fields, "world", stamp))
        log.write(topics.GRASP_QUERY_POINTS, t.PointCloud(result.query_points, frame_id="grasp", stamp=stamp))
        log.write(topics.GRASP_POSE, result.grasp_world, stamp)
        log.write(topics.DEMO_GRASP_OBJECT, result.grasp_object, stamp)
        log.write(topics.OBJECTS, t.Transforms(["object"], [result.object_pose], stamp))
        log.stage_boundary()
        held = t.EpisodeOutcome(result.success, 0, 0, "" if result.success else "grasp_missed_handle", result.reason, stamp)
        log.write(topics.OUTCOME, held)


def record_demos(out: Path, config: Config, progress: bool = True) -> tuple[Path, int, int]:
    """Record demonstrations into `out`; returns (demo set path, kept, attempted)."""
    if config.demo.target == "handle" and config.demo.object_class not in EVAL_CLASSES:  # failed on its first instance
        raise UserError(f"demo.object_class={config.demo.object_class}: a {config.demo.object_class} has no handle; "
                        f"demo.target=handle takes {', '.join(EVAL_CLASSES)} (demo.target=rim takes every class)")
    split = demo_split(config.demo.object_class)
    size = SPLIT_SEEDS[split][1] - SPLIT_SEEDS[split][0]
    last = config.demo.first_index + config.demo.max_attempts
    if last > size:  # the attempts would run past the split's instances
        raise UserError(f"demo.first_index={config.demo.first_index} with demo.max_attempts={config.demo.max_attempts} "
                        f"runs past the {split} split's {size} {config.demo.object_class} instances (indices 0-{size - 1}): "
                        "lower either")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out} is a file: give a directory for the demos")
    demo_set_path = out / f"{config.demo.object_class}_{config.demo.target}.npz"
    if demo_set_path.exists():
        raise UserError(f"{demo_set_path} exists already: choose another --out")
    earlier = sorted((out / "episodes").glob("demo-*.mcap")) if (out / "episodes").is_dir() else []
    if earlier:
        raise UserError(f"{out / 'episodes'} holds the logs of an earlier recording ({earlier[0].name}, ...): choose another --out")
    (out / "episodes").mkdir(parents=True, exist_ok=True)
    kept: list[DemoResult] = []
    attempts = 0
    bar = tqdm(total=config.demo.num_demos, desc="demos", unit="demo", disable=not progress)
    for result in attempt_demos(config, config.demo):
        log_demo(out / "episodes" / f"demo-{attempts:04d}-{result.container.name}.mcap", result, config)
        attempts += 1
        if result.success:
            kept.append(result)
            bar.update(1)
        bar.set_postfix_str(f"{attempts} attempts")
    bar.close()
    if not kept:
        raise UserError(f"no demonstration held in {attempts} attempts: see the logs in {out / 'episodes'}")
    make_demo_set(kept, config, config.demo).save(demo_set_path)
    return demo_set_path, len(kept), attempts
