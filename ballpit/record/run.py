"""A run: many recorded episodes in one directory, with an index, resumable at any point.

    runs/NAME/
      run.json              the run's resolved config and episode list: a resumed run must match
      episodes/<id>.mcap    one log per episode
      episodes/<id>.broken-<k>.mcap   what an interrupted episode had left, recovered and kept
      index.parquet         one row per finished episode: card, outcome, stage times

Started again after an interruption, a run skips every episode whose log is complete, recovers
the log of the one that was cut (kept beside it, never deleted) and records it again.
"""

from __future__ import annotations

import contextlib
import json
import os
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pandas as pd
from tqdm import tqdm

from ballpit.config import Config
from ballpit.errors import SceneError, UserError
from ballpit.log import topics
from ballpit.log.reader import EpisodeReader
from ballpit.log.recover import recover
from ballpit.record.executors import Executor, SerialExecutor
from ballpit.record.runner import EpisodeSpec
from ballpit.record.scene import container_for
from ballpit.stages.resources import Resources

CLASS_IDS = {"mug": 0, "basket": 1, "bowl": 2, "cup": 3, "bottle": 4, "box": 5}
INSTANCES = 1_000_000  # instances per class in the eval split


def eval_specs(object_class: str, episodes: int, seed: int, kind: str = "eval") -> list[EpisodeSpec]:
    """The episodes of an evaluation: held-out instances, each with its own derived seed."""
    if object_class not in CLASS_IDS:
        raise UserError(f"unknown object class {object_class!r} (known: {', '.join(CLASS_IDS)})")
    specs = []
    for i in range(episodes):
        derived = np.random.SeedSequence([seed, CLASS_IDS[object_class], i]).generate_state(2)
        specs.append(
            EpisodeSpec(
                episode_id=f"{kind}-{object_class}-s{seed}-{i:04d}",
                kind=kind,
                object_class=object_class,
                instance=int(derived[0]) % INSTANCES,
                seed=int(derived[1]),
            )
        )
    return specs


def _run_record(config: Config, specs: list[EpisodeSpec]) -> dict:
    return {"config": json.loads(config.to_json()), "episodes": [asdict(s) for s in specs]}


def prepare_run_dir(out: Path, config: Config, specs: list[EpisodeSpec]) -> None:
    """Create the run directory, or check that an existing one is this same run."""
    record = _run_record(config, specs)
    path = out / "run.json"
    if path.exists():
        try:
            old = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as err:
            raise UserError(f"{path} is unreadable ({err}): remove it or choose another --out") from None
        if old["config"] != record["config"]:
            raise UserError(f"{out} holds a run with another config: choose another --out")
        known = {e["episode_id"]: e for e in old["episodes"]}
        clash = [s.episode_id for s in specs if s.episode_id in known and known[s.episode_id] != asdict(s)]
        if clash:
            raise UserError(f"{out}: episode {clash[0]} was planned differently in the existing run")
        record["episodes"] = old["episodes"] + [asdict(s) for s in specs if s.episode_id not in known]
    (out / "episodes").mkdir(parents=True, exist_ok=True)
    _write_atomic(path, json.dumps(record, indent=1).encode())


def _write_atomic(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def episode_path(out: Path, spec: EpisodeSpec) -> Path:
    return out / "episodes" / f"{spec.episode_id}.mcap"


def finished(path: Path) -> bool:
    """A complete log with an outcome."""
    if not path.exists():
        return False
    try:
        log = EpisodeReader(path, recover=True)
    except UserError:
        return False
    return log.complete and topics.OUTCOME in log.topic_names()


def set_aside(path: Path) -> Path:
    """Keep what an interrupted episode wrote: recovered into a valid file beside it."""
    k = 0
    while (kept := path.with_name(f"{path.stem}.broken-{k}.mcap")).exists():
        k += 1
    try:
        recover(path, kept)
    except UserError:
        os.replace(path, kept.with_suffix(".raw"))  # not even a readable header: keep the bytes
    else:
        path.unlink()
    return kept


def index_row(path: Path) -> dict:
    log = EpisodeReader(path)
    card, outcome = log.card, log.last(topics.OUTCOME)
    stages = {name: rec.wall_time_s for name in ("perception", "grasping", "kinematics") if (rec := log.last(topics.stage(name)))}
    return {
        **{k: v for k, v in asdict(card).items() if k != "extra"},
        "success": outcome.success,
        "balls_in_pit": outcome.balls_in_pit,
        "balls_total": outcome.balls_total,
        "details": outcome.details,
        **{f"time_{k}_s": v for k, v in stages.items()},
        "path": str(path.relative_to(path.parent.parent)),
    }


def write_index(out: Path, rows: list[dict]) -> pd.DataFrame:
    frame = pd.DataFrame(rows)
    tmp = out / "index.parquet.tmp"
    frame.to_parquet(tmp, index=False)
    os.replace(tmp, out / "index.parquet")
    return frame


def _prepare_container(config: Config) -> None:
    """Read and decompose an external mesh once, here, before any worker: a mesh the user must
    fix (unreadable, in millimetres) stops the run at once with one line, and the workers find
    its pieces in the cache instead of each computing them."""
    if config.world.object_mesh:
        with contextlib.suppress(SceneError):  # no usable container: every episode logs that as its failure
            container_for(config.world, 0)


def record_run(
    out: Path,
    config: Config,
    specs: list[EpisodeSpec],
    *,
    progress: bool = True,
    executor: Executor | None = None,
    resources: Resources | None = None,
) -> pd.DataFrame:
    """Record every episode of `specs` not yet finished in `out`; returns the run's index.

    The index is rewritten after every episode, so an interrupted run loses nothing finished."""
    out = Path(out)
    _prepare_container(config)
    prepare_run_dir(out, config, specs)
    rows = {s.episode_id: index_row(p) for s in specs if finished(p := episode_path(out, s))}
    todo = [s for s in specs if s.episode_id not in rows]
    for spec in todo:
        if episode_path(out, spec).exists():
            set_aside(episode_path(out, spec))
    executor = executor or SerialExecutor(resources)
    successes = sum(r["success"] for r in rows.values())
    bar = tqdm(total=len(todo), desc=f"recording {out.name}", unit="episode", disable=not progress)
    for summary in executor.run(config, [(s, episode_path(out, s)) for s in todo]):
        rows[summary.spec.episode_id] = index_row(summary.path)
        successes += int(summary.outcome.success)
        bar.update(1)
        bar.set_postfix_str(f"success {successes}/{len(rows)}")
        write_index(out, [rows[s.episode_id] for s in specs if s.episode_id in rows])
    bar.close()
    return write_index(out, [rows[s.episode_id] for s in specs if s.episode_id in rows])
