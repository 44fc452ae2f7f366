"""`ballpit main`, `ballpit record ...` and `ballpit evaluate`: commands that record episodes."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from ballpit.cli.common import ConfigFiles, Overrides
from ballpit.errors import UserError

app = typer.Typer(help="Record episodes: evaluations and scripted demonstrations.", no_args_is_help=True)


MAIN_CLASSES = ("mug", "basket", "bowl")



def main_job(
    out: Annotated[Path, typer.Option(help="Run directory.")] = Path("runs/main"),
    seed: Annotated[int, typer.Option(help="Seed of the episodes.")] = 0,
    overrides: Overrides = None,
    config: ConfigFiles = None,
) -> None:
    """The main job: one evaluation episode per class on the embedded defaults, then where the logs are."""
    from ballpit.config import load_config
    from ballpit.record.run import eval_specs, record_run
    from ballpit.replay.view import build_view

    cfg = load_config(config or [], overrides or [])
    specs = [s for cls in MAIN_CLASSES for s in eval_specs(cls, 1, seed)]
    index = record_run(out, cfg, specs)
    _print_outcomes(out, index)
    logs = [out / p for p in index["path"]]
    rrd = out / "main.rrd"
    if rrd.exists():
        rrd.unlink()  # derived from the logs, rebuilt every time
    build_view(logs, rrd, "save")
    typer.echo(f"Rerun recording of the {len(logs)} episodes: {rrd}  (open it with: rerun {rrd})")


def _print_outcomes(out: Path, index) -> None:
    from ballpit.analysis.table import episode_table

    table = episode_table([out / p for p in index["path"]])
    for row in table.itertuples():
        verdict = "success" if row.success else f"FAILED ({row.failure_mode})"
        typer.echo(f"{row.episode_id:<28} {row.object_class:<7} {verdict:<34} {row.path}")
    typer.echo(f"\n{_summary(table)}; index: {out / 'index.parquet'}")
    if len(table):
        first = table.iloc[0]["path"]
        typer.echo(f"inspect one in Rerun:  ballpit replay view {first} --save {Path(first).with_suffix('.rrd')}")


def _summary(table) -> str:
    """How many succeeded, and how many scenes could not be made (those are failures too)."""
    line = f"{int(table['success'].sum())}/{len(table)} succeeded"
    invalid = int((table["failure_mode"] == "scene_invalid").sum())
    return line + (f" ({invalid} failed as scene_invalid: the scene could not be made)" if invalid else "")


@app.command("eval")
def record_eval(
    object_class: Annotated[str, typer.Option("--object", help="mug, basket or bowl.")],
    episodes: Annotated[int, typer.Option("--episodes", min=1, help="How many episodes.")] = 1,
    seed: Annotated[int, typer.Option("--seed", min=0, help="Seed of the run: episodes derive theirs from it.")] = 0,
    out: Annotated[Path, typer.Option("--out", help="Run directory (resumed when it exists).")] = Path("runs/eval"),
    overrides: Overrides = None,
    config: ConfigFiles = None,
) -> None:
    """Record evaluation episodes on held-out instances; resumes an interrupted run."""
    from ballpit.config import load_config
    from ballpit.record.run import eval_specs, record_run

    cfg = load_config(config or [], overrides or [])
    index = record_run(out, cfg, eval_specs(object_class, episodes, seed))
    _print_outcomes(out, index)


@app.command("demos")
def record_demos_cmd(
    n: Annotated[int, typer.Option("--n", min=1, help="How many demonstrations to keep.")] = 10,
    out: Annotated[Path, typer.Option("--out", help="Directory for the demo logs and the demo set.")] = Path("runs/demos"),
    overrides: Overrides = None,
    config: ConfigFiles = None,
) -> None:
    """Record scripted demonstrations (mug handles by default; demo.target=rim for rims)."""
    from ballpit.config import load_config
    from ballpit.record.demos import record_demos

    cfg = load_config(config or [], [f"demo.num_demos={n}", *(overrides or [])])
    path, kept, attempts = record_demos(out, cfg)
    typer.echo(f"{kept} of {attempts} attempts held; demo set: {path} (use it with grasping.demos={path})")


EVALUATION_KEYS = {"classes", "episodes", "seed", "executor", "workers", "ray_address"}


def _split_evaluation_args(args: list[str]) -> tuple[dict[str, str], list[str]]:
    """Bare `key=value` arguments naming evaluation settings, and the config overrides."""
    settings, overrides = {}, []
    for arg in args:
        key, sep, value = arg.partition("=")
        if sep and "." not in key and key in EVALUATION_KEYS:
            settings[key] = value
        elif sep and "." not in key:
            raise UserError(f"unknown evaluation setting {key!r} (known: {', '.join(sorted(EVALUATION_KEYS))}); config keys have dots")
        else:
            overrides.append(arg)
    return settings, overrides


def evaluate(
    args: Annotated[list[str] | None, typer.Argument(help="classes=mug,basket,bowl episodes=100 seed=0 executor=process|ray|serial workers=N ray_address=ADDR, and config key=value overrides.")] = None,
    out: Annotated[Path, typer.Option("--out", help="Run directory (resumed when it exists).")] = Path("runs/evaluation"),
) -> None:
    """The paper's protocol: held-out instances, random yaw, balls dropped from random heights,
    40 s, per class; in parallel, resumable, with the report at the end."""
    from ballpit.config import load_config
    from ballpit.record.executors import make_executor

    settings, overrides = _split_evaluation_args(args or [])
    classes = [c for c in settings.get("classes", "mug,basket,bowl").split(",") if c]
    try:
        episodes, seed = int(settings.get("episodes", 100)), int(settings.get("seed", 0))
        workers = int(settings["workers"]) if "workers" in settings else None  # the executor's default
    except ValueError as err:
        raise UserError(f"evaluation setting: {err}") from None
    cfg = load_config([], overrides)
    # before the heavy imports below: a wrong executor setting is refused at once
    executor = make_executor(settings.get("executor", "process"), workers, settings.get("ray_address"))

    from ballpit.analysis.report import render_report
    from ballpit.analysis.table import episode_table
    from ballpit.record.run import eval_specs, record_run

    specs = [s for cls in classes for s in eval_specs(cls, episodes, seed)]
    record_run(out, cfg, specs, executor=executor)
    table = episode_table(out)
    typer.echo(_summary(table))
    typer.echo(f"report: {render_report(table, out, out / 'report')}")


