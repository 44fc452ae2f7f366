"""Choosing episodes of a run: the failed ones, those of one failure mode or class, or named ones.

    chosen = select_episodes("runs/eval", Selection("failed", mode="grasp_slipped", object_class="basket"))
    chosen["path"], chosen["failure_mode"]

The run's index (`index.parquet`, written by the recorder) says which episodes failed, so only the
failed episodes' logs are read, and only to classify them when a mode is asked for
(`failures.classify`, as the report does): choosing from a 300-episode run reads a dozen logs, not
300. A run without an index reads the logs of the episodes its run.json plans (`table.log_paths`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import pandas as pd

from ballpit.analysis.failures import MODES
from ballpit.analysis.table import episode_row, episode_table, log_paths, read_index
from ballpit.errors import UserError
from ballpit.log.runs import check_run_dir

Which = Literal["failed", "all", "episodes"]
COLUMNS = ["episode_id", "object_class", "success", "failure_mode", "path"]


@dataclass(frozen=True)
class Selection:
    """Which episodes: `failed`, `all`, or the `episodes` named; then only those of
    `object_class`, and (failed ones) of primary failure mode `mode`."""

    which: Which
    episodes: tuple[str, ...] = ()
    mode: str | None = None
    object_class: str | None = None

    def describe(self) -> str:
        parts = [{"failed": "failed", "all": "every episode", "episodes": "episodes " + ",".join(self.episodes)}[self.which]]
        parts += [f"mode {self.mode}"] if self.mode else []
        parts += [f"class {self.object_class}"] if self.object_class else []
        return ", ".join(parts)


def selection(failed: bool, all_: bool, episodes: str | None, mode: str | None, object_class: str | None) -> Selection:
    """The selection the command-line flags ask for (`--failed`, `--all`, `--episodes ID,...`,
    `--mode`, `--class`); `--mode` alone means the failed episodes of that mode."""
    chosen = [name for name, given in (("--failed", failed), ("--all", all_), ("--episodes", episodes is not None)) if given]
    if len(chosen) > 1:
        raise UserError(f"choose one of --failed, --all and --episodes (got {' and '.join(chosen)})")
    if not chosen and mode is None:
        raise UserError("with a run directory, say which episodes: --failed, --all, --episodes ID,... or --mode MODE")
    if mode is not None and mode not in MODES:
        raise UserError(f"--mode {mode}: not a failure mode (one of {', '.join(MODES)})")
    if episodes is not None:
        ids = tuple(dict.fromkeys(i.strip() for i in episodes.split(",") if i.strip()))
        if not ids:
            raise UserError("--episodes: give episode ids, comma-separated")
        return Selection("episodes", ids, mode, object_class)
    return Selection("all" if all_ else "failed", (), mode, object_class)


def _index(run: Path) -> pd.DataFrame:
    """episode_id, object_class, success and path (absolute) of every episode of `run`."""
    index = run / "index.parquet"
    if index.exists():
        table = read_index(run, ["episode_id", "object_class", "success", "path"])
        return table.assign(path=[str(run / p) for p in table["path"]], failure_mode="")
    table = episode_table(log_paths(run))
    if table.empty:
        raise UserError(f"{run}: no episode logs (*.mcap) found")
    return table[["episode_id", "object_class", "success", "failure_mode", "path"]]


def select_episodes(run: str | Path, chosen: Selection) -> pd.DataFrame:
    """The episodes of `run` that `chosen` names, in the run's order (columns `COLUMNS`;
    `failure_mode` is filled for the failed ones when the logs were read to classify them)."""
    run = check_run_dir(run)
    table = everything = _index(run)
    if chosen.which == "episodes":
        missing = [i for i in chosen.episodes if i not in set(table["episode_id"])]
        if missing:
            raise UserError(f"{run}: no episode {', '.join(missing)} in this run")
        table = table[table["episode_id"].isin(chosen.episodes)]
    elif chosen.which == "failed" or chosen.mode is not None:
        table = table[~table["success"].astype(bool)]
    if chosen.object_class is not None:
        classes = sorted(set(everything["object_class"]))
        if chosen.object_class not in classes:
            raise UserError(f"--class {chosen.object_class}: the run has no such class (it has {', '.join(classes)})")
        table = table[table["object_class"] == chosen.object_class]
    if chosen.mode is not None:
        modes = [episode_row(path)["failure_mode"] if not ok else "" for path, ok in zip(table["path"], table["success"])]
        table = table.assign(failure_mode=modes)
        table = table[table["failure_mode"] == chosen.mode]
    if table.empty:
        raise UserError(f"{run}: no episode matches ({chosen.describe()})")
    return table[COLUMNS].reset_index(drop=True)
