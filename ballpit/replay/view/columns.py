"""Timelines and the column helpers every entity logger of the view shares."""

from __future__ import annotations

import re
from collections.abc import Iterable

import numpy as np
import rerun as rr

from ballpit.errors import LogFormatError
from ballpit.log.codec import to_ns
from ballpit.log.reader import EpisodeReader

SIM_TIME = "sim_time"


STEP = "step"


PALETTE = np.array([
    [31, 119, 180], [255, 127, 14], [44, 160, 44], [214, 39, 40], [148, 103, 189], [140, 86, 75],
    [227, 119, 194], [127, 127, 127], [188, 189, 34], [23, 190, 207],
], dtype=np.uint8)


def nanoseconds(seconds: float) -> np.timedelta64:
    """Sim time as the log keeps it, in whole nanoseconds (`ballpit.log.codec.to_ns`): a float of
    seconds handed to Rerun would be truncated, a nanosecond early half the time."""
    return np.timedelta64(to_ns(seconds), "ns")


def sim_time(seconds: Iterable[float]) -> rr.TimeColumn:
    # `to_ns` for every element at once: the same product and the same round-half-to-even
    ns = np.round(np.fromiter(seconds, dtype=np.float64) * 1e9).astype(np.int64)
    return rr.TimeColumn(SIM_TIME, duration=ns.astype("timedelta64[ns]"))


def at(rec: rr.RecordingStream, seconds: float) -> None:
    rec.set_time(SIM_TIME, duration=nanoseconds(seconds))


def scalars(rec: rr.RecordingStream, entity: str, index: rr.TimeColumn, values: np.ndarray) -> None:
    rec.send_columns(entity, indexes=[index], columns=rr.Scalars.columns(scalars=values))


def safe_name(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]", "_", text) or "episode"


def episode_id_of(log: EpisodeReader) -> str:
    try:
        return log.card.episode_id
    except LogFormatError:
        return log.path.stem


def energy_colors(energy: np.ndarray) -> np.ndarray:
    """(N, 3) uint8 from green (lowest energy: best) through yellow to red (highest)."""
    energy = np.asarray(energy, dtype=np.float64)
    finite = np.isfinite(energy)
    lo, hi = (energy[finite].min(), energy[finite].max()) if finite.any() else (0.0, 1.0)
    x = np.clip((np.where(finite, energy, hi) - lo) / (hi - lo if hi > lo else 1.0), 0.0, 1.0)
    ramp = np.stack([np.minimum(1.0, 2 * x), np.minimum(1.0, 2 * (1 - x)), np.zeros_like(x)], axis=1)
    return (230 * ramp).astype(np.uint8)
