"""The `ballpit` command. Sub-commands map onto the package's folders (record, replay, ...), one
module each here.

Errors the user can act on (`ballpit.errors.UserError`) are printed on one line and exit with
status 2; so are the operating system's refusals (`OSError`: a full disk, a read-only or missing
directory, a name too long, no permission), which say which file and why. Anything else is a
bug: it is said on one line too, with the file its traceback was written to (exit status 1), so
that no traceback reaches a user and none is lost; `BALLPIT_TRACEBACK=1` lets it propagate
instead, for a debugger.
"""

from __future__ import annotations

import os
import sys
import tempfile
import time
import traceback
from pathlib import Path

import typer

from ballpit import allocator
from ballpit.cli import analysis, config, record, replay, training
from ballpit.errors import UserError
from ballpit.record.quiet import import_pybullet_quietly

# The base of click's errors (bad or missing parameters, unknown commands), as the click that this
# typer uses has it (typer 0.29 carries its own copy of click, and does not export the base).
_CLICK_ERROR = next(c for c in typer.BadParameter.__mro__ if c.__name__ == "ClickException")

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


def main(argv: list[str] | None = None) -> None:
    import_pybullet_quietly()
    try:
        allocator.tune()  # this process's malloc; worker processes tune their own
        # Not standalone: click's own errors (a bad flag value, a missing option) come here, to be
        # said on one line like every other error, instead of in a usage box.
        code = app(args=argv, prog_name="ballpit", standalone_mode=False)
    except _CLICK_ERROR as err:
        ctx = getattr(err, "ctx", None)
        if type(err).__name__ == "NoArgsIsHelpError" and ctx is not None:
            typer.echo(ctx.get_help())  # `ballpit record` alone: its help, as always
            sys.exit(2)
        where = f" (see `{ctx.command_path} --help`)" if ctx is not None else ""
        message = " ".join(err.format_message().split()).rstrip(".")
        typer.echo(f"ballpit: error: {message}{where}", err=True)
        sys.exit(err.exit_code)
    except typer.Abort:
        typer.echo("ballpit: aborted", err=True)
        sys.exit(1)
    except UserError as err:
        typer.echo(f"ballpit: error: {err}", err=True)
        sys.exit(err.exit_code)
    except OSError as err:  # the system refused a file operation: the user can act on it
        if os.environ.get("BALLPIT_TRACEBACK"):
            raise
        typer.echo(f"ballpit: error: {os_error_message(err)}", err=True)
        sys.exit(UserError.exit_code)
    except Exception as err:  # noqa: BLE001 (a bug: one line and a file, never a traceback on screen)
        if os.environ.get("BALLPIT_TRACEBACK"):
            raise
        report = _save_traceback(sys.argv[1:] if argv is None else argv)
        first = str(err).splitlines()[0] if str(err) else ""
        typer.echo(f"ballpit: internal error: {type(err).__name__}: {first} (a bug in ballpit; its traceback is in "
                   f"{report}; please report it)", err=True)
        sys.exit(1)
    if code == 130:
        typer.echo("ballpit: interrupted", err=True)
    if code:
        sys.exit(code)


def os_error_message(err: OSError) -> str:
    """One line for an operating-system error: the file(s) it names and the system's reason."""
    reason = err.strerror or str(err) or type(err).__name__
    names = [str(n) for n in (err.filename, err.filename2) if n is not None]
    line = f"{' -> '.join(names)}: {reason}" if names else reason
    cache = os.environ.get("BALLPIT_CACHE_DIR")
    if cache and any(_within(name, cache) for name in names):  # a path the user set, but not on the command line
        line += f" (the cache directory BALLPIT_CACHE_DIR={cache})"
    return line


def _within(name: str, folder: str) -> bool:
    try:
        return Path(name).resolve().is_relative_to(Path(folder).resolve())
    except (OSError, ValueError):
        return False


def _save_traceback(argv: list[str]) -> Path:
    """Write the exception being handled, with the command line, to a new file; return its path."""
    folder = Path(os.environ.get("BALLPIT_CRASH_DIR") or tempfile.gettempdir())
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd, name = tempfile.mkstemp(prefix=f"ballpit-crash-{time.strftime('%Y%m%d-%H%M%S')}-", suffix=".txt",
                                    dir=folder)
    except OSError:
        fd, name = tempfile.mkstemp(prefix="ballpit-crash-", suffix=".txt")
    with os.fdopen(fd, "w") as f:
        f.write(f"ballpit {' '.join(argv)}\n\n{traceback.format_exc()}")
    return Path(name)


if __name__ == "__main__":
    main()
