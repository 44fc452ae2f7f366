"""`ballpit analysis ...`: failure-mode analysis of recorded runs."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from ballpit.cli.common import Force
from ballpit.errors import UserError

app = typer.Typer(help="Failure-mode analysis of recorded runs (pandas).", no_args_is_help=True)

TOP_MODES = 3  # failure modes named in a table's summary


@app.command("table")
def analysis_table(
    run: Annotated[Path, typer.Argument(help="A run directory (or one episode log).")],
    out: Annotated[Path | None, typer.Option("--out", help="Write the table (.parquet or .csv) and print a summary.")] = None,
    workers: Annotated[int, typer.Option(min=1, help="Processes reading the logs.")] = 1,
    force: Force = False,
) -> None:
    """One row per episode: outcome, failure mode, stage times, perception and grasp quality.
    Without --out the rows are printed; with it, the table is written and summarised."""
    from ballpit.analysis.table import episode_table, log_paths

    if not run.exists():
        raise UserError(f"{run}: no such run directory or file")
    if out is not None:
        if out.suffix not in (".parquet", ".csv"):
            raise UserError(f"--out {out}: use a .parquet or .csv file name")
        if out.is_dir():
            raise UserError(f"--out {out} is a directory: give a .parquet or .csv file name")
        if out.exists() and not force:
            raise UserError(f"{out} exists already: choose another --out, or --force to overwrite it")
    paths = log_paths(run)
    if not paths:
        raise UserError(f"{run}: no episode logs (*.mcap) found")
    table = episode_table(paths, workers=workers)
    if out is None:
        cols = ["episode_id", "object_class", "success", "failure_mode", "mask_iou", "grasp_distance_mm", "time_grasping_s"]
        typer.echo(table[cols].to_string(index=False))
        return
    out.parent.mkdir(parents=True, exist_ok=True)
    table.to_parquet(out, index=False) if out.suffix == ".parquet" else table.to_csv(out, index=False)
    for line in summary_lines(table):
        typer.echo(line)
    typer.echo(f"table: {out} ({len(table)} rows, {len(table.columns)} columns; pandas.read_{out.suffix[1:]}({str(out)!r}))")


def summary_lines(table) -> list[str]:
    """A table in a few lines: episodes, success per class, the commonest failure modes."""
    per_class = table.groupby("object_class", sort=False)["success"].agg(["sum", "count"])
    rates = ", ".join(f"{name} {int(r['sum'])}/{int(r['count'])}" for name, r in per_class.iterrows())
    lines = [f"{len(table)} episodes, {int(table['success'].sum())} succeeded ({rates})"]
    modes = table.loc[~table["success"], "failure_mode"].value_counts()
    if len(modes):
        top = ", ".join(f"{mode} {count}" for mode, count in modes.head(TOP_MODES).items())
        more = f" and {len(modes) - TOP_MODES} more" if len(modes) > TOP_MODES else ""
        lines.append(f"failure modes: {top}{more}")
    if (~table["complete"]).any() or table["recovered"].any():
        lines.append(f"logs cut short: {int((~table['complete']).sum())}, rewritten by replay recover: {int(table['recovered'].sum())}")
    return lines


@app.command("report")
def analysis_report(
    run: Annotated[Path, typer.Argument(help="A run directory.")],
    out: Annotated[Path, typer.Option("--out", help="Directory for report.md and its plots (must not hold a report).")] = ...,
    workers: Annotated[int, typer.Option(min=1, help="Processes reading the logs.")] = 1,
    force: Force = False,
) -> None:
    """Table II (success per class with Wilson intervals), failure modes, stage timing, plots."""
    from ballpit.analysis.report import check_report_dir, write_report

    if run.is_file():
        raise UserError(f"{run} is a file, not a run directory: a report is of a run (`ballpit analysis table {run}` reads one log)")
    if not run.is_dir():
        raise UserError(f"{run}: no such run directory")
    check_report_dir(out, overwrite=force)
    typer.echo(f"report: {write_report(run, out, workers=workers, overwrite=force)}")
