"""The text of an episode in the view: planner, events, stages and outcome logs, and the outcome
document."""

from __future__ import annotations

from collections.abc import Sequence

import rerun as rr

from ballpit.errors import LogFormatError
from ballpit.log import topics
from ballpit.log import types as t
from ballpit.log.reader import EpisodeReader, LoggedMessage
from ballpit.replay.view.columns import episode_id_of, sim_time
from ballpit.replay.view.verdict import Verdict

LEVELS = {"info": "INFO", "warning": "WARN", "error": "ERROR"}


def _text_log(rec: rr.RecordingStream, entity: str, rows: list[tuple[float, str, str]]) -> None:
    if rows:
        rec.send_columns(entity, indexes=[sim_time(r[0] for r in rows)],
                         columns=rr.TextLog.columns(text=[r[1] for r in rows], level=[r[2] for r in rows]))


def log_text(rec: rr.RecordingStream, root: str, by_topic: dict[str, list[LoggedMessage]], verdict: Verdict) -> None:
    planner = [(m.time, f"{m.value.previous or '-'} -> {m.value.state}: {m.value.reason}", "INFO")
               for m in by_topic.get(topics.PLANNER_STATE, [])]
    events = [(m.time, f"[{m.value.kind}] {m.value.message}", LEVELS.get(m.value.severity, "WARN"))
              for m in by_topic.get(topics.EVENTS, [])]
    stages = [(m.time, _stage_line(m.value), "INFO" if m.value.status == "ok" else "ERROR") for m in _stage_messages(by_topic)]
    outcome = [(m.time, _outcome_line(m.value, verdict), "INFO" if m.value.success else "ERROR") for m in by_topic.get(topics.OUTCOME, [])]
    for name, rows in (("planner", planner), ("events", events), ("stages", stages), ("outcome", outcome)):
        _text_log(rec, f"{root}/{name}", rows)


def _stage_messages(by_topic: dict[str, list[LoggedMessage]]) -> list[LoggedMessage]:
    return sorted((m for name, ms in by_topic.items() if name.startswith("/stage/") for m in ms), key=lambda m: m.log_time_ns)


def _stage_line(record: t.StageRecord) -> str:
    error = f": {record.error}" if record.error else ""
    return f"stage {record.stage} {record.status} in {record.wall_time_s:.3f} s (inputs {record.inputs_digest[:12]}){error}"


def _outcome_line(outcome: t.EpisodeOutcome, verdict: Verdict) -> str:
    said = "success" if outcome.success else f"failure ({verdict.mode}: {verdict.classification.evidence})"
    return f"{said}, {outcome.balls_in_pit}/{outcome.balls_total} balls in the pit"


# The topics whose absence says which stage an episode never reached.


STAGE_OUTPUTS = (topics.PERCEPTION_CLOUD, topics.GRASP_CANDIDATES, topics.GRASP_POSE, topics.KINEMATICS_PLAN,
                 topics.JOINT_STATE, topics.OBJECTS, topics.OUTCOME)


def outcome_markdown(log: EpisodeReader, by_topic: dict[str, list[LoggedMessage]], verdict: Verdict,
                     drawn: Sequence[str] = ()) -> str:
    """The verdict (the failure mode, its evidence and numbers, when it happened, what is drawn),
    the episode's card, outcome, stage records and the stage outputs it lacks."""
    found = by_topic.get(topics.OUTCOME)
    outcome = found[-1].value if found else None
    title = f"# {episode_id_of(log)}: {'FAILED, ' if verdict.failed else ''}{verdict.headline()}"
    if outcome is not None:
        title += f" ({outcome.balls_in_pit} of {outcome.balls_total} balls in the pit)"
    lines = [title, "", *_verdict_lines(verdict, drawn), *_card_lines(log), *_outcome_lines(outcome),
             *_stage_table([m.value for m in _stage_messages(by_topic)])]
    missing = [name for name in STAGE_OUTPUTS if name not in by_topic]
    if missing:
        lines += ["", "## Not in this log", ""] + [f"- `{name}`" for name in missing]
    return "\n".join(lines) + "\n"


def _card_lines(log: EpisodeReader) -> list[str]:
    truncated = "" if log.complete else f" (TRUNCATED, recovered: {log.recovery_note})"
    try:
        card = log.card
    except LogFormatError:
        return ["- no episode card", f"- file: `{log.path}`{truncated}"]
    return [
        f"- object: {card.object_class} / {card.object_instance}, yaw {card.yaw:.3f} rad, {card.num_balls} ball(s)",
        f"- episode kind {card.kind}, seed {card.seed}",
        f"- file: `{log.path}`{truncated}",
    ]


def _number(value: float) -> str:
    return f"{value:.4g}"


def _verdict_lines(v: Verdict, drawn: Sequence[str]) -> list[str]:
    """The classifier's verdict (`ballpit.analysis.failures`): the same words as the report's."""
    c = v.classification
    if not v.failed:
        near = f" (near misses: {', '.join(c.secondary)})" if c.secondary else ""
        return [f"**Verdict: success**{near}", ""]
    when = [f"cause at {c.at:.2f} s"] if c.at is not None else []
    when += [f"failure showed at {c.shown_at:.2f} s"] if c.shown_at is not None else []
    lines = [f"**Verdict: {c.primary}**: {c.evidence}", ""]
    if when:
        lines.append(f"- when: {', '.join(when)} (marked on the timeline: entity `failure`)")
    if c.values:
        lines.append("- numbers: " + ", ".join(f"{name} {_number(value)}" for name, value in c.values))
    also = [(mode, finding) for mode, finding in c.findings if mode != c.primary]
    lines += [f"- also: {mode}: {finding.evidence}" for mode, finding in also]
    if drawn:
        lines.append("- drawn in the scene: " + ", ".join(f"`{path.split('/')[-1]}`" for path in drawn))
    return [*lines, ""]


def _outcome_lines(outcome: t.EpisodeOutcome | None) -> list[str]:
    if outcome is None:
        return []
    lines = ["", "## Outcome", "", f"- success: {outcome.success}",
             f"- balls in the pit: {outcome.balls_in_pit} of {outcome.balls_total}"]
    return lines + ([f"- details: {outcome.details}"] if outcome.details else [])


def _stage_table(stages: list[t.StageRecord]) -> list[str]:
    if not stages:
        return []
    rows = [f"| {s.stage} | {s.status} | {s.wall_time_s:.3f} | {s.error} |" for s in stages]
    return ["", "## Stages", "", "| stage | status | wall time s | error |", "|---|---|---|---|", *rows]
