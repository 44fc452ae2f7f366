"""The Rerun blueprint of `ballpit replay view`: one function per layout, from entity paths only.

`EpisodeEntities` names every entity path of an episode; the loggers write there and the layout
shows it, so the two cannot drift apart. Every episode's entities live under its own prefix
(see `ballpit.replay.view`), so one layout
function, given a prefix, lays out one episode; two episodes go side by side (an episode and its
re-run or re-simulation), more go into one tab each (the failures of a run). The layout depends
only on the prefixes and camera names, so it can be sent before any data is logged.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import rerun as rr
import rerun.blueprint as rrb

Layout = Literal["auto", "single", "side_by_side", "tabs"]

# The children of a camera entity that are images: the 3-D view shows the camera's frustum only.
CAMERA_IMAGES = ("rgb", "depth", "mask", "gt_mask", "detections")
# Plots under `<prefix>/plots/`: joints and grasp energies have a view each, the rest share one.
PLOT_GROUPS = ("joints", "kinematics", "events", "contacts", "perception", "grasp_energy")
SHARED_PLOTS = ("kinematics", "events", "contacts", "perception")


@dataclass(frozen=True)
class EpisodeEntities:
    """Where one episode was logged: `prefix` ("/<label>") and the cameras found in its log;
    `verdict` titles its views ("success", or the failure mode and when it showed) and `marker`
    is the sim time of its failure (None for a success)."""

    label: str
    prefix: str
    cameras: tuple[str, ...]
    verdict: str = ""
    marker: float | None = None

    @property
    def title(self) -> str:
        return f"{self.label}: {self.verdict}" if self.verdict else self.label

    @property
    def world(self) -> str:
        return f"{self.prefix}/world"

    @property
    def robot(self) -> str:
        return f"{self.world}/robot"

    @property
    def objects(self) -> str:
        return f"{self.world}/objects"

    @property
    def contacts(self) -> str:
        return f"{self.world}/contacts"

    @property
    def ball_pit(self) -> str:
        return f"{self.world}/ball_pit"

    @property
    def perception(self) -> str:
        return f"{self.world}/perception"

    @property
    def grasp(self) -> str:
        return f"{self.world}/grasp"

    def camera(self, name: str) -> str:
        return f"{self.world}/cameras/{name}"

    @property
    def plots(self) -> str:
        return f"{self.prefix}/plots"

    def plot(self, group: str) -> str:
        """A group of plots: one of `PLOT_GROUPS`."""
        if group not in PLOT_GROUPS:
            raise ValueError(f"unknown plot group {group!r}")
        return f"{self.plots}/{group}"

    @property
    def events(self) -> str:
        """The events in the 3-D scene, each shown while it holds (`scene.log_events`)."""
        return f"{self.world}/events"

    @property
    def verdict_entities(self) -> str:
        """The evidence of the verdict (`verdict.log_verdict`)."""
        return f"{self.world}/verdict"

    @property
    def failure(self) -> str:
        """The failure's marked points on the timeline."""
        return f"{self.prefix}/failure"

    @property
    def log(self) -> str:
        return f"{self.prefix}/log"

    @property
    def outcome(self) -> str:
        return f"{self.prefix}/outcome"


# The 3-D view's eye (world frame, m): in front of the table, close enough that the container,
# the grasp evidence and their labels read at 1920x1200, with the arm and the ball pit in view.
EYE_POSITION = (1.25, -0.55, 0.75)
EYE_TARGET = (0.3, 0.15, 0.1)


def scene_view(ep: EpisodeEntities, title: str) -> rrb.Spatial3DView:
    hidden = [f"- {ep.camera(c)}/{child}" for c in ep.cameras for child in CAMERA_IMAGES]
    eye = rrb.EyeControls3D(position=EYE_POSITION, look_target=EYE_TARGET, eye_up=(0.0, 0.0, 1.0))
    return rrb.Spatial3DView(origin=ep.world, contents=[f"+ {ep.world}/**", *hidden], name=title, eye_controls=eye)


def camera_views(ep: EpisodeEntities, title: str) -> list[rrb.Spatial2DView]:
    """Per camera, left to right: RGB with the predicted mask and the detections over it, RGB with
    the ground-truth mask, depth."""
    views = []
    for c in ep.cameras:
        cam = ep.camera(c)
        views += [
            rrb.Spatial2DView(origin=cam, contents=[f"+ {cam}/rgb", f"+ {cam}/mask", f"+ {cam}/detections"], name=f"{title}{c}: predicted"),
            rrb.Spatial2DView(origin=cam, contents=[f"+ {cam}/rgb", f"+ {cam}/gt_mask"], name=f"{title}{c}: ground truth"),
            rrb.Spatial2DView(origin=cam, contents=[f"+ {cam}/depth"], name=f"{title}{c}: depth"),
        ]
    return views


def plot_views(ep: EpisodeEntities, title: str) -> list[rrb.TimeSeriesView]:
    return [
        rrb.TimeSeriesView(origin=ep.plot("joints"), name=f"{title}joints: commanded vs measured"),
        rrb.TimeSeriesView(
            origin=ep.plots,
            contents=[f"+ {ep.plot(group)}/**" for group in SHARED_PLOTS],
            name=f"{title}IK residual, manipulability, contacts, events",
        ),
        # Energies are indexed by optimiser iteration only: they show on the `step` timeline.
        rrb.TimeSeriesView(origin=ep.plot("grasp_energy"), name=f"{title}grasp energy per candidate (timeline: step)"),
    ]


def text_views(ep: EpisodeEntities, title: str) -> list[rrb.View]:
    """The outcome and verdict, what went wrong (the marked points, warnings, errors and the
    planner around the failure), and the whole text log."""
    return [
        rrb.TextDocumentView(origin=ep.outcome, name=f"{title}outcome and verdict"),
        rrb.TextLogView(origin=ep.prefix, contents=[f"+ {ep.failure}", f"+ {ep.log}/verdict"], name=f"{title}what went wrong"),
        rrb.TextLogView(origin=ep.log, contents=[f"+ {ep.log}/**", f"- {ep.log}/verdict"], name=f"{title}planner, events, stages"),
    ]


def episode_container(ep: EpisodeEntities, *, compact: bool = False, titled: bool = False) -> rrb.Container:
    """One episode's views. `compact` stacks them in one column (for a side-by-side comparison)."""
    title = f"{ep.title}: " if titled else ""
    scene = scene_view(ep, f"{title}scene")
    cameras = rrb.Grid(*camera_views(ep, title), grid_columns=3, name=f"{title}cameras")
    plots = rrb.Tabs(*plot_views(ep, title))
    text = rrb.Tabs(*text_views(ep, title))
    if compact:
        return rrb.Vertical(rrb.Tabs(scene, cameras), plots, text, row_shares=[3, 2, 1.5], name=ep.title)
    return rrb.Horizontal(
        rrb.Vertical(scene, plots, row_shares=[3, 2]),
        rrb.Vertical(cameras, text, row_shares=[3, 2]),
        column_shares=[3, 2],
        name=ep.title,
    )


# Seconds of sim time either side of a failure that the time panel selects.
FAILURE_WINDOW_S = 1.0


def time_panel(episodes: Sequence[EpisodeEntities]) -> rrb.TimePanel:
    """The time panel on `sim_time`; one failed episode alone gets its failure selected on it."""
    marker = episodes[0].marker if len(episodes) == 1 else None
    if marker is None:
        return rrb.TimePanel(timeline="sim_time")
    window = rrb.components.AbsoluteTimeRange(
        rr.encodings.TimeInt(seconds=max(0.0, marker - FAILURE_WINDOW_S)), rr.encodings.TimeInt(seconds=marker + FAILURE_WINDOW_S))
    return rrb.TimePanel(timeline="sim_time", time_selection=window)


def view_blueprint(episodes: Sequence[EpisodeEntities], layout: Layout = "auto") -> rrb.Blueprint:
    """`auto`: one episode alone, two side by side, more in one tab each."""
    if not episodes:
        raise ValueError("a view needs at least one episode")
    if layout == "auto":
        layout = {1: "single", 2: "side_by_side"}.get(len(episodes), "tabs")
    if layout == "single" and len(episodes) > 1:
        raise ValueError(f"layout 'single' shows one episode, got {len(episodes)}")
    if layout == "single":
        root = episode_container(episodes[0])
    elif layout == "side_by_side":
        root = rrb.Horizontal(*(episode_container(ep, compact=True, titled=True) for ep in episodes))
    else:
        root = rrb.Tabs(*(episode_container(ep) for ep in episodes))
    return rrb.Blueprint(root, time_panel(episodes), collapse_panels=False)
