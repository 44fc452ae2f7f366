"""What-if evaluations and paired comparisons, on real small runs.

A run of three real episodes (one per class, the oracle grasp and perception so that they take
seconds) is evaluated again: with nothing changed it must come back bit for bit, reusing the
stages it says it reuses (the stage functions and the cameras are made to fail if called);
tipping the pour 30 degrees must break what poured, and tipping it back must fix it, which the
comparison counts; the McNemar p-value is scipy's; a simulation that does not reproduce its log
is flagged as diverged.
"""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import binomtest

from ballpit.analysis.compare import compare_runs, compare_tables, render_comparison
from ballpit.analysis.select import Selection
from ballpit.analysis.stats import mcnemar_exact, paired_difference_interval
from ballpit.analysis.table import episode_table, run_progress
from ballpit.config import RECORDED_BEFORE, Config, as_recorded
from ballpit.errors import UserError
from ballpit.log import topics
from ballpit.log.reader import EpisodeReader
from ballpit.record.run import eval_specs, plan_run, record_run
from ballpit.replay.diff import diff_topics
from ballpit.replay.rerun import episode_config, rerun_stage
from ballpit.replay.whatif import first_rerun, summary_lines, touched, whatif_run
from ballpit.stages import table as stage_table
from ballpit.stages.table import PIPELINE, stage_for

from conftest import tiny_resources

ORACLES = ["episode.grasp=ground_truth", "perception.backend=oracle", "episode.duration_s=20"]
# The source run's: every container tilted by `pour_angle_deg` (a basket too: it hangs), so that
# the what-ifs below that change it move all three.
SOURCE = [*ORACLES, "kinematics.hanging_pour_angle_deg=null"]
BALLPIT = str(Path(sys.executable).with_name("ballpit"))


@pytest.fixture(scope="module")
def resources():
    return tiny_resources(0, ORACLES)


@pytest.fixture(scope="module")
def source(tmp_path_factory, resources) -> Path:
    run = tmp_path_factory.mktemp("whatif") / "source"
    specs = [s for cls in ("mug", "basket", "bowl") for s in eval_specs(cls, 1, seed=3)]
    index = record_run(run, Config().override(SOURCE), specs, progress=False, resources=resources)
    assert index["success"].all(), "the source run's episodes all pour (the oracle grasp)"
    return run


@pytest.fixture(scope="module")
def tipped(source, resources, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("whatif") / "tipped"
    whatif_run(source, ["kinematics.pour_angle_deg=30"], out, resources=resources, progress=False)
    return out


def _refuse(*_, **__):
    raise AssertionError("called, though its result should have been reused")


def test_what_a_change_touches():
    assert touched(["kinematics.pour_angle_deg=30", "episode.duration_s=10"]) == {"kinematics", "execution"}
    assert first_rerun(["grasping.iterations=5"], {}, None) == PIPELINE.index("grasping")
    assert first_rerun(["episode.grasp=lndf"], {}, None) == PIPELINE.index("grasping")
    assert first_rerun(["world.num_balls=3", "kinematics.lift_height=0.3"], {}, None) == 0  # a new scene: everything
    assert first_rerun([], {"grasping": Path("x")}, None) == PIPELINE.index("kinematics")
    assert first_rerun(["episode.duration_s=10"], {}, None) == len(PIPELINE)
    with pytest.raises(UserError, match="--from nosuch"):
        first_rerun([], {}, "nosuch")


def test_the_summary_tells_a_changed_record_from_a_changed_motion():
    index = pd.DataFrame({
        "episode_id": ["a", "b", "c", "d"],
        "outputs_changed": ["", "kinematics", "kinematics", "kinematics"],
        "same_trajectory": [True, True, True, False],
        "outcome_changed": [False, False, False, True],
        "diverged": [False, False, False, False],
        "success": [True, True, True, False],
    })
    assert summary_lines(index) == [
        "1 of 4 episodes reproduced their source exactly (stage outputs, trajectory, outcome)",
        ("3 of 4 executed their source's joint trajectory bit for bit (2 of them with stage outputs that differ, "
         "e.g. by the changed setting they record)"),
        "1 changed their outcome; success 3/4",
    ]
    same = index.assign(outputs_changed="", same_trajectory=True, outcome_changed=False, success=True)
    assert summary_lines(same) == ["4 of 4 episodes reproduced their source exactly (stage outputs, trajectory, outcome)",
                                   "0 changed their outcome; success 4/4"]


@pytest.mark.slow
def test_nothing_changed_reproduces_every_episode_bit_for_bit_reusing_the_stages(source, resources, tmp_path, monkeypatch):
    # the reused stages and the cameras must not run: if they do, the episode fails here
    for name in ("perception", "grasping"):
        monkeypatch.setitem(stage_table.STAGES, name, dataclasses.replace(stage_table.STAGES[name], function=_refuse))
    monkeypatch.setattr(stage_table, "GROUND_TRUTH_GRASPING", dataclasses.replace(stage_table.GROUND_TRUTH_GRASPING, function=_refuse))
    monkeypatch.setattr("ballpit.record.runner.capture", _refuse)
    index = whatif_run(source, [], tmp_path / "same", resources=resources, progress=False)
    assert len(index) == 3 and index["success"].all()
    assert list(index["reused"]) == ["perception,grasping"] * 3 and list(index["rerun"]) == ["kinematics"] * 3
    assert (index["outputs_changed"] == "").all() and not index["outcome_changed"].any()
    assert index["same_trajectory"].all() and not index["diverged"].any()
    assert summary_lines(index)[0] == "3 of 3 episodes reproduced their source exactly (stage outputs, trajectory, outcome)"
    for row in index.itertuples():  # every topic but the stage records' wall times, bit for bit
        old, new = EpisodeReader(row.source_path), EpisodeReader(tmp_path / "same" / row.path)
        for name in PIPELINE:
            stage = stage_for(name, Config().override(ORACLES))
            assert all(d.identical for d in diff_topics(old, new, stage.outputs, stage.compares)), name
        for topic in (topics.PERCEPTION_QUALITY, topics.OBJECTS, topics.CONTACTS, topics.EVENTS, topics.PLANNER_STATE,
                      topics.JOINT_COMMAND, "/camera/left/rgb", "/tf"):
            assert diff_topics(old, new, (topic,))[0].identical, topic
        assert new.metadata["provenance"]["source"] == row.source_path


@pytest.mark.slow
def test_running_every_stage_again_reproduces_too(source, resources, tmp_path):
    index = whatif_run(source, [], tmp_path / "again", Selection("episodes", ("eval-basket-s3-0000",)), rerun_from="perception",
                       resources=resources, progress=False)
    (row,) = index.itertuples()
    assert (row.reused, row.rerun, row.outputs_changed, row.outcome_changed, row.same_trajectory, row.diverged) == (
        "", "perception,grasping,kinematics", "", False, True, False)


@pytest.mark.slow
def test_a_change_known_to_break_shows_up_as_broken_and_its_reverse_as_fixed(source, tipped, resources, tmp_path):
    broken = compare_runs(source, tipped)
    overall = broken.by_class.set_index("object_class").loc["all"]
    assert (overall["broken"], overall["fixed"], overall["kept"]) == (3, 0, 0)
    assert overall["mcnemar_p"] == pytest.approx(binomtest(0, 3, 0.5).pvalue)
    assert overall["change"] == -1.0 and overall["change_low"] == -1.0 < overall["change_high"] < 0
    assert list(broken.flipped["flip"]) == ["broken"] * 3 and broken.pairs["scene_matches"].all()
    assert set(pd.read_parquet(tipped / "index.parquet")["outputs_changed"]) == {"kinematics"}
    fixed_run = tmp_path / "fixed"
    whatif_run(tipped, ["kinematics.pour_angle_deg=120"], fixed_run, Selection("failed"), resources=resources, progress=False)
    fixed = compare_runs(tipped, fixed_run)  # paired by the what-if's source episode
    assert fixed.by_class.set_index("object_class").loc["all", ["fixed", "broken"]].tolist() == [3, 0]
    assert fixed.modes.loc["pour_missed_pit"].tolist() == [3, 0]
    text = render_comparison(fixed, tmp_path / "report").read_text()
    assert "| all | 3 | 0 | 3 | 3 | 0 | 0 | 0 | 0.25 |" in text and "**fixed** `eval-mug-s3-0000`" in text


@pytest.mark.slow
def test_the_what_if_run_is_an_ordinary_resumable_run(source, tipped, resources, monkeypatch):
    record = json.loads((tipped / "run.json").read_text())
    assert record["whatif"] == {"source": str(source.resolve()), "overrides": ["kinematics.pour_angle_deg=30"], "takes": {}, "from": None}
    assert record["config"]["kinematics"]["pour_angle_deg"] == 30
    table = episode_table(tipped)  # every analysis command reads it
    assert list(table["source_episode"]) == list(table["episode_id"]) and set(table["reused_stages"]) == {"perception,grasping"}
    calls = []
    monkeypatch.setattr("ballpit.replay.whatif.run_episode", lambda *a, **k: calls.append(a))
    again = whatif_run(source, ["kinematics.pour_angle_deg=30"], tipped, resources=resources, progress=False)
    assert calls == [] and len(again) == 3  # finished: nothing re-simulated
    with pytest.raises(UserError, match="another config"):
        whatif_run(source, ["kinematics.pour_angle_deg=31"], tipped, resources=resources, progress=False)


@pytest.mark.slow
def test_a_stage_taken_from_another_run(source, tipped, resources, tmp_path):
    index = whatif_run(tipped, [], tmp_path / "taken", Selection("episodes", ("eval-mug-s3-0000",)), takes={"grasping": source},
                       resources=resources, progress=False)
    (row,) = index.itertuples()
    assert (row.reused, row.taken, row.rerun) == ("perception", "grasping", "kinematics")
    log = EpisodeReader(tmp_path / "taken" / row.path)
    assert log.last(topics.GRASP_POSE) == EpisodeReader(source / "episodes" / "eval-mug-s3-0000.mcap").last(topics.GRASP_POSE)
    assert json.loads(log.metadata["provenance"]["taken"])["grasping"].startswith(str(source.resolve()))


@pytest.mark.slow
def test_a_simulation_that_does_not_reproduce_its_log_is_flagged(source, resources, tmp_path, monkeypatch):
    import pybullet as p

    from ballpit.record.world import World

    step = World.command_and_step  # the execution loop's step

    def nudged(self, commands, k: int):  # a simulator that is not deterministic: the same inputs, another trajectory
        if self.time > 6.0 and not getattr(self, "_nudged", False):
            self._nudged = True
            p.applyExternalForce(self.container_body, -1, [0.0, 0.0, 2.0], [0.0, 0.0, 0.0], p.WORLD_FRAME, physicsClientId=self.client)
        step(self, commands, k)

    monkeypatch.setattr(World, "command_and_step", nudged)
    index = whatif_run(source, [], tmp_path / "nudged", Selection("episodes", ("eval-bowl-s3-0000",)), resources=resources,
                       progress=False)
    (row,) = index.itertuples()
    assert row.outputs_changed == "" and not row.same_trajectory and row.diverged
    assert summary_lines(index)[-1].startswith("DIVERGED: 1 episode(s)")


@pytest.mark.slow
def test_the_commands(source, tipped, tmp_path):
    out = tmp_path / "cli-fixed"
    proc = subprocess.run([BALLPIT, "replay", "whatif", str(tipped), "kinematics.pour_angle_deg=120", "--episodes", "eval-bowl-s3-0000",
                           "--out", str(out), "executor=serial"], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    assert "1 changed their outcome; success 1/1" in proc.stdout
    report = tmp_path / "cmp"
    proc = subprocess.run([BALLPIT, "analysis", "compare", str(source), str(tipped), "--out", str(report)],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    assert "all      pairs    3  fixed   0  broken   3" in proc.stdout
    assert (report / "report.md").exists() and (report / "comparison_by_class.png").exists()
    assert sorted(p.name.split("-", 2)[1] for p in (report / "flipped").glob("*.rrd")) == ["broken"] * 3
    pairs = pd.read_parquet(report / "pairs.parquet")
    assert set(pairs["flip"]) == {"broken"}
    proc = subprocess.run([BALLPIT, "analysis", "compare", str(source), str(tipped), "--out", str(report)],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 2 and "holds a report.md already" in proc.stderr and "--force" in proc.stderr
    proc = subprocess.run([BALLPIT, "analysis", "compare", str(source), str(tipped), "--out", str(report), "--force"],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr


def test_a_what_if_of_a_run_still_recording_says_it_takes_the_finished_episodes(source, tmp_path):
    from ballpit.record.run import index_row, write_index

    partial = tmp_path / "partial"
    shutil.copytree(source, partial)
    logs = sorted((partial / "episodes").glob("*.mcap"))
    write_index(partial, [index_row(p) for p in logs[:2]])  # as a run with 2 of its 3 episodes finished leaves it
    out = tmp_path / "wi"
    proc = subprocess.run([BALLPIT, "replay", "whatif", str(partial), "--out", str(out), "executor=serial"],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    assert f"note: {partial} has 2 of its 3 episodes finished" in proc.stderr
    assert len(pd.read_parquet(out / "index.parquet")) == 2
    named = pd.read_parquet(partial / "index.parquet")["episode_id"].iloc[0]
    proc = subprocess.run([BALLPIT, "replay", "whatif", str(partial), "--episodes", named, "--out", str(tmp_path / "named"),
                           "executor=serial"], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0 and "note:" not in proc.stderr, proc.stderr  # a finished episode, named: nothing left out
    proc = subprocess.run([BALLPIT, "replay", "whatif", str(source), "--episodes", "eval-mug-s3-0000", "--out",
                           str(tmp_path / "whole"), "executor=serial"], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0 and "note:" not in proc.stderr, proc.stderr


def test_the_analysis_of_a_run_still_recording_says_which_part_it_covers(source, tmp_path):
    from ballpit.record.run import index_row, write_index

    partial = tmp_path / "partial"
    shutil.copytree(source, partial)
    logs = sorted((partial / "episodes").glob("*.mcap"))
    write_index(partial, [index_row(p) for p in logs[:2]])  # 2 of its 3 episodes finished
    note = f"note: {partial} holds 2 of the 3 episodes its run.json plans"
    commands = {
        "table": ["analysis", "table", str(partial)],
        "report": ["analysis", "report", str(partial), "--out", str(tmp_path / "report")],
        "compare": ["analysis", "compare", str(source), str(partial), "--out", str(tmp_path / "compare")],
    }
    for name, args in commands.items():
        proc = subprocess.run([BALLPIT, *args], capture_output=True, text=True, timeout=600)
        assert proc.returncode == 0, proc.stderr
        assert note in proc.stderr, (name, proc.stderr)
    assert "**Unfinished run.** " + note.removeprefix("note: ") in (tmp_path / "report" / "report.md").read_text()
    assert "**Unfinished run (B).** " + note.removeprefix("note: ") in (tmp_path / "compare" / "report.md").read_text()
    proc = subprocess.run([BALLPIT, "analysis", "report", str(source), "--out", str(tmp_path / "whole")],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0 and "note:" not in proc.stderr, proc.stderr
    assert "Unfinished run" not in (tmp_path / "whole" / "report.md").read_text()


@pytest.mark.slow
def test_two_independent_evaluations_with_the_same_seeds_pair_and_say_their_scenes_matched(source, resources, tmp_path):
    other = tmp_path / "other"  # another config, recorded afresh: the mug of the same seed only
    record_run(other, Config().override([*ORACLES, "kinematics.pour_angle_deg=100"]), eval_specs("mug", 1, seed=3), progress=False,
               resources=resources)
    c = compare_runs(source, other)
    assert list(c.pairs["episode"]) == ["eval-mug-s3-0000"] and c.pairs["scene_matches"].all()
    assert sorted(c.only_a["episode_id"]) == ["eval-basket-s3-0000", "eval-bowl-s3-0000"] and c.only_b.empty
    text = render_comparison(c, tmp_path / "report").read_text()
    assert "Every pair's scene matched" in text and "## Only in A (2)" in text


# -- pairing and statistics ----------------------------------------------------------------------


def _table(ids, classes, successes, source=None) -> pd.DataFrame:
    n = len(ids)
    return pd.DataFrame({"episode_id": ids, "object_class": classes, "success": successes, "failure_mode": ["" if s else "pour_missed_pit" for s in successes],
                         "evidence": [""] * n, "object_instance": ["x"] * n, "seed": [1] * n, "yaw": [0.0] * n, "num_balls": [1] * n,
                         "world_sha256": ["w"] * n,
                         "source_episode": source or [""] * n, "reused_stages": [""] * n, "time_grasping_s": [1.0] * n, "path": [""] * n})


def test_pairs_by_source_episode_and_lists_the_unpaired():
    a = _table(["e1", "e2", "e3"], ["mug", "mug", "bowl"], [True, False, False])
    b = _table(["n1", "n2", "n4"], ["mug", "mug", "bowl"], [False, True, True], source=["e1", "e2", "e4"])
    c = compare_tables(a, b, Path("A"), Path("B"))
    assert list(c.pairs["episode"]) == ["e1", "e2"] and list(c.pairs["flip"]) == ["broken", "fixed"]
    assert list(c.only_a["episode_id"]) == ["e3"] and list(c.only_b["episode_id"]) == ["n4"]
    assert list(c.flipped["flip"]) == ["broken", "fixed"]  # broken first
    assert c.pairs["scene_matches"].all()
    other = compare_tables(a, b.assign(world_sha256=["w", "v", "w"]), Path("A"), Path("B"))  # another world for e2
    assert list(other.pairs["scene_matches"]) == [True, False] and other.pairs["planned_matches"].all()
    moved = compare_tables(a, b.assign(yaw=[0.0, 1.0, 0.0], world_sha256=["v", "w", "w"]), Path("A"), Path("B"))
    assert list(moved.pairs["planned_matches"]) == [True, False] and not moved.pairs["scene_matches"].any()


def test_the_report_tells_other_scenes_from_other_world_settings(tmp_path):
    a = _table(["e1", "e2", "e3"], ["mug", "mug", "mug"], [True, True, True])
    b = _table(["n1", "n2", "n3"], ["mug", "mug", "mug"], [True, True, True], source=["e1", "e2", "e3"])
    same = render_comparison(compare_tables(a, b, Path("A"), Path("B")), tmp_path / "same").read_text()
    assert "Every pair's scene matched" in same and "different scenes" not in same and "world settings (`world.*`)" not in same
    b = b.assign(world_sha256=["v", "v", "w"], yaw=[0.0, 0.0, 2.0])
    text = render_comparison(compare_tables(a, b, Path("A"), Path("B")), tmp_path / "both").read_text()
    assert "**1 pair(s) had different scenes**: e3" in text
    assert "2 pair(s) had the same container, seed, yaw and balls in other world settings (`world.*`)" in text
    assert "e1, e2" in text and "Every pair's scene matched" not in text


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 60), st.integers(0, 60))
def test_mcnemar_is_the_exact_binomial_test_of_scipy(fixed, broken):
    expected = binomtest(min(fixed, broken), fixed + broken, 0.5).pvalue if fixed + broken else 1.0
    assert mcnemar_exact(fixed, broken) == pytest.approx(expected, rel=1e-9, abs=1e-15)


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 40), st.integers(0, 40), st.integers(0, 40), st.integers(0, 40))
def test_the_paired_interval_holds_the_change_and_stays_in_range(both, only_a, only_b, neither):
    n = both + only_a + only_b + neither
    difference, low, high = paired_difference_interval(both, only_a, only_b, neither)
    if n == 0:
        assert math.isnan(difference)
        return
    assert difference == pytest.approx((only_b - only_a) / n)
    assert -1.0 <= low <= difference + 1e-12 and difference - 1e-12 <= high <= 1.0


def test_the_paired_interval_covers_the_true_change_about_95_percent_of_the_time():
    rng = np.random.default_rng(0)
    cells = np.array([0.7, 0.05, 0.15, 0.1])  # both, only A, only B, neither: the true change is +10 %
    hits = 0
    draws = rng.multinomial(60, cells, size=2000)
    for both, only_a, only_b, neither in draws:
        _, low, high = paired_difference_interval(int(both), int(only_a), int(only_b), int(neither))
        hits += low <= 0.10 <= high
    assert 0.93 <= hits / len(draws) <= 0.985


def _recorded_without(key: tuple[str, ...], config: Config, run: Path, resources, monkeypatch, object_class: str = "mug") -> Path:
    """Record one mug episode of `config` into `run` with `key` left out of every recorded config
    (the episode log's and run.json's), as the code before the key wrote them; the log's path."""
    to_json = Config.to_json

    def without_key(self: Config) -> str:
        data = json.loads(to_json(self))
        node = data
        for part in key[:-1]:
            node = node[part]
        del node[key[-1]]
        return json.dumps(data)

    with monkeypatch.context() as patch:
        patch.setattr(Config, "to_json", without_key)
        record_run(run, config, eval_specs(object_class, 1, seed=3), progress=False, resources=resources)
    (log,) = (run / "episodes").glob("*.mcap")
    return log


def test_a_run_recorded_before_the_library_was_widened_replays_its_own_container(resources, tmp_path, monkeypatch):
    """Logs and run.json written before `world.object_sizes` existed (made here by recording with
    "compact" sizes and leaving the key out of every recorded config, as the code before wrote
    them) must replay the compact container they recorded, whatever the default is."""
    old = Config().override([*ORACLES, "world.object_sizes=compact"])
    log = _recorded_without(("world", "object_sizes"), old, tmp_path / "old", resources, monkeypatch)
    assert "object_sizes" not in EpisodeReader(log).config["world"]
    assert "object_sizes" not in json.loads((tmp_path / "old" / "run.json").read_text())["config"]["world"]

    assert as_recorded({"world": {}})["world"]["object_sizes"] == "compact"
    assert as_recorded({"world": {"object_sizes": "real"}})["world"]["object_sizes"] == "real"
    assert episode_config(EpisodeReader(log), []).world.object_sizes == "compact"
    index = whatif_run(tmp_path / "old", [], tmp_path / "again", resources=resources, progress=False)
    (row,) = index.itertuples()
    assert row.outputs_changed == "" and row.same_trajectory and not row.diverged
    # the replay takes the missing key's value from RECORDED_BEFORE: told "real", it builds another mug
    monkeypatch.setitem(RECORDED_BEFORE, ("world", "object_sizes"), "real")
    assert episode_config(EpisodeReader(log), []).world.object_sizes == "real"
    (row,) = whatif_run(tmp_path / "old", [], tmp_path / "real", resources=resources, progress=False).itertuples()
    assert not row.same_trajectory
    monkeypatch.undo()
    # resuming the old run with real sizes is another config; saying "compact" is the same one
    with pytest.raises(UserError, match="another config"):
        record_run(tmp_path / "old", Config().override([*ORACLES, "world.object_sizes=real"]), eval_specs("mug", 1, seed=3),
                   progress=False, resources=resources)
    record_run(tmp_path / "old", old, eval_specs("mug", 1, seed=3), progress=False, resources=resources)


@pytest.mark.parametrize("key, off, strict", [("max_points_beyond", None, 0), ("max_fraction_beyond", None, 0),
                                              ("approach_distance", 0.0, 0.5)])
def test_a_log_recorded_before_a_grasp_rule_replays_its_grasp_without_it(resources, tmp_path, monkeypatch, key, off, strict):
    """A log written before `grasping.feasibility.max_points_beyond` (or `max_fraction_beyond`,
    or `approach_distance`) existed (recorded here with that rule off and its key left out of
    every recorded config) re-runs its learned grasp as it ran, with no rule, whatever the
    default is; told otherwise by RECORDED_BEFORE (a value strict enough to move the grasp), it
    does not."""
    cli = "null" if off is None else off
    old = Config().override(["perception.backend=oracle", "episode.duration_s=20", f"grasping.feasibility.{key}={cli}"])
    log = _recorded_without(("grasping", "feasibility", key), old, tmp_path / "old", resources, monkeypatch)
    assert key not in EpisodeReader(log).config["grasping"]["feasibility"]
    assert as_recorded({"grasping": {"feasibility": {}}})["grasping"]["feasibility"][key] == off
    assert getattr(episode_config(EpisodeReader(log), []).grasping.feasibility, key) == off
    assert getattr(Config().grasping.feasibility, key) != off  # the default has the rule
    again = rerun_stage(log, "grasping", [], tmp_path / "again.mcap", resources=resources)
    assert again.identical, [d.summary() for d in again.diffs if not d.identical]
    monkeypatch.setitem(RECORDED_BEFORE, ("grasping", "feasibility", key), strict)
    assert getattr(episode_config(EpisodeReader(log), []).grasping.feasibility, key) == strict
    assert not rerun_stage(log, "grasping", [], tmp_path / "strict.mcap", resources=resources).identical


def test_a_run_recorded_before_the_landed_stop_replays_running_on(resources, tmp_path, monkeypatch):
    """Logs written before `episode.stop_when_landed` existed (recorded here with it off and the
    key left out of every recorded config) ran on past the moment their ball lay in the pit: a
    what-if with no change replays them so, whatever the default is; told otherwise by
    RECORDED_BEFORE, the replay stops there, and its trajectory is another (shorter) one."""
    old = Config().override([*ORACLES, "episode.stop_when_landed=false"])
    log = _recorded_without(("episode", "stop_when_landed"), old, tmp_path / "old", resources, monkeypatch)
    assert "stop_when_landed" not in EpisodeReader(log).config["episode"]
    assert Config().episode.stop_when_landed and not episode_config(EpisodeReader(log), []).episode.stop_when_landed
    (row,) = whatif_run(tmp_path / "old", [], tmp_path / "again", resources=resources, progress=False).itertuples()
    assert row.success and row.outputs_changed == "" and row.same_trajectory and not row.diverged
    monkeypatch.setitem(RECORDED_BEFORE, ("episode", "stop_when_landed"), True)
    (row,) = whatif_run(tmp_path / "old", [], tmp_path / "stopped", resources=resources, progress=False).itertuples()
    assert row.success and not row.same_trajectory


@pytest.mark.parametrize("key, default", [("hanging_pour_lead", 0.04), ("hanging_pour_angle_deg", 140.0)])
def test_a_basket_recorded_before_its_own_pour_rule_replays_its_pour_with_the_common_one(resources, tmp_path, monkeypatch,
                                                                                         key, default):
    """A log written before `kinematics.hanging_pour_lead` (or `hanging_pour_angle_deg`) existed
    (a basket held by its arch, recorded here with the key null and left out of every recorded
    config) re-plans its pour as it ran, with `pour_lead` (`pour_angle_deg`), whatever the default
    is; told otherwise by RECORDED_BEFORE, it does not."""
    old = Config().override([*ORACLES, f"kinematics.{key}=null"])
    log = _recorded_without(("kinematics", key), old, tmp_path / "old", resources, monkeypatch, "basket")
    assert key not in EpisodeReader(log).config["kinematics"]
    assert getattr(Config().kinematics, key) == default
    assert getattr(episode_config(EpisodeReader(log), []).kinematics, key) is None
    again = rerun_stage(log, "kinematics", [], tmp_path / "again.mcap", resources=resources)
    assert again.identical, [d.summary() for d in again.diffs if not d.identical]
    monkeypatch.setitem(RECORDED_BEFORE, ("kinematics", key), default)
    assert not rerun_stage(log, "kinematics", [], tmp_path / "new.mcap", resources=resources).identical  # the basket hangs


def test_a_take_that_lacks_an_episode_is_refused_before_anything_runs(source, resources, tmp_path):
    """Found mid-run, a missing or resultless episode of a --perception-from / --grasp-from run
    ended the what-if part-way and left a partial run behind."""
    take = tmp_path / "take"
    shutil.copytree(source, take)
    gone = sorted((take / "episodes").glob("*.mcap"))[-1]
    gone.unlink()
    out = tmp_path / "wi"
    with pytest.raises(UserError, match=f"--perception-from {take}: it has no episode {gone.stem}"):
        whatif_run(source, [], out, takes={"perception": take}, resources=resources, progress=False)
    with pytest.raises(UserError, match=f"--grasp-from {take}: it has no episode {gone.stem}"):
        whatif_run(source, [], out, takes={"grasping": take}, resources=resources, progress=False)
    assert not out.exists()


def test_a_take_whose_episode_has_no_result_of_the_stage_is_refused_before_anything_runs(source, resources, tmp_path, monkeypatch):
    """The take's episode is there, but its perception raised (a failed stage is a result, and is
    taken as one; a stage that raised left none): there is nothing to take, and the what-if says
    so before it writes anything."""
    def broken(**_):
        raise RuntimeError("a bug in the stage")

    take = tmp_path / "take"
    mug = eval_specs("mug", 1, seed=3)
    with monkeypatch.context() as patch:
        patch.setitem(stage_table.STAGES, "perception", dataclasses.replace(stage_table.STAGES["perception"], function=broken))
        record_run(take, Config().override(ORACLES), mug, progress=False, resources=resources)
    assert EpisodeReader(take / "episodes" / f"{mug[0].episode_id}.mcap").last(topics.stage("perception")).status == "error"
    out = tmp_path / "wi"
    with pytest.raises(UserError, match=f"--perception-from {take}: .*{mug[0].episode_id}.mcap has no perception result to take"):
        whatif_run(source, [], out, Selection("episodes", (mug[0].episode_id,)), takes={"perception": take},
                   resources=resources, progress=False)
    assert not out.exists()


def test_resim_refuses_a_grasp_from_another_episodes_log(source, resources, tmp_path):
    from ballpit.replay.resim import resim

    mug, basket = (next((source / "episodes").glob(f"eval-{cls}-*.mcap")) for cls in ("mug", "basket"))
    with pytest.raises(UserError, match=f"is a log of {basket.stem}, not of {mug.stem}"):
        resim(mug, [], tmp_path / "re.mcap", grasp_from=basket, resources=resources)
    assert not (tmp_path / "re.mcap").exists()


# --- a run's own files, damaged or replaced (session 26's audit of analysis and replay) ---------


def _copy(run: Path, tmp_path: Path, name: str = "run") -> Path:
    out = tmp_path / name
    shutil.copytree(run, out)
    return out


def test_a_what_if_names_a_source_run_json_it_cannot_read_or_whose_config_is_bad(source, resources, tmp_path):
    """A run.json of random bytes was an internal error (UnicodeDecodeError); a bad key in it
    was named as though the user's override were wrong; a log given for the run was "run.json
    ... Not a directory"."""
    run = _copy(source, tmp_path)
    record = (run / "run.json").read_text()
    (run / "run.json").write_bytes(bytes(range(128, 256)) * 4)
    with pytest.raises(UserError, match=r"run.json is unreadable \('utf-8' codec"):
        whatif_run(run, [], tmp_path / "a", resources=resources, progress=False)
    bad = json.loads(record)
    bad["config"]["world"]["num_balls"] = "three"
    (run / "run.json").write_text(json.dumps(bad))
    with pytest.raises(UserError, match=r"run.json: its recorded config is not one this ballpit reads \(config key "
                                         r"'world.num_balls'.*fix the run.json, or record the run again"):
        whatif_run(run, [], tmp_path / "b", resources=resources, progress=False)
    with pytest.raises(UserError, match="is not a run directory: a what-if takes the directory a recording wrote"):
        whatif_run(run / "episodes" / "eval-mug-s3-0000.mcap", [], tmp_path / "c", resources=resources, progress=False)
    assert not any((tmp_path / n).exists() for n in "abc")


@pytest.mark.parametrize("content", ["{}", "[]", "null", '{"config": {}}', '{"config": {}, "episodes": [1]}'])
def test_every_reader_of_a_run_json_refuses_the_same_shapes(source, resources, tmp_path, content):
    """run.json had three readers that judged it three ways: a what-if took a record with a
    config and no episode list, and said "holds no run config" of one without; the recorder
    refused both. One reader (`ballpit.log.runs`) now judges the shape for all of them."""
    run = _copy(source, tmp_path)
    (run / "run.json").write_text(content)
    with pytest.raises(UserError, match=r"run.json is not a run record \("):
        whatif_run(run, [], tmp_path / "a", resources=resources, progress=False)
    with pytest.raises(UserError, match=r"run.json is not a run record \(.*choose another --out"):
        plan_run(run, Config().override(SOURCE), eval_specs("mug", 1, seed=3))
    assert run_progress(run) is None  # the analysis reads the logs there are and says nothing of a plan
    assert not (tmp_path / "a").exists()


def test_a_resumed_run_records_again_an_episode_whose_log_is_another_episodes(source, resources, tmp_path):
    """A complete log copied in under another episode's name was taken as that episode's record:
    the index then listed the copy's id twice. It is set aside whole and the episode recorded."""
    run = _copy(source, tmp_path)
    mug, basket = run / "episodes" / "eval-mug-s3-0000.mcap", run / "episodes" / "eval-basket-s3-0000.mcap"
    foreign = basket.read_bytes()
    mug.write_bytes(foreign)
    specs = [s for cls in ("mug", "basket", "bowl") for s in eval_specs(cls, 1, seed=3)]
    index = record_run(run, Config().override(SOURCE), specs, progress=False, resources=resources)
    assert list(index["episode_id"]) == [s.episode_id for s in specs]
    assert EpisodeReader(mug).card.episode_id == "eval-mug-s3-0000"
    assert mug.with_name("eval-mug-s3-0000.broken-0.raw").read_bytes() == foreign  # the user's bytes, kept


def test_a_run_without_its_index_reads_the_episodes_its_run_json_plans(source, cli, tmp_path):
    """Without index.parquet every log below the run was read: a re-run written into episodes/
    (or a copy) was counted as a failed episode of the run."""
    run = _copy(source, tmp_path)
    (run / "index.parquet").unlink()
    shutil.copy(run / "episodes" / "eval-mug-s3-0000.mcap", run / "episodes" / "eval-mug-s3-0000.perception.mcap")
    table = episode_table(run)
    assert sorted(table["episode_id"]) == ["eval-basket-s3-0000", "eval-bowl-s3-0000", "eval-mug-s3-0000"]
    assert table["success"].all()


@pytest.mark.parametrize("edit, message", [
    (lambda t: pd.concat([t, t.iloc[:1]]), "episodes/eval-mug-s3-0000.mcap twice"),
    (lambda t: t.assign(path=["../other/episodes/x.mcap", *t["path"][1:]]), "../other/episodes/x.mcap, outside"),
])
def test_an_index_listing_a_log_twice_or_outside_the_run_is_refused(source, tmp_path, edit, message):
    run = _copy(source, tmp_path)
    index = pd.read_parquet(run / "index.parquet")
    edit(index).to_parquet(run / "index.parquet")
    with pytest.raises(UserError, match=f"index.parquet lists {message}"):
        episode_table(run)


def test_a_run_whose_episodes_folder_is_a_link_to_other_storage_reads_as_before(source, tmp_path):
    run = _copy(source, tmp_path)
    shutil.move(run / "episodes", tmp_path / "scratch")
    (run / "episodes").symlink_to(tmp_path / "scratch")
    assert len(episode_table(run)) == 3 and episode_table(run)["success"].all()


@pytest.mark.parametrize("target", ["episodes/eval-basket-s3-0000.mcap", "run.json", "index.parquet"])
def test_outputs_over_a_runs_own_files_are_refused_even_with_force(source, cli, tmp_path, target):
    """`replay view --save` overwrote a run's other logs, run.json and index with --force, and
    `analysis table --out` its index through a link; re-runs could be written into episodes/."""
    from conftest import refused, snapshot

    run = _copy(source, tmp_path)
    log = run / "episodes" / "eval-mug-s3-0000.mcap"
    before = snapshot(run)
    link = tmp_path / "link.rrd"
    link.symlink_to(run / target)
    refused(cli("replay", "view", log, "--save", link, "--force"), "own", "choose a path outside them")
    table = tmp_path / "link.parquet"
    table.symlink_to(run / target)
    refused(cli("analysis", "table", run, "--out", table, "--force"), "own", "choose a path outside them")
    if target.endswith(".mcap"):
        refused(cli("replay", "view", log, "--save", run / target, "--force"), "use a .rrd file name")
        refused(cli("replay", "rerun", "kinematics", log, "--out", run / "episodes" / "x.mcap"), "is in the run")
        refused(cli("replay", "resim", log, "--out", run / "episodes" / "y.mcap"), "is in the run")
    assert snapshot(run) == before


def test_a_what_if_into_a_recorded_run_says_it_is_one(source, resources, tmp_path):
    """It said "holds a run with another whatif" of a run that is no what-if."""
    run = _copy(source, tmp_path)
    with pytest.raises(UserError, match="holds a run with no whatif \\(a recorded run, not a whatif\\)"):
        whatif_run(source, [], run, resources=resources, progress=False)


def test_a_what_if_refuses_a_source_run_json_its_episodes_did_not_run_with(source, resources, tmp_path):
    """An edited run.json went into the what-if's run.json while its episodes ran each log's
    config: "reproduced exactly" under a config that said another pour angle."""
    run = _copy(source, tmp_path)
    record = json.loads((run / "run.json").read_text())
    record["config"]["kinematics"]["pour_angle_deg"] = 100.0
    (run / "run.json").write_text(json.dumps(record))
    with pytest.raises(UserError, match=r"run.json says another config than its episodes ran with "
                                         r"\(kinematics.pour_angle_deg: 100.0 -> 120.0; eval-mug-s3-0000.mcap as recorded\)"):
        whatif_run(run, [], tmp_path / "out", resources=resources, progress=False)
    assert not (tmp_path / "out").exists()
