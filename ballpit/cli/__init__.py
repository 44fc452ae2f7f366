"""The `ballpit` command. Sub-commands map onto the package's folders (record, replay, ...), one
module each here.

Errors the user can act on (`ballpit.errors.UserError`) are printed on one line and exit with
status 2; anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import os
import sys

import typer

from ballpit.cli import analysis, config, record, replay, training
from ballpit.errors import UserError

app = typer.Typer(
    help="Record, replay and analyse a Ballpit-NDF pouring pipeline (PyBullet + MCAP + Rerun).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
app.command("main")(record.main_job)
app.command("evaluate", context_settings={"allow_extra_args": True})(record.evaluate)
app.add_typer(record.app, name="record")
app.add_typer(replay.app, name="replay")
app.add_typer(analysis.app, name="analysis")
app.add_typer(training.datasets_app, name="datasets")
app.add_typer(training.train_app, name="train")
app.add_typer(config.app, name="config")


def _import_pybullet_quietly() -> None:
    """pybullet prints its build time on stderr when imported; import it once with stderr
    closed, so that the command's stderr holds only what it has to say."""
    saved, devnull = os.dup(2), os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 2)
    try:
        import pybullet  # noqa: F401
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(devnull)


def main(argv: list[str] | None = None) -> None:
    _import_pybullet_quietly()
    try:
        app(args=argv, prog_name="ballpit", standalone_mode=True)
    except UserError as err:
        typer.echo(f"ballpit: error: {err}", err=True)
        sys.exit(err.exit_code)


if __name__ == "__main__":
    main()
