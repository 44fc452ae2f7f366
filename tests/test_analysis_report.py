"""The run report: Table II with Wilson intervals, failure modes, stage timing, plots, replays."""

from __future__ import annotations

import math
import shutil
import urllib.parse
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from PIL import Image
from scipy.stats import binomtest

from ballpit.analysis import failures as f
from ballpit.analysis.report import (
    failure_modes_by_class,
    grasp_accuracy,
    pour_misses_by_class,
    render_report,
    stage_timing,
    success_by_class,
    write_report,
)
from ballpit.analysis.stats import wilson_interval
from ballpit.analysis.table import episode_table
from ballpit.errors import UserError
from ballpit.log import events as ev

from test_analysis_failures import MISSED, Planned, case, write_episode

IK_AT_GRASP = {"planned": (Planned(ev.IK_NOT_CONVERGED, "grasp", "error", "IK did not reach the grasp keyframe"),), **MISSED}
# (class, failure or None) in recording order: mug 7 of 10, basket 1 of 4
PLAN = [("mug", None)] * 7 + [
    ("mug", MISSED),
    ("mug", {"balls": ("stays",)}),  # poured, but the ball stayed in the container
    ("mug", {"killed": True}),
    ("basket", None),
    ("basket", IK_AT_GRASP),
    ("basket", MISSED),
    ("basket", MISSED),
]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("runs") / "eval"
    (run / "episodes").mkdir(parents=True)
    paths = []
    for i, (cls, failure) in enumerate(PLAN):
        ep = case(episode_id=f"eval-{cls}-{i:04d}", object_class=cls, **(failure or {}))
        paths.append(write_episode(run / "episodes" / f"{ep.episode_id}.mcap", ep).relative_to(run).as_posix())
    pd.DataFrame({"path": paths}).to_parquet(run / "index.parquet")  # the run's order: mug first
    return run


def known_times(table: pd.DataFrame) -> pd.DataFrame:
    """The run's table with stage times the timing figures can be checked against (the logs
    hold the measured ones): perception 1..14 s, grasping 2 s, kinematics 3 s."""
    return table.assign(time_perception_s=np.arange(1.0, len(table) + 1), time_grasping_s=2.0, time_kinematics_s=3.0)


@pytest.fixture(scope="module")
def report(run_dir, tmp_path_factory) -> Path:
    return render_report(known_times(episode_table(run_dir)), run_dir, tmp_path_factory.mktemp("report"))


def test_write_report_renders_the_runs_table(run_dir, tmp_path):
    written = write_report(run_dir, tmp_path / "a")
    rendered = render_report(episode_table(run_dir), run_dir, tmp_path / "b")
    assert written.read_text() == rendered.read_text()


def test_wilson_interval_matches_known_values():
    assert wilson_interval(7, 10) == pytest.approx((0.3968, 0.8922), abs=1e-4)  # Wilson (1927) at 95 %
    assert wilson_interval(0, 10) == (0.0, pytest.approx(0.2775, abs=1e-4))
    assert wilson_interval(10, 10) == (pytest.approx(0.7225, abs=1e-4), 1.0)
    for k, n in ((1, 3), (48, 100), (94, 100), (225, 300)):
        ci = binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
        assert wilson_interval(k, n) == pytest.approx((ci.low, ci.high), abs=1e-12)
    assert wilson_interval(7, 10, confidence=0.99)[0] < 0.3968
    assert all(math.isnan(x) for x in wilson_interval(0, 0))
    with pytest.raises(ValueError):
        wilson_interval(11, 10)


def test_table_ii_numbers(run_dir):
    rates = success_by_class(episode_table(run_dir)).set_index("object_class")
    assert list(rates.index) == ["mug", "basket", "average"]
    assert rates.loc["mug", ["episodes", "successes"]].tolist() == [10, 7] and rates.loc["mug", "success_rate"] == 0.7
    assert (rates.loc["mug", "ci_low"], rates.loc["mug", "ci_high"]) == pytest.approx((0.3968, 0.8922), abs=1e-4)
    assert rates.loc["basket", ["episodes", "successes"]].tolist() == [4, 1]
    assert rates.loc["average", ["episodes", "successes"]].tolist() == [14, 8]


def test_failure_modes_and_timing(run_dir):
    table = known_times(episode_table(run_dir))
    modes = failure_modes_by_class(table)
    assert list(modes.columns) == [f.TIMEOUT_OR_CRASH, f.GRASP_MISSED_HANDLE, f.IK_NOT_CONVERGED, f.POUR_MISSED_PIT, "failures"]
    assert modes.loc["mug"].tolist() == [1, 1, 0, 1, 3]
    assert modes.loc["basket"].tolist() == [0, 2, 1, 0, 3]
    timing = stage_timing(table).set_index("stage")
    assert timing.loc["perception"].tolist() == [14, 7.5, pytest.approx(12.7)]  # times 1..14 s
    assert timing.loc["kinematics"].tolist() == [14, 3.0, 3.0]


def test_grasp_accuracy_by_class_and_outcome(run_dir):
    accuracy = grasp_accuracy(episode_table(run_dir)).set_index(["object_class", "outcome"])
    assert accuracy.loc[("mug", "success"), ["episodes", "measured"]].tolist() == [7, 7]
    # the constructed grasps lie 5 mm from the handle; the killed episode has a pose too
    assert accuracy.loc[("mug", "success"), "distance_mm_median"] == pytest.approx(5.0, abs=1e-6)
    assert accuracy.loc[("mug", "success"), "poured_fraction"] == 1.0
    assert accuracy.loc[("basket", "failure"), "episodes"] == 3 and accuracy.loc[("basket", "failure"), "poured_fraction"] == 0.0


def test_report_markdown(report, run_dir):
    text = report.read_text()
    assert report.name == "report.md"
    assert "| `mug` | 10 | 7 | 70.0 | [39.7, 89.2] |" in text
    lo, hi = wilson_interval(8, 14)
    assert f"| average | 14 | 8 | 57.1 | [{100 * lo:.1f}, {100 * hi:.1f}] |" in text
    assert "| `basket` | 0 | 2 | 1 | 0 | 3 |" in text
    assert "| perception | 14 | 7.50 | 12.70 |" in text
    assert "| `mug` | success | 7 | 5.0 / 5.0 | 0.0 / 0.0 | 1.00 |" in text


def test_each_failure_links_its_replay(report, run_dir):
    lines = [line for line in report.read_text().splitlines() if line.startswith("- [")]
    failed = [p for p in sorted((run_dir / "episodes").glob("*.mcap")) if p.stem in {f"eval-{c}-{i:04d}" for i, (c, x) in enumerate(PLAN) if x}]
    assert len(lines) == len(failed) == 6
    for path in failed:
        line = next(line for line in lines if line.startswith(f"- [{path.stem}]("))
        assert line.endswith(f"Replay: `ballpit replay view {run_dir} --episodes {path.stem} --save {path.stem}.rrd`")
        link = line.split("](", 1)[1].split(")", 1)[0]
        assert (report.parent / urllib.parse.unquote(link)).resolve() == path.resolve()
    assert "**ik_not_converged** at " in next(line for line in lines if "basket-0011" in line)
    text = report.read_text()
    assert f"`ballpit replay view {run_dir} --failed --serve-web`" in text
    assert f"`ballpit replay view {run_dir} --mode {f.IK_NOT_CONVERGED} --serve-web`" in text


@pytest.mark.parametrize("name, size", [("success_by_class.png", (600, 400)), ("failure_modes_by_class.png", (700, 400))])
def test_plots_are_valid_png_images(report, name, size):
    path = report.parent / name
    assert f"]({name})" in report.read_text()
    with Image.open(path) as image:
        assert (image.format, image.size) == ("PNG", size)
        image.verify()


def test_an_empty_run_is_a_user_error(tmp_path):
    with pytest.raises(UserError, match="no episode logs"):
        write_report(tmp_path, tmp_path / "report")


def test_a_failures_link_holds_no_space_when_the_run_folder_has_one(run_dir, tmp_path):
    """A Markdown link's target ended at the space of "my run": the link pointed nowhere."""
    run = tmp_path / "my run"
    shutil.copytree(run_dir, run)
    report = render_report(known_times(episode_table(run)), run, tmp_path / "the report")
    links = [line.split("](", 1)[1].split(")", 1)[0] for line in report.read_text().splitlines() if line.startswith("- [")]
    assert len(links) == 6 and all(" " not in link and "%20" in link for link in links)
    assert all((report.parent / urllib.parse.unquote(link)).is_file() for link in links)


def test_missed_pours_by_where_their_balls_went(run_dir, report, tmp_path):
    """The report breaks the missed pours down by `pour_miss`, per class, in its order, and says
    nothing of them when none missed."""
    assert pour_misses_by_class(episode_table(run_dir)).to_dict() == {"stayed_in": {"mug": 1}}
    assert "### Missed pours: where the balls went" in report.read_text()
    assert "| Object class | `stayed_in` |\n|---|---|\n| `mug` | 1 |" in report.read_text()
    run = tmp_path / "run"
    (run / "episodes").mkdir(parents=True)
    for i, (cls, balls) in enumerate([("bowl", ("pit", "bounced")), ("mug", ("outside",)), ("bowl", ("outside",)), ("mug", ("pit",))]):
        write_episode(run / "episodes" / f"eval-{cls}-{i:04d}.mcap", case(episode_id=f"eval-{cls}-{i:04d}", object_class=cls, balls=balls))
    misses = pour_misses_by_class(episode_table(run))
    assert list(misses.columns) == ["beside_pit", "bounced_out"] and misses.to_dict() == {
        "beside_pit": {"bowl": 1, "mug": 1}, "bounced_out": {"bowl": 1, "mug": 0}}
    only_successes = episode_table(run).query("success")
    assert pour_misses_by_class(only_successes).empty
    assert "Missed pours" not in render_report(only_successes, run, tmp_path / "report").read_text()
