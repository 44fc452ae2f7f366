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

import dataclasses
import hashlib
import json
import multiprocessing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from ballpit.config import Config, apply_overrides, build_config
from ballpit.errors import UserError
from ballpit.log import events as ev
from ballpit.log import topics
from ballpit.log import types as t
from ballpit.log.reader import EpisodeReader
from ballpit.log.versions import code_revision
from ballpit.log.writer import EpisodeWriter
from ballpit.pipeline.grasping.stage import predict_grasp
from ballpit.pipeline.kinematics.stage import plan_episode
from ballpit.pipeline.perception.stage import perceive
from ballpit.record import stage_io
from ballpit.record.oracle import ground_truth_grasp
from ballpit.record.resources import Resources
from ballpit.record.stages import StageRun, from_jsonable, inputs_digest, run_stage
from ballpit.replay.diff import TopicDiff, diff_topics


@dataclass(frozen=True)
class StageSpec:
    """What replay needs to know about a stage."""

    name: str
    function: Callable[..., Any]
    config_section: str
    outputs: tuple[str, ...]  # topics (patterns with {name} for per-camera ones)
    failed: Callable[[Any], str]
    log_outputs: Callable[[Any, Any, float], None]


STAGES: dict[str, StageSpec] = {
    "perception": StageSpec(
        "perception", perceive, "perception",
        (topics.PERCEPTION_CLOUD, topics.PERCEPTION_SAMPLE, topics.PERCEPTION_OUTLIERS,
         "/perception/{name}/mask", "/perception/{name}/detections", "/perception/{name}/cloud"),
        lambda r: "" if r.ok else r.reason, stage_io.log_perception,
    ),
    "grasping": StageSpec(
        "grasping", predict_grasp, "grasping",
        (topics.GRASP_POSE, topics.GRASP_CANDIDATES, topics.GRASP_INITIAL_CANDIDATES, topics.GRASP_ENERGIES,
         topics.GRASP_DESCRIPTORS, topics.GRASP_TARGET_DESCRIPTORS),
        lambda r: "", stage_io.log_grasp,
    ),
    "kinematics": StageSpec(
        "kinematics", plan_episode, "kinematics",
        (topics.KINEMATICS_PLAN, topics.KINEMATICS_KEYFRAMES, topics.KINEMATICS_DIAGNOSTICS, topics.EVENTS),
        lambda plan: "" if plan.ok else "; ".join(e.message for e in plan.events if e.severity == "error"),
        None,  # set per call: the plan's start time comes from the record
    ),
}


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


def _stage_overrides(stage: str, overrides: list[str]) -> list[str]:
    """Overrides of a stage re-run may omit the stage's section: `iterations=50` means
    `grasping.iterations=50`."""
    section = STAGES[stage].config_section
    return [o if o.split("=", 1)[0].startswith(f"{section}.") else f"{section}.{o}" for o in overrides]


def _recorded(log: EpisodeReader, stage: str) -> tuple[t.StageRecord, dict[str, Any]]:
    record = log.last(topics.stage(stage))
    if record is None:
        raise UserError(f"{log.path} has no record of the {stage} stage: nothing to re-run")
    return record, json.loads(record.config_json)


def _inputs(log: EpisodeReader, stage: str) -> dict[str, Any]:
    """The stage's data inputs, as the recorder passed them."""
    if stage == "perception":
        return {"frames": log.camera_frames()}
    if stage == "grasping":
        cloud, query = log.last(topics.PERCEPTION_SAMPLE), log.last(topics.GRASP_QUERY_POINTS)
        if cloud is None or query is None:
            raise UserError(f"{log.path} lacks the grasp stage's input cloud or query points")
        return {"cloud": cloud, "query_points": query.xyz}
    pose = log.last(topics.GRASP_POSE)
    if pose is None:
        raise UserError(f"{log.path} has no grasp pose: the kinematics stage cannot be re-run")
    return {"grasp_pose": pose}


def _version_warnings(log: EpisodeReader, resources: Resources | None, references: dict[str, str]) -> list[str]:
    out = []
    recorded = log.metadata.get("code", {}).get("revision", "unknown")
    current = code_revision()["revision"]
    if recorded != current:
        out.append(f"recorded with code {recorded[:12]}, re-running with {current[:12]}")
    if resources is not None:
        for key, value in resources.metadata().items():
            if key in references and references[key] != value:
                out.append(f"recorded with {key} {references[key][:12]}, re-running with {value[:12]}")
    return out


def episode_config(log: EpisodeReader, overrides: list[str]) -> Config:
    try:
        base = json.loads(log.config_json)
    except json.JSONDecodeError:
        raise UserError(f"{log.path}: its config record is not valid JSON") from None
    return build_config(apply_overrides(base, overrides))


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
    record, recorded_config = _recorded(log, stage)
    spec = STAGES[stage]
    full = _stage_overrides(stage, overrides)
    config = episode_config(log, full)
    stage_config = getattr(config, spec.config_section)
    references = recorded_config.get("references", {})
    scalars = from_jsonable(recorded_config.get("inputs", {}))
    oracle = stage == "grasping" and references.get("method") == "ground_truth"
    inputs = {"ground_truth": log.last(topics.GRASP_GROUND_TRUTH)} if oracle else _inputs(log, stage)
    if not oracle and (stage != "perception" or config.perception.backend == "grounded_sam"):
        resources = resources or Resources.load(config)
    call_extra = {} if oracle else _call_extra(stage, resources)
    if stage == "grasping" and not oracle:
        inputs["demos"] = resources.demos
    if oracle:
        spec = dataclasses.replace(spec, function=ground_truth_grasp)
    warnings = _version_warnings(log, resources, references)
    matches = inputs_digest({**inputs, **scalars}, references) == record.inputs_digest
    if not matches:
        warnings.append("the rebuilt inputs differ from the recorded ones (digest mismatch)")
    run = _write_derived(log, source, out, spec, full, config, stage_config, inputs, scalars, references, call_extra, record)
    diffs = diff_topics(log, EpisodeReader(out), spec.outputs, _keep)
    return RerunReport(stage, source, out, list(overrides), run.record.status, record.status, matches, warnings, diffs)


def _keep(topic: str, value: Any) -> bool:
    """On /events only the plan's own events are the kinematics stage's output (the rest are
    what the monitor saw while the plan executed)."""
    return topic != topics.EVENTS or value.kind in ev.PLANNED


def _call_extra(stage: str, resources: Resources | None) -> dict[str, Any]:
    if stage == "perception":
        return {"models": resources.gsam if resources else None}
    if stage == "grasping":
        return {"model": resources.model}
    return {"arm": resources.arm}


def _write_derived(log, source, out, spec, overrides, config, stage_config, inputs, scalars, references, call_extra, record) -> StageRun:
    stage = spec.name
    card = log.card
    with EpisodeWriter(out, card, config.to_json()) as w:
        w.metadata("provenance", {
            "source": str(source), "source_sha256": file_sha256(source), "stage": stage,
            "overrides": json.dumps(overrides), "kind": "rerun",
        })
        for name, data in log.attachments.items():
            w.attach(name, data)
        _write_inputs(w, log, stage, inputs, record.stamp)
        log_outputs = spec.log_outputs
        if stage == "kinematics":
            log_outputs = lambda lg, plan, stamp: stage_io.log_kinematics(lg, plan, stamp, record.stamp)  # noqa: E731
        return run_stage(
            w, stage, spec.function, inputs, stage_config, stamp=record.stamp, references=references,
            scalars=scalars, call_extra=call_extra, failed=spec.failed, log_outputs=log_outputs,
        )


def _write_inputs(w: EpisodeWriter, log: EpisodeReader, stage: str, inputs: dict[str, Any], stamp: float) -> None:
    """The inputs the re-run used, so the derived log stands alone (and can be re-run itself)."""
    if stage == "perception":
        for frame in inputs["frames"]:
            w.camera_frame(frame)
    elif stage == "grasping" and "cloud" in inputs:
        w.write(topics.PERCEPTION_SAMPLE, inputs["cloud"])
        w.write(topics.GRASP_QUERY_POINTS, log.last(topics.GRASP_QUERY_POINTS))
    else:
        w.write(topics.GRASP_POSE, inputs["grasp_pose"], stamp)
    truth = log.last(topics.GRASP_GROUND_TRUTH)
    if truth is not None:
        w.write(topics.GRASP_GROUND_TRUTH, truth)
    w.stage_boundary()


def report_lines(report: RerunReport) -> list[str]:
    """What `ballpit replay rerun` prints."""
    lines = [f"warning: {w}" for w in report.warnings]
    status = f"status {report.recorded_status} -> {report.status}" if report.status != report.recorded_status else f"status {report.status}"
    verdict = "identical to the recorded outputs" if report.identical else "outputs differ"
    lines.append(f"{report.stage} re-run of {report.source} -> {report.out}: {verdict} ({status})")
    lines += [f"  {d.summary()}" for d in report.diffs]
    return lines


def _rerun_one(args: tuple[Path, str, list[str], Path]) -> tuple[str, bool, str, str]:
    source, stage, overrides, out = args
    try:
        report = rerun_stage(source, stage, overrides, out)
    except UserError as err:
        return str(source), False, "error", str(err)
    return str(source), report.identical, report.status, "; ".join(d.summary() for d in report.diffs if not d.identical)


def rerun_batch(sources: list[Path], stage: str, overrides: list[str], out_dir: Path, workers: int = 1) -> list[tuple[str, bool, str, str]]:
    """Re-run `stage` on many logs (in parallel processes); one (source, identical, status,
    what changed) per log. Each derived log goes to `out_dir/<name>.<stage>.mcap`."""
    from concurrent.futures import ProcessPoolExecutor

    out_dir.mkdir(parents=True, exist_ok=True)
    jobs = [(s, stage, overrides, out_dir / f"{s.stem}.{stage}.mcap") for s in sources]
    clash = [j[3] for j in jobs if j[3].exists()]
    if clash:
        raise UserError(f"{clash[0]} exists already: choose another --out")
    if workers <= 1:
        return [_rerun_one(j) for j in jobs]
    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        return list(pool.map(_rerun_one, jobs))
