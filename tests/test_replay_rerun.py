"""Offline stage re-runs: bit-exact without overrides on every class, diffs with overrides."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from ballpit.config import Config
from ballpit.log import topics
from ballpit.log.reader import EpisodeReader
from ballpit.record.run import eval_specs
from ballpit.record.runner import run_episode
from ballpit.replay.rerun import rerun_batch, rerun_stage

from conftest import tiny_resources

SHORT = ["episode.duration_s=6", "grasping.iterations=20", "grasping.num_query_points=100"]


@pytest.fixture(scope="module")
def resources():
    return tiny_resources(1, SHORT)


@pytest.fixture(scope="module")
def episodes(tmp_path_factory, resources) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("episodes")
    out = {}
    for cls in ("mug", "basket", "bowl"):
        spec = eval_specs(cls, 1, seed=11)[0]
        out[cls] = root / f"{cls}.mcap"
        run_episode(spec, Config().override(SHORT), resources, out[cls])
    return out


@pytest.mark.parametrize("cls", ["mug", "basket", "bowl"])
@pytest.mark.parametrize("stage", ["perception", "grasping", "kinematics"])
def test_rerun_without_overrides_is_bit_exact(episodes, resources, tmp_path, cls, stage):
    report = rerun_stage(episodes[cls], stage, [], tmp_path / "rerun.mcap", resources=resources)
    assert report.inputs_match, report.warnings
    assert report.identical, [d.summary() for d in report.diffs if not d.identical]
    assert report.diffs and all(d.counts[0] > 0 for d in report.diffs if d.topic != topics.EVENTS)
    derived = EpisodeReader(tmp_path / "rerun.mcap")
    assert derived.metadata["provenance"]["stage"] == stage
    assert derived.last(topics.stage(stage)).inputs_digest == EpisodeReader(episodes[cls]).last(topics.stage(stage)).inputs_digest


def test_rerun_with_override_reports_what_changed(episodes, resources, tmp_path):
    # Fewer iterations and other starts: on this short episode's cloud the chosen result can be a
    # start itself (the points-beyond rule refusing where its descent went), which fewer
    # iterations alone would leave where it was.
    report = rerun_stage(episodes["mug"], "grasping", ["iterations=5", "init_samples=300"], tmp_path / "g.mcap",
                         resources=resources)
    assert not report.identical
    pose = next(d for d in report.diffs if d.topic == topics.GRASP_POSE)
    assert pose.pose_mm is not None and (pose.pose_mm > 0 or pose.pose_deg > 0)
    energies = next(d for d in report.diffs if d.topic == topics.GRASP_ENERGIES)
    assert any("shape" in c for c in energies.changed)
    assert EpisodeReader(tmp_path / "g.mcap").last(topics.stage("grasping")).config_json.count('"iterations": 5') == 1


def test_a_rerun_with_the_rerank_on_logs_its_energies_and_its_inputs(episodes, resources, tmp_path):
    """`grasping.rerank.enabled=true` from a recorded episode: the stage gets the lattice and the
    demos' descriptors there (so its inputs digest changes) and logs each result's re-rank
    energy; the chosen candidate is the feasible one with the lowest (or the descent's, if none)."""
    rerun_stage(episodes["mug"], "grasping", ["rerank.enabled=true", "rerank.num_query_points=300"],
                tmp_path / "r.mcap", resources=resources)
    source, derived = EpisodeReader(episodes["mug"]), EpisodeReader(tmp_path / "r.mcap")
    assert "rerank_energy" not in source.last(topics.GRASP_CANDIDATES).values
    assert derived.last(topics.stage("grasping")).inputs_digest != source.last(topics.stage("grasping")).inputs_digest
    values = derived.last(topics.GRASP_CANDIDATES).values
    chosen = int(values["chosen"].argmax())
    feasible = values["feasible"] == 1.0
    if feasible.any():
        assert feasible[chosen] and values["rerank_energy"][chosen] == values["rerank_energy"][feasible].min()
    assert len(values["rerank_energy"]) == len(values["energy"])


def test_rerun_of_a_rerun_is_exact(episodes, resources, tmp_path):
    first = tmp_path / "first.mcap"
    rerun_stage(episodes["bowl"], "grasping", ["iterations=7"], first, resources=resources)
    again = rerun_stage(first, "grasping", [], tmp_path / "second.mcap", resources=resources)
    assert again.identical


def test_batch_rerun_in_parallel(episodes, tmp_path, monkeypatch):
    # Worker processes load resources themselves; a random-init model has no file, so the batch
    # runs the perception stage (geometric backend needs no weights).
    results = rerun_batch(list(episodes.values()), "perception", [], tmp_path / "batch", workers=2)
    assert len(results) == 3 and all(r.identical for r in results)
    changed = rerun_batch(list(episodes.values()), "perception", ["num_points=512"], tmp_path / "batch2", workers=2)
    assert all(not r.identical and r.status == "ok" for r in changed)


def test_cli_rerun_errors_are_one_line(episodes, tmp_path):
    ballpit = str(Path(sys.executable).with_name("ballpit"))
    proc = subprocess.run([ballpit, "replay", "rerun", "planning", str(episodes["mug"]), "--out", str(tmp_path / "x.mcap")], capture_output=True, text=True)
    assert proc.returncode == 2 and "unknown stage" in proc.stderr and "Traceback" not in proc.stderr
    proc = subprocess.run([ballpit, "replay", "rerun", "perception", str(episodes["mug"]), "nope.key=1", "--out", str(tmp_path / "y.mcap")], capture_output=True, text=True)
    assert proc.returncode == 2 and "unknown config key" in proc.stderr
    proc = subprocess.run([ballpit, "replay", "rerun", "perception", str(episodes["mug"]), "--out", str(tmp_path / "z.mcap")], capture_output=True, text=True)
    assert proc.returncode == 0 and "identical to the recorded outputs" in proc.stdout, proc.stderr


def test_every_stage_of_a_ground_truth_grasp_episode_reruns_bit_exact(resources, tmp_path):
    # The oracle grasp is the grasping stage's variant in the table: its re-run gathers the
    # ground-truth frames from the log like any other input (it used to raise KeyError).
    overrides = [*SHORT, "episode.grasp=ground_truth"]
    source = tmp_path / "gt.mcap"
    run_episode(eval_specs("basket", 1, seed=11)[0], Config().override(overrides), resources, source)
    for stage in ("perception", "grasping", "kinematics"):
        report = rerun_stage(source, stage, [], tmp_path / f"gt.{stage}.mcap", resources=resources)
        assert report.inputs_match and report.identical, (stage, [d.summary() for d in report.diffs if not d.identical])
    record = EpisodeReader(tmp_path / "gt.grasping.mcap").last(topics.stage("grasping"))
    assert '"method": "ground_truth"' in record.config_json
