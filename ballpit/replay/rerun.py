"""Re-running a stage offline from what an episode log recorded, and diffing the outputs.

    report = rerun_stage("ep.mcap", "grasping", ["iterations=50"], out="ep.rerun.mcap")

The stage's inputs are rebuilt from the log (camera frames for perception, the grasp input
cloud, query points and demos for grasping, the grasp pose and the recorded initial joints for
kinematics), checked against the recorded inputs digest, and fed to the same stage function with
the recorded config plus the overrides. The derived log holds the inputs it used, the new
outputs, and its provenance (source file digest, stage, overrides); the report compares the new
outputs with the recorded ones topic by topic.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing
from dataclasses import dataclass, field
from pathlib import Path

from ballpit import allocator
from ballpit.config import Config, apply_overrides, as_recorded, build_config
from ballpit.errors import UserError
from ballpit.log import topics
from ballpit.log import types as t
from ballpit.log.files import whole_file
from ballpit.log.reader import EpisodeReader
from ballpit.log.versions import code_revision
from ballpit.log.writer import EpisodeWriter
from ballpit.replay.diff import TopicDiff, diff_topics
from ballpit.replay.overrides import stage_overrides
from ballpit.stages.call import call_stage, recorded_world_inputs
from ballpit.stages.preflight import check_stage_files
from ballpit.stages.resources import Resources
from ballpit.stages.table import STAGES, MissingInput, Stage, stage_for


@dataclass
class RerunReport:
    stage: str
    source: Path
    out: Path
    overrides: list[str]
    status: str
    recorded_status: str
    inputs_match: bool
    warnings: list[str] = field(default_factory=list)
    diffs: list[TopicDiff] = field(default_factory=list)

    @property
    def identical(self) -> bool:
        return self.status == self.recorded_status and all(d.identical for d in self.diffs)


def file_sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _recorded(log: EpisodeReader, stage: str) -> t.StageRecord:
    record = log.last(topics.stage(stage))
    if record is None:
        raise UserError(f"{log.path} has no record of the {stage} stage: nothing to re-run")
    return record


def _version_warnings(log: EpisodeReader, record: t.StageRecord, references: dict[str, str]) -> list[str]:
    out = []
    recorded = log.metadata.get("code", {}).get("revision", "unknown")
    current = code_revision()["revision"]
    if recorded != current:
        out.append(f"recorded with code {recorded[:12]}, re-running with {current[:12]}")
    before = json.loads(record.config_json).get("references", {})
    for key, value in references.items():
        if key in before and before[key] != value:
            out.append(f"recorded with {key} {before[key][:12]}, re-running with {value[:12]}")
    return out


def copy_inputs(log: EpisodeReader, out: EpisodeWriter, stage: Stage) -> None:
    """Write what `stage` reads from a log, as `log` recorded it, into `out` (and the ground-truth
    grasps, which the analysis compares any grasp with), so that `out` stands alone: the stage
    gathers its inputs from it as it did live, and `out` can be re-run itself."""
    if stage.reads_frames:
        for frame in log.camera_frames(stage.reads_frames):
            out.camera_frame(frame, stage.reads_frames)
    for topic in dict.fromkeys((*stage.input_topics, topics.GRASP_GROUND_TRUTH)):
        value = log.last(topic)
        if value is None and topic in stage.input_topics:
            raise MissingInput(f"{log.path} has no {topic}: the {stage.name} stage has no input there")
        if value is not None:
            out.write(topic, value)
    out.stage_boundary()


def episode_config(log: EpisodeReader, overrides: list[str]) -> Config:
    try:
        base = json.loads(log.config_json)
    except json.JSONDecodeError:
        raise UserError(f"{log.path}: its config record is not valid JSON") from None
    return build_config(apply_overrides(as_recorded(base), overrides))


def rerun_stage(
    source: str | Path,
    stage: str,
    overrides: list[str],
    out: str | Path,
    *,
    resources: Resources | None = None,
) -> RerunReport:
    """Re-run `stage` of the episode logged in `source` (see the module docstring)."""
    if stage not in STAGES:
        raise UserError(f"unknown stage {stage!r}: one of {', '.join(STAGES)}")
    source, out = Path(source), Path(out)
    log = EpisodeReader(source)
    record = _recorded(log, stage)
    full = stage_overrides(stage, overrides)
    config = episode_config(log, full)
    spec = stage_for(stage, config)
    world = recorded_world_inputs(record, spec, source)
    if resources is None:
        check_stage_files(stage, config)  # what the stage loads, before anything is written
        resources = Resources(config)
    with whole_file(out) as partial, EpisodeWriter(partial, log.card, config.to_json()) as w:
        w.metadata("provenance", {
            "source": str(source), "source_sha256": file_sha256(source), "stage": stage,
            "overrides": json.dumps(full), "kind": "rerun",
        })
        for name, data in log.attachments.items():
            w.attach(name, data)
        copy_inputs(log, w, spec)
        run = call_stage(w, spec, config, resources, world, stamp=record.stamp)
    warnings = _version_warnings(log, record, spec.references(resources))
    matches = run.record.inputs_digest == record.inputs_digest
    if not matches:
        warnings.append("the rebuilt inputs differ from the recorded ones (digest mismatch)")
    diffs = diff_topics(log, EpisodeReader(out), spec.outputs, spec.compares)
    return RerunReport(stage, source, out, list(overrides), run.record.status, record.status, matches, warnings, diffs)


def report_lines(report: RerunReport) -> list[str]:
    """What `ballpit replay rerun` prints."""
    lines = [f"warning: {w}" for w in report.warnings]
    status = f"status {report.recorded_status} -> {report.status}" if report.status != report.recorded_status else f"status {report.status}"
    verdict = "identical to the recorded outputs" if report.identical else "outputs differ"
    lines.append(f"{report.stage} re-run of {report.source} -> {report.out}: {verdict} ({status})")
    lines += [f"  {d.summary()}" for d in report.diffs]
    return lines


@dataclass(frozen=True)
class BatchItem:
    """One log of a batch re-run: the new stage status (or "error" when the re-run could not be
    made, with the reason in `change`), whether the outputs are identical, and what changed."""

    source: str
    identical: bool
    status: str
    change: str


def _rerun_one(args: tuple[Path, str, list[str], Path]) -> BatchItem:
    source, stage, overrides, out = args
    try:
        report = rerun_stage(source, stage, overrides, out)
    except UserError as err:
        return BatchItem(str(source), False, "error", str(err))
    return BatchItem(str(source), report.identical, report.status,
                     "; ".join(d.summary() for d in report.diffs if not d.identical))


def rerun_batch(sources: list[Path], stage: str, overrides: list[str], out_dir: Path, workers: int = 1) -> list[BatchItem]:
    """Re-run `stage` on many logs (in parallel processes), one item per log. Each derived log
    goes to `out_dir/<name>.<stage>.mcap`."""
    from concurrent.futures import ProcessPoolExecutor

    out_dir.mkdir(parents=True, exist_ok=True)
    jobs = [(s, stage, overrides, out_dir / f"{s.stem}.{stage}.mcap") for s in sources]
    clash = [j[3] for j in jobs if j[3].exists()]
    if clash:
        raise UserError(f"{clash[0]} exists already: choose another --out")
    if workers <= 1:
        return [_rerun_one(j) for j in jobs]
    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"), initializer=allocator.tune) as pool:
        return list(pool.map(_rerun_one, jobs))
