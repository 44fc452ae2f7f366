"""Differences between the values two logs hold on the same topics.

For each topic: identical or not (bit for bit, arrays by dtype, shape and bytes), the largest
absolute difference of every array field (of quaternion fields, the largest rotation between
them in degrees: q and -q are the same rotation), for poses the distance (mm) and angle (deg), for
grasp candidates whether their ranking by energy changed, for events which kinds appeared or
went away.
"""

from __future__ import annotations

import dataclasses
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from ballpit.log import topics as tp
from ballpit.log import types as t
from ballpit.log.reader import EpisodeReader


@dataclass
class TopicDiff:
    topic: str
    identical: bool
    counts: tuple[int, int]
    max_abs: dict[str, float] = field(default_factory=dict)  # array field -> max |a - b|
    max_deg: dict[str, float] = field(default_factory=dict)  # quaternion field -> largest rotation between a and b
    changed: list[str] = field(default_factory=list)  # non-array fields that differ
    pose_mm: float | None = None
    pose_deg: float | None = None
    notes: list[str] = field(default_factory=list)

    def summary(self) -> str:
        if self.identical:
            return f"{self.topic}: identical"
        parts = []
        if self.counts[0] != self.counts[1]:
            parts.append(f"{self.counts[0]} -> {self.counts[1]} messages")
        if self.pose_mm is not None:
            parts.append(f"pose moved {self.pose_mm:.2f} mm, {self.pose_deg:.2f} deg")
        parts += [f"{k} max |diff| {v:.3g}" for k, v in self.max_abs.items() if v != 0.0]
        parts += [f"{k} rotated up to {v:.3g} deg" for k, v in self.max_deg.items()]
        parts += [k if " shape " in k else f"{k} changed" for k in self.changed]
        parts += self.notes
        return f"{self.topic}: " + ("; ".join(parts) if parts else "differs")


def pose_difference(a: t.Pose, b: t.Pose) -> tuple[float, float]:
    mm = float(np.linalg.norm(a.position - b.position) * 1000.0)
    deg = float(np.degrees((Rotation.from_quat(a.quaternion).inv() * Rotation.from_quat(b.quaternion)).magnitude()))
    return mm, deg


def rotation_angles_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle (deg) of the rotation between quaternions a and b, row by row (..., 4): the sign of
    a quaternion does not change its rotation, so it is compared as |<a, b>|."""
    a, b = np.asarray(a, np.float64).reshape(-1, 4), np.asarray(b, np.float64).reshape(-1, 4)
    norms = np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1)
    cos_half = np.clip(np.abs(np.sum(a * b, axis=1)) / np.where(norms > 0, norms, 1.0), 0.0, 1.0)
    return np.degrees(2.0 * np.arccos(cos_half))


def _is_quaternion_field(path: str, a: np.ndarray) -> bool:
    return path.rsplit(".", 1)[-1] in ("quaternion", "quaternions") and a.ndim >= 1 and a.shape[-1] == 4


def _same_array(a: np.ndarray, b: np.ndarray) -> bool:
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


def _max_abs(a: np.ndarray, b: np.ndarray) -> float:
    """Largest |a - b| of two same-shape arrays (NaN in both counts as equal, in one as inf)."""
    if not np.issubdtype(a.dtype, np.number) or not np.issubdtype(b.dtype, np.number):
        return float("inf")
    if a.size == 0:
        return 0.0
    a, b = np.atleast_1d(a), np.atleast_1d(b)  # a 0-d array's difference is a scalar, not an array
    diff = np.abs(a.astype(np.float64) - b.astype(np.float64))
    both_nan = np.isnan(a.astype(np.float64)) & np.isnan(b.astype(np.float64))
    diff[both_nan] = 0.0
    return float(np.nanmax(np.where(np.isnan(diff), np.inf, diff)))


def _compare(a: Any, b: Any, path: str, out: TopicDiff) -> bool:
    """Walk two values; record what differs in `out`; True when identical."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        a, b = np.asarray(a), np.asarray(b)
        same = _same_array(a, b)
        if same:
            return True
        if a.shape != b.shape:
            out.changed.append(f"{path} shape {a.shape} -> {b.shape}")
        elif _is_quaternion_field(path, a) and a.size:
            out.max_deg[path] = max(out.max_deg.get(path, 0.0), float(np.max(rotation_angles_deg(a, b))))
        else:
            out.max_abs[path] = max(out.max_abs.get(path, 0.0), _max_abs(a, b))
        return False
    if dataclasses.is_dataclass(a) and type(a) is type(b):
        results = [_compare(getattr(a, f.name), getattr(b, f.name), f"{path}.{f.name}".lstrip("."), out) for f in dataclasses.fields(a)]
        return all(results)
    if isinstance(a, dict) and isinstance(b, dict):
        keys = set(a) | set(b)
        return all(_compare(a.get(k), b.get(k), f"{path}[{k}]", out) for k in sorted(keys))
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)) and len(a) == len(b):
        return all(_compare(x, y, f"{path}[{i}]", out) for i, (x, y) in enumerate(zip(a, b)))
    if a != b:
        out.changed.append(path or "value")
        return False
    return True


def _notes(old: list[Any], new: list[Any], out: TopicDiff) -> None:
    if old and new and isinstance(old[-1], t.Pose):
        out.pose_mm, out.pose_deg = pose_difference(old[-1], new[-1])
    if old and new and isinstance(old[-1], t.PoseSet) and "energy" in old[-1].values and "energy" in new[-1].values:
        a, b = (np.argsort(v[-1].values["energy"], kind="stable") for v in (old, new))
        if a[0] != b[0]:
            out.notes.append(f"best candidate changed from #{a[0]} to #{b[0]}")
        elif not np.array_equal(a, b):
            out.notes.append(f"best candidate unchanged (#{a[0]}), the ranking of the others changed")
    if old and isinstance(old[0], t.Event) or new and isinstance(new[0], t.Event):
        before, after = Counter(e.kind for e in old), Counter(e.kind for e in new)
        if before != after:
            gone, added = before - after, after - before
            out.notes.append(f"events: +{dict(added)} -{dict(gone)}")


def diff_topic(topic: str, old: list[Any], new: list[Any]) -> TopicDiff:
    out = TopicDiff(topic, False, (len(old), len(new)))
    same = [_compare(a, b, "", out) for a, b in zip(old, new)]
    out.identical = len(old) == len(new) and all(same)
    _notes(old, new, out)
    return out


def expand_topics(patterns: tuple[str, ...], logs: tuple[EpisodeReader, ...]) -> list[str]:
    names = sorted({n for log in logs for n in log.topic_names()})
    found = []
    for pattern in patterns:
        spec = tp.Topic(pattern, object, "")
        found += [n for n in names if spec.matches(n)] if "{name}" in pattern else [pattern]
    return found


def diff_topics(
    old: EpisodeReader,
    new: EpisodeReader,
    patterns: tuple[str, ...],
    keep: Callable[[str, Any], bool] = lambda topic, value: True,
) -> list[TopicDiff]:
    """Compare the values of every topic matching `patterns` (those `keep` selects)."""
    out = []
    for topic in expand_topics(patterns, (old, new)):
        a = [v for v in old.values(topic) if keep(topic, v)] if topic in old.topic_names() else []
        b = [v for v in new.values(topic) if keep(topic, v)] if topic in new.topic_names() else []
        out.append(diff_topic(topic, a, b))
    return out


RawTopics = dict[str, list[tuple[int, bytes]]]  # topic -> (log time, encoded bytes) of each message, in file order


def raw_topics(log: EpisodeReader, names: Iterable[str]) -> RawTopics:
    """The encoded messages of the topics `names` of `log`, read in one pass over the file."""
    out: RawTopics = {name: [] for name in names}
    present = set(out) & set(log.topic_names())
    if present:
        for channel, m in log.raw_messages(present):
            out[channel.topic].append((m.log_time, bytes(m.data)))
    return out


def topics_identical(
    old: EpisodeReader,
    new: EpisodeReader,
    patterns: tuple[str, ...],
    keep: Callable[[str, Any], bool] = lambda topic, value: True,
    raw: tuple[RawTopics, RawTopics] | None = None,
) -> bool:
    """Whether every topic matching `patterns` holds the same values in both logs (those `keep`
    selects), as `diff_topics` would say, but first on the encoded bytes: messages identical in
    time and bytes are identical values, and the values are decoded only where the bytes differ
    (where `keep` may leave the difference out). `raw`: both logs' `raw_topics`, read once for
    several checks (each must hold every topic the patterns expand to)."""
    names = expand_topics(patterns, (old, new))
    a, b = raw if raw is not None else (raw_topics(old, names), raw_topics(new, names))
    return all(a[topic] == b[topic] or diff_topics(old, new, (topic,), keep)[0].identical for topic in names)
