"""Failure modes from logged signals: one primary mode per failed episode, plus secondary signals.

A failure shows late (the ball is not in the pit) but starts early (a bad crop, a grasp beside
the handle, a keyframe IK could not reach). The rules below are tried in this order, causes
before the symptoms they produce, so the first rule that matches names the primary mode and
every other rule that matches is a secondary signal. Each matching rule also says why (its
`Finding`): the evidence in words taken from the log, the moment it happened (sim time) and the
numbers it used. The report, the episode table and the Rerun view all classify with `classify`,
so they tell the same story; an old log is classified by the rules of today.

| # | mode | rule |
|---|---|---|
| 1 | `scene_invalid` | the scene could not be made or did not settle into a pouring task (a `scene_invalid` event: a container mesh without usable collision pieces or cavity, no place for a ball, the container fell over or a ball was not in it once settled) |
| 2 | `timeout_or_crash` | the episode did not end normally: no outcome was logged (the process was killed, e.g. by a wall-clock timeout), a stage raised (status `error`), or a `crash` event |
| 3 | `perception` | bad crop: the perception stage failed, or against the ground truth the mean mask IoU (of what lies at least 5 mm above the floor, which depth can tell from it) is below `min_mask_iou`, the cloud precision below `min_cloud_precision` or the cloud coverage below `min_cloud_coverage` |
| 4 | `grasp_missed_handle` | the chosen grasp pose is more than `max_grasp_distance_mm` from every valid handle grasp |
| 5 | `singularity_or_joint_limit` | a relevant `ik_not_converged` error, preceded in the same planner state by a `singularity` or `joint_limit` event (the arm ran out of reach, so IK could not converge) |
| 6 | `ik_not_converged` | a relevant `ik_not_converged` error: a keyframe the plan never reached |
| 7 | `kinematic_collision` | the approach pushed the container (`container_displaced`), or touched it (`contact_before_grasp`) and the grasp then failed (`grasp_missed` or `grasp_lost`) |
| 8 | `grasp_missed_handle` | the lift left the container on the floor (`grasp_missed`) |
| 9 | `grasp_slipped` | the container left the hand after the lift (`grasp_lost`) |
| 10 | `ball_lost_before_pour` | a ball left the container (`ball_left_container`) before the planner entered `pour` |
| 11 | `timeout_or_crash` | out of time: the robot was executing its plan, but the episode's duration ended before the pour had finished |
| 12 | `kinematic_collision` | a robot link pressed on the floor or the ball pit (`robot_struck`) no later than the failure showed: the arm driven into the pit or the floor, e.g. in the pour |
| 13 | `pour_missed_pit` | the pour finished with the container in the hand (no `grasp_missed` or `grasp_lost`) and fewer balls are in the pit than were still in the container when the pour began: they stayed in it, left it beside the pit, or landed in the pit and bounced out (`ball_left_container`'s `outside_pit_m`, `ball_left_pit`; `pour_miss`) |
| 14 | `unexplained` | failed, and none of the above |

Kinematics events are relevant when they happened no later than the failure showed (the first
`grasp_missed`, `grasp_lost` or ball lost before the pour; else the end of the pour; else the
end of the episode): an IK error on the way home cannot have failed the pour. `singularity` and
`joint_limit` are warnings of the planner (a plan that brushes a limit can still be fine), which
is why rule 4 asks for the IK error they led to.

Successful episodes get no primary mode; the rules they match are listed as their secondary
signals (near misses: an IK error during the pour that the ball survived).

The moment of a finding is when its cause happened: the stage record's stamp for a stage that
raised or failed and for a grasp chosen beside the handle (the grasp stage's time), the event's
stamp for an event rule (for a cause followed by a consequence, the cause's), the end of the
episode for one that ran out of time, the end of the pour for a pour that missed; None when the
log does not say (no outcome: the episode was cut short). `Classification.shown_at` is when the
failure showed (the horizon above).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

from ballpit.log import events as ev
from ballpit.log.types import Event, PlannerTransition

SCENE_INVALID = ev.SCENE_INVALID
TIMEOUT_OR_CRASH = "timeout_or_crash"
PERCEPTION = "perception"
GRASP_MISSED_HANDLE = "grasp_missed_handle"
SINGULARITY_OR_JOINT_LIMIT = "singularity_or_joint_limit"
IK_NOT_CONVERGED = "ik_not_converged"
KINEMATIC_COLLISION = "kinematic_collision"
GRASP_SLIPPED = "grasp_slipped"
BALL_LOST_BEFORE_POUR = "ball_lost_before_pour"
POUR_MISSED_PIT = "pour_missed_pit"
UNEXPLAINED = "unexplained"

POUR = "pour"  # the planner state in which the container is tipped over the pit


@dataclass(frozen=True)
class Thresholds:
    """Where perception and grasp quality stop being good enough (see the rules above)."""

    min_mask_iou: float = 0.7
    min_cloud_precision: float = 0.9  # fraction of cloud points within 5 mm of the true surface
    min_cloud_coverage: float = 0.5  # fraction of the truly visible surface the cloud covers
    max_grasp_distance_mm: float = 40.0  # beyond this the fingers close beside the handle
    held_turn_deg: float = 10.0  # a missed pour's evidence names a turn in the hand this far off the plan's


@dataclass(frozen=True)
class EpisodeSignals:
    """What the classifier looks at, extracted from one log (`ballpit.analysis.table.signals_of`)."""

    has_outcome: bool
    success: bool
    balls_total: int = 0
    balls_in_pit: int = 0
    end: float | None = None  # sim time of the outcome
    stage_status: dict[str, str] = field(default_factory=dict)
    stage_error: dict[str, str] = field(default_factory=dict)  # first line of each stage's error
    mask_iou: float = math.nan  # mean over the cameras
    cloud_precision: float = math.nan
    cloud_coverage: float = math.nan
    grasp_distance_mm: float = math.nan  # chosen grasp to the nearest valid handle grasp
    grasp_angle_deg: float = math.nan  # and the angle between the two
    stage_stamp: dict[str, float] = field(default_factory=dict)  # sim time of each stage record
    events: tuple[Event, ...] = ()
    transitions: tuple[PlannerTransition, ...] = ()  # as executed, in sim time

    @property
    def pour_start(self) -> float | None:
        return next((tr.stamp for tr in self.transitions if tr.state == POUR), None)

    @property
    def pour_end(self) -> float | None:
        return next((tr.stamp for tr in self.transitions if tr.previous == POUR), None)

    def state_at(self, stamp: float) -> str:
        """The planner state at sim time `stamp` ("" before the first transition)."""
        state = ""
        for tr in self.transitions:
            if tr.stamp > stamp:
                break
            state = tr.state
        return state


@dataclass(frozen=True)
class Finding:
    """Why a rule matched: `evidence` in words, `at` the sim time of the cause (None when the log
    does not say), `values` the numbers the rule used (name -> value)."""

    evidence: str
    at: float | None = None
    values: tuple[tuple[str, float], ...] = ()


@dataclass(frozen=True)
class Classification:
    primary: str  # "" for a success
    secondary: tuple[str, ...]  # other modes whose rules matched, each once, in rule order
    evidence: str  # why the primary rule matched ("" for a success)
    at: float | None = None  # when the primary cause happened (sim time; None: unknown or a success)
    shown_at: float | None = None  # when the failure showed (`failure_time`; None for a success)
    values: tuple[tuple[str, float], ...] = ()  # the numbers the primary rule used
    findings: tuple[tuple[str, Finding], ...] = ()  # every matching rule's (mode, finding), in rule order


Check = Callable[[EpisodeSignals, Thresholds], Finding | None]


@dataclass(frozen=True)
class Rule:
    mode: str
    check: Check  # the finding when the rule matches, else None


def _first(events: tuple[Event, ...], kinds: set[str]) -> Event | None:
    return next((e for e in events if e.kind in kinds), None)


def lost_before_pour(s: EpisodeSignals) -> list[Event]:
    """The monitor's `ball_left_container` events (one per ball) before the pour began."""
    start = s.pour_start if s.pour_start is not None else math.inf
    return [e for e in s.events if e.kind == ev.BALL_LEFT_CONTAINER and e.stamp < start]


def failure_time(s: EpisodeSignals) -> float:
    """When the failure showed (see the module docstring): the horizon of relevant events."""
    shown = [e.stamp for e in s.events if e.kind in (ev.GRASP_MISSED, ev.GRASP_LOST)]
    shown += [e.stamp for e in lost_before_pour(s)]
    if shown:
        return min(shown)
    if s.pour_end is not None:
        return s.pour_end
    return s.end if s.end is not None else math.inf


def _ik_errors(s: EpisodeSignals) -> list[Event]:
    horizon = failure_time(s)
    return [e for e in s.events if e.kind == ev.IK_NOT_CONVERGED and e.severity == "error" and e.stamp <= horizon]


def _at(e: Event) -> str:
    return f"{e.message} ({e.stamp:.2f} s)"


def _event(e: Event, evidence: str | None = None) -> Finding:
    """A finding about event `e`: at its time, with the values it carries."""
    return Finding(evidence or _at(e), e.stamp, e.values)


def _scene_invalid(s: EpisodeSignals, th: Thresholds) -> Finding | None:
    found = _first(s.events, {ev.SCENE_INVALID})
    return _event(found, f"scene invalid: {found.message}") if found else None


def _crash(s: EpisodeSignals, th: Thresholds) -> Finding | None:
    if not s.has_outcome:
        return Finding("no outcome logged: the episode was killed or cut short")
    raised = [name for name, status in s.stage_status.items() if status == "error"]
    if raised:
        return Finding(f"the {raised[0]} stage raised: {s.stage_error.get(raised[0], '')}", s.stage_stamp.get(raised[0]))
    crash = _first(s.events, {ev.CRASH})
    return _event(crash, f"crashed: {crash.message.splitlines()[0]}") if crash else None


def _bad_crop(s: EpisodeSignals, th: Thresholds) -> Finding | None:
    at = s.stage_stamp.get("perception")
    if s.stage_status.get("perception") == "failed":
        return Finding(f"perception failed: {s.stage_error.get('perception', '')}", at)
    # NaN (no ground truth, an empty cloud) compares False: no evidence either way.
    checks = (
        ("mask IoU", "mask_iou", s.mask_iou, th.min_mask_iou),
        ("cloud precision", "cloud_precision", s.cloud_precision, th.min_cloud_precision),
        ("cloud coverage", "cloud_coverage", s.cloud_coverage, th.min_cloud_coverage),
    )
    low = [(words, key, value, limit) for words, key, value, limit in checks if value < limit]
    if not low:
        return None
    values = tuple(v for _, key, value, limit in low for v in ((key, value), (f"min_{key}", limit)))
    return Finding("bad crop: " + ", ".join(f"{words} {value:.2f} < {limit:g}" for words, _, value, limit in low), at, values)


def _grasp_off_handle(s: EpisodeSignals, th: Thresholds) -> Finding | None:
    if s.grasp_distance_mm > th.max_grasp_distance_mm:
        return Finding(
            f"the chosen grasp is {s.grasp_distance_mm:.0f} mm from the nearest handle grasp",
            s.stage_stamp.get("grasping"),
            (("grasp_distance_mm", s.grasp_distance_mm), ("grasp_angle_deg", s.grasp_angle_deg),
             ("max_grasp_distance_mm", th.max_grasp_distance_mm)),
        )
    return None


def _out_of_reach(s: EpisodeSignals, th: Thresholds) -> Finding | None:
    for ik in _ik_errors(s):
        state = s.state_at(ik.stamp)
        limits = (e for e in s.events if e.kind in (ev.SINGULARITY, ev.JOINT_LIMIT) and e.stamp <= ik.stamp)
        cause = next((e for e in limits if s.state_at(e.stamp) == state), None)
        if cause is not None:
            return Finding(f"{_at(cause)}, then {_at(ik)}", ik.stamp, (*cause.values, *ik.values))
    return None


def _ik_not_converged(s: EpisodeSignals, th: Thresholds) -> Finding | None:
    errors = _ik_errors(s)
    return _event(errors[0]) if errors else None


def _collision(s: EpisodeSignals, th: Thresholds) -> Finding | None:
    displaced = _first(s.events, {ev.CONTAINER_DISPLACED})
    if displaced:
        return _event(displaced)
    touched = _first(s.events, {ev.CONTACT_BEFORE_GRASP})
    failed = _first(s.events, {ev.GRASP_MISSED, ev.GRASP_LOST})
    if touched and failed:
        return Finding(f"{_at(touched)}, then {_at(failed)}", touched.stamp, (*touched.values, *failed.values))
    return None


def _struck(s: EpisodeSignals, th: Thresholds) -> Finding | None:
    struck = _first(s.events, {ev.ROBOT_STRUCK})
    return _event(struck) if struck and struck.stamp <= failure_time(s) else None


def _event_rule(kind: str) -> Check:
    def check(s: EpisodeSignals, th: Thresholds) -> Finding | None:
        found = _first(s.events, {kind})
        return _event(found) if found else None

    return check


def _ball_lost(s: EpisodeSignals, th: Thresholds) -> Finding | None:
    lost = lost_before_pour(s)
    return _event(lost[0]) if lost else None


def _out_of_time(s: EpisodeSignals, th: Thresholds) -> Finding | None:
    if not s.has_outcome or s.success or not s.transitions or s.pour_end is not None:
        return None
    return Finding(f"the episode ended at {s.end:.2f} s during {s.transitions[-1].state}, before the pour had finished", s.end)


def pour_exits(s: EpisodeSignals) -> dict[int, float]:
    """Ball -> how far beside the pit's footprint it left the container in the pour (m; 0: over
    it), for every ball that left it in the pour, not before: by a `ball_left_container` event,
    or by a `ball_in_pit` one with none before it (no look saw the ball between the two: it left
    over the pit). All NaN when the log does not say where balls left (a `ball_left_container`
    without `outside_pit_m`: made before the monitor said, or by one that did not know the pit)."""
    start = s.pour_start
    first: dict[int, Event] = {}
    for e in s.events:
        if e.kind in (ev.BALL_LEFT_CONTAINER, ev.BALL_IN_PIT):
            first.setdefault(int(dict(e.values).get("ball", -1)), e)
    said = all("outside_pit_m" in dict(e.values) for e in s.events if e.kind == ev.BALL_LEFT_CONTAINER)
    exits: dict[int, float] = {}
    for ball, e in first.items():
        if start is None or e.stamp < start:
            continue  # lost before the pour (`lost_before_pour`), or never poured
        exits[ball] = math.nan if not said else dict(e.values)["outside_pit_m"] if e.kind == ev.BALL_LEFT_CONTAINER else 0.0
    return exits


def _last_pit_event(s: EpisodeSignals) -> dict[int, str]:
    last: dict[int, str] = {}
    for e in s.events:
        if e.kind in (ev.BALL_IN_PIT, ev.BALL_LEFT_PIT):
            last[int(dict(e.values).get("ball", -1))] = e.kind
    return last


def bounced_out(s: EpisodeSignals) -> set[int]:
    """The balls that bounced or rolled off the pit's footprint after landing in it and did not
    land in it again (`ball_left_pit` their last pit event)."""
    return {ball for ball, kind in _last_pit_event(s).items() if kind == ev.BALL_LEFT_PIT}


def landed(s: EpisodeSignals) -> set[int]:
    """The balls whose last pit event is landing in it (`ball_in_pit`)."""
    return {ball for ball, kind in _last_pit_event(s).items() if kind == ev.BALL_IN_PIT}


@dataclass(frozen=True, eq=False)
class PourMiss:
    """What became of the balls of a pour, as the monitor saw it: `exits`, where each ball that
    left the container in the pour left it (`pour_exits`); of those not in the pit, the ones that
    left it beside the pit (their distances off its edge, m), that bounced out of it, and that left
    it over the pit and never landed in it; and how many never left it."""

    exits: dict[int, float]
    beside_m: tuple[float, ...]
    bounced: int
    over: int
    stayed: int

    @property
    def said(self) -> bool:
        """Whether the log says where the balls that left went (True when none left)."""
        return all(math.isfinite(d) for d in self.exits.values())

    @property
    def how(self) -> str:
        """The first that applies: beside_pit, bounced_out, stayed_in, over_pit ("unknown" when
        the log does not say where a ball that left went; "" when nothing missed)."""
        if not self.said:
            return "unknown"
        for name, count in (("beside_pit", len(self.beside_m)), ("bounced_out", self.bounced), ("stayed_in", self.stayed),
                            ("over_pit", self.over)):
            if count:
                return name
        return ""


def pour_miss(s: EpisodeSignals) -> PourMiss:
    """`PourMiss` of an episode (whatever its outcome: a success has none of each)."""
    exits, down, out = pour_exits(s), landed(s), bounced_out(s)
    carried = s.balls_total - len(lost_before_pour(s))
    missed = {ball: d for ball, d in exits.items() if ball not in down}
    beside = tuple(d for ball, d in missed.items() if ball not in out and d > 0.0)
    over = sum(ball not in out and d == 0.0 for ball, d in missed.items())
    return PourMiss(exits, beside, len(out & set(missed)), over, max(carried - len(exits), 0))


def _pour_missed(s: EpisodeSignals, th: Thresholds) -> Finding | None:
    carried = s.balls_total - len(lost_before_pour(s))
    if s.pour_end is None or s.balls_in_pit >= carried or _first(s.events, {ev.GRASP_MISSED, ev.GRASP_LOST}):
        return None
    miss = pour_miss(s)
    values: tuple[tuple[str, float], ...] = (
        ("balls_in_pit", float(s.balls_in_pit)), ("balls_carried", float(carried)), ("balls_poured_out", float(len(miss.exits))))
    where = _where_they_fell(miss)
    if where:
        values += (("balls_left_beside_pit", float(len(miss.beside_m))), ("balls_bounced_out", float(miss.bounced)))
    # How far the container tipped (a ball stays in one that turned in the hand and came short).
    tilt = next((dict(e.values) for e in s.events if e.kind == ev.POUR_TILT), {})
    reached, planned = tilt.get("max_tilt_deg", math.nan), tilt.get("planned_tilt_deg", math.nan)
    how = ""
    if math.isfinite(reached):
        how = f"; the container tipped at most {reached:.0f} deg" + (f" of the {planned:.0f} planned" if math.isfinite(planned) else "")
        values += (("max_tilt_deg", reached), ("planned_tilt_deg", planned))
    # How far it had turned in the hand before the pour (the closing fingers turn what they
    # pinch; an unplanned turn moves where the balls leave).
    held = next((dict(e.values) for e in s.events if e.kind == ev.HELD_TURN), {})
    turn, expected = held.get("turn_deg", math.nan), held.get("planned_deg", 0.0)
    if math.isfinite(turn) and abs(turn - expected) >= th.held_turn_deg:
        plan = f"the plan expected {expected:+.0f}" if expected else "planned as carried rigidly"
        how += f"; it had turned {turn:+.0f} deg in the hand about the approach axis before the pour ({plan})"
        values += (("held_turn_deg", turn),)
    return Finding(
        f"{s.balls_in_pit} of {s.balls_total} balls in the pit after the pour ({len(miss.exits)} left the container during it{where}){how}",
        s.pour_end, values)


def _where_they_fell(miss: PourMiss) -> str:
    """In words, what became of the poured balls that are not in the pit (`PourMiss`): how many
    left the container beside the pit (and the most one missed its edge by), bounced out of it,
    or left it over the pit and never landed in it. "" when none left, or the log does not say."""
    if not miss.exits or not miss.said:
        return ""
    parts = []
    if miss.beside_m:
        parts.append(f"{len(miss.beside_m)} beside the pit, up to {max(miss.beside_m) * 1000:.0f} mm off its edge")
    if miss.bounced:
        parts.append(f"{miss.bounced} in the pit that bounced out of it")
    if miss.over:
        parts.append(f"{miss.over} over the pit that never landed in it")
    return ": " + ", ".join(parts) if parts else ""


RULES: tuple[Rule, ...] = (
    Rule(SCENE_INVALID, _scene_invalid),
    Rule(TIMEOUT_OR_CRASH, _crash),
    Rule(PERCEPTION, _bad_crop),
    Rule(GRASP_MISSED_HANDLE, _grasp_off_handle),
    Rule(SINGULARITY_OR_JOINT_LIMIT, _out_of_reach),
    Rule(IK_NOT_CONVERGED, _ik_not_converged),
    Rule(KINEMATIC_COLLISION, _collision),
    Rule(GRASP_MISSED_HANDLE, _event_rule(ev.GRASP_MISSED)),
    Rule(GRASP_SLIPPED, _event_rule(ev.GRASP_LOST)),
    Rule(BALL_LOST_BEFORE_POUR, _ball_lost),
    Rule(TIMEOUT_OR_CRASH, _out_of_time),
    Rule(KINEMATIC_COLLISION, _struck),
    Rule(POUR_MISSED_PIT, _pour_missed),
)

MODES: tuple[str, ...] = (*dict.fromkeys(r.mode for r in RULES), UNEXPLAINED)


def warnings_of(s: EpisodeSignals) -> tuple[str, ...]:
    """Event kinds of severity warning or error, each once, in order of first appearance."""
    return tuple(dict.fromkeys(e.kind for e in s.events if e.severity in ("warning", "error")))


def classify(s: EpisodeSignals, thresholds: Thresholds = Thresholds()) -> Classification:
    """The primary mode (the first rule that matches), the other matching modes, the evidence,
    its moment and numbers, and every matching rule's finding."""
    matched = tuple((rule.mode, found) for rule in RULES if (found := rule.check(s, thresholds)) is not None)
    modes = tuple(dict.fromkeys(mode for mode, _ in matched))
    if s.has_outcome and s.success:
        return Classification("", modes, "", findings=matched)
    shown = failure_time(s)
    shown_at = shown if math.isfinite(shown) else None
    if not matched:
        return Classification(UNEXPLAINED, (), "failed, and no rule matched", shown_at, shown_at)
    primary, finding = matched[0]
    return Classification(primary, tuple(m for m in modes if m != primary), finding.evidence, finding.at, shown_at,
                          finding.values, matched)
