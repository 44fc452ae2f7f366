"""One pandas row per episode log: who it was, how it ended, why, and what each stage measured.

    df = episode_table("runs/eval")               # the run's episodes (`log_paths`: its index's, else its run.json's)
    df = episode_table([path1, path2], workers=2)

Only the small topics the table needs are decoded (outcome, events, planner transitions, stage
records, perception quality, grasp candidates, pose and ground truth, kinematics diagnostics,
final state): never an image, a cloud or the joints at sim rate, so hundreds of logs take
seconds. A log cut short is read in recovery mode and flagged (`complete` is False); its missing
outcome makes it `timeout_or_crash`. A log that `ballpit replay recover` rewrote is complete but
flagged `recovered` (what it dropped is in its `recovered` metadata); a damaged log is refused
(`ballpit.errors.CorruptLogError`), never read as if it were whole.

Columns, in order:
    episode_id, kind, object_class, object_instance, seed, yaw, num_balls   the episode card
    object_sizes                           the procedural library's size range the container
                                           was drawn from (`world.object_sizes`: compact, real;
                                           compact for logs made before the key; "" for a
                                           given mesh, `world.object_mesh`)
    success, failure_mode, secondary, evidence, cause_time_s, failure_time_s, warnings
                                           `failures.classify`: the primary cause's moment and
                                           when the failure showed (sim s; NaN: unknown)
    balls_total, balls_in_pit, complete, recovered                        outcome, file state
    status_<stage>, time_<stage>_s         per stage record: status and wall time (seconds);
                                           perception, grasping, kinematics, then any other
    mask_iou, cloud_precision, cloud_coverage      perception against the ground truth
    grasp_energy                           L-NDF energy of the chosen candidate
    grasp_feasible, grasp_feasible_candidates   the chosen candidate's gripper verdict (1/0;
                                           NaN for logs made before the verdict existed) and
                                           how many candidates passed it
    grasp_seat_mm                          how far the grasp was seated along its approach
                                           (`grasping.seat`; NaN: logged before the seat)
    grasp_align_deg                        how far the grasp was turned about its approach into
                                           line with what its pads pinch (`grasping.align`;
                                           NaN: not enabled)
    grasp_pinch_slope_deg                  how far what its pads pinch slopes from level
                                           (`grasping.align.max_slope_deg`; NaN: not enabled
                                           or nothing with a direction between them)
    grasp_distance_mm, grasp_angle_deg     chosen grasp to the nearest valid handle grasp
    ik_position_error_max_mm, ik_rotation_error_max_deg, manipulability_min   over the plan
    exit_aim_mm                            how far the plan moved the pivot to aim the exit
                                           point (`kinematics.exit_aim`; 0: not moved)
    pour_raise_mm                          how far the plan raised the pour to keep the arm
                                           clear of the pit (`kinematics.min_arm_height`; 0: not)
    pinch_turn_deg                         the turn about the approach axis the plan expected
                                           the closing fingers to give the container
                                           (`kinematics.pinch_turn`; 0: planned rigid)
    held_turn_deg                          the container's turn in the hand about the approach
                                           axis between the grasp and the pour, as the recorder
                                           measured it (NaN: no pour, or logged before it)
    second_look_used                       with `held.enabled`: 1 when the pour re-planned for
                                           the second look's measure was followed, 0 when the
                                           first plan went on (the event says why; NaN: no look)
    second_look_turn_deg, second_look_fitness   the turn in the hand it measured, and its
                                           registration's fitness (NaN: not used)
    contact_events                         unexpected contacts (touched or displaced the container)
    exit_outside_pit_mm, balls_bounced_out where the balls that left the container in the pour
                                           left it: the farthest beside the pit's footprint (mm;
                                           0: all over it; NaN: none left, or logged before the
                                           monitor said), and how many bounced out of the pit
                                           and did not land in it again
    pour_miss                              for a `pour_missed_pit`, what became of the balls
                                           not in the pit (`failures.pour_miss`): the first that
                                           applies of beside_pit (one left the container beside
                                           the pit), bounced_out (one landed in it and bounced
                                           out), stayed_in (one never left the container),
                                           over_pit (one left it over the pit and never landed in
                                           it); unknown for a log that does not say where balls
                                           left; "" otherwise
    events                                 every event kind, comma-separated, in order
    final_ball_positions                   [[x, y, z], ...] in metres, one per ball
    code_version, code_revision, code_dirty, weights_sha256   what made the log
    world_sha256                           the resolved world settings the scene was planned
                                           from, hashed (with the card's instance, seed and yaw
                                           they say whether two episodes had the same scene)
    source_episode, reused_stages          a derived log's (a what-if's) source episode and the
                                           stages it reused from it ("" for a recorded episode)
    path
`secondary` and `warnings` are comma-separated; empty strings and NaN stand for "not logged".
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing
import os
from collections.abc import Iterable
from concurrent.futures import ProcessPoolExecutor
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from scipy.spatial.transform import Rotation

from ballpit import allocator
from ballpit.analysis.failures import (
    POUR_MISSED_PIT,
    EpisodeSignals,
    Thresholds,
    bounced_out,
    classify,
    pour_miss,
    warnings_of,
)
from ballpit.configbase import as_recorded
from ballpit.errors import UserError
from ballpit.log import events as ev
from ballpit.log import topics
from ballpit.log import types as t
from ballpit.log.reader import EpisodeReader
from ballpit.log.runs import RunRecordError, read_run_json

PIPELINE_STAGES = ("perception", "grasping", "kinematics")
_STAGE_PREFIX = topics.stage("")
_TOPICS = frozenset({
    topics.OUTCOME,
    topics.PERCEPTION_QUALITY,
    topics.EVENTS,
    topics.REPOUR_EVENTS,
    topics.GRASP_CANDIDATES,
    topics.GRASP_POSE,
    topics.GRASP_GROUND_TRUTH,
    topics.KINEMATICS_DIAGNOSTICS,
    topics.PLANNER_STATE,
    topics.FINAL_STATE,
})
_CONTACT_KINDS = (ev.CONTACT_BEFORE_GRASP, ev.CONTAINER_DISPLACED)

Found = dict[str, list[Any]]  # topic -> its decoded values, in log order


def nearest_grasp(pose: t.Pose, truth: t.PoseSet) -> tuple[int, float, float]:
    """The nearest ground-truth grasp frame to `pose`: its index, distance (mm) and angle (deg).

    `truth` lists every equivalent frame (the handle's symmetries included); nearest means the
    smallest `mm / 10 + deg / 10` (1 cm weighs like 10 degrees). Index -1 and NaN when `truth`
    is empty.
    """
    if len(truth.positions) == 0:
        return -1, float("nan"), float("nan")
    dist_mm = np.linalg.norm(truth.positions - pose.position, axis=1) * 1000.0
    rel = Rotation.from_quat(truth.quaternions).inv() * Rotation.from_quat(pose.quaternion)
    angle_deg = np.degrees(rel.magnitude())
    best = int(np.argmin(dist_mm / 10.0 + angle_deg / 10.0))
    return best, float(dist_mm[best]), float(angle_deg[best])


def grasp_error(pose: t.Pose, truth: t.PoseSet) -> tuple[float, float]:
    """Distance (mm) and angle (deg) to the nearest ground-truth grasp frame (`nearest_grasp`)."""
    _, mm, deg = nearest_grasp(pose, truth)
    return mm, deg


def read_topics(log: EpisodeReader) -> Found:
    """The values of the topics the table needs (and every stage record) of one log."""
    names = set(log.topic_names())
    wanted = (_TOPICS | {n for n in names if n.startswith(_STAGE_PREFIX)}) & names
    found: Found = {}
    for m in log.messages(wanted):
        found.setdefault(m.topic, []).append(m.value)
    return found


def _last(found: Found, topic: str) -> Any:
    return found.get(topic, [None])[-1]


def _tensor(found: Found, topic: str, name: str) -> np.ndarray | None:
    return next((v.data for v in found.get(topic, []) if v.name == name), None)


def _reduce(arr: np.ndarray | None, fn) -> float:
    """`fn` over the finite values; NaN when there are none (not logged, or all NaN)."""
    if arr is None:
        return float("nan")
    finite = np.asarray(arr, dtype=np.float64)[np.isfinite(arr)]
    return float(fn(finite)) if finite.size else float("nan")


def _stage_names(found: Found) -> list[str]:
    logged = sorted(n.removeprefix(_STAGE_PREFIX) for n in found if n.startswith(_STAGE_PREFIX))
    return [*PIPELINE_STAGES, *(n for n in logged if n not in PIPELINE_STAGES)]


def _chosen_candidate(found: Found) -> dict[str, float]:
    """The chosen candidate's gripper verdict and the number of feasible candidates (NaN when
    the log has no verdict)."""
    pose, candidates = _last(found, topics.GRASP_POSE), _last(found, topics.GRASP_CANDIDATES)
    out = {"grasp_feasible": float("nan"), "grasp_feasible_candidates": float("nan"), "grasp_seat_mm": float("nan"),
           "grasp_align_deg": float("nan"), "grasp_pinch_slope_deg": float("nan")}
    if pose is None or candidates is None or "feasible" not in candidates.values or not len(candidates.positions):
        return out
    chosen = t.chosen_candidate(candidates, pose)
    feasible = np.asarray(candidates.values["feasible"])
    seat = candidates.values.get("seat_advance")
    align, slope = candidates.values.get("align_turn"), candidates.values.get("align_slope")
    return {"grasp_feasible": float(feasible[chosen]), "grasp_feasible_candidates": float(np.sum(feasible == 1.0)),
            "grasp_seat_mm": float(seat[chosen]) * 1000.0 if seat is not None else float("nan"),
            "grasp_align_deg": float(np.degrees(align[chosen])) if align is not None else float("nan"),
            "grasp_pinch_slope_deg": float(np.degrees(slope[chosen])) if slope is not None else float("nan")}


def _event_value(found: Found, kind: str, name: str, missing: float = float("nan")) -> float:
    """Value `name` of the last event of `kind` of what was executed (`executed_events`);
    `missing` when there is none."""
    events = [e for e in executed_events(found) if e.kind == kind]
    return float(dict(events[-1].values).get(name, float("nan"))) if events else missing


def _planned_value(found: Found, kind: str, name: str) -> float:
    """Value `name` of the plan's last event of `kind` (`exit_aim`, `pinch_turn`, `pour_raised`): 0 when the
    plan has none (it did not aim, or planned the container rigid), NaN for a log without a plan."""
    if topics.KINEMATICS_DIAGNOSTICS not in found:
        return float("nan")
    return _event_value(found, kind, name, missing=0.0)


def _chosen_grasp(found: Found) -> tuple[float, float, float]:
    """Energy of the chosen candidate, and its distance (mm) and angle (deg) to the handle."""
    pose, truth = _last(found, topics.GRASP_POSE), _last(found, topics.GRASP_GROUND_TRUTH)
    distance, angle = grasp_error(pose, truth) if pose is not None and truth is not None else (np.nan, np.nan)
    candidates = _last(found, topics.GRASP_CANDIDATES)
    energy = float("nan")
    if pose is not None and candidates is not None and "energy" in candidates.values and len(candidates.positions):
        energy = float(candidates.values["energy"][t.chosen_candidate(candidates, pose)])
    return energy, distance, angle



def signals_of(found: Found) -> EpisodeSignals:
    """What the failure-mode classifier reads, from the topics of one log."""
    outcome = _last(found, topics.OUTCOME)
    records = {s: _last(found, topics.stage(s)) for s in _stage_names(found)}
    records = {s: r for s, r in records.items() if r is not None}
    _, distance, angle = _chosen_grasp(found)
    return EpisodeSignals(
        has_outcome=outcome is not None,
        success=bool(outcome is not None and outcome.success),
        balls_total=outcome.balls_total if outcome else 0,
        balls_in_pit=outcome.balls_in_pit if outcome else 0,
        end=outcome.stamp if outcome else None,
        stage_status={s: r.status for s, r in records.items()},
        stage_error={s: r.error.splitlines()[0] for s, r in records.items() if r.error},
        mask_iou=_reduce(_tensor(found, topics.PERCEPTION_QUALITY, "mask_iou"), np.mean),
        cloud_precision=_reduce(_tensor(found, topics.PERCEPTION_QUALITY, "cloud_precision"), np.mean),
        cloud_coverage=_reduce(_tensor(found, topics.PERCEPTION_QUALITY, "cloud_coverage"), np.mean),
        grasp_distance_mm=distance,
        grasp_angle_deg=angle,
        stage_stamp={s: r.stamp for s, r in records.items()},
        events=executed_events(found),
        transitions=tuple(found.get(topics.PLANNER_STATE, [])),
    )


# A plan's events about the whole plan (stamped at its start), not about a moment of it.
_WHOLE_PLAN = frozenset({ev.POUR_VARIANT, ev.EXIT_AIM, ev.PINCH_TURN, ev.POUR_RAISED})


def executed_events(found: Found) -> tuple[t.Event, ...]:
    """The events of what was executed: /events, but where the second look's re-planned pour was
    followed (a `second_look` event with `used` 1), the re-planned one's own events
    (`/repour/events`) stand in for the first plan's: those about a moment after the switch (up to
    it the two plans are the same) and those about the whole plan (the pour variant, the exit aim,
    the raise: the pour executed is the re-planned one's)."""
    events = list(found.get(topics.EVENTS, []))
    switched = [e.stamp for e in events if e.kind == ev.SECOND_LOOK and dict(e.values).get("used") == 1.0]
    if not switched:
        return tuple(events)
    at = switched[0]

    def replaced(e: t.Event) -> bool:
        return e.kind in _WHOLE_PLAN or e.stamp > at

    planned = [e for e in events if e.kind in ev.PLANNED and not replaced(e)]
    planned += [e for e in found.get(topics.REPOUR_EVENTS, []) if e.kind in ev.PLANNED and replaced(e)]
    return (*planned, *(e for e in events if e.kind not in ev.PLANNED))  # the plan's first, as /events has them


def _card_columns(card: t.EpisodeCard) -> dict[str, Any]:
    return {
        "episode_id": card.episode_id,
        "kind": card.kind,
        "object_class": card.object_class,
        "object_instance": card.object_instance,
        "seed": card.seed,
        "yaw": card.yaw,
        "num_balls": card.num_balls,
    }


def _verdict_columns(s: EpisodeSignals, thresholds: Thresholds) -> dict[str, Any]:
    verdict = classify(s, thresholds)
    return {
        "success": s.success,
        "failure_mode": verdict.primary,
        "secondary": ",".join(verdict.secondary),
        "evidence": verdict.evidence,
        "cause_time_s": verdict.at if verdict.at is not None else float("nan"),
        "failure_time_s": verdict.shown_at if verdict.shown_at is not None else float("nan"),
        "warnings": ",".join(warnings_of(s)),
        "balls_total": s.balls_total,
        "balls_in_pit": s.balls_in_pit,
    }


def _stage_columns(found: Found) -> dict[str, Any]:
    row: dict[str, Any] = {}
    for stage in _stage_names(found):
        record = _last(found, topics.stage(stage))
        row[f"status_{stage}"] = record.status if record else ""
        row[f"time_{stage}_s"] = record.wall_time_s if record else float("nan")
    return row


def _measure_columns(found: Found, s: EpisodeSignals) -> dict[str, Any]:
    energy, distance, angle = _chosen_grasp(found)
    diagnostics = partial(_tensor, found, topics.KINEMATICS_DIAGNOSTICS)
    return {
        "mask_iou": s.mask_iou,
        "cloud_precision": s.cloud_precision,
        "cloud_coverage": s.cloud_coverage,
        "grasp_energy": energy,
        **_chosen_candidate(found),
        "grasp_distance_mm": distance,
        "grasp_angle_deg": angle,
        "ik_position_error_max_mm": _reduce(diagnostics("position_error_mm"), np.max),
        "ik_rotation_error_max_deg": _reduce(diagnostics("rotation_error_deg"), np.max),
        "manipulability_min": _reduce(diagnostics("manipulability"), np.min),
        "exit_aim_mm": _planned_value(found, ev.EXIT_AIM, "shift_m") * 1000.0,
        "pour_raise_mm": _planned_value(found, ev.POUR_RAISED, "raise_m") * 1000.0,
        "pinch_turn_deg": _planned_value(found, ev.PINCH_TURN, "turn_deg"),
        "held_turn_deg": _event_value(found, ev.HELD_TURN, "turn_deg"),
        "second_look_used": _event_value(found, ev.SECOND_LOOK, "used"),
        "second_look_turn_deg": _event_value(found, ev.SECOND_LOOK, "turn_deg"),
        "second_look_fitness": _event_value(found, ev.SECOND_LOOK, "fitness"),
    }


def _final_columns(found: Found, s: EpisodeSignals, failure_mode: str) -> dict[str, Any]:
    final = _last(found, topics.FINAL_STATE)
    balls = [p.position.tolist() for c, p in zip(final.children, final.poses) if c.startswith("ball")] if final else []
    return {
        "contact_events": sum(e.kind in _CONTACT_KINDS for e in s.events),
        **_pour_exits(s, failure_mode),
        "events": ",".join(e.kind for e in s.events),
        "final_ball_positions": balls,
    }


def _pour_exits(s: EpisodeSignals, failure_mode: str) -> dict[str, Any]:
    """Where the balls that left the container in the pour left it, as the monitor saw it (see
    the module docstring: `exit_outside_pit_mm`, `balls_bounced_out`, `pour_miss`)."""
    miss = pour_miss(s)
    return {"exit_outside_pit_mm": max(miss.exits.values()) * 1000.0 if miss.exits and miss.said else float("nan"),
            "balls_bounced_out": len(bounced_out(s)),
            "pour_miss": miss.how if failure_mode == POUR_MISSED_PIT else ""}


def _recorded_world(meta: dict[str, dict[str, str]]) -> dict[str, Any] | None:
    """The `world` section of the config a log recorded (None: unreadable)."""
    try:
        world = json.loads(meta.get("config", {}).get("json", "{}")).get("world", {})
    except (json.JSONDecodeError, AttributeError):
        return None
    return world if isinstance(world, dict) else None


def _world_sha256(world: dict[str, Any] | None) -> str:
    return "" if world is None else hashlib.sha256(json.dumps(world, sort_keys=True).encode()).hexdigest()


def _object_sizes(world: dict[str, Any] | None) -> str:
    if world is None or world.get("object_mesh"):
        return ""
    return str(as_recorded({"world": world})["world"].get("object_sizes", ""))


def _version_columns(meta: dict[str, dict[str, str]], world: dict[str, Any] | None) -> dict[str, Any]:
    code = meta.get("code", {})
    return {
        "code_version": code.get("version", ""),
        "code_revision": code.get("revision", ""),
        "code_dirty": code.get("dirty", ""),
        "weights_sha256": meta.get("models", {}).get("lndf_weights_sha256", ""),
        "world_sha256": _world_sha256(world),
        "source_episode": meta.get("provenance", {}).get("source_episode", ""),
        "reused_stages": meta.get("provenance", {}).get("reused", ""),
    }


def episode_row(path: str | Path, thresholds: Thresholds = Thresholds()) -> dict[str, Any]:
    """The table's row for one log (columns: see the module docstring)."""
    log = EpisodeReader(path, recover=True)
    found = read_topics(log)
    signals = signals_of(found)
    world = _recorded_world(log.metadata)  # read once: two columns come from it
    verdict = _verdict_columns(signals, thresholds)
    return {
        **_card_columns(log.card),
        "object_sizes": _object_sizes(world),
        **verdict,
        "complete": log.complete,
        "recovered": log.recovered is not None,
        **_stage_columns(found),
        **_measure_columns(found, signals),
        **_final_columns(found, signals, verdict["failure_mode"]),
        **_version_columns(log.metadata, world),
        "path": str(path),
    }


def log_paths(run: str | Path | Iterable[str | Path]) -> list[Path]:
    """The episode logs of a run: those its index lists; else, for a run whose run.json lists
    its episodes, the logs of those (`episodes/<id>.mcap`, the ones there are: not the re-runs,
    what-ifs or copies a user wrote beside them); else every log below the folder (not the
    recovered remains of interrupted episodes, `*.broken-<k>.mcap`); or the given paths."""
    if not isinstance(run, (str, Path)):
        return [Path(p) for p in run]
    root = Path(run)
    if not root.is_dir():
        return [root]
    index = root / "index.parquet"
    if index.exists():
        return _indexed(root, read_index(root, ["path"])["path"])
    planned = _planned_ids(root)
    if planned is not None:
        return [path for i in planned if (path := root / "episodes" / f"{i}.mcap").exists()]
    return sorted(p for p in root.rglob("*.mcap") if ".broken-" not in p.name)


def _indexed(run: Path, paths: Iterable[object]) -> list[Path]:
    """The logs an index lists, refused (naming the index) when it lists one outside the run's
    folder (an absolute path, or one through "..") or one twice: an index is written by the run,
    with paths relative to it, and such a one was edited or copied. (The paths are judged as
    written: a run whose episodes/ is a link to other storage is read as before.)"""
    out, seen = [], set()
    for entry in paths:
        written = Path(str(entry))
        problem = ("a path that is not text" if not isinstance(entry, str) else
                   f"{entry}, outside {run}" if written.is_absolute() or ".." in written.parts else
                   f"{entry} twice" if os.path.normpath(entry) in seen else "")
        if problem:
            raise UserError(f"{run / 'index.parquet'} lists {problem}: it was edited or copied from another run; "
                            "remove it to read the logs its run.json plans")
        seen.add(os.path.normpath(entry))
        out.append(run / written)
    return out


def _planned_ids(run: Path) -> list[str] | None:
    """The episode ids a run's run.json plans, in its order; None without a readable one."""
    try:
        ids = [str(e["episode_id"]) for e in read_run_json(run / "run.json")["episodes"]]
    except (OSError, RunRecordError, KeyError):
        return None
    return ids if all(Path(i).name == i and i not in ("", ".", "..") for i in ids) else None


def run_progress(run: str | Path, recorded: int | None = None) -> tuple[int, int] | None:
    """(recorded, planned) episodes of a run directory: planned is what its run.json lists
    (`_planned_ids`), recorded `recorded` or else the logs the analysis reads of it (`log_paths`:
    its index's, or those of its planned episodes there are when it has none). None when run.json
    cannot be read (not a run directory, a run made by other means) or its index is damaged."""
    run = Path(run)
    planned = _planned_ids(run)
    if planned is None:
        return None
    try:
        return (len(log_paths(run)) if recorded is None else recorded), len(planned)
    except UserError:
        return None


def unfinished_note(run: str | Path, recorded: int | None = None) -> str | None:
    """A line for a run that holds fewer episodes than its run.json plans (still recording, or
    interrupted; `run_progress`): figures read from it cover the finished ones only. None when it
    is complete or does not say."""
    progress = run_progress(run, recorded)
    if progress is None or progress[0] >= progress[1]:
        return None
    done, planned = progress
    return (f"note: {run} holds {done} of the {planned} episodes its run.json plans (still recording, or "
            f"interrupted): these figures cover those {done}")


def read_index(run: Path, columns: list[str]) -> pd.DataFrame:
    """`columns` of a run's index.parquet; a damaged or foreign one is named (`UserError`)."""
    index = run / "index.parquet"
    try:
        return pd.read_parquet(index, columns=columns)
    except PermissionError as err:  # not damaged: not ours to read
        raise UserError(f"{index}: cannot read it ({err.strerror})") from None
    except (OSError, ValueError, KeyError) as err:  # pyarrow's ArrowInvalid is a ValueError
        first = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise UserError(f"{index} is damaged ({first}): resuming the run with the command that made it rewrites it; "
                        f"or remove it to read the logs {run}'s run.json plans") from None


def episode_table(
    run: str | Path | Iterable[str | Path], workers: int = 1, thresholds: Thresholds = Thresholds()
) -> pd.DataFrame:
    """The DataFrame of every log of a run directory (or of the given paths), one row each, in
    the order of `log_paths`. `workers` > 1 reads the logs in that many processes."""
    paths = log_paths(run)
    row = partial(episode_row, thresholds=thresholds)
    if workers > 1 and len(paths) > 1:
        with ProcessPoolExecutor(min(workers, len(paths)), mp_context=multiprocessing.get_context("spawn"),
                                 initializer=allocator.tune) as pool:
            rows = list(pool.map(row, paths, chunksize=max(1, len(paths) // (4 * workers))))
    else:
        rows = [row(p) for p in paths]
    return pd.DataFrame(rows)
