"""One pandas row per episode log: who it was, how it ended, why, and what each stage measured.

    df = episode_table("runs/eval")          # every *.mcap below the run directory
    df = episode_table([path1, path2])

Only the topics the table needs are read (the images are never decompressed unless they share
a chunk with them), so hundreds of logs take seconds. Logs cut short are read in recovery
mode and flagged (`complete` is False); their missing outcome makes them `timeout_or_crash`.
"""

from __future__ import annotations

from collections.abc import Iterable
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from scipy.spatial.transform import Rotation

from ballpit.analysis.failures import EpisodeSignals, classify, warnings_of
from ballpit.log import events as ev
from ballpit.log import topics
from ballpit.log import types as t
from ballpit.log.reader import EpisodeReader

STAGES = ("perception", "grasping", "kinematics", "execution")
_TOPICS = {
    topics.OUTCOME,
    topics.PERCEPTION_QUALITY,
    topics.EVENTS,
    topics.GRASP_CANDIDATES,
    topics.GRASP_POSE,
    topics.GRASP_GROUND_TRUTH,
    topics.KINEMATICS_DIAGNOSTICS,
    topics.PLANNER_STATE,
    topics.FINAL_STATE,
    *(topics.stage(s) for s in STAGES),
}


def grasp_error(pose: t.Pose, truth: t.PoseSet) -> tuple[float, float]:
    """Distance (mm) and angle (deg) to the nearest ground-truth grasp frame.

    `truth` lists every equivalent frame (the handle's symmetries included); nearest means the
    smallest `mm / 10 + deg / 10` (1 cm weighs like 10 degrees).
    """
    if len(truth.positions) == 0:
        return float("nan"), float("nan")
    dist_mm = np.linalg.norm(truth.positions - pose.position, axis=1) * 1000.0
    rel = Rotation.from_quat(truth.quaternions).inv() * Rotation.from_quat(pose.quaternion)
    angle_deg = np.degrees(rel.magnitude())
    best = int(np.argmin(dist_mm / 10.0 + angle_deg / 10.0))
    return float(dist_mm[best]), float(angle_deg[best])


def _collect(log: EpisodeReader) -> dict[str, list[Any]]:
    found: dict[str, list[Any]] = {}
    for m in log.messages(_TOPICS & set(log.topic_names())):
        found.setdefault(m.topic, []).append(m.value)
    return found


def _tensor(values: list[t.Tensor], name: str) -> np.ndarray | None:
    for v in values:
        if v.name == name:
            return v.data
    return None


def _nanmean(arr: np.ndarray | None) -> float:
    return float(np.nanmean(arr)) if arr is not None and np.size(arr) and not np.all(np.isnan(arr)) else float("nan")


def _extreme(arr: np.ndarray | None, fn) -> float:
    if arr is None or not np.size(arr) or np.all(np.isnan(arr)):
        return float("nan")
    return float(fn(arr))


def signals_of(found: dict[str, list[Any]]) -> EpisodeSignals:
    outcome = found.get(topics.OUTCOME, [None])[-1]
    quality = found.get(topics.PERCEPTION_QUALITY, [])
    pour = [tr.stamp for tr in found.get(topics.PLANNER_STATE, []) if tr.state == "pour"]
    return EpisodeSignals(
        has_outcome=outcome is not None,
        success=bool(outcome and outcome.success),
        balls_total=outcome.balls_total if outcome else 0,
        balls_in_pit=outcome.balls_in_pit if outcome else 0,
        stage_status={s: found[topics.stage(s)][-1].status for s in STAGES if topics.stage(s) in found},
        mask_iou=_nanmean(_tensor(quality, "mask_iou")),
        cloud_precision=_nanmean(_tensor(quality, "cloud_precision")),
        events=list(found.get(topics.EVENTS, [])),
        pour_start=min(pour) if pour else None,
    )


def episode_row(path: str | Path) -> dict[str, Any]:
    """The table's row for one log."""
    log = EpisodeReader(path, recover=True)
    card = log.card
    found = _collect(log)
    signals = signals_of(found)
    verdict = classify(signals)
    row: dict[str, Any] = {
        "episode_id": card.episode_id,
        "kind": card.kind,
        "object_class": card.object_class,
        "object_instance": card.object_instance,
        "seed": card.seed,
        "yaw": card.yaw,
        "num_balls": card.num_balls,
        "success": signals.success,
        "failure_mode": verdict.primary,
        "secondary": ",".join(verdict.secondary),
        "warnings": ",".join(warnings_of(signals)),
        "balls_in_pit": signals.balls_in_pit,
        "complete": log.complete,
    }
    for stage in STAGES:
        rec = found.get(topics.stage(stage), [None])[-1]
        row[f"status_{stage}"] = rec.status if rec else ""
        row[f"time_{stage}_s"] = rec.wall_time_s if rec else float("nan")
    quality = found.get(topics.PERCEPTION_QUALITY, [])
    row["mask_iou"] = signals.mask_iou
    row["cloud_precision"] = signals.cloud_precision
    row["cloud_coverage"] = _nanmean(_tensor(quality, "cloud_coverage"))
    candidates = found.get(topics.GRASP_CANDIDATES, [None])[-1]
    energies = candidates.values.get("energy") if candidates is not None else None
    row["grasp_energy"] = _extreme(energies, np.nanmin)
    pose, truth = found.get(topics.GRASP_POSE, [None])[-1], found.get(topics.GRASP_GROUND_TRUTH, [None])[-1]
    row["grasp_distance_mm"], row["grasp_angle_deg"] = grasp_error(pose, truth) if pose and truth else (np.nan, np.nan)
    diagnostics = found.get(topics.KINEMATICS_DIAGNOSTICS, [])
    row["ik_position_error_max_mm"] = _extreme(_tensor(diagnostics, "position_error_mm"), np.nanmax)
    row["ik_rotation_error_max_deg"] = _extreme(_tensor(diagnostics, "rotation_error_deg"), np.nanmax)
    row["manipulability_min"] = _extreme(_tensor(diagnostics, "manipulability"), np.nanmin)
    kinds = [e.kind for e in signals.events]
    row["contact_events"] = sum(k in (ev.CONTACT_BEFORE_GRASP, ev.CONTAINER_DISPLACED) for k in kinds)
    row["events"] = ",".join(kinds)
    final = found.get(topics.FINAL_STATE, [None])[-1]
    balls = [p.position.tolist() for c, p in zip(final.children, final.poses) if c.startswith("ball")] if final else []
    row["final_ball_positions"] = balls
    meta = log.metadata
    row["code_revision"] = meta.get("code", {}).get("revision", "")
    row["weights_sha256"] = meta.get("models", {}).get("lndf_weights_sha256", "")
    row["path"] = str(path)
    return row


def log_paths(run: str | Path | Iterable[str | Path]) -> list[Path]:
    """The episode logs of a run: those its index lists, else every log below it (not the
    recovered remains of interrupted episodes, `*.broken-<k>.mcap`); or the given paths."""
    if not isinstance(run, (str, Path)):
        return [Path(p) for p in run]
    root = Path(run)
    if not root.is_dir():
        return [root]
    index = root / "index.parquet"
    if index.exists():
        return [root / p for p in pd.read_parquet(index, columns=["path"])["path"]]
    return sorted(p for p in root.rglob("*.mcap") if ".broken-" not in p.name)


def episode_table(run: str | Path | Iterable[str | Path], workers: int = 1) -> pd.DataFrame:
    """The DataFrame of every log of a run directory (or of the given paths), one row each."""
    paths = log_paths(run)
    if workers > 1 and len(paths) > 1:
        with ProcessPoolExecutor(workers) as pool:
            rows = list(pool.map(episode_row, paths, chunksize=8))
    else:
        rows = [episode_row(p) for p in paths]
    return pd.DataFrame(rows)
