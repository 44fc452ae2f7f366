"""`ballpit analysis ...`: failure-mode analysis of recorded runs."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from ballpit.cli.common import Force, check_output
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
    from ballpit.analysis.table import episode_table, log_paths, unfinished_note

    if not run.exists():
        raise UserError(f"{run}: no such run directory or file")
    if out is not None:
        if out.suffix not in (".parquet", ".csv"):
            raise UserError(f"--out {out}: use a .parquet or .csv file name")
        check_output(out, "--out", new=True, force=force)  # --force does not lift the run's own files
    paths = log_paths(run)
    if not paths:
        raise UserError(f"{run}: no episode logs (*.mcap) found")
    table = episode_table(paths, workers=workers)
    note = unfinished_note(run, len(table)) if run.is_dir() else None
    if note:
        typer.echo(note, err=True)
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
    from ballpit.analysis.table import unfinished_note
    from ballpit.log.runs import check_run_dir

    if run.is_file():
        raise UserError(f"{run} is a file, not a run directory: a report is of a run (`ballpit analysis table {run}` reads one log)")
    check_run_dir(run)
    check_output(out, "--out", directory=True)
    check_report_dir(out, overwrite=force)
    report = write_report(run, out, workers=workers, overwrite=force)
    note = unfinished_note(run)
    if note:
        typer.echo(note, err=True)
    typer.echo(f"report: {report}")


MAX_RECORDINGS = 20  # flipped pairs written as Rerun recordings, broken ones first


@app.command("compare")
def analysis_compare(
    run_a: Annotated[Path, typer.Argument(help="Run A (e.g. the recorded evaluation).")],
    run_b: Annotated[Path, typer.Argument(help="Run B (e.g. its what-if, or another evaluation with the same seeds).")],
    out: Annotated[Path, typer.Option("--out", help="Directory for report.md, pairs.parquet, the plot and the recordings.")] = ...,
    workers: Annotated[int, typer.Option(min=1, help="Processes reading the logs.")] = 1,
    max_recordings: Annotated[int, typer.Option(min=0, help="Flipped pairs written as Rerun recordings (broken first).")] = MAX_RECORDINGS,
    force: Force = False,
) -> None:
    """Pair two runs' episodes (by id, or by a what-if's source episode) and report per class what
    B fixed and broke, the exact McNemar test, the paired change in success rate, failure modes
    and stage times before and after, and a Rerun recording of each flipped pair side by side."""
    from ballpit.analysis.compare import compare_runs, render_comparison

    check_output(out, "--out", directory=True)
    if (out / "report.md").exists() and not force:
        raise UserError(f"{out} holds a report.md already (a comparison's, or a run's report): choose another --out, "
                        "or --force to overwrite it")
    result = compare_runs(run_a, run_b, workers=workers)
    for _, note in result.unfinished:
        typer.echo(note, err=True)
    out.mkdir(parents=True, exist_ok=True)
    result.pairs.to_parquet(out / "pairs.parquet", index=False)
    for stale in (out / "flipped").glob("*.rrd"):  # --force: the earlier comparison's recordings go with it
        stale.unlink()
    recordings = _flipped_recordings(result, out / "flipped", max_recordings)
    report = render_comparison(result, out, recordings)
    for row in result.by_class.itertuples():
        typer.echo(f"{row.object_class:<8} pairs {row.pairs:>4}  fixed {row.fixed:>3}  broken {row.broken:>3}  kept {row.kept:>4}  "
                   f"still failing {row.still_failing:>3}  McNemar p {row.mcnemar_p:.3g}  change {100 * row.change:+.1f} % "
                   f"[{100 * row.change_low:+.1f}, {100 * row.change_high:+.1f}]")
    if len(result.only_a) or len(result.only_b):
        typer.echo(f"only in A: {len(result.only_a)}, only in B: {len(result.only_b)} (listed in the report)")
    typer.echo(f"report: {report}")


def _flipped_recordings(result, out: Path, cap: int) -> list[str]:
    """One side-by-side recording (A, B) per flipped pair, broken ones first, at most `cap`."""
    from ballpit.replay.view import build_view

    flipped = result.flipped
    if flipped.empty or cap == 0:
        return []
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for k, row in enumerate(flipped.head(cap).itertuples(), start=1):
        rrd = out / f"{k:02d}-{row.flip}-{row.episode}.rrd"
        build_view([Path(row.path_a), Path(row.path_b)], rrd, layout="side_by_side", labels=[f"A_{row.episode}", f"B_{row.episode}"])
        paths.append(str(rrd))
    if len(flipped) > cap:
        typer.echo(f"{len(flipped)} pairs flipped: recordings of the first {cap} (--max-recordings)")
    return paths
