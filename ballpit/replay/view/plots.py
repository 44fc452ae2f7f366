"""The time-series plots of an episode: joints, kinematics diagnostics, event values, grasp energies."""

from __future__ import annotations

import re
from collections import defaultdict

import numpy as np
import rerun as rr

from ballpit.log import topics
from ballpit.log import types as t
from ballpit.log.reader import LoggedMessage
from ballpit.replay.view.columns import PALETTE, STEP, energy_colors, safe_name, scalars, sim_time
from ballpit.replay.view.robot import JointSeries


def log_joint_plots(rec: rr.RecordingStream, root: str, joints: dict[str, JointSeries | None]) -> None:
    """One entity per joint and kind, so each joint's commanded and measured curves share a colour."""
    widths = {"commanded": 1.0, "measured": 2.0, "planned": 1.0}
    for kind, series in joints.items():
        if series is None:
            continue
        for j, name in enumerate(series.names):
            entity = f"{root}/{name}/{kind}"
            color = PALETTE[_joint_index(name) % len(PALETTE)]
            rec.log(entity, rr.SeriesLines(names=f"{name} {kind}", colors=color, widths=widths[kind]), static=True)
            scalars(rec, entity, sim_time(series.times), series.positions[:, j])


def _joint_index(name: str) -> int:
    digits = re.findall(r"\d+", name)
    return int(digits[-1]) if digits else 0


def tensor_series(tensor: t.Tensor, stamp: float, plan_times: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """(times (T,), values (T, k)) of a Tensor to plot. A tensor whose first dimension matches
    the plan's samples is a per-sample series over the plan's times (the kinematics stage's
    residuals and manipulability); any other is one point per element at the message's time."""
    data = np.asarray(tensor.data, dtype=np.float64)
    if plan_times is not None and data.ndim >= 1 and data.shape[0] == len(plan_times):
        return plan_times, data.reshape(len(plan_times), -1)
    return np.array([stamp]), data.reshape(1, -1)


def log_tensor_plots(rec: rr.RecordingStream, root: str, by_topic: dict[str, list[LoggedMessage]], plan: JointSeries | None) -> None:
    plotted = [name for name in by_topic if name.startswith("/kinematics/") or name == topics.PERCEPTION_QUALITY]
    for topic in plotted:
        for m in by_topic[topic]:
            if not isinstance(m.value, t.Tensor):
                continue
            times, values = tensor_series(m.value, m.time, plan.times if plan is not None else None)
            for k in range(values.shape[1]):
                suffix = f"/{k}" if values.shape[1] > 1 else ""
                scalars(rec, f"{root}{topic}{suffix}", sim_time(times), values[:, k])


def log_event_plots(rec: rr.RecordingStream, root: str, events: list[t.Event]) -> None:
    """Each value an event carries (IK residual, manipulability, limits) as points at its time."""
    series: dict[str, list[tuple[float, float]]] = defaultdict(list)
    for e in events:
        for name, value in e.values:
            series[f"{safe_name(e.kind)}/{safe_name(name)}"].append((e.stamp, value))
    for path, samples in series.items():
        entity = f"{root}/{path}"
        rec.log(entity, rr.SeriesPoints(names=path, markers="diamond", marker_sizes=4.0), static=True)
        scalars(rec, entity, sim_time(s for s, _ in samples), np.array([v for _, v in samples]))


def _chosen_candidate(by_topic: dict[str, list[LoggedMessage]], last: np.ndarray) -> int:
    """Index of the chosen candidate: the one marked "chosen", else the one at the logged grasp
    pose (the stage ranks by energy among the candidates its gripper check passes), else the
    lowest final energy."""
    candidates, pose = by_topic.get(topics.GRASP_CANDIDATES), by_topic.get(topics.GRASP_POSE)
    if candidates and len(candidates[-1].value.positions) == len(last):
        chosen = t.chosen_candidate(candidates[-1].value, pose[-1].value if pose else None)
        if chosen is not None:
            return chosen
    return int(np.nanargmin(last)) if np.isfinite(last).any() else -1


def log_energies(rec: rr.RecordingStream, root: str, by_topic: dict[str, list[LoggedMessage]]) -> None:
    """Each candidate's energy per optimiser iteration (iterations x candidates), on `step`;
    a pruned candidate's curve ends where its energies turn NaN."""
    found = by_topic.get(topics.GRASP_ENERGIES)
    if not found:
        return
    data = found[-1].value.data
    energies = np.asarray(data, dtype=np.float64).reshape(data.shape[0] if data.ndim else 1, -1)
    finite = np.isfinite(energies)
    last = np.array([energies[finite[:, k], k][-1] if finite[:, k].any() else np.nan for k in range(energies.shape[1])])
    colors = energy_colors(last)
    winner = _chosen_candidate(by_topic, last)
    for k in np.flatnonzero(finite.any(axis=0)):
        rows = np.flatnonzero(finite[:, k])
        entity = f"{root}/{k:02d}"
        name = f"candidate {k}" + (" (chosen)" if k == winner else "")
        rec.log(entity, rr.SeriesLines(names=name, colors=colors[k], widths=3.0 if k == winner else 1.0), static=True)
        scalars(rec, entity, rr.TimeColumn(STEP, sequence=rows), energies[rows, k])
