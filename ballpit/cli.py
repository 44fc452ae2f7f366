"""The `ballpit` command. Sub-commands map onto the package's folders (record, replay, ...).

Errors the user can act on (`ballpit.errors.UserError`) are printed on one line and exit with
status 2; anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Annotated

import typer

from ballpit.errors import UserError

app = typer.Typer(
    help="Record, replay and analyse a Ballpit-NDF pouring pipeline (PyBullet + MCAP + Rerun).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
record_app = typer.Typer(help="Record episodes: evaluations and scripted demonstrations.", no_args_is_help=True)
replay_app = typer.Typer(help="Inspect, recover, view and re-run recorded episode logs.", no_args_is_help=True)
analysis_app = typer.Typer(help="Failure-mode analysis of recorded runs (pandas).", no_args_is_help=True)
datasets_app = typer.Typer(help="Data sets: the occupancy training shapes.", no_args_is_help=True)
train_app = typer.Typer(help="Train models: the L-NDF occupancy network.", no_args_is_help=True)
config_app = typer.Typer(help="Show and check configuration.", no_args_is_help=True)
app.add_typer(record_app, name="record")
app.add_typer(replay_app, name="replay")
app.add_typer(analysis_app, name="analysis")
app.add_typer(datasets_app, name="datasets")
app.add_typer(train_app, name="train")
app.add_typer(config_app, name="config")

ConfigFiles = Annotated[list[Path] | None, typer.Option("--config", "-c", help="YAML config file (repeatable).")]
Overrides = Annotated[list[str] | None, typer.Argument(help="key=value overrides, e.g. world.num_balls=7")]


MAIN_CLASSES = ("mug", "basket", "bowl")


@app.command("main")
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
    typer.echo(f"\n{int(table['success'].sum())}/{len(table)} succeeded; index: {out / 'index.parquet'}")
    if len(table):
        first = table.iloc[0]["path"]
        typer.echo(f"inspect one in Rerun:  ballpit replay view {first} --save {Path(first).with_suffix('.rrd')}")


@record_app.command("eval")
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


@record_app.command("demos")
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


@analysis_app.command("table")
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


@analysis_app.command("report")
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


@app.command("evaluate", context_settings={"allow_extra_args": True})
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

    from ballpit.analysis.report import write_report
    from ballpit.record.run import eval_specs, record_run

    specs = [s for cls in classes for s in eval_specs(cls, episodes, seed)]
    index = record_run(out, cfg, specs, executor=executor)
    typer.echo(f"{int(index['success'].sum())}/{len(index)} succeeded")
    typer.echo(f"report: {write_report(out, out / 'report')}")


@datasets_app.command("shapes")
def datasets_shapes(
    out: Annotated[Path, typer.Option("--out", help="Directory for the shards (resumed when it exists).")] = Path("runs/shapes-seed0"),
    count: Annotated[int, typer.Option(min=1, help="Samples (partial cloud + occupancy queries) to make.")] = 3250,
    seed: Annotated[int, typer.Option(min=0, help="Seed of the data set.")] = 0,
    workers: Annotated[int, typer.Option(min=1, help="Processes.")] = 1,
) -> None:
    """Build the occupancy training set from the container library's train split: partial
    clouds seen as the world's cameras see them, and occupancy samples near the surface."""
    from ballpit.training.shapes import build_shapes

    try:
        shards = build_shapes(out, count, seed, workers)
    except ValueError as err:
        raise UserError(str(err)) from None
    typer.echo(f"{out}: {count} samples in {len(shards)} shards")


@train_app.command("lndf")
def train_lndf_cmd(
    data: Annotated[Path, typer.Option("--data", help="Shards made by `ballpit datasets shapes`.")] = Path("runs/shapes-seed0"),
    out: Annotated[Path, typer.Option("--out", help="Checkpoints, losses and the weights (resumed when it exists).")] = Path("runs/lndf"),
    steps: Annotated[int | None, typer.Option(min=1, help="Training steps (default: the shipped recipe's).")] = None,
) -> None:
    """Train the L-NDF occupancy network (BCE + rotation-contrastive); resumable."""
    from dataclasses import replace

    from ballpit.training.lndf import SHIPPED_RECIPE, train_lndf

    if not (data / "manifest.json").exists():
        raise UserError(f"{data}: no training shapes here: make them with `ballpit datasets shapes --out {data}`")
    settings = SHIPPED_RECIPE if steps is None else replace(SHIPPED_RECIPE, steps=steps)
    digest = train_lndf(data, out, settings)
    typer.echo(f"{out / 'lndf.safetensors'}: sha256 {digest} (use it with grasping.weights={out / 'lndf.safetensors'})")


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
    save: Annotated[Path | None, typer.Option("--save", help="Write the Rerun recording (.rrd) here.")] = None,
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


@replay_app.command("rerun")
def replay_rerun(
    stage: Annotated[str, typer.Argument(help="perception, grasping or kinematics.")],
    source: Annotated[Path, typer.Argument(help="An episode log, or a run directory (with --failed or --all).")],
    overrides: Overrides = None,
    out: Annotated[Path | None, typer.Option("--out", help="Derived log (one episode) or directory (a run).")] = None,
    failed: Annotated[bool, typer.Option("--failed", help="With a run directory: re-run the failed episodes.")] = False,
    all_: Annotated[bool, typer.Option("--all", help="With a run directory: re-run every episode.")] = False,
    workers: Annotated[int, typer.Option(min=1, help="Parallel processes for a run.")] = 1,
) -> None:
    """Re-run a stage offline from the recorded inputs (recorded config + overrides) and diff."""
    from ballpit.replay.rerun import report_lines, rerun_batch, rerun_stage

    if source.is_dir():
        from ballpit.analysis.table import episode_table, log_paths

        if failed == all_:
            raise UserError("with a run directory, say which episodes: --failed or --all")
        paths = log_paths(source)
        if failed:
            table = episode_table(paths)
            paths = [Path(p) for p in table.loc[~table["success"], "path"]]
        results = rerun_batch(paths, stage, overrides or [], out or source / f"rerun-{stage}", workers)
        for path, identical, status, change in results:
            typer.echo(f"{'identical' if identical else 'CHANGED  '} {status:<7} {path}  {change}")
        changed = sum(not r[1] for r in results)
        typer.echo(f"\n{changed} of {len(results)} re-runs changed their outputs")
        return
    if out is None:
        raise UserError("say where the derived log goes: --out NEW.mcap")
    for line in report_lines(rerun_stage(source, stage, overrides or [], out)):
        typer.echo(line)


@replay_app.command("resim")
def replay_resim(
    source: Annotated[Path, typer.Argument(help="An episode log.")],
    overrides: Overrides = None,
    out: Annotated[Path, typer.Option("--out", help="The re-simulated episode's log (must not exist).")] = ...,
    grasp_from: Annotated[Path | None, typer.Option("--grasp-from", help="Take the grasp from this log (e.g. a re-run).")] = None,
) -> None:
    """Re-simulate an episode from its log (same scene), optionally re-configured or with another
    log's grasp, and compare outcome and joint trajectory with the original."""
    from ballpit.replay.resim import resim

    for line in resim(source, overrides or [], out, grasp_from=grasp_from).lines():
        typer.echo(line)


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
