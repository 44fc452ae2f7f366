"""`ballpit replay ...`: inspect, recover, view, re-run and re-simulate episode logs."""

from __future__ import annotations

import os
import shlex
from pathlib import Path
from typing import Annotated

import typer

from ballpit.cli.common import (
    PER_EPISODE,
    ExecutorKind,
    Force,
    Overrides,
    RayAddress,
    check_output,
    given_keys,
    refuse_keys,
    setting,
    split_settings,
)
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


def recovered_path(broken: Path, out: str) -> Path:
    """Where `replay recover` writes: FIXED itself, or a file of BROKEN's name in the folder FIXED
    names: an existing folder (as `cp` takes it), or a name ending in / (which `Path` would drop;
    the folder is made if need be, as other outputs' folders are)."""
    if not out:
        raise UserError("FIXED is empty: give the path of the file to write")
    if out.endswith(("/", os.sep)) or Path(out).is_dir():
        return Path(out) / broken.name
    return Path(out)


@app.command("recover")
def replay_recover(
    broken: Annotated[Path, typer.Argument(help="A log cut short (the writer was killed).")],
    out: Annotated[str, typer.Argument(metavar="FIXED", help="Where to write the valid file (must not exist); a folder "
                                        "(existing, or named with a trailing /): the file goes into it, under BROKEN's name.")],
) -> None:
    """Write a valid, complete log holding every message of the broken file's completed chunks."""
    from ballpit.log.recover import recover

    fixed = recovered_path(broken, out)
    check_output(fixed, "FIXED")
    report = recover(broken, fixed)
    for damage in report.dropped:
        typer.echo(f"dropped: {damage.describe()}")
    state = {"damaged": "was damaged", "cut short": f"was {report.stopped_by}", "intact": "was complete and intact"}[report.state]
    typer.echo(f"{fixed}: {report.messages} messages, {report.metadata} metadata, {report.attachments} attachments ({broken} {state})")


MAX_VIEWED = 24  # episodes in one recording unless --max-episodes says otherwise


def _run_selection(paths: list[Path], failed: bool, all_: bool, episodes: str | None, mode: str | None,
                   object_class: str | None, max_episodes: int) -> tuple[list[Path], str]:
    """The logs `replay view` shows: the files given, or the episodes chosen from one run."""
    from ballpit.analysis.select import select_episodes, selection

    runs = [p for p in paths if p.is_dir()]
    asked = failed or all_ or episodes is not None or mode is not None or object_class is not None
    if not runs:
        if asked:
            raise UserError("--failed, --all, --episodes, --mode and --class choose episodes of a run directory")
        return paths, ""
    if len(paths) > 1:
        raise UserError(f"{runs[0]} is a run directory: view one run's episodes (or give episode logs only)")
    chosen = selection(failed, all_, episodes, mode, object_class)
    table = select_episodes(runs[0], chosen)
    if len(table) > max_episodes:
        raise UserError(f"{len(table)} episodes of {runs[0]} selected ({chosen.describe()}): one recording shows at most "
                        f"{max_episodes} (--max-episodes); narrow it with --mode, --class or --episodes")
    return [Path(p) for p in table["path"]], f"{chosen.describe()} of {runs[0]}"


@app.command("view")
def replay_view(
    paths: Annotated[list[Path], typer.Argument(help="Episode logs (an episode and its re-run, or many failures), or one run directory.")],
    save: Annotated[Path | None, typer.Option("--save", help="Write the Rerun recording (.rrd) here (must not exist).")] = None,
    serve_web: Annotated[bool, typer.Option("--serve-web", help="Serve the web viewer on 127.0.0.1 until Ctrl-C.")] = False,
    spawn: Annotated[bool, typer.Option("--spawn", help="Open the native Rerun viewer.")] = False,
    layout: Annotated[str, typer.Option(help="auto, single, side_by_side or tabs.")] = "auto",
    failed: Annotated[bool, typer.Option("--failed", help="With a run directory: its failed episodes.")] = False,
    all_: Annotated[bool, typer.Option("--all", help="With a run directory: every episode.")] = False,
    episodes: Annotated[str | None, typer.Option("--episodes", help="With a run directory: these episode ids (ID,ID,...).")] = None,
    mode: Annotated[str | None, typer.Option("--mode", help="Only failures of this primary failure mode (alone: --failed too).")] = None,
    object_class: Annotated[str | None, typer.Option("--class", help="Only episodes of this object class.")] = None,
    max_episodes: Annotated[int, typer.Option(min=1, help="The most episodes one recording shows.")] = MAX_VIEWED,
    web_port: Annotated[int | None, typer.Option(min=1, max=65535, help="Port of the web viewer (with --serve-web; default: a free one).")] = None,
    grpc_port: Annotated[int | None, typer.Option(min=1, max=65535, help="Port of the viewer's gRPC proxy (default: a free one; 9876 with --spawn).")] = None,
    force: Force = False,
) -> None:
    """Build a Rerun recording of episode logs with a blueprint: cameras, 3-D scene, plots, text,
    and the failure-mode verdict of each (marked on the timeline, its evidence drawn). A run's
    episodes go one tab each, titled with the episode id and its verdict."""
    if serve_web + spawn > 1:
        raise UserError("choose one of --serve-web and --spawn")
    if not (save or serve_web or spawn):
        raise UserError("say where the view goes: --save OUT.rrd, --serve-web or --spawn")
    if layout not in ("auto", "single", "side_by_side", "tabs"):
        raise UserError(f"unknown layout {layout!r}: auto, single, side_by_side or tabs")
    if save is not None:
        # first what no --force lifts: its advice would lead to another refusal
        if save.suffix != ".rrd":  # e.g. a log's name: --force would have overwritten it
            raise UserError(f"--save {save}: use a .rrd file name (a Rerun recording)")
        check_output(save, "--save", new=True, force=force)
    from ballpit.log.reader import EpisodeReader
    from ballpit.replay.view import build_view
    from ballpit.replay.view.server import stop_on_signals

    logs, chosen = _run_selection(paths, failed, all_, episodes, mode, object_class, max_episodes)
    if serve_web:  # before the recording is made: a busy port would serve another program's page
        from ballpit.replay.view.server import check_ports_free

        check_ports_free(web_port, grpc_port)
    if save is not None and save.exists() and any(save.samefile(log) for log in logs if Path(log).exists()):
        raise UserError(f"--save {save} is one of the logs viewed: give the recording another name")
    if layout == "single" and len(logs) > 1:
        raise UserError(f"--layout single shows one episode, and {len(logs)} were given: choose auto, side_by_side or tabs")
    for path in logs:  # every log checked before anything is written
        EpisodeReader(path, recover=True)
    # --force: the old recording is replaced only once the new one is complete (`build_view`)
    mode_ = "serve" if serve_web else "spawn" if spawn else "save"
    with stop_on_signals():  # SIGTERM, SIGHUP: the web viewer is stopped and its files removed, as on Ctrl-C
        result = build_view(logs, save, mode_, layout=layout, web_port=web_port, grpc_port=grpc_port)  # type: ignore[arg-type]
        names = ", ".join(e.title for e in result.episodes)
        if result.rrd is not None and save is not None:
            typer.echo(f"{result.rrd}: {len(result.episodes)} episode(s) ({names}) in {result.seconds:.2f} s")
        if chosen:
            typer.echo(f"viewing {len(logs)} episode(s): {chosen}")
        if result.viewer is not None:
            with result.viewer as viewer:
                typer.echo(f"web viewer at {viewer.url} (Ctrl-C to stop)")
                viewer.wait()


def _check_stage(stage: str) -> None:
    from ballpit.stages.names import PIPELINE, SECOND_LOOK

    if stage not in (*PIPELINE, *SECOND_LOOK):
        raise UserError(f"unknown stage {stage!r}: one of {', '.join((*PIPELINE, *SECOND_LOOK))}")


def _check_stage_files(stage: str, paths: list[Path], overrides: list[str]) -> None:
    """The files the stage loads, as the first log's config with the overrides names them, are
    refused at once (`check_stage_files`) rather than by every re-run of the batch; a first log
    that cannot be read is left to its own re-run's line."""
    from ballpit.log.reader import EpisodeReader
    from ballpit.replay.overrides import stage_overrides
    from ballpit.replay.rerun import episode_config
    from ballpit.stages.preflight import check_stage_files

    if not paths:
        return
    try:
        config = episode_config(EpisodeReader(paths[0]), stage_overrides(stage, overrides))
    except UserError:
        return
    check_stage_files(stage, config)


@app.command("rerun")
def replay_rerun(
    stage: Annotated[str, typer.Argument(help="perception, grasping or kinematics; held or repour (the second look).")],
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
    from ballpit.replay.overrides import stage_overrides

    stage_overrides(stage, overrides or [])  # a mistyped key refused before the pipeline is imported
    if source.is_dir():
        if failed == all_:
            raise UserError("with a run directory, say which episodes: --failed or --all")
        check_output(out or source / f"rerun-{stage}", "--out", directory=True)
        from ballpit.analysis.select import Selection, select_episodes
        from ballpit.analysis.table import log_paths
        from ballpit.replay.rerun import rerun_batch

        # --all reads no log here (each re-run opens its own); --failed reads the index or the logs
        paths = [Path(p) for p in select_episodes(source, Selection("failed"))["path"]] if failed else log_paths(source)
        _check_stage_files(stage, paths, overrides or [])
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
    if failed or all_:  # they were ignored: one log is one episode
        raise UserError(f"{'--failed' if failed else '--all'} chooses episodes of a run directory; {source} is one "
                        "episode's log")
    if out is None:
        raise UserError("say where the derived log goes: --out NEW.mcap")
    check_output(out, "--out", new=True)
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
    check_output(out, "--out", new=True)
    refuse_keys(given_keys([], overrides or []), PER_EPISODE, "comes from the recorded episode: resim re-simulates its scene")
    from ballpit.config import apply_overrides, as_recorded, build_config
    from ballpit.log.reader import EpisodeReader
    from ballpit.stages.preflight import check_files

    # the logs, the config and the files it names, checked before the models load
    log = EpisodeReader(source)
    if grasp_from is not None:
        EpisodeReader(grasp_from)
    check_files(build_config(apply_overrides(as_recorded(log.config), overrides or [])))
    from ballpit.replay.resim import resim

    for line in resim(source, overrides or [], out, grasp_from=grasp_from).lines():
        typer.echo(line)




WHATIF_SETTINGS = {"executor", "workers", "ray_address"}


@app.command("whatif", context_settings={"allow_extra_args": True})
def replay_whatif(
    source: Annotated[Path, typer.Argument(help="A recorded run directory.")],
    args: Annotated[list[str] | None, typer.Argument(help="key=value config overrides, and executor=process|ray|serial workers=N ray_address=ADDR.")] = None,
    out: Annotated[Path, typer.Option("--out", help="The new run directory (resumed when it holds this same what-if).")] = ...,
    failed: Annotated[bool, typer.Option("--failed", help="Only the source run's failed episodes.")] = False,
    all_: Annotated[bool, typer.Option("--all", help="Every episode of the source run (the default).")] = False,
    episodes: Annotated[str | None, typer.Option("--episodes", help="These episode ids (ID,ID,...).")] = None,
    mode: Annotated[str | None, typer.Option("--mode", help="Only failures of this primary failure mode.")] = None,
    object_class: Annotated[str | None, typer.Option("--class", help="Only episodes of this object class.")] = None,
    grasp_from: Annotated[Path | None, typer.Option("--grasp-from", help="Take each episode's grasp from this run (same episode id).")] = None,
    perception_from: Annotated[Path | None, typer.Option("--perception-from", help="Take each episode's perception from this run.")] = None,
    rerun_from: Annotated[str | None, typer.Option("--from", help="Run the stages again from this one on, whatever the change touches.")] = None,
    workers: Annotated[int | None, typer.Option(min=1, help="Parallel workers (the executor's default: one per core).")] = None,
    executor: ExecutorKind = None,
    ray_address: RayAddress = None,
) -> None:
    """Evaluate a recorded run again with a change: the stages the change does not touch are
    reused from the logs, the others run again, every episode is re-simulated from its recorded
    scene, checked against its source (identical, changed, or diverged), and written as a run."""
    from ballpit.analysis.select import Selection, selection
    from ballpit.record.executors import make_executor

    check_output(out, "--out", directory=True)
    settings, overrides = split_settings(args or [], WHATIF_SETTINGS, "what-if")
    refuse_keys(given_keys([], overrides), PER_EPISODE, "comes from each recorded episode: a what-if re-simulates its scene")
    chosen = (selection(failed, all_, episodes, mode, object_class) if (failed or episodes is not None or mode or all_)
              else Selection("all", object_class=object_class))  # --episodes "" names none: refused there
    run_executor = make_executor(setting(settings, "executor", "--executor", executor) or "process",
                                 setting(settings, "workers", "--workers", workers, int),
                                 setting(settings, "ray_address", "--ray-address", ray_address))
    if (source / "episodes").is_dir() and out.resolve().is_relative_to(source.resolve()):  # a run nested in its source's files
        raise UserError(f"--out {out} lies inside the source run {source}: give the what-if a folder of its own")
    from ballpit.replay.whatif import summary_lines, unfinished_note, whatif_run

    note = unfinished_note(source) if chosen.which != "episodes" else None  # named ones are there, or refused
    if note:
        typer.echo(note, err=True)
    takes = {stage: run for stage, run in (("grasping", grasp_from), ("perception", perception_from)) if run is not None}
    index = whatif_run(source, overrides, out, chosen, takes=takes, rerun_from=rerun_from, executor=run_executor)
    for line in summary_lines(index):
        typer.echo(line)
    q = lambda path: shlex.quote(str(path))  # noqa: E731 (a path with spaces must paste as one word)
    typer.echo(f"run: {out} (index {out / 'index.parquet'}); compare: ballpit analysis compare {q(source)} {q(out)} "
               f"--out {q(out / 'compare')}")
