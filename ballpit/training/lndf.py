"""Training the occupancy network: occupancy BCE plus L-NDF's rotation-contrastive term.

    sha256 = train_lndf(Path("data/shapes"), Path("runs/lndf"))   # the shipped recipe
    history = train(model, dataset, TrainSettings(steps=6000), Path("runs/lndf"))

`train_lndf` is the entry point: shards of `ballpit.training.shapes` in, a weights file,
`losses.csv` and `losses.png` out.

`dataset` is any sequence of `OccupancySample` (partial cloud, query points, occupancy labels),
all with the same cloud and query-point counts so that they stack into batches. Step `s` draws
its batch from a generator seeded by (seed, s), so a resumed run sees the same batches as an
uninterrupted one. Every `checkpoint_every` steps, `checkpoint.pt` (model, optimiser, step,
history) is replaced atomically and `losses.csv` rewritten; `train` resumes from the checkpoint
in `out_dir` if there is one. Ctrl-C (SIGINT) stops training after the step in flight, with a
checkpoint of it (`TrainingInterrupted`); a second Ctrl-C stops at once.

`train_lndf` keeps the recipe (every setting that changes the result, and the data set's hash)
in `out_dir/recipe.json` beside the checkpoint, as a run directory keeps its run.json: resuming
with another recipe (another `steps`, whose learning-rate schedule depends on it, or other data)
is refused, since the result would match neither.

The contrastive term (L-NDF): for an anchor occupied point of each sample and 256 other occupied
points, the cosine similarities between the anchor's descriptor on the cloud and the points'
descriptors on a randomly rotated copy are logits; the target distribution is proportional to
1 / (distance + 2 mm), so descriptors become (nearly) invariant to rotating the object.
"""

from __future__ import annotations

import csv
import json
import math
import os
import pickle
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from ballpit.errors import UserError, first_line
from ballpit.pipeline.grasping.config import LNDFConfig
from ballpit.pipeline.grasping.model import LNDF, FeatureGrid, save_model
from ballpit.pipeline.grasping.optimize import torch_threads
from ballpit.pipeline.grasping.rotations import random_rotations
from ballpit.training.shapes import load_shapes, read_manifest, shapes_sha256
from ballpit.training.synthetic import OccupancySample

_DISTANCE_FLOOR = 0.002  # metres, L-NDF's offset in the contrastive target
RECIPE = "recipe.json"
CHECKPOINT = "checkpoint.pt"


class TrainingInterrupted(UserError):
    """Training stopped by Ctrl-C, with a checkpoint written: the same command resumes it."""

    exit_code = 130


class _Stop:
    requested = False


@contextmanager
def _stop_on_interrupt() -> Iterator[_Stop]:
    """While training: the first SIGINT asks to stop after the step in flight (so that the
    checkpoint is of whole steps), a second one stops at once."""
    stop = _Stop()
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return

    def handler(signum, frame) -> None:
        if stop.requested:
            raise KeyboardInterrupt
        stop.requested = True
        tqdm.write("stopping after this step, with a checkpoint (Ctrl-C again stops at once)", file=sys.stderr)

    previous = signal.signal(signal.SIGINT, handler)
    try:
        yield stop
    finally:
        signal.signal(signal.SIGINT, previous)


@dataclass(frozen=True)
class TrainSettings:
    steps: int
    batch_size: int = 8
    learning_rate: float = 1e-4
    # Cosine decay from `learning_rate` to this fraction of it at the last step; 1 keeps it
    # constant. A function of the step only, so resuming does not change the schedule.
    final_lr_fraction: float = 1.0
    contrastive_weight: float = 0.1
    contrastive_points: int = 256
    checkpoint_every: int = 100
    seed: int = 0
    progress: bool = True
    # Torch threads: on a busy machine more threads than free cores make every kernel spin
    # (measured 100x slower with 2 threads on 2 loaded cores), so it is a setting.
    num_threads: int = 2


@dataclass(frozen=True)
class Batch:
    cloud: torch.Tensor  # (B, N, 3)
    points: torch.Tensor  # (B, M, 3)
    occupancy: torch.Tensor  # (B, M) float 0/1


def make_batch(samples: Sequence[OccupancySample]) -> Batch:
    return Batch(
        torch.from_numpy(np.stack([s.cloud for s in samples])),
        torch.from_numpy(np.stack([s.points for s in samples])),
        torch.from_numpy(np.stack([s.occupancy for s in samples]).astype(np.float32)),
    )


def occupancy_loss(model: LNDF, batch: Batch, grid: FeatureGrid | None = None) -> torch.Tensor:
    """Mean BCE of the occupancy logits; `grid` is the batch's encoding if already made."""
    grid = model.encode(batch.cloud) if grid is None else grid
    return F.binary_cross_entropy_with_logits(model.occupancy_logits(grid, batch.points), batch.occupancy)


def rotation_contrastive_loss(
    model: LNDF, batch: Batch, num_points: int, generator: torch.Generator, grid: FeatureGrid | None = None
) -> torch.Tensor:
    """L-NDF's term, one anchor per sample; samples without occupied points are skipped.
    `grid` is the batch's encoding if already made (the encoder is most of a step's cost)."""
    anchors, others = _contrastive_points(batch, num_points, generator)
    keep = anchors >= 0
    if not keep.any():
        return batch.cloud.new_zeros(())
    grid = model.encode(batch.cloud) if grid is None else grid
    grid = FeatureGrid(grid.kind, grid.features[keep], grid.centre[keep])
    cloud, points = batch.cloud[keep], batch.points[keep]
    anchors, others = anchors[keep], others[keep]
    rows = torch.arange(len(cloud))
    anchor_xyz = points[rows, anchors].unsqueeze(1)  # (B, 1, 3)
    other_xyz = torch.cat([anchor_xyz, points[rows.unsqueeze(1), others]], 1)  # (B, 1 + K, 3)
    rotation = random_rotations(len(cloud), generator, dtype=cloud.dtype)
    d_anchor = model.descriptors(grid, anchor_xyz)
    d_rotated = model.descriptors(model.encode(cloud @ rotation.transpose(1, 2)), other_xyz @ rotation.transpose(1, 2))
    logits = (d_anchor * d_rotated).sum(-1)  # (B, 1 + K) cosine similarities
    weights = 1.0 / ((other_xyz - anchor_xyz).norm(dim=-1) + _DISTANCE_FLOOR)
    target = weights / weights.sum(-1, keepdim=True)
    return -(target * F.log_softmax(logits, dim=-1)).sum(-1).mean()


def _contrastive_points(batch: Batch, k: int, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """Per sample: an anchor index (-1 if nothing is occupied) and k occupied indices (at most
    one fewer than the sample's points)."""
    b, m = batch.occupancy.shape
    k = min(k, m - 1)
    # Random keys, occupied points first: the k + 1 smallest keys are random occupied points
    # (repeats of the anchor fill in when fewer are occupied).
    keys = torch.rand(b, m, generator=generator) + 2.0 * (batch.occupancy < 0.5)
    order = keys.argsort(dim=1)
    occupied = batch.occupancy.sum(1).long()
    anchors = torch.where(occupied > 0, order[:, 0], -1)
    slots = torch.arange(1, k + 1).unsqueeze(0)
    chosen = torch.where(slots < occupied.unsqueeze(1), order[:, 1 : k + 1], order[:, :1])
    return anchors, chosen


def train_step(model: LNDF, optimiser: torch.optim.Optimizer, batch: Batch, settings: TrainSettings, generator: torch.Generator) -> dict[str, float]:
    model.train()
    grid = model.encode(batch.cloud)
    bce = occupancy_loss(model, batch, grid)
    contrastive = rotation_contrastive_loss(model, batch, settings.contrastive_points, generator, grid)
    loss = bce + settings.contrastive_weight * contrastive
    optimiser.zero_grad(set_to_none=True)
    loss.backward()
    optimiser.step()
    return {"loss": loss.item(), "bce": bce.item(), "contrastive": contrastive.item()}


def train(model: LNDF, dataset: Sequence[OccupancySample], settings: TrainSettings, out_dir: Path,
          on_start: Callable[[int], None] | None = None) -> list[dict[str, float]]:
    """Train for `settings.steps` steps in total (resuming from `out_dir`); return the loss history.
    Raises `TrainingInterrupted` (after writing a checkpoint) when stopped with Ctrl-C. `on_start`
    hears the step training starts from once Ctrl-C stops it with a checkpoint, not before (a
    Ctrl-C right after "resuming" must not fall between the two)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    optimiser = torch.optim.Adam(model.parameters(), lr=settings.learning_rate)
    start, history = _resume(model, optimiser, out_dir)
    steps = tqdm(range(start, settings.steps), initial=start, total=settings.steps, disable=not settings.progress)
    # Wall time accumulates across resumptions: it is what a from-scratch run would have cost.
    clock = time.perf_counter() - (history[-1]["time_s"] if history else 0.0)
    with torch_threads(settings.num_threads), _stop_on_interrupt() as stop:
        if on_start is not None:
            on_start(start)
        for step in steps:
            if stop.requested:
                steps.close()
                _checkpoint(model, optimiser, step, history, out_dir)
                raise TrainingInterrupted(f"interrupted at step {step} of {settings.steps}: checkpoint {out_dir / CHECKPOINT} "
                                          "written; the same command resumes it")
            generator = torch.Generator().manual_seed(settings.seed * 1_000_003 + step)
            picks = torch.randint(len(dataset), (settings.batch_size,), generator=generator).tolist()
            for group in optimiser.param_groups:
                group["lr"] = learning_rate_at(settings, step)
            record = train_step(model, optimiser, make_batch([dataset[i] for i in picks]), settings, generator)
            history.append({"step": step, **record, "time_s": time.perf_counter() - clock})
            steps.set_postfix(loss=f"{record['loss']:.4f}", bce=f"{record['bce']:.4f}", refresh=False)
            if (step + 1) % settings.checkpoint_every == 0 or step + 1 == settings.steps:
                _checkpoint(model, optimiser, step + 1, history, out_dir)
    model.eval()
    return history


def learning_rate_at(settings: TrainSettings, step: int) -> float:
    f = settings.final_lr_fraction
    return settings.learning_rate * (f + (1.0 - f) * 0.5 * (1.0 + math.cos(math.pi * step / settings.steps)))


def _resume(model: LNDF, optimiser: torch.optim.Optimizer, out_dir: Path) -> tuple[int, list[dict[str, float]]]:
    path = out_dir / CHECKPOINT
    if not path.exists():
        return 0, []
    try:
        state = torch.load(path, weights_only=True)
        model.load_state_dict(state["model"])
        optimiser.load_state_dict(state["optimiser"])
        return int(state["step"]), [dict(zip(state["history_keys"], row)) for row in state["history"]]
    except (OSError, RuntimeError, EOFError, KeyError, TypeError, ValueError, pickle.UnpicklingError) as err:
        # kept as it is: the user decides whether to restore it or start over
        raise UserError(f"{path}: the checkpoint cannot be resumed from ({type(err).__name__}: {first_line(err)}); "
                        f"move it away to train {out_dir} from the start") from None


def _checkpoint(model: LNDF, optimiser: torch.optim.Optimizer, step: int, history: list[dict[str, float]], out_dir: Path) -> None:
    keys = list(history[0]) if history else []
    state = {
        "model": model.state_dict(),
        "optimiser": optimiser.state_dict(),
        "step": step,
        "history_keys": keys,
        "history": [[row[k] for k in keys] for row in history],
    }
    tmp = out_dir / f"{CHECKPOINT}.tmp"
    torch.save(state, tmp)
    os.replace(tmp, out_dir / CHECKPOINT)  # a crash mid-write leaves the old checkpoint
    with open(out_dir / "losses.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=keys)
        writer.writeheader()
        writer.writerows(history)


# The shipped weights' recipe (`ballpit/assets/weights/README.md`): about 20 minutes on one
# thread of this shared 2-core machine. A higher rate than ConvONet's 1e-4, decayed, because
# the budget allows thousands of steps, not hundreds of thousands.
SHIPPED_RECIPE = TrainSettings(steps=2400, batch_size=8, learning_rate=1e-3, final_lr_fraction=0.05, num_threads=1)
SHIPPED_QUERY_POINTS = 1024  # of each sample's 2048: half the decoder cost
# Balanced queries (up to half occupied: about 35 % in practice, against 18 % stored) with 5000
# steps were tried and lost (weights README): on 15 train instances per class the lift test fell
# from 93 / 87 / 80 % to 87 / 27 / 33 % (mug / basket / bowl), the contrastive loss ended higher
# (5.52 against 5.34). The shipped recipe keeps the stored balance.
SHIPPED_BALANCED = False
# Descriptors from every decoder block, the contrastive term acting on all of them: on train-split
# instances this lifted 17 of 24 handles against 12 with the last block only (README there).
SHIPPED_MODEL = LNDFConfig(descriptor_layers=(0, 1, 2, 3))


def recipe_of(
    data_dir: Path, settings: TrainSettings, model_config: LNDFConfig, cloud_points: int | None, query_points: int | None, balanced: bool
) -> dict:
    """Everything that makes a training's result what it is: settings (not the progress bar or
    the checkpoint interval), architecture, points per sample, and the data set (its manifest
    and hash)."""
    manifest = data_dir / "manifest.json"
    return {
        "settings": {k: v for k, v in asdict(settings).items() if k not in ("progress", "checkpoint_every")},
        "model": model_config.model_dump(mode="json"),
        "cloud_points": cloud_points,
        "query_points": query_points,
        "balanced": balanced,
        "data": {"manifest": _manifest(manifest), "sha256": shapes_sha256(data_dir)},
    }


def _manifest(path: Path) -> Any:
    if not path.exists():
        return None
    return read_manifest(path, f"build the data set again with `ballpit datasets shapes --out {path.parent}`")



def _differences(old: Any, new: Any, prefix: str = "") -> list[str]:
    if isinstance(old, dict) and isinstance(new, dict):
        return [d for k in sorted(set(old) | set(new)) for d in _differences(old.get(k), new.get(k), f"{prefix}{k}.")]
    return [] if old == new else [f"{prefix.rstrip('.')} {old} -> {new}"]


def check_recipe(out_dir: Path, recipe: dict) -> None:
    """Refuse to resume a training in `out_dir` made with another recipe (or a checkpoint that
    has none)."""
    path = out_dir / RECIPE
    if path.exists():
        try:
            old = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as err:
            raise UserError(f"{path} is unreadable ({err}): choose another --out") from None
        changed = _differences(old, json.loads(json.dumps(recipe)))
        if changed:
            raise UserError(f"{out_dir} holds a training with another recipe ({'; '.join(changed[:3])}): resume it with the "
                            "same settings and data, or choose another --out")
        return
    if (out_dir / CHECKPOINT).exists():
        raise UserError(f"{out_dir} holds a checkpoint without its recipe ({RECIPE}), so a resumption cannot be checked: choose another --out")


def _record_recipe(out_dir: Path, recipe: dict) -> None:
    """Write a new training's recipe before its first step: a folder never holds a checkpoint
    without it."""
    path = out_dir / RECIPE
    if path.exists():
        return
    out_dir.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(recipe, indent=1))
    os.replace(tmp, path)


def train_lndf(
    data_dir: Path,
    out_dir: Path,
    settings: TrainSettings = SHIPPED_RECIPE,
    model_config: LNDFConfig = SHIPPED_MODEL,
    cloud_points: int | None = None,
    query_points: int | None = SHIPPED_QUERY_POINTS,
    balanced: bool = SHIPPED_BALANCED,
    on_start: Callable[[int], None] | None = None,
) -> str:
    """Train an occupancy network on the shards in `data_dir` (`ballpit.training.shapes`),
    checkpointing into and resuming from `out_dir` (with the same recipe only: `check_recipe`);
    write `out_dir/lndf.safetensors` and `out_dir/losses.png`, and return the weights' content
    hash. `cloud_points` / `query_points` train on that many of each sample's points (None: all);
    `balanced`: up to half of those queries occupied (`load_shapes`). `on_start` hears the step
    training starts from (0, or the checkpoint's)."""
    recipe = recipe_of(data_dir, settings, model_config, cloud_points, query_points, balanced)
    check_recipe(out_dir, recipe)
    dataset = load_shapes(data_dir, cloud_points, query_points, balanced)
    _record_recipe(out_dir, recipe)
    with torch.random.fork_rng():
        torch.manual_seed(settings.seed)  # the initial weights are part of the recipe
        model = LNDF(model_config)
    history = train(model, dataset, settings, out_dir, on_start)
    plot_losses(history, out_dir / "losses.png")
    return save_model(model, out_dir / "lndf.safetensors")


def plot_losses(history: list[dict[str, float]], path: Path, window: int = 50) -> None:
    """The loss terms against steps, each smoothed by a running mean over `window` steps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(12, 3.2))
    steps = np.array([row["step"] for row in history])
    for ax, key in zip(axes, ("loss", "bce", "contrastive")):
        values = np.array([row[key] for row in history])
        smooth = np.convolve(values, np.ones(window) / window, mode="valid") if len(values) >= window else values
        ax.plot(steps, values, alpha=0.25, lw=0.5)
        ax.plot(steps[len(steps) - len(smooth):], smooth)
        ax.set_title(key)
        ax.set_xlabel("step")
        ax.set_yscale("log")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
