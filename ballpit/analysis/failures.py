"""Failure modes from logged signals: one primary mode per failed episode, plus secondary signals.

The rules, in the order they are tried (upstream first, so the primary mode is the earliest
cause in the pipeline; every other rule that matches becomes a secondary signal):

| mode | rule |
|---|---|
| `timeout_or_crash` | no outcome was logged, a stage raised (status `error`), or the episode crashed (a `crash` event) |
| `perception` | the perception stage failed, or (with ground truth) the mean mask IoU is below `min_mask_iou` or the cloud precision below `min_cloud_precision` |
| `ik_not_converged` | an `ik_not_converged` event of severity error |
| `singularity_or_joint_limit` | a `singularity` or `joint_limit` event of severity error |
| `kinematic_collision` | a `contact_before_grasp` or `container_displaced` event (the approach hit the container) |
| `grasp_missed_handle` | the grasping stage failed, or a `grasp_missed` event (the lift left the container down) |
| `grasp_slipped` | a `grasp_lost` event (the container left the hand after the lift) |
| `ball_lost_before_pour` | a `ball_left_container` event before the planner entered `pour` |
| `pour_missed_pit` | balls were poured out but not all of them are in the pit |
| `unexplained` | failed, and none of the above |

Successful episodes get no primary mode; their secondary signals (warnings) are still listed.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ballpit.log import events as ev
from ballpit.log.types import Event

TIMEOUT_OR_CRASH = "timeout_or_crash"
PERCEPTION = "perception"
IK_NOT_CONVERGED = "ik_not_converged"
SINGULARITY_OR_JOINT_LIMIT = "singularity_or_joint_limit"
KINEMATIC_COLLISION = "kinematic_collision"
GRASP_MISSED_HANDLE = "grasp_missed_handle"
GRASP_SLIPPED = "grasp_slipped"
BALL_LOST_BEFORE_POUR = "ball_lost_before_pour"
POUR_MISSED_PIT = "pour_missed_pit"
UNEXPLAINED = "unexplained"

MODES = (
    TIMEOUT_OR_CRASH,
    PERCEPTION,
    IK_NOT_CONVERGED,
    SINGULARITY_OR_JOINT_LIMIT,
    KINEMATIC_COLLISION,
    GRASP_MISSED_HANDLE,
    GRASP_SLIPPED,
    BALL_LOST_BEFORE_POUR,
    POUR_MISSED_PIT,
)


@dataclass(frozen=True)
class Thresholds:
    min_mask_iou: float = 0.7
    min_cloud_precision: float = 0.9


@dataclass
class EpisodeSignals:
    """What the classifier looks at, extracted from one log (`ballpit.analysis.table`)."""

    has_outcome: bool
    success: bool
    balls_total: int = 0
    balls_in_pit: int = 0
    stage_status: dict[str, str] = field(default_factory=dict)
    mask_iou: float = float("nan")
    cloud_precision: float = float("nan")
    events: list[Event] = field(default_factory=list)
    pour_start: float | None = None  # sim time the planner entered `pour`, if it did


@dataclass(frozen=True)
class Classification:
    primary: str  # "" for a success
    secondary: tuple[str, ...]


def _has(events: list[Event], kinds: set[str], severity: str | None = None) -> bool:
    return any(e.kind in kinds and (severity is None or e.severity == severity) for e in events)


def _ball_lost_before_pour(s: EpisodeSignals) -> bool:
    lost = [e.stamp for e in s.events if e.kind == ev.BALL_LEFT_CONTAINER]
    return bool(lost) and (s.pour_start is None or min(lost) < s.pour_start)


def _rules(s: EpisodeSignals, th: Thresholds) -> dict[str, bool]:
    bad_iou = not np.isnan(s.mask_iou) and s.mask_iou < th.min_mask_iou
    bad_precision = not np.isnan(s.cloud_precision) and s.cloud_precision < th.min_cloud_precision
    return {
        TIMEOUT_OR_CRASH: not s.has_outcome or "error" in s.stage_status.values() or _has(s.events, {ev.CRASH}),
        PERCEPTION: s.stage_status.get("perception") == "failed" or bad_iou or bad_precision,
        IK_NOT_CONVERGED: _has(s.events, {ev.IK_NOT_CONVERGED}, "error"),
        SINGULARITY_OR_JOINT_LIMIT: _has(s.events, {ev.SINGULARITY, ev.JOINT_LIMIT}, "error"),
        KINEMATIC_COLLISION: _has(s.events, {ev.CONTACT_BEFORE_GRASP, ev.CONTAINER_DISPLACED}),
        GRASP_MISSED_HANDLE: s.stage_status.get("grasping") == "failed" or _has(s.events, {ev.GRASP_MISSED}),
        GRASP_SLIPPED: _has(s.events, {ev.GRASP_LOST}),
        BALL_LOST_BEFORE_POUR: _ball_lost_before_pour(s),
        POUR_MISSED_PIT: s.has_outcome and s.balls_in_pit < s.balls_total and s.pour_start is not None,
    }


def warnings_of(s: EpisodeSignals) -> tuple[str, ...]:
    """Event kinds of severity warning or error, each once, in order of first appearance."""
    seen: dict[str, None] = {}
    for e in s.events:
        if e.severity in ("warning", "error"):
            seen.setdefault(e.kind, None)
    return tuple(seen)


def classify(s: EpisodeSignals, thresholds: Thresholds = Thresholds()) -> Classification:
    matched = [mode for mode, hit in _rules(s, thresholds).items() if hit]
    if s.has_outcome and s.success:
        return Classification("", tuple(matched))
    primary = matched[0] if matched else UNEXPLAINED
    return Classification(primary, tuple(matched[1:]))
