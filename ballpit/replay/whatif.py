"""What-if evaluations: a recorded run again with a change, reusing everything the change does not touch.

    index = whatif_run("runs/eval", ["kinematics.pour_angle_deg=140"], "runs/eval-pour140", Selection("failed"))

For every chosen episode of the source run, the stages upstream of the first one the change
touches are not run: their recorded outputs are read back from the episode's log
(`Stage.read_outputs`) and logged again as they were, so a grasping change re-renders no camera
and re-runs no perception. The stages from the first touched one on run again on what the new
log holds (the recorded inputs, or the new outputs upstream), and the episode is re-simulated
from its recorded scene (the card's seed and instance, as `replay resim`). Which stage a change
touches is its config section (`perception.*`, `grasping.*` and `episode.grasp`, `kinematics.*`);
a change of the scene or the cameras (`world.*`, `cameras.*`) re-runs everything and renders the
cameras again; `episode.*` changes only the execution. `takes` put another run's outputs of a
stage in its place (`--grasp-from RUN`: the grasp of the episode with the same id there), and the
stages downstream run again. Kinematics always plans again when the episode executes: the log
keeps the plan and what the robot did, not the plan's per-sample states.

The new run is an ordinary run directory (`record.run`): run.json names the source run and the
change, each log's `provenance` record names its source log, what was reused, taken and re-run,
the index has the columns below, and an interrupted what-if resumes.

Faithfulness is checked for every episode against its source (`compare_with_source`): whether
each stage's outputs are bit for bit the recorded ones, the outcome and the measured joint
trajectory the same. With nothing changed, every episode must come back identical; one whose
stage outputs are all identical while its outcome or trajectory is not has `diverged` (the
simulation did not reproduce its log), which the index flags and the summary counts.

Index columns, after `record.run.index_row`'s: source_episode, source_path, reused, taken,
rerun (comma-separated stage names), outputs_changed (the stages whose outputs differ from the
source's), outcome_changed, same_trajectory, diverged.
"""

from __future__ import annotations

import functools
import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd

from ballpit.analysis.select import Selection, select_episodes
from ballpit.analysis.table import run_progress
from ballpit.config import Config, apply_overrides, as_recorded, build_config
from ballpit.errors import ConfigError, UserError
from ballpit.log import topics
from ballpit.log.reader import EpisodeReader
from ballpit.log.runs import RunRecordError, check_run_dir, read_run_json
from ballpit.record.executors import Executor
from ballpit.record.run import config_difference, index_row, record_run
from ballpit.record.runner import EpisodeSpec, EpisodeSummary, Recorded, run_episode
from ballpit.replay.diff import expand_topics, raw_topics, topics_identical
from ballpit.replay.rerun import episode_config, file_sha256
from ballpit.replay.resim import check_recorded_mesh, spec_of
from ballpit.stages.resources import Resources
from ballpit.stages.table import PIPELINE, stage_for

SCENE = "scene"  # what a change of the world or the cameras touches: everything, from the captures on
EXECUTION = "execution"  # what `episode.*` touches: the simulation only
# Config sections and keys, and the first thing they touch.
TOUCHES = {"world": SCENE, "cameras": SCENE, "perception": "perception", "grasping": "grasping", "kinematics": "kinematics"}
KEY_TOUCHES = {"episode.grasp": "grasping"}


def touched(overrides: Sequence[str]) -> set[str]:
    """What the overrides touch: stage names, `SCENE`, `EXECUTION`."""
    out = set()
    for item in overrides:
        key = item.partition("=")[0].strip()
        section = key.split(".", 1)[0]
        out.add(KEY_TOUCHES.get(key) or TOUCHES.get(section) or (EXECUTION if section == "episode" else SCENE))
    return out


def first_rerun(overrides: Sequence[str], takes: dict[str, Path], rerun_from: str | None) -> int:
    """Index in `PIPELINE` of the first stage that runs again (len(PIPELINE): none; 0 and a
    changed scene: everything). A stage taken from another run is not run, those after it are."""
    hit = touched(overrides)
    if SCENE in hit:
        return 0
    firsts = [PIPELINE.index(s) for s in hit if s in PIPELINE]
    firsts += [PIPELINE.index(s) + 1 for s in takes]
    if rerun_from is not None:
        if rerun_from not in PIPELINE:
            raise UserError(f"--from {rerun_from}: one of {', '.join(PIPELINE)}")
        firsts.append(PIPELINE.index(rerun_from))
    return min(firsts, default=len(PIPELINE))


@dataclass(frozen=True)
class WhatIf:
    """The change and where every episode comes from (what each worker is given)."""

    source_run: Path
    sources: dict[str, Path]  # episode id -> its source log
    overrides: tuple[str, ...] = ()
    takes: dict[str, Path] = field(default_factory=dict)  # stage -> the run whose outputs it takes
    rerun_from: str | None = None

    @property
    def first(self) -> int:
        return first_rerun(self.overrides, self.takes, self.rerun_from)

    @property
    def scene_changed(self) -> bool:
        return SCENE in touched(self.overrides)

    @property
    def execution_changed(self) -> bool:
        """Whether the change can alter what the simulation does with the same stage outputs."""
        return bool(touched(self.overrides) & {SCENE, EXECUTION})

    def record(self) -> dict[str, Any]:
        """run.json's `whatif` record."""
        return {"source": str(self.source_run), "overrides": list(self.overrides),
                "takes": {stage: str(run) for stage, run in sorted(self.takes.items())}, "from": self.rerun_from}


TAKE_FLAGS = {"grasping": "--grasp-from", "perception": "--perception-from"}  # the command's flag per stage


def _taken_log(run: Path, episode_id: str, stage: str) -> EpisodeReader:
    path = run / "episodes" / f"{episode_id}.mcap"
    if not path.is_file():
        raise UserError(f"{TAKE_FLAGS.get(stage, stage)} {run}: it has no episode {episode_id}")
    return EpisodeReader(path)


def check_takes(takes: dict[str, Path], episode_ids: Sequence[str], config: Config) -> None:
    """Refuse, before anything runs, a what-if whose `takes` (stage -> run) lack an episode or its
    stage's result, or hold a damaged log of it: found mid-run, it ended the what-if part-way,
    leaving a partial run behind."""
    for name, run in takes.items():
        stage = stage_for(name, config)
        for episode_id in episode_ids:
            log = _taken_log(run, episode_id, name)
            if stage.read_outputs is not None and stage.read_outputs(log) is None:
                raise UserError(f"{TAKE_FLAGS.get(name, name)} {run}: {log.path} has no {name} result to take")


def _returning(result: Any):
    """A stage function that returns `result` (a recorded one) whatever it is given."""
    return lambda **_: result


def whatif_episode(spec: EpisodeSpec, config: Config, resources: Resources, path: Path, *, plan: WhatIf) -> EpisodeSummary:
    """Re-simulate one episode of the source run with the change (the executors' task)."""
    source = plan.sources[spec.episode_id]
    log = EpisodeReader(source)
    ep_config = episode_config(log, list(plan.overrides))
    first = plan.first
    replacements: dict[str, Any] = {}
    reused: list[str] = []
    taken: dict[str, str] = {}
    for index, name in enumerate(PIPELINE):
        stage = stage_for(name, ep_config)
        origin = None
        if name in plan.takes:
            origin = _taken_log(plan.takes[name], spec.episode_id, name)
            taken[name] = str(origin.path)
        elif index < first:
            origin = log
        result = stage.read_outputs(origin) if origin is not None and stage.read_outputs is not None else None
        if result is None:
            if name in taken:
                raise UserError(f"{taken[name]} has no {name} result to take")
            first = min(first, index)  # nothing to reuse (the stage raised, or cannot be read back): run it
            continue
        replacements[name] = _returning(result)
        if name not in taken:
            reused.append(name)
    rerun = [name for name in PIPELINE if name not in replacements]
    recorded = Recorded(
        frames=None if plan.scene_changed else (log.camera_frames() or None),  # none recorded: render them
        quality=log.values(topics.PERCEPTION_QUALITY) if "perception" in reused else None,
    )
    provenance = {
        "kind": "whatif", "source": str(source), "source_sha256": file_sha256(source), "source_run": str(plan.source_run),
        "source_episode": log.card.episode_id, "overrides": json.dumps(list(plan.overrides)), "reused": ",".join(reused),
        "taken": json.dumps(taken), "rerun": ",".join(rerun), "execution_changed": str(plan.execution_changed).lower(),
    }
    return run_episode(spec_of(log), ep_config, resources, path, replacements=replacements,
                       metadata={"provenance": provenance}, recorded=recorded)


@dataclass(frozen=True)
class Faithfulness:
    """An episode against its source: which stages' outputs differ, the outcome, the trajectory."""

    outputs_changed: tuple[str, ...]
    outcome_changed: bool
    same_trajectory: bool
    diverged: bool


def compare_with_source(path: Path, new: EpisodeReader | None = None) -> Faithfulness:
    """`path` (a what-if episode; `new`, its reader when already open) against the log its
    provenance names (see the module docstring)."""
    new = new or EpisodeReader(path)
    provenance = new.metadata.get("provenance", {})
    if provenance.get("kind") != "whatif":
        raise UserError(f"{path} is not a what-if episode (no whatif provenance)")
    old = EpisodeReader(provenance["source"])
    config = build_config(as_recorded(new.config))
    stages = [stage_for(name, config) for name in PIPELINE]
    # Every topic compared below, read once from each file (not once per topic and file).
    names = expand_topics(tuple(p for stage in stages for p in stage.outputs) + (topics.JOINT_STATE,), (old, new))
    raw = (raw_topics(old, names), raw_topics(new, names))
    changed = [name for name, stage in zip(PIPELINE, stages) if not topics_identical(old, new, stage.outputs, stage.compares, raw)]
    a, b = old.last(topics.OUTCOME), new.last(topics.OUTCOME)
    outcome_changed = (a is None) != (b is None) or (a is not None and b is not None and
                                                      (a.success, a.balls_in_pit) != (b.success, b.balls_in_pit))
    same = topics_identical(old, new, (topics.JOINT_STATE,), raw=raw)  # the measured joints, every sample, bit for bit
    nothing_changed = not changed and provenance.get("execution_changed") != "true"
    return Faithfulness(tuple(changed), outcome_changed, same, nothing_changed and (outcome_changed or not same))


def whatif_row(path: Path) -> dict:
    """The what-if run's index row: `record.run.index_row` and the faithfulness columns."""
    log = EpisodeReader(path)
    provenance = log.metadata.get("provenance", {})
    check = compare_with_source(path, log)
    return {
        **index_row(path),
        "source_episode": provenance.get("source_episode", ""),
        "source_path": provenance.get("source", ""),
        "reused": provenance.get("reused", ""),
        "taken": ",".join(json.loads(provenance.get("taken", "{}"))),
        "rerun": provenance.get("rerun", ""),
        "outputs_changed": ",".join(check.outputs_changed),
        "outcome_changed": check.outcome_changed,
        "same_trajectory": check.same_trajectory,
        "diverged": check.diverged,
    }


def _source_config(run: Path) -> dict:
    """The source run's recorded config, checked on its own: a bad key in it is the run.json's
    to name, not the user's overrides'."""
    if run.exists() and not run.is_dir():
        raise UserError(f"{run} is not a run directory: a what-if takes the directory a recording wrote "
                        "(its episodes/ and run.json)")
    path = run / "run.json"
    try:
        record = read_run_json(path)
    except FileNotFoundError:
        raise UserError(f"{run}: no run.json: a what-if needs a recorded run directory") from None
    except RunRecordError as err:
        raise UserError(f"{path} {err}") from None
    config = as_recorded(record["config"])
    try:
        build_config(config)
    except ConfigError as err:
        raise UserError(f"{path}: its recorded config is not one this ballpit reads ({err}): the source run's "
                        "config is what its episodes ran with; fix the run.json, or record the run again") from None
    return config


def _check_logs_ran(run: Path, recorded: dict, log: EpisodeReader) -> None:
    """Refuse a source whose run.json says another config than its episodes ran with (an edited
    run.json): the what-if's run.json is the source's with the overrides, its episodes each log's
    with them, and the two would disagree. The container instance is each episode's own."""
    planned = json.loads(build_config(recorded).to_json())
    ran = json.loads(episode_config(log, []).to_json())
    for key in ("object_class", "object_instance"):
        ran["world"][key] = planned["world"][key]
    if ran != planned:
        raise UserError(f"{run / 'run.json'} says another config than its episodes ran with "
                        f"({config_difference(planned, ran)}; {log.path.name} as recorded): the logs are what ran; "
                        "put the run.json back, or record the run again")


def whatif_run(
    source_run: str | Path,
    overrides: Sequence[str],
    out: str | Path,
    chosen: Selection = Selection("all"),
    *,
    takes: dict[str, Path] | None = None,
    rerun_from: str | None = None,
    executor: Executor | None = None,
    resources: Resources | None = None,
    progress: bool = True,
) -> pd.DataFrame:
    """Evaluate the chosen episodes of `source_run` again with `overrides` into the run
    directory `out` (resumed when it holds this same what-if); returns its index."""
    source_run, out = Path(source_run).resolve(), Path(out)
    if out.resolve() == source_run:
        raise UserError("--out must not be the source run")
    recorded = _source_config(source_run)
    config = build_config(apply_overrides(recorded, overrides))
    table = select_episodes(source_run, chosen)
    sources = {row.episode_id: Path(row.path).resolve() for row in table.itertuples()}
    takes = {stage: Path(run).resolve() for stage, run in (takes or {}).items()}
    for stage, run in takes.items():
        check_run_dir(run, TAKE_FLAGS.get(stage, stage))
        if not (run / "episodes").is_dir():
            raise UserError(f"{TAKE_FLAGS.get(stage, stage)} {run}: not a run directory (no episodes/ in it)")
    plan = WhatIf(source_run, sources, tuple(overrides), takes, rerun_from)
    first_rerun(plan.overrides, takes, rerun_from)  # a bad --from is refused before anything runs
    check_takes(takes, list(sources), config)
    specs = [spec_of(EpisodeReader(path)) for path in sources.values()]
    for (episode_id, path), spec in zip(sources.items(), specs, strict=True):
        if spec.episode_id != episode_id:  # its index and the log disagree: copied or renamed in
            raise UserError(f"{path} holds episode {spec.episode_id}, not {episode_id} as {source_run} lists it: "
                            "a log copied or renamed into the run; put that episode's own log back, or record it again")
    if sources:  # a run has one config, so one mesh file: its first episode's card speaks for every one
        first = EpisodeReader(next(iter(sources.values())))
        _check_logs_ran(source_run, recorded, first)
        check_recorded_mesh(first, list(overrides))
    return record_run(out, config, specs, progress=progress, executor=executor, resources=resources,
                      task=functools.partial(whatif_episode, plan=plan), row=whatif_row, extra={"whatif": plan.record()})


def unfinished_note(source_run: str | Path) -> str | None:
    """A line for a source run whose index holds fewer episodes than its run.json plans (still
    recording, or interrupted; `run_progress`): a what-if takes the finished ones only. None when
    it is complete, or when its run.json does not say (a run made by other means)."""
    progress = run_progress(source_run)
    if progress is None or progress[0] >= progress[1]:
        return None
    done, planned = progress
    return (f"note: {source_run} has {done} of its {planned} episodes finished (still recording, or interrupted): "
            f"the what-if takes those {done}; once the source is complete, the same command adds the rest")


def summary_lines(index: pd.DataFrame) -> list[str]:
    """What `ballpit replay whatif` prints: how many reproduced, changed, diverged."""
    n = len(index)
    if not n:
        return ["no episodes"]
    same = ~index["outcome_changed"] & index["same_trajectory"] & (index["outputs_changed"] == "")
    lines = [f"{int(same.sum())} of {n} episodes reproduced their source exactly (stage outputs, trajectory, outcome)"]
    moved = index["same_trajectory"] & (index["outputs_changed"] != "")
    if moved.any():  # a changed setting is in the stage records: the plan and the arm's motion may still be the same
        lines.append(f"{int(index['same_trajectory'].sum())} of {n} executed their source's joint trajectory bit for bit "
                     f"({int(moved.sum())} of them with stage outputs that differ, e.g. by the changed setting they record)")
    lines.append(f"{int(index['outcome_changed'].sum())} changed their outcome; success {int(index['success'].sum())}/{n}")
    diverged = index[index["diverged"]]
    if len(diverged):
        lines.append(f"DIVERGED: {len(diverged)} episode(s) re-simulated differently with the same stage outputs: "
                     + ", ".join(diverged["episode_id"]))
    return lines

