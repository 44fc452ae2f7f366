"""Two runs of the same episodes, compared episode by episode: did a change change any outcome?

    .venv/bin/python scripts/compare_runs.py RUN_A RUN_B [--ignore-event settled] [--position-tol 0.01]

For every episode in both runs (matched by episode id), the outcome (success, balls in the pit
of how many, the failure mode and secondary signals of `ballpit.analysis.failures`), the events
in order of their kinds (less the `--ignore-event` kinds: the `settled` event of an episode that
stopped early, say), and the balls' final positions (within `--position-tol` metres) must agree.
Prints the differences, a summary per class, and the execution time each run spent; exits 1
if any episode differs or either run lacks an episode of the other.

For example, the same evaluation episodes run to their duration and stopped once settled:

    ballpit evaluate ... episode.stop_when_settled=false --out runs/full
    ballpit evaluate ... episode.stop_when_settled=true --out runs/stopped
    .venv/bin/python scripts/compare_runs.py runs/full runs/stopped --ignore-event settled
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from ballpit.analysis.table import episode_table

OUTCOME = ("success", "balls_total", "balls_in_pit", "failure_mode", "secondary")


def _events(text: str, ignore: set[str]) -> list[str]:
    return [kind for kind in text.split(",") if kind and kind not in ignore]


def _position_gap(a, b) -> float:
    a, b = np.asarray(list(a), dtype=float).reshape(-1, 3), np.asarray(list(b), dtype=float).reshape(-1, 3)
    if a.shape != b.shape:
        return float("inf")
    return float(np.abs(a - b).max()) if a.size else 0.0


def compare(a: pd.DataFrame, b: pd.DataFrame, ignore: set[str], tol: float) -> tuple[list[str], pd.DataFrame]:
    """(one line per difference, the merged table with a `position_gap_m` column)."""
    merged = a.merge(b, on="episode_id", how="outer", suffixes=("_a", "_b"), indicator="which")
    problems = [f"{row.episode_id}: only in run {'A' if row.which == 'left_only' else 'B'}"
                for row in merged.itertuples() if row.which != "both"]
    merged = merged[merged["which"] == "both"].copy()
    gaps = []
    for _, row in merged.iterrows():
        for column in OUTCOME:
            if row[f"{column}_a"] != row[f"{column}_b"]:
                problems.append(f"{row.episode_id}: {column} {row[f'{column}_a']!r} -> {row[f'{column}_b']!r}")
        events_a, events_b = _events(row["events_a"], ignore), _events(row["events_b"], ignore)
        if events_a != events_b:
            problems.append(f"{row.episode_id}: events {events_a} -> {events_b}")
        gap = _position_gap(row["final_ball_positions_a"], row["final_ball_positions_b"])
        gaps.append(gap)
        if not gap <= tol:
            problems.append(f"{row.episode_id}: final ball positions differ by {gap * 1000:.1f} mm")
    merged["position_gap_m"] = gaps
    return problems, merged


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_a", type=Path)
    parser.add_argument("run_b", type=Path)
    parser.add_argument("--ignore-event", action="append", default=[], help="an event kind to leave out (repeatable)")
    parser.add_argument("--position-tol", type=float, default=0.01, help="metres")
    parser.add_argument("--workers", type=int, default=1, help="processes reading the logs")
    args = parser.parse_args()
    a, b = (episode_table(run, workers=args.workers) for run in (args.run_a, args.run_b))
    problems, merged = compare(a, b, set(args.ignore_event), args.position_tol)
    for line in problems:
        print(line)
    print(f"{len(merged)} episodes in both runs; {len(problems)} differences")
    per_class = merged.groupby("object_class_a").agg(
        episodes=("episode_id", "size"), success_a=("success_a", "sum"), success_b=("success_b", "sum"),
        max_ball_gap_mm=("position_gap_m", lambda g: 1000 * g.max()),
        execution_a_s=("time_execution_s_a", "sum"), execution_b_s=("time_execution_s_b", "sum"))
    print(per_class.to_string())
    sys.exit(1 if problems else 0)


if __name__ == "__main__":
    main()
