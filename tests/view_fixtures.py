"""A real recorded episode for the Rerun view's tests and its benchmark, and what its log holds.

`record_view_episode` records one episode with the real recorder (world, cameras, the three stages
through the stage table, execution, monitor, writer) and returns the counts the view's rows must
match, read back from the log (`ViewEpisode`): a view that drops, duplicates or misplaces samples
fails against them, and since nothing is written by hand the log cannot drift from the
recorder's. The tests record a short episode with a small random L-NDF (`conftest.tiny_resources`);
the benchmark a full 40 s one with the shipped weights.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ballpit.config import Config
from ballpit.log import topics
from ballpit.log.reader import EpisodeReader
from ballpit.record.run import eval_specs
from ballpit.record.runner import run_episode
from ballpit.stages.resources import Resources

CAMERAS = ("left", "front", "right")
# A short real episode: the grasp stage descends little, the arm gets as far as the lift.
SHORT = ("episode.duration_s=7", "grasping.iterations=15", "grasping.num_query_points=100", "grasping.init_samples=50")


@dataclass(frozen=True)
class ViewEpisode:
    """What the log holds: the counts the view's rows must match."""

    path: Path
    episode_id: str
    joint_samples: int
    object_messages: int  # the recorder's looks: /sim/objects is logged at each
    contact_sets: int  # the looks at which something touched
    balls: int
    candidates: int
    finite_energies: tuple[int, ...]  # per candidate, the iterations it was descended
    transitions: int
    events: int
    stages: int


def read_view_episode(path: Path) -> ViewEpisode:
    log = EpisodeReader(path)
    energies = log.last(topics.GRASP_ENERGIES)
    candidates = log.last(topics.GRASP_CANDIDATES)
    objects = log.values(topics.OBJECTS)
    return ViewEpisode(
        path=path,
        episode_id=log.card.episode_id,
        joint_samples=sum(len(b.times) for b in log.values(topics.JOINT_STATE)),
        object_messages=len(objects),
        contact_sets=len(log.values(topics.CONTACTS)),
        balls=sum(child.startswith("ball/") for child in objects[0].children) if objects else 0,
        candidates=len(candidates.positions) if candidates is not None else 0,
        finite_energies=tuple(int(c) for c in np.isfinite(energies.data).sum(axis=0)) if energies is not None else (),
        transitions=len(log.values(topics.PLANNER_STATE)),
        events=len(log.values(topics.EVENTS)),
        stages=sum(name.startswith(topics.stage("")) for name in log.topic_names()),
    )


def record_view_episode(path: Path, resources: Resources, overrides=SHORT, *, object_class: str = "mug",
                        seed: int = 21) -> ViewEpisode:
    """Record one evaluation episode of `object_class` at `path` and read back what it holds."""
    spec = eval_specs(object_class, 1, seed=seed)[0]
    run_episode(spec, Config().override(list(overrides)), resources, path)
    return read_view_episode(path)
