"""`ballpit main`, `ballpit record ...` and `ballpit evaluate`: commands that record episodes.

One style for all of them: what to run as flags (`--object`/`--classes`, `--episodes`, `--seed`,
`--workers`, `--out`), how as YAML files (`-c`, in order) and then `key=value` overrides. A flag
and a config key that say the same thing must agree. `evaluate` also takes its settings as bare
words (`classes=mug episodes=100 seed=0 workers=2`), as it always has; a word and a flag for the
same setting must agree too. Everything that can be checked is checked before the run directory
is made (`ballpit.record.run.record_run`).
"""

from __future__ import annotations

import shlex
from pathlib import Path
from typing import Annotated

import typer

from ballpit.cli.common import (
    PER_EPISODE,
    ConfigFiles,
    ExecutorKind,
    Overrides,
    RayAddress,
    check_output,
    given_keys,
    refuse_disagreement,
    refuse_keys,
    refuse_run_folder,
    setting,
    split_settings,
)
from ballpit.errors import UserError

app = typer.Typer(help="Record episodes: evaluations and scripted demonstrations.", no_args_is_help=True)


MAIN_CLASSES = ("mug", "basket", "bowl")


def _run_config(config: list[Path], overrides: list[str]):
    """The config of a run: each episode sets its own container, so config keys that would say
    otherwise are refused rather than silently overridden."""
    from ballpit.config import load_config

    refuse_keys(given_keys(config, overrides), PER_EPISODE, "is set per episode by the run (--object / --classes)")
    return load_config(config, overrides)


def _say_plan(plan) -> None:
    if plan.note():
        typer.echo(plan.note(), err=True)


def main_job(
    out: Annotated[Path, typer.Option(help="Run directory.")] = Path("runs/main"),
    seed: Annotated[int, typer.Option(help="Seed of the episodes.")] = 0,
    overrides: Overrides = None,
    config: ConfigFiles = None,
) -> None:
    """The main job: one evaluation episode per class on the embedded defaults, then where the logs are."""
    from ballpit.record.run import eval_specs, record_run
    from ballpit.replay.view import build_view

    check_output(out, "--out", directory=True)
    rrd = out / "main.rrd"
    if rrd.exists() and not (out / "run.json").is_file():  # not a recording this command made: not its to replace
        raise UserError(f"--out {out} holds a main.rrd but no run (no run.json): choose another --out")
    cfg = _run_config(config or [], overrides or [])
    specs = [s for cls in MAIN_CLASSES for s in eval_specs(cls, 1, seed)]
    index = record_run(out, cfg, specs, on_plan=_say_plan)
    _print_outcomes(out, index)
    logs = [out / p for p in index["path"]]
    if rrd.exists():
        rrd.unlink()  # derived from the run's logs, like its index: rebuilt every time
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
        first = table.iloc[0]["path"]  # the recording beside the run's episodes/, not in it (`check_not_in_run`)
        rrd = out / f"{Path(first).stem}.rrd"
        typer.echo(f"inspect one in Rerun:  ballpit replay view {shlex.quote(str(first))} --save {shlex.quote(str(rrd))}")


def _summary(table) -> str:
    """How many succeeded, and how many scenes could not be made (those are failures too)."""
    if table.empty:
        return "0/0 succeeded"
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
    from ballpit.record.run import eval_specs, record_run

    check_output(out, "--out", directory=True)
    cfg = _run_config(config or [], overrides or [])
    index = record_run(out, cfg, eval_specs(object_class, episodes, seed, split=cfg.world.object_split), on_plan=_say_plan)
    _print_outcomes(out, index)


@app.command("demos")
def record_demos_cmd(
    n: Annotated[int | None, typer.Option("--n", min=1, help="How many demonstrations to keep (demo.num_demos; default 10).")] = None,
    out: Annotated[Path, typer.Option("--out", help="Directory for the demo logs and the demo set (must not hold either).")] = Path("runs/demos"),
    overrides: Overrides = None,
    config: ConfigFiles = None,
) -> None:
    """Record scripted demonstrations (mug handles by default; demo.target=rim for rims)."""
    from ballpit.config import load_config
    from ballpit.record.demos import record_demos

    overrides = overrides or []
    if n is not None:
        refuse_disagreement(given_keys(config or [], overrides), "demo.num_demos", n, f"--n {n}")
        overrides = [*overrides, f"demo.num_demos={n}"]
    check_output(out, "--out", directory=True)
    refuse_run_folder(out, "the demos")  # their logs would join that run's episodes
    cfg = load_config(config or [], overrides)
    path, kept, attempts = record_demos(out, cfg)
    typer.echo(f"{kept} of {attempts} attempts held; demo set: {path} (use it with grasping.demos={path})")
    if kept < cfg.demo.num_demos:  # a smaller set than asked for, made without a word before
        typer.echo(f"warning: the set holds {kept} of the {cfg.demo.num_demos} demonstrations asked for: "
                   f"demo.max_attempts={cfg.demo.max_attempts} ran out (raise it for more)", err=True)


EVALUATION_KEYS = {"classes", "episodes", "seed", "executor", "workers", "ray_address"}


def evaluate(
    args: Annotated[list[str] | None, typer.Argument(help="Config key=value overrides; evaluation settings may also be given as "
                                                          "classes=... episodes=... seed=... executor=... workers=... ray_address=...")] = None,
    out: Annotated[Path, typer.Option("--out", help="Run directory (resumed when it exists).")] = Path("runs/evaluation"),
    classes: Annotated[str | None, typer.Option("--classes", help="Comma-separated classes (default mug,basket,bowl).")] = None,
    episodes: Annotated[int | None, typer.Option("--episodes", help="Episodes per class (default 100).")] = None,
    seed: Annotated[int | None, typer.Option("--seed", help="Seed of the run (default 0).")] = None,
    executor: ExecutorKind = None,
    workers: Annotated[int | None, typer.Option("--workers", help="Parallel workers (default: one per core / Ray CPU).")] = None,
    ray_address: RayAddress = None,
    config: ConfigFiles = None,
) -> None:
    """The paper's protocol: held-out instances, random yaw, balls dropped from random heights,
    40 s, per class; in parallel, resumable, with the report (in OUT/report) at the end."""
    from ballpit.record.executors import make_executor

    words, overrides = split_settings(args or [], EVALUATION_KEYS, "evaluation")
    named = setting(words, "classes", "--classes", classes)
    label = f"--classes {named!r}" if classes is not None else f"classes={named}"  # as typed
    class_list = [c.strip() for c in ("mug,basket,bowl" if named is None else named).split(",")]
    if class_list == [""]:
        class_list = []  # "" names none: refused below
    elif "" in class_list:
        raise UserError(f"{label} has an empty name in it (comma-separated names: mug,basket,bowl)")
    twice = sorted({c for c in class_list if class_list.count(c) > 1})
    if twice:  # each class's episodes would be planned (and counted) twice under the same ids
        raise UserError(f"{label} names {', '.join(twice)} more than once")
    n = setting(words, "episodes", "--episodes", episodes, int)
    run_seed = setting(words, "seed", "--seed", seed, int)
    kind = setting(words, "executor", "--executor", executor) or "process"
    ray = setting(words, "ray_address", "--ray-address", ray_address)
    workers = setting(words, "workers", "--workers", workers, int)  # None: the executor's default
    n, run_seed = 100 if n is None else n, 0 if run_seed is None else run_seed
    if not class_list:
        raise UserError("classes: name at least one class")
    check_output(out, "--out", directory=True)
    cfg = _run_config(config or [], overrides)
    # before the heavy imports below (the simulator, torch, open3d): a wrong executor setting is refused at once
    run_executor = make_executor(kind, workers, ray)
    from ballpit.record.run import eval_specs

    specs = [s for cls in class_list for s in eval_specs(cls, n, run_seed, split=cfg.world.object_split)]

    from ballpit.analysis.report import render_report
    from ballpit.analysis.table import episode_table
    from ballpit.record.run import record_run

    record_run(out, cfg, specs, executor=run_executor, on_plan=_say_plan)
    table = episode_table(out)  # the report's table: failure modes, scene_invalid counted
    typer.echo(_summary(table))
    typer.echo(f"report: {render_report(table, out, out / 'report')}")
