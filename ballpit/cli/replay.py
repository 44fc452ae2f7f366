"""`ballpit replay ...`: inspect, recover, view, re-run and re-simulate episode logs."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from ballpit.cli.common import Force, Overrides
from ballpit.errors import UserError

app = typer.Typer(help="Inspect, recover, view and re-run recorded episode logs.", no_args_is_help=True)


@app.command("info")
def replay_info(path: Annotated[Path, typer.Argument(help="An episode log (.mcap).")]) -> None:
    """Print the episode card, topics with message counts and time ranges, and completeness."""
    from ballpit.log.reader import EpisodeReader

    log = EpisodeReader(path, recover=True)
    card = log.card
    typer.echo(f"file      {path}")
    status = "complete" if log.complete else f"TRUNCATED (read what precedes: {log.recovery_note})"
    typer.echo(f"status    {status}")
    if log.recovered is not None:
        typer.echo(f"recovered {recovered_line(log.recovered)}")
    typer.echo(f"episode   {card.episode_id} ({card.kind})")
    typer.echo(f"object    {card.object_class} / {card.object_instance}, yaw {card.yaw:.3f} rad, {card.num_balls} ball(s)")
    typer.echo(f"seed      {card.seed}")
    code = log.metadata.get("code", {})
    typer.echo(f"code      {code.get('version', '?')} @ {code.get('revision', '?')[:12]}{' (dirty)' if code.get('dirty') == 'true' else ''}")
    attachments = log.attachments
    if attachments:
        typer.echo("attached  " + ", ".join(f"{k} ({len(v)} B)" for k, v in sorted(attachments.items())))
    infos = log.topics()
    width = max([len(i.topic) for i in infos], default=5)
    typer.echo(f"\n{'topic':<{width}}  {'count':>7}  {'start s':>9}  {'end s':>9}  schema")
    for i in infos:
        typer.echo(f"{i.topic:<{width}}  {i.count:>7}  {i.start:>9.3f}  {i.end:>9.3f}  {i.schema}")


def recovered_line(note: dict) -> str:
    """What `replay recover` did to make a file, in one line."""
    dropped = note.get("dropped") or []
    what = f"; dropped {len(dropped)} damaged part(s): {', '.join(d['what'] for d in dropped)}" if dropped else ""
    return f"from {note.get('source', '?')} ({note.get('state', '?')}{what})"


@app.command("recover")
def replay_recover(
    broken: Annotated[Path, typer.Argument(help="A log cut short (the writer was killed).")],
    fixed: Annotated[Path, typer.Argument(help="Where to write the valid file (must not exist).")],
) -> None:
    """Write a valid, complete log holding every message of the broken file's completed chunks."""
    from ballpit.log.recover import recover

    report = recover(broken, fixed)
    for damage in report.dropped:
        typer.echo(f"dropped: {damage.describe()}")
    state = {"damaged": "was damaged", "cut short": f"was {report.stopped_by}", "intact": "was complete and intact"}[report.state]
    typer.echo(f"{fixed}: {report.messages} messages, {report.metadata} metadata, {report.attachments} attachments ({broken} {state})")


@app.command("view")
def replay_view(
    paths: Annotated[list[Path], typer.Argument(help="One or more episode logs (an episode and its re-run, or many failures).")],
    save: Annotated[Path | None, typer.Option("--save", help="Write the Rerun recording (.rrd) here (must not exist).")] = None,
    serve_web: Annotated[bool, typer.Option("--serve-web", help="Serve the web viewer on 127.0.0.1 until Ctrl-C.")] = False,
    spawn: Annotated[bool, typer.Option("--spawn", help="Open the native Rerun viewer.")] = False,
    layout: Annotated[str, typer.Option(help="auto, single, side_by_side or tabs.")] = "auto",
    web_port: Annotated[int, typer.Option(help="Port of the web viewer (with --serve-web).")] = 9090,
    force: Force = False,
) -> None:
    """Build a Rerun recording of episode logs with a blueprint: cameras, 3-D scene, plots, text."""
    if serve_web + spawn > 1:
        raise UserError("choose one of --serve-web and --spawn")
    if not (save or serve_web or spawn):
        raise UserError("say where the view goes: --save OUT.rrd, --serve-web or --spawn")
    if layout not in ("auto", "single", "side_by_side", "tabs"):
        raise UserError(f"unknown layout {layout!r}: auto, single, side_by_side or tabs")
    if save is not None:
        _check_new_file(save, force, "--save")
    from ballpit.log.reader import EpisodeReader
    from ballpit.replay.view import build_view

    for path in paths:  # every log checked before anything is written
        EpisodeReader(path, recover=True)
    if save is not None and save.exists():
        save.unlink()  # --force: the old recording goes only once every log has been opened
    mode = "serve" if serve_web else "spawn" if spawn else "save"
    result = build_view(paths, save, mode, layout=layout, web_port=web_port)  # type: ignore[arg-type]
    names = ", ".join(e.prefix for e in result.episodes)
    if result.rrd is not None and save is not None:
        typer.echo(f"{result.rrd}: {len(result.episodes)} episode(s) ({names}) in {result.seconds:.2f} s")
    if result.viewer is not None:
        typer.echo(f"web viewer at {result.viewer.url} (Ctrl-C to stop)")
        try:
            result.viewer.wait()
        except KeyboardInterrupt:
            pass
        finally:
            result.viewer.close()


def _check_new_file(path: Path, force: bool, flag: str) -> None:
    """An output file: refused when it exists (unless `force`) or names a directory."""
    if path.is_dir():
        raise UserError(f"{flag} {path} is a directory: give a file name")
    if path.exists() and not force:
        raise UserError(f"{path} exists already: choose another {flag}" + (", or --force to overwrite it" if flag == "--save" else ""))


def _check_stage(stage: str) -> None:
    from ballpit.stages.names import PIPELINE

    if stage not in PIPELINE:
        raise UserError(f"unknown stage {stage!r}: one of {', '.join(PIPELINE)}")


@app.command("rerun")
def replay_rerun(
    stage: Annotated[str, typer.Argument(help="perception, grasping or kinematics.")],
    source: Annotated[Path, typer.Argument(help="An episode log, or a run directory (with --failed or --all).")],
    overrides: Overrides = None,
    out: Annotated[Path | None, typer.Option("--out", help="Derived log (one episode, must not exist) or directory (a run).")] = None,
    failed: Annotated[bool, typer.Option("--failed", help="With a run directory: re-run the failed episodes.")] = False,
    all_: Annotated[bool, typer.Option("--all", help="With a run directory: re-run every episode.")] = False,
    workers: Annotated[int, typer.Option(min=1, help="Parallel processes for a run.")] = 1,
) -> None:
    """Re-run a stage offline from the recorded inputs (recorded config + overrides) and diff.
    With a run directory, exit status 1 says that some re-runs could not be made (each is listed)."""
    _check_stage(stage)
    if source.is_dir():
        if failed == all_:
            raise UserError("with a run directory, say which episodes: --failed or --all")
        if out is not None and out.exists() and not out.is_dir():
            raise UserError(f"--out {out} is a file: give a directory for the derived logs of a run")
        from ballpit.analysis.table import episode_table, log_paths
        from ballpit.replay.rerun import rerun_batch

        paths = log_paths(source)
        if failed:
            table = episode_table(paths)
            paths = [Path(p) for p in table.loc[~table["success"], "path"]]
        results = rerun_batch(paths, stage, overrides or [], out or source / f"rerun-{stage}", workers)
        for item in results:
            verdict = "ERROR    " if item.status == "error" else "identical" if item.identical else "CHANGED  "
            typer.echo(f"{verdict} {item.status:<7} {item.source}  {item.change}")
        errors = sum(r.status == "error" for r in results)
        changed = sum(not r.identical and r.status != "error" for r in results)
        made = len(results) - errors
        typer.echo(f"\n{changed} of {made} re-runs changed their outputs" + (f"; {errors} of {len(results)} could not be made" if errors else ""))
        if errors:
            raise typer.Exit(1)
        return
    if out is None:
        raise UserError("say where the derived log goes: --out NEW.mcap")
    _check_new_file(out, False, "--out")
    from ballpit.log.reader import EpisodeReader

    EpisodeReader(source)  # a missing or damaged log is refused before the models load
    from ballpit.replay.rerun import report_lines, rerun_stage

    for line in report_lines(rerun_stage(source, stage, overrides or [], out)):
        typer.echo(line)


@app.command("resim")
def replay_resim(
    source: Annotated[Path, typer.Argument(help="An episode log.")],
    overrides: Overrides = None,
    out: Annotated[Path, typer.Option("--out", help="The re-simulated episode's log (must not exist).")] = ...,
    grasp_from: Annotated[Path | None, typer.Option("--grasp-from", help="Take the grasp from this log (e.g. a re-run).")] = None,
) -> None:
    """Re-simulate an episode from its log (same scene), optionally re-configured or with another
    log's grasp, and compare outcome and joint trajectory with the original."""
    _check_new_file(out, False, "--out")
    from ballpit.config import apply_overrides, build_config
    from ballpit.log.reader import EpisodeReader
    from ballpit.stages.preflight import check_files

    # the logs, the config and the files it names, checked before the models load
    log = EpisodeReader(source)
    if grasp_from is not None:
        EpisodeReader(grasp_from)
    check_files(build_config(apply_overrides(log.config, overrides or [])))
    from ballpit.replay.resim import resim

    for line in resim(source, overrides or [], out, grasp_from=grasp_from).lines():
        typer.echo(line)
