"""`ballpit datasets shapes`, `ballpit datasets inspect` and `ballpit train lndf`: the occupancy
network's data and training, and a check of a container mesh someone brings."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from ballpit.cli.common import ConfigFiles, Overrides, check_output, given_keys, refuse_run_folder
from ballpit.errors import UserError

datasets_app = typer.Typer(help="Data sets: the occupancy training shapes; container meshes.", no_args_is_help=True)
train_app = typer.Typer(help="Train models: the L-NDF occupancy network.", no_args_is_help=True)


@datasets_app.command("shapes")
def datasets_shapes(
    out: Annotated[Path, typer.Option("--out", help="Directory for the shards (resumed when it exists).")] = Path("runs/shapes-seed0"),
    count: Annotated[int, typer.Option(min=1, max=1_000_000, help="Samples (partial cloud + occupancy queries) to make.")] = 3250,
    seed: Annotated[int, typer.Option(min=0, help="Seed of the data set.")] = 0,
    workers: Annotated[int, typer.Option(min=1, help="Processes.")] = 1,
    sizes: Annotated[str, typer.Option("--sizes", help="The train split's size ranges: compact (what the shipped weights were trained on) or real (`world.object_sizes`).")] = "compact",
) -> None:
    """Build the occupancy training set from the container library's train split: partial
    clouds seen as the world's cameras see them, and occupancy samples near the surface."""
    from ballpit.datasets.containers import SIZES
    from ballpit.training.shapes import ShapesSettings, build_shapes, shapes_sha256

    if sizes not in SIZES:
        raise UserError(f"--sizes {sizes}: not one of {', '.join(SIZES)}")

    check_output(out, "--out", directory=True)
    refuse_run_folder(out, "the shapes")
    try:
        shards = build_shapes(out, count, seed, workers, ShapesSettings(object_sizes=sizes), progress=True)
    except ValueError as err:
        raise UserError(str(err)) from None
    typer.echo(f"{out}: {count} samples in {len(shards)} shard{'s' if len(shards) != 1 else ''}, sha256 {shapes_sha256(out)}")


@datasets_app.command("inspect")
def datasets_inspect(
    mesh: Annotated[str, typer.Argument(help="OBJ, STL or URDF file of a container.")],
    overrides: Overrides = None,
    save: Annotated[Path | None, typer.Option("--save", help="Rerun recording (.rrd) of the mesh, its pieces and cavity.")] = None,
    config: ConfigFiles = None,
) -> None:
    """Load a container mesh as the world would (world.* keys apply) and report whether episodes
    can run on it: pieces, cavity, rim, handle, upright after settling, a dropped ball inside."""
    from ballpit.config import load_config
    from ballpit.record.inspect import check_recording_path, inspect_mesh, write_recording

    other = given_keys([], overrides or []).get("world.object_mesh")  # MESH comes after config files' settings
    if other is not None and Path(str(other[0])).resolve() != Path(mesh).resolve():  # it was read in MESH's place
        raise UserError(f"{other[1]} names another mesh than MESH ({mesh}), which is what inspect reads: give one")
    if save is not None:
        check_output(save, "--save", new=True)
        check_recording_path(save)
    cfg = load_config(config or [], [*(overrides or []), f"world.object_mesh={mesh}"])
    report = inspect_mesh(cfg)
    for line in report.lines():
        typer.echo(line)
    if save is not None:
        check_output(save, "--save", new=True)  # again: a file made there during the inspection is kept
        typer.echo(f"Rerun recording: {write_recording(report, save)}  (open it with: rerun {save})")


@train_app.command("lndf")
def train_lndf_cmd(
    data: Annotated[Path, typer.Option("--data", help="Shards made by `ballpit datasets shapes`.")] = Path("runs/shapes-seed0"),
    out: Annotated[Path, typer.Option("--out", help="Checkpoints, recipe, losses and the weights (resumed when it exists).")] = Path("runs/lndf"),
    steps: Annotated[int | None, typer.Option(min=1, help="Training steps (default: the shipped recipe's).")] = None,
    checkpoint_every: Annotated[int | None, typer.Option(min=1, help="Steps between checkpoints (default: the shipped recipe's).")] = None,
) -> None:
    """Train the L-NDF occupancy network (BCE + rotation-contrastive); resumable with the same
    recipe. Ctrl-C stops after the step in flight, with a checkpoint."""
    from dataclasses import replace

    if not (data / "manifest.json").exists():
        raise UserError(f"{data}: no training shapes here: make them with `ballpit datasets shapes --out {data}`")
    check_output(out, "--out", directory=True)
    refuse_run_folder(out, "the training")
    if out.resolve() == data.resolve():  # its checkpoints among the shards it reads
        raise UserError(f"--out {out} is the --data folder: give the training a folder of its own")
    from ballpit.training.lndf import SHIPPED_RECIPE, train_lndf

    settings = replace(SHIPPED_RECIPE, steps=steps or SHIPPED_RECIPE.steps, checkpoint_every=checkpoint_every or SHIPPED_RECIPE.checkpoint_every)

    def say_start(step: int) -> None:
        if step:
            typer.echo(f"resuming {out} from its checkpoint at step {step} of {settings.steps}", err=True)

    digest = train_lndf(data, out, settings, on_start=say_start)
    typer.echo(f"{out / 'lndf.safetensors'}: sha256 {digest} (use it with grasping.weights={out / 'lndf.safetensors'})")
