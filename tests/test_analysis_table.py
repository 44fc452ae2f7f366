"""The episode table: every column from the topics it needs and no others, runs, the CLI."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from ballpit.analysis import failures as f
from ballpit.analysis.table import episode_row, episode_table, log_paths
from ballpit.cli import app
from ballpit.config import Config
from ballpit.log import codec, topics
from ballpit.log import events as ev
from ballpit.log import types as t
from ballpit.log.reader import EpisodeReader
from ballpit.log.versions import code_revision
from ballpit.log.writer import EpisodeWriter

from conftest import make_card, make_frame
from test_analysis_failures import IK_POUR, MISSED, WEIGHTS, Planned, _plan, case, write_episode

COLUMNS = [
    "episode_id", "kind", "object_class", "object_instance", "seed", "yaw", "num_balls", "object_sizes",
    "success", "failure_mode", "secondary", "evidence", "cause_time_s", "failure_time_s", "warnings", "balls_total", "balls_in_pit", "complete", "recovered",
    "status_perception", "time_perception_s", "status_grasping", "time_grasping_s", "status_kinematics", "time_kinematics_s",
    "mask_iou", "cloud_precision", "cloud_coverage", "grasp_energy", "grasp_feasible", "grasp_feasible_candidates",
    "grasp_seat_mm", "grasp_align_deg", "grasp_pinch_slope_deg", "grasp_distance_mm", "grasp_angle_deg", "ik_position_error_max_mm", "ik_rotation_error_max_deg",
    "manipulability_min", "exit_aim_mm", "pour_raise_mm", "pinch_turn_deg", "held_turn_deg",
    "second_look_used", "second_look_turn_deg", "second_look_fitness", "contact_events", "exit_outside_pit_mm", "balls_bounced_out", "pour_miss", "events", "final_ball_positions",
    "code_version", "code_revision", "code_dirty", "weights_sha256", "world_sha256", "source_episode", "reused_stages", "path",
]


def test_every_column_is_there_and_right(tmp_path):
    # the fingers brush the container on the way in, and IK misses the pour keyframe: it still pours
    path = write_episode(tmp_path / "ep.mcap", case(grasp_offset_mm=12.0, grasp_turn_deg=10.0, touch="grasp", planned=(IK_POUR,)))
    row = episode_row(path)
    log = EpisodeReader(path)
    assert list(row) == COLUMNS
    assert row["episode_id"] == "eval-mug-0000" and row["kind"] == "eval"
    assert (row["object_class"], row["object_instance"], row["seed"], row["yaw"], row["num_balls"]) == ("mug", "mug-7", 11, 0.35, 1)
    assert row["success"] and row["failure_mode"] == "" and row["secondary"] == f.IK_NOT_CONVERGED and row["evidence"] == ""
    assert np.isnan(row["cause_time_s"]) and np.isnan(row["failure_time_s"])
    assert row["warnings"] == "ik_not_converged,contact_before_grasp"  # the plan's events are logged before execution's
    assert (row["balls_total"], row["balls_in_pit"], row["complete"], row["recovered"]) == (1, 1, True, False)
    assert [row[f"status_{s}"] for s in ("perception", "grasping", "kinematics")] == ["ok", "ok", "failed"]
    assert [row[f"time_{s}_s"] for s in ("perception", "grasping", "kinematics")] == [
        log.last(topics.stage(s)).wall_time_s for s in ("perception", "grasping", "kinematics")]
    assert row["mask_iou"] == pytest.approx(0.94)  # the camera without the container (NaN) is left out
    assert (row["cloud_precision"], row["cloud_coverage"]) == (0.98, 0.97)
    assert row["grasp_energy"] == 0.02  # the chosen candidate's, not the lowest
    assert (row["grasp_feasible"], row["grasp_feasible_candidates"]) == (1.0, 2.0)
    assert row["grasp_seat_mm"] == pytest.approx(7.0)  # the chosen candidate's advance
    assert row["grasp_distance_mm"] == pytest.approx(12.0) and row["grasp_angle_deg"] == pytest.approx(10.0)
    plan = _plan()
    assert row["ik_position_error_max_mm"] == np.nanmax(plan.position_error_mm) > 0
    assert row["ik_rotation_error_max_deg"] == np.nanmax(plan.rotation_error_deg)
    assert row["manipulability_min"] == np.min(plan.manipulability) > 0
    assert row["exit_aim_mm"] == 0.0 and row["pinch_turn_deg"] == 0.0  # planned rigid, not aimed
    assert row["contact_events"] == 1
    # the ball left the container over the pit and landed in it: not a missed pour
    assert (row["exit_outside_pit_mm"], row["balls_bounced_out"], row["pour_miss"]) == (0.0, 0, "")
    assert row["events"] == "ik_not_converged,contact_before_grasp,container_lifted,ball_left_container,ball_in_pit,pour_tilt"
    assert row["final_ball_positions"] == [[0.0, 0.55, 0.02]]
    assert row["code_revision"] == code_revision()["revision"] and row["weights_sha256"] == WEIGHTS


def test_the_object_sizes_column_is_the_recorded_world_s(tmp_path):
    def world(**changes) -> str:
        data = json.loads(Config().to_json())
        data["world"].update(changes)
        for key in [k for k, v in changes.items() if v is None]:
            del data["world"][key]
        return json.dumps(data)

    logs = {
        "default": None,
        "real": world(object_sizes="real"),
        "before the key": world(object_sizes=None),  # logs made before it ran with compact sizes
        "a given mesh": world(object_sizes="real", object_mesh="/data/mug.obj"),
    }
    got = {name: episode_row(write_episode(tmp_path / f"{i}.mcap", case(), config))["object_sizes"]
           for i, (name, config) in enumerate(logs.items())}
    assert got == {"default": "compact", "real": "real", "before the key": "compact", "a given mesh": ""}


def test_the_exit_aim_column_reads_the_plans_event(tmp_path):
    aimed = Planned(ev.EXIT_AIM, "initial", "info", "pivot moved 42 mm along the pour axis", (("shift_m", 0.042),))
    row = episode_row(write_episode(tmp_path / "ep.mcap", case(planned=(aimed,))))
    assert row["exit_aim_mm"] == pytest.approx(42.0) and row["success"]


def test_the_pour_raise_column_reads_the_plans_event(tmp_path):
    raised = Planned(ev.POUR_RAISED, "initial", "info", "pour raised 31 mm", (("raise_m", 0.031), ("lowest_m", 0.089)))
    row = episode_row(write_episode(tmp_path / "ep.mcap", case(planned=(raised,))))
    plain = episode_row(write_episode(tmp_path / "plain.mcap", case()))
    assert row["pour_raise_mm"] == pytest.approx(31.0) and plain["pour_raise_mm"] == 0.0


def test_the_grasp_align_column_reads_the_chosen_candidates_turn(tmp_path):
    aligned = episode_row(write_episode(tmp_path / "aligned.mcap", case(grasp_align_deg=-12.0, pinch_slope_deg=7.0)))
    plain = episode_row(write_episode(tmp_path / "plain.mcap", case()))
    assert aligned["grasp_align_deg"] == pytest.approx(-12.0) and np.isnan(plain["grasp_align_deg"])
    assert aligned["grasp_pinch_slope_deg"] == pytest.approx(7.0) and np.isnan(plain["grasp_pinch_slope_deg"])


def test_the_held_turn_column_reads_the_recorders_measure(tmp_path):
    turned = episode_row(write_episode(tmp_path / "turned.mcap", case(held_turn_deg=-17.0)))
    blind = episode_row(write_episode(tmp_path / "blind.mcap", case()))
    assert turned["held_turn_deg"] == pytest.approx(-17.0, abs=0.5) and np.isnan(blind["held_turn_deg"])


def test_the_pinch_turn_column_reads_the_plans_event(tmp_path):
    turned = Planned(ev.PINCH_TURN, "initial", "info", "planned for the container turned -23 deg",
                     (("turn_deg", -23.0), ("shift_m", 0.004)))
    row = episode_row(write_episode(tmp_path / "ep.mcap", case(planned=(turned,))))
    assert row["pinch_turn_deg"] == pytest.approx(-23.0) and row["success"]


def test_the_verdicts_moments(tmp_path):
    row = episode_row(write_episode(tmp_path / "ep.mcap", case(drop_in="move_to_pit", balls=("stays",))))
    lost = next(e for e in EpisodeReader(tmp_path / "ep.mcap").values(topics.EVENTS) if e.kind == ev.GRASP_LOST)
    assert (row["failure_mode"], row["cause_time_s"], row["failure_time_s"]) == (f.GRASP_SLIPPED, lost.stamp, lost.stamp)


def test_a_stage_that_never_ran_is_empty(tmp_path):
    ep = case(statuses={"perception": "failed", "grasping": "ok", "kinematics": "ok"}, error="no box")
    row = episode_row(write_episode(tmp_path / "ep.mcap", ep))
    assert (row["status_perception"], row["status_grasping"], row["failure_mode"]) == ("failed", "", f.PERCEPTION)
    assert np.isnan(row["time_grasping_s"]) and np.isnan(row["grasp_distance_mm"]) and np.isnan(row["ik_position_error_max_mm"])
    assert np.isnan(row["grasp_seat_mm"]) and np.isnan(row["exit_aim_mm"]) and np.isnan(row["pinch_turn_deg"])
    assert np.isnan(row["pour_raise_mm"])
    assert row["mask_iou"] == pytest.approx(0.94)  # the recorder measures a failed perception's masks too
    assert row["final_ball_positions"] == [[0.0, 0.2, 0.02]]


def test_a_cut_log_is_flagged(tmp_path):
    row = episode_row(write_episode(tmp_path / "ep.mcap", case(killed=True)))
    assert (row["complete"], row["success"], row["failure_mode"]) == (False, False, f.TIMEOUT_OR_CRASH)
    assert row["episode_id"] == "eval-mug-0000" and row["status_kinematics"] == "ok"


def test_only_the_needed_topics_are_decoded(tmp_path, rng, monkeypatch):
    path = tmp_path / "ep.mcap"
    with EpisodeWriter(path, make_card(), "{}") as log:
        for camera in ("left", "front", "right"):
            log.camera_frame(make_frame(rng, camera))
        log.write(topics.PERCEPTION_CLOUD, t.PointCloud(rng.random((100, 3), dtype=np.float32)), 0.5)
        log.stage_boundary()
        for k in range(240):
            log.joint_sample(topics.JOINT_STATE, ["j1", "j2"], 1 + k / 240, rng.normal(size=2))
        log.write(topics.stage("execution"), t.StageRecord("execution", "ok", "", "{}", 3.0), 40.0)
        log.write(topics.OUTCOME, t.EpisodeOutcome(True, 1, 1, stamp=40.0))
    decoded = []
    real_decode = codec.decode
    monkeypatch.setattr(codec, "decode", lambda schema, *a: decoded.append(schema) or real_decode(schema, *a))
    row = episode_row(path)
    # the images, depth, masks, calibration, /tf, the cloud and the joints are never decoded
    assert set(decoded) == {"ballpit.StageRecord", "ballpit.EpisodeOutcome"}
    assert (row["status_execution"], row["time_execution_s"]) == ("ok", 3.0)  # a stage beyond the pipeline's three


@pytest.fixture
def run_dir(tmp_path):
    episodes = tmp_path / "run" / "episodes"
    episodes.mkdir(parents=True)
    write_episode(episodes / "b.mcap", case(episode_id="b", **MISSED))
    write_episode(episodes / "a.mcap", case(episode_id="a", object_class="bowl"))
    write_episode(episodes / "a.broken-0.mcap", case(episode_id="a", killed=True))
    return tmp_path / "run"


def test_log_paths_follow_the_index_else_every_complete_log(run_dir):
    assert [p.name for p in log_paths(run_dir)] == ["a.mcap", "b.mcap"]
    pd.DataFrame({"path": ["episodes/b.mcap", "episodes/a.mcap"]}).to_parquet(run_dir / "index.parquet")
    assert log_paths(run_dir) == [run_dir / "episodes" / "b.mcap", run_dir / "episodes" / "a.mcap"]
    assert list(episode_table(run_dir)["episode_id"]) == ["b", "a"]


def test_the_cli_writes_the_api_table(run_dir, tmp_path):
    out = tmp_path / "table.parquet"
    result = CliRunner().invoke(app, ["analysis", "table", str(run_dir), "--out", str(out)])
    assert result.exit_code == 0, result.output
    expected = episode_table(run_dir)
    written = pd.read_parquet(out)
    assert list(written["failure_mode"]) == ["", f.GRASP_MISSED_HANDLE]
    pd.testing.assert_frame_equal(written.drop(columns="final_ball_positions"), expected.drop(columns="final_ball_positions"))
    assert [np.stack(v).tolist() for v in written["final_ball_positions"]] == list(expected["final_ball_positions"])


def test_workers_read_the_same_table(run_dir):
    pd.testing.assert_frame_equal(episode_table(run_dir, workers=2), episode_table(run_dir))


@pytest.mark.parametrize(("balls", "tilt", "how", "outside_mm", "bounced"), [
    (("outside",), 120.0, "beside_pit", 110.0, 0),
    (("pit", "bounced"), 120.0, "bounced_out", 0.0, 1),
    (("pit", "stays"), 120.0, "stayed_in", 0.0, 0),
    (("stays",), 62.0, "stayed_in", np.nan, 0),
    (("outside", "bounced"), 120.0, "beside_pit", 110.0, 1),  # beside the pit comes first
    (("late_in", "stays"), 120.0, "stayed_in", 110.0, 0),  # left beside the pit, but it rolled in: not why it missed
    (("back", "stays"), 120.0, "stayed_in", 0.0, 0),  # bounced out and back in: in the pit
])
def test_a_missed_pour_says_what_became_of_the_balls(tmp_path, balls, tilt, how, outside_mm, bounced):
    """`pour_miss` names the first of: a ball left the container beside the pit, one left it
    over the pit and bounced out, one never left it; with the farthest exit beside the pit's
    footprint and the balls that bounced out, from the monitor's events."""
    row = episode_row(write_episode(tmp_path / "ep.mcap", case(balls=balls, tilt_deg=tilt)))
    assert row["failure_mode"] == f.POUR_MISSED_PIT
    assert row["pour_miss"] == how and row["balls_bounced_out"] == bounced
    assert row["exit_outside_pit_mm"] == pytest.approx(outside_mm, abs=1e-6, nan_ok=True)


def test_a_log_made_before_the_monitor_said_where_a_ball_left_is_unknown_not_a_guess(tmp_path):
    """An older log's `ball_left_container` carries only the ball (a monitor without the pit, as
    before it said where): where it left is unknown, so the table says so and the evidence says
    no more than it did."""
    for balls in (("outside",), ("pit", "bounced")):  # the second: into the pit first, then out
        row = episode_row(write_episode(tmp_path / f"ep-{len(balls)}.mcap", case(balls=balls, monitor_pit=False)))
        assert row["failure_mode"] == f.POUR_MISSED_PIT and row["pour_miss"] == "unknown"
        assert np.isnan(row["exit_outside_pit_mm"])
        assert f"({len(balls)} left the container during it);" in row["evidence"]
