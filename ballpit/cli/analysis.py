"""`ballpit analysis ...`: failure-mode analysis of recorded runs."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from ballpit.errors import UserError

app = typer.Typer(help="Failure-mode analysis of recorded runs (pandas).", no_args_is_help=True)


@app.command("table")
def analysis_table(
    run: Annotated[Path, typer.Argument(help="A run directory (or one episode log).")],
    out: Annotated[Path | None, typer.Option("--out", help="Write the table (.parquet or .csv).")] = None,
    workers: Annotated[int, typer.Option(min=1, help="Processes reading the logs.")] = 1,
) -> None:
    """One row per episode: outcome, failure mode, stage times, perception and grasp quality."""
    from ballpit.analysis.table import episode_table, log_paths

    if not run.exists():
        raise UserError(f"{run}: no such run directory or file")
    if out is not None and out.suffix not in (".parquet", ".csv"):
        raise UserError(f"--out {out}: use a .parquet or .csv file name")
    paths = log_paths(run)
    if not paths:
        raise UserError(f"{run}: no episode logs (*.mcap) found")
    table = episode_table(paths, workers=workers)
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        table.to_parquet(out, index=False) if out.suffix == ".parquet" else table.to_csv(out, index=False)
        typer.echo(f"{out}: {len(table)} episodes")
    cols = ["episode_id", "object_class", "success", "failure_mode", "mask_iou", "grasp_distance_mm", "time_grasping_s"]
    typer.echo(table[cols].to_string(index=False))


@app.command("report")
def analysis_report(
    run: Annotated[Path, typer.Argument(help="A run directory.")],
    out: Annotated[Path, typer.Option("--out", help="Directory for report.md and its plots.")] = ...,
    workers: Annotated[int, typer.Option(min=1, help="Processes reading the logs.")] = 1,
) -> None:
    """Table II (success per class with Wilson intervals), failure modes, stage timing, plots."""
    from ballpit.analysis.report import write_report

    if not run.is_dir():
        raise UserError(f"{run}: no such run directory")
    typer.echo(f"report: {write_report(run, out, workers=workers)}")


