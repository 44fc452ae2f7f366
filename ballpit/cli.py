"""The `ballpit` command. Sub-commands map onto the package's folders (record, replay, ...).

Errors the user can act on (`ballpit.errors.UserError`) are printed on one line and exit with
status 2; anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated, Optional

import typer

from ballpit.errors import UserError

app = typer.Typer(
    help="Record, replay and analyse a Ballpit-NDF pouring pipeline (PyBullet + MCAP + Rerun).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
replay_app = typer.Typer(help="Inspect, recover and re-run recorded episode logs.", no_args_is_help=True)
config_app = typer.Typer(help="Show and check configuration.", no_args_is_help=True)
app.add_typer(replay_app, name="replay")
app.add_typer(config_app, name="config")

ConfigFiles = Annotated[Optional[list[Path]], typer.Option("--config", "-c", help="YAML config file (repeatable).")]
Overrides = Annotated[Optional[list[str]], typer.Argument(help="key=value overrides, e.g. world.num_balls=7")]


@config_app.command("show")
def config_show(overrides: Overrides = None, config: ConfigFiles = None) -> None:
    """Print the resolved config (defaults, then YAML files, then overrides) as YAML."""
    import yaml

    from ballpit.config import load_config

    cfg = load_config(config or [], overrides or [])
    typer.echo(yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False).rstrip())


@replay_app.command("info")
def replay_info(path: Annotated[Path, typer.Argument(help="An episode log (.mcap).")]) -> None:
    """Print the episode card, topics with message counts and time ranges, and completeness."""
    from ballpit.log.reader import EpisodeReader

    log = EpisodeReader(path, recover=True)
    card = log.card
    typer.echo(f"file      {path}")
    status = "complete" if log.complete else f"TRUNCATED (recovered what precedes: {log.recovery_note})"
    typer.echo(f"status    {status}")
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


@replay_app.command("recover")
def replay_recover(
    broken: Annotated[Path, typer.Argument(help="A log cut short (the writer was killed).")],
    fixed: Annotated[Path, typer.Argument(help="Where to write the valid file (must not exist).")],
) -> None:
    """Write a valid, complete log holding every message of the broken file's completed chunks."""
    from ballpit.log.recover import recover

    report = recover(broken, fixed)
    state = "was truncated" if report.was_truncated else "was complete already"
    typer.echo(f"{fixed}: {report.messages} messages, {report.metadata} metadata, {report.attachments} attachments ({broken} {state})")


@replay_app.command("view")
def replay_view(
    paths: Annotated[list[Path], typer.Argument(help="One or more episode logs (an episode and its re-run, or many failures).")],
    save: Annotated[Optional[Path], typer.Option("--save", help="Write the Rerun recording (.rrd) here.")] = None,
    serve_web: Annotated[bool, typer.Option("--serve-web", help="Serve the web viewer on 127.0.0.1 until Ctrl-C.")] = False,
    spawn: Annotated[bool, typer.Option("--spawn", help="Open the native Rerun viewer.")] = False,
    layout: Annotated[str, typer.Option(help="auto, single, side_by_side or tabs.")] = "auto",
    web_port: Annotated[int, typer.Option(help="Port of the web viewer (with --serve-web).")] = 9090,
) -> None:
    """Build a Rerun recording of episode logs with a blueprint: cameras, 3-D scene, plots, text."""
    from ballpit.replay.view import build_view

    if serve_web + spawn > 1:
        raise UserError("choose one of --serve-web and --spawn")
    if not (save or serve_web or spawn):
        raise UserError("say where the view goes: --save OUT.rrd, --serve-web or --spawn")
    if layout not in ("auto", "single", "side_by_side", "tabs"):
        raise UserError(f"unknown layout {layout!r}: auto, single, side_by_side or tabs")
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


def main(argv: list[str] | None = None) -> None:
    try:
        app(args=argv, prog_name="ballpit", standalone_mode=True)
    except UserError as err:
        typer.echo(f"ballpit: error: {err}", err=True)
        sys.exit(err.exit_code)


if __name__ == "__main__":
    main()
