"""A run: many recorded episodes in one directory, with an index, resumable at any point.

    runs/NAME/
      run.json              the run's resolved config and episode list: a resumed run must match
                            (the same episodes, or more of them: `plan_run`)
      episodes/<id>.mcap    one log per episode
      episodes/<id>.broken-<k>.mcap   what an interrupted episode had left, recovered and kept
      episodes/<id>.broken-<k>.raw    a damaged log's original bytes (or a log with no readable header)
      index.parquet         one row per finished episode: card, outcome, stage times

Started again after an interruption, a run skips every episode whose log is complete, recovers
the log of the one that was cut (kept beside it, never deleted) and records it again.
"""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from tqdm import tqdm

from ballpit.config import Config, as_recorded, build_config
from ballpit.datasets.splits import SPLIT_CLASSES, SPLIT_SEEDS
from ballpit.errors import SceneError, UserError
from ballpit.log import topics
from ballpit.log.files import whole_file
from ballpit.log.reader import EpisodeReader
from ballpit.log.runs import RunRecordError, read_run_json
from ballpit.record.aside import set_aside
from ballpit.record.executors import Executor, SerialExecutor, Task, record_episode
from ballpit.record.runner import EpisodeSpec
from ballpit.record.scene import container_for
from ballpit.stages.preflight import check_files
from ballpit.stages.resources import Resources

CLASS_IDS = {"mug": 0, "basket": 1, "bowl": 2, "cup": 3, "bottle": 4, "box": 5}
INSTANCES = 1_000_000  # instances per class in the eval split
SPEC_FIELDS = tuple(f.name for f in fields(EpisodeSpec))


MAX_EPISODES = 100_000  # per class: days of recording already


def config_difference(old: dict, new: dict, limit: int = 3) -> str:
    """The keys whose values differ between two config dicts, as `key: old -> new`, the first
    `limit` of them (and how many more)."""
    def flat(node: Any, prefix: str = "") -> dict[str, Any]:
        if not isinstance(node, dict):
            return {prefix: node}
        return {k: v for key, child in node.items() for k, v in flat(child, f"{prefix}{key}.").items()} or {prefix: {}}

    a, b = flat(old), flat(new)
    keys = [key for key in sorted(a.keys() | b.keys()) if a.get(key, "(unset)") != b.get(key, "(unset)")]
    def short(value: Any) -> str:
        text = repr(value)
        return text if len(text) <= 40 else text[:40] + "..."

    shown = "; ".join(f"{key.rstrip('.')}: {short(a.get(key, '(unset)'))} -> {short(b.get(key, '(unset)'))}"
                      for key in keys[:limit])
    return shown + (f"; and {len(keys) - limit} more" if len(keys) > limit else "")


def _as_config_now(recorded: dict) -> dict:
    """A run's recorded config (`read_run_record`: keys of `RECORDED_BEFORE` filled in) with the
    keys this version added since at their defaults, which by `RECORDED_BEFORE`'s rule do what
    the run did without them: so a run this version has a new key for still resumes. One this
    version cannot read (a key it no longer has) is compared as it was recorded."""
    try:
        now = json.loads(build_config(recorded).to_json())
    except UserError:
        return recorded
    if _sections(now) - _sections(recorded):
        # A whole section the run lacks: `RECORDED_BEFORE` fills keys of sections the record
        # has, so what the run did in it cannot be told; a difference.
        return recorded
    return now


def _sections(config: dict, prefix: str = "") -> set[str]:
    """The dotted names of every section (nested mapping) of a config dict."""
    names: set[str] = set()
    for key, value in config.items():
        if isinstance(value, dict):
            names |= {f"{prefix}{key}", *_sections(value, f"{prefix}{key}.")}
    return names


def eval_specs(object_class: str, episodes: int, seed: int, kind: str = "eval", split: str = "eval") -> list[EpisodeSpec]:
    """The episodes of an evaluation: instances of `split` (the held-out eval split unless the
    run's `world.object_split` says otherwise), each with its own derived seed.

    An instance is the derived number modulo the eval split's size, then modulo `split`'s: for
    the eval split the second does nothing, and in the smaller train split it changes only the
    numbers that lie beyond its end (which used to fail), so every episode that ran before is
    the same."""
    if object_class not in CLASS_IDS:
        raise UserError(f"unknown object class {object_class!r} (known: {', '.join(CLASS_IDS)})")
    if episodes < 1:
        raise UserError(f"episodes={episodes}: a run has at least 1 episode")
    if episodes > MAX_EPISODES:  # the specs are made here, up front: a billion took forever, in silence
        raise UserError(f"episodes={episodes}: a run has at most {MAX_EPISODES} episodes per class")
    if seed < 0:
        raise UserError(f"seed={seed}: a seed is a whole number from 0 up")
    if split not in SPLIT_SEEDS:
        raise UserError(f"unknown split {split!r} (known: {', '.join(SPLIT_SEEDS)})")
    start, stop = SPLIT_SEEDS[split]
    specs = []
    for i in range(episodes):
        derived = np.random.SeedSequence([seed, CLASS_IDS[object_class], i]).generate_state(2)
        specs.append(
            EpisodeSpec(
                episode_id=f"{kind}-{object_class}-s{seed}-{i:04d}",
                kind=kind,
                object_class=object_class,
                instance=int(derived[0]) % INSTANCES % (stop - start),
                seed=int(derived[1]),
            )
        )
    return specs


def check_classes(config: Config, classes: Iterable[str]) -> None:
    """Each class is one the world can build in its split (`world.object_split`) and, with the
    grounded_sam backend, has a prompt: refused before anything runs."""
    if config.world.object_mesh:
        return  # an external mesh is the container whatever the class says
    split = config.world.object_split
    for name in dict.fromkeys(classes):
        if name not in SPLIT_CLASSES[split]:
            hint = "; world.object_split=train records training instances of it" if name in SPLIT_CLASSES["train"] else ""
            raise UserError(f"class {name!r} has no instances in the {split} split, which has {', '.join(SPLIT_CLASSES[split])}{hint}")
        if config.perception.backend == "grounded_sam":
            config.perception.prompt(name)


def _run_record(config: Config, specs: list[EpisodeSpec], extra: dict | None = None) -> dict:
    return {"config": json.loads(config.to_json()), **(extra or {}), "episodes": [asdict(s) for s in specs]}


def read_run_record(path: Path) -> dict:
    """An existing run.json, checked to be one (`read_run_json`, and every episode entry an
    episode card's fields), with its config's keys of `RECORDED_BEFORE` filled in."""
    fix = "remove it (the command that made the run writes it again) or choose another --out"
    try:
        record = read_run_json(path)
    except RunRecordError as err:
        raise UserError(f"{path} {err}: {fix}") from None
    except OSError as err:  # gone since it was seen
        raise UserError(f"{path} is unreadable ({err}): {fix}") from None
    for entry in record["episodes"]:
        if set(entry) != set(SPEC_FIELDS):
            raise UserError(f"{path} is not a run record (an episode entry without {', '.join(SPEC_FIELDS)}): {fix}")
    return {**record, "config": as_recorded(record["config"])}


@dataclass(frozen=True)
class RunPlan:
    """What a run directory will hold: every episode of the run (its run.json), and how many of
    them this command added to an existing run."""

    specs: list[EpisodeSpec]
    added: int
    existing: int

    def note(self) -> str:
        """What resuming does, in words ("" for a new run or a plain resumption)."""
        if self.existing and self.added:
            return f"the run planned {self.existing} episodes; it now plans {self.existing + self.added} (the {self.added} new ones are recorded)"
        return ""


def _has_logs(out: Path) -> bool:
    return any((out / "episodes").glob("*.mcap")) if (out / "episodes").is_dir() else False


def plan_run(out: Path, config: Config, specs: list[EpisodeSpec], extra: dict | None = None) -> RunPlan:
    """The run `out` will hold when it records `specs`; refuses (`UserError`) a directory that
    holds another run. Writes nothing.

    A new directory (or one with a run.json but no episode log yet: nothing recorded can disagree)
    gets `specs`. An existing run is resumed with the same config and the same episodes, or
    extended with more of them (more episodes, more classes); fewer or other episodes than it
    holds are refused, so that its run.json and its index always describe every log in it.
    `extra` are more records of run.json (a what-if's source and overrides) that a resumed run
    must match."""
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out} is a file: give a directory for the run")
    path = out / "run.json"
    if not path.exists():
        if _has_logs(out):  # a run writes its run.json before any log: these are another command's (demos, a copy)
            raise UserError(f"--out {out} holds episode logs but no run.json (demonstrations, or logs put there): "
                            "choose another --out")
        return RunPlan(list(specs), len(specs), 0)
    old = read_run_record(path)
    if not _has_logs(out):
        return RunPlan(list(specs), len(specs), 0)
    new, recorded = json.loads(config.to_json()), _as_config_now(old["config"])
    if recorded != new:
        raise UserError(f"{out} holds a run with another config ({config_difference(recorded, new)}): "
                        "choose another --out, or resume it with the config it was made with")
    changed = [key for key, value in (extra or {}).items() if old.get(key) != value]
    if changed:
        what = f"no {changed[0]} (a recorded run, not a {changed[0]})" if changed[0] not in old else f"another {changed[0]}"
        raise UserError(f"{out} holds a run with {what}: choose another --out")
    planned = [EpisodeSpec(**e) for e in old["episodes"]]
    known = {s.episode_id: s for s in planned}
    asked = {s.episode_id for s in specs}
    clash = [s.episode_id for s in specs if s.episode_id in known and known[s.episode_id] != s]
    if clash:
        raise UserError(f"{out}: episode {clash[0]} was planned differently in the existing run")
    missing = [s.episode_id for s in planned if s.episode_id not in asked]
    if missing:
        other = [s.episode_id for s in specs if s.episode_id not in known]
        what = f"other episodes ({other[0]}, ...) than the {len(planned)} it holds" if other else f"{len(specs)} of its {len(planned)} episodes"
        raise UserError(f"{out} holds a run of {len(planned)} episodes ({planned[0].episode_id} ... {planned[-1].episode_id}); "
                        f"this command asks for {what}: resume it with the same classes, episodes and seed (or more episodes), "
                        "or choose another --out")
    added = [s for s in specs if s.episode_id not in known]
    return RunPlan(planned + added, len(added), len(planned))


def prepare_run_dir(out: Path, config: Config, specs: list[EpisodeSpec], extra: dict | None = None) -> RunPlan:
    """Create the run directory, or check that an existing one is this same run (`plan_run`),
    and write its run.json (with `extra`'s records)."""
    plan = plan_run(out, config, specs, extra)
    (out / "episodes").mkdir(parents=True, exist_ok=True)
    _write_atomic(out / "run.json", json.dumps(_run_record(config, plan.specs, extra), indent=1).encode())
    return plan


def _write_atomic(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def episode_path(out: Path, spec: EpisodeSpec) -> Path:
    return out / "episodes" / f"{spec.episode_id}.mcap"


def finished(path: Path, spec: EpisodeSpec | None = None) -> bool:
    """A complete log with an outcome (and with `spec`, of that episode: its id and seed; another
    run's log copied in under this one's name is no record of it, and is set aside whole)."""
    if not path.exists():
        return False
    try:
        log = EpisodeReader(path, recover=True)
    except UserError:
        return False
    if spec is not None and (log.card.episode_id, log.card.seed) != (spec.episode_id, spec.seed):
        return False
    return log.complete and topics.OUTCOME in log.topic_names()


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
    """The run's index, replaced whole (`whole_file`): a write that fails (a full disk, a folder
    in the index's place) leaves the old index as it was and no partial file beside it."""
    frame = pd.DataFrame(rows)
    with whole_file(out / "index.parquet") as partial:
        frame.to_parquet(partial, index=False)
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
    on_plan: Callable[[RunPlan], None] | None = None,
    task: Task = record_episode,
    row: Callable[[Path], dict] = index_row,
    extra: dict | None = None,
) -> pd.DataFrame:
    """Record every episode of the run in `out` not yet finished (`specs`, and those an existing
    run already planned); returns the run's index.

    Everything that can be checked first is (`check_classes`, the files the config names unless
    `resources` are given, `plan_run`) before anything is written. `on_plan` hears what the run
    will hold. `task` makes an episode's log (by default, records it); `row` makes its index row
    from the log; `extra` goes into run.json. The index is rewritten after every episode, so an interrupted run loses nothing
    finished, and it lists every finished episode of the run."""
    out = Path(out)
    try:
        check_classes(config, [s.object_class for s in specs])
        if resources is None:
            check_files(config)
        _prepare_container(config)
        plan = prepare_run_dir(out, config, specs, extra)
    except BaseException:
        close = getattr(executor, "close", None)  # a Ray executor holds a session from its constructor
        if close is not None:
            close()
        raise
    if on_plan is not None:
        on_plan(plan)
    specs = plan.specs
    rows = {s.episode_id: row(p) for s in specs if finished(p := episode_path(out, s), s)}
    todo = [s for s in specs if s.episode_id not in rows]
    for spec in todo:
        if episode_path(out, spec).exists():
            set_aside(episode_path(out, spec))
    executor = executor or SerialExecutor(resources)
    successes = sum(r["success"] for r in rows.values())
    bar = tqdm(total=len(todo), desc=f"recording {out.name}", unit="episode", disable=not progress)
    for summary in executor.run(config, [(s, episode_path(out, s)) for s in todo], task):
        rows[summary.spec.episode_id] = row(summary.path)
        successes += int(summary.outcome.success)
        bar.update(1)
        bar.set_postfix_str(f"success {successes}/{len(rows)}")
        write_index(out, [rows[s.episode_id] for s in specs if s.episode_id in rows])
    bar.close()
    return write_index(out, [rows[s.episode_id] for s in specs if s.episode_id in rows])
