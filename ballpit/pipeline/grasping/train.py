"""Training the occupancy network: occupancy BCE plus L-NDF's rotation-contrastive term.

    history = train(model, dataset, TrainSettings(steps=6000), Path("runs/lndf"))

`dataset` is any sequence of `OccupancySample` (partial cloud, query points, occupancy labels),
all with the same cloud and query-point counts so that they stack into batches. Step `s` draws
its batch from a generator seeded by (seed, s), so a resumed run sees the same batches as an
uninterrupted one. Every `checkpoint_every` steps, `checkpoint.pt` (model, optimiser, step,
history) is replaced atomically and `losses.csv` rewritten; `train` resumes from the checkpoint
in `out_dir` if there is one.

The contrastive term (L-NDF): for an anchor occupied point of each sample and 256 other occupied
points, the cosine similarities between the anchor's descriptor on the cloud and the points'
descriptors on a randomly rotated copy are logits; the target distribution is proportional to
1 / (distance + 2 mm), so descriptors become (nearly) invariant to rotating the object.
"""

from __future__ import annotations

import csv
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from ballpit.pipeline.grasping.model import LNDF
from ballpit.pipeline.grasping.optimize import torch_threads
from ballpit.pipeline.grasping.rotations import random_rotations
from ballpit.pipeline.grasping.synthetic import OccupancySample

_DISTANCE_FLOOR = 0.002  # metres, L-NDF's offset in the contrastive target


@dataclass(frozen=True)
class TrainSettings:
    steps: int
    batch_size: int = 8
    learning_rate: float = 1e-4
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


def occupancy_loss(model: LNDF, batch: Batch) -> torch.Tensor:
    grid = model.encode(batch.cloud)
    return F.binary_cross_entropy_with_logits(model.occupancy_logits(grid, batch.points), batch.occupancy)


def rotation_contrastive_loss(model: LNDF, batch: Batch, num_points: int, generator: torch.Generator) -> torch.Tensor:
    """L-NDF's term, one anchor per sample; samples without occupied points are skipped."""
    anchors, others = _contrastive_points(batch, num_points, generator)
    keep = anchors >= 0
    if not keep.any():
        return batch.cloud.new_zeros(())
    cloud, points = batch.cloud[keep], batch.points[keep]
    anchors, others = anchors[keep], others[keep]
    rows = torch.arange(len(cloud))
    anchor_xyz = points[rows, anchors].unsqueeze(1)  # (B, 1, 3)
    other_xyz = torch.cat([anchor_xyz, points[rows.unsqueeze(1), others]], 1)  # (B, 1 + K, 3)
    rotation = random_rotations(len(cloud), generator, dtype=cloud.dtype)
    d_anchor = model.descriptors(model.encode(cloud), anchor_xyz)
    d_rotated = model.descriptors(model.encode(cloud @ rotation.transpose(1, 2)), other_xyz @ rotation.transpose(1, 2))
    logits = (d_anchor * d_rotated).sum(-1)  # (B, 1 + K) cosine similarities
    weights = 1.0 / ((other_xyz - anchor_xyz).norm(dim=-1) + _DISTANCE_FLOOR)
    target = weights / weights.sum(-1, keepdim=True)
    return -(target * F.log_softmax(logits, dim=-1)).sum(-1).mean()


def _contrastive_points(batch: Batch, k: int, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """Per sample: an anchor index (-1 if nothing is occupied) and k occupied indices."""
    b, m = batch.occupancy.shape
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
    bce = occupancy_loss(model, batch)
    contrastive = rotation_contrastive_loss(model, batch, settings.contrastive_points, generator)
    loss = bce + settings.contrastive_weight * contrastive
    optimiser.zero_grad(set_to_none=True)
    loss.backward()
    optimiser.step()
    return {"loss": loss.item(), "bce": bce.item(), "contrastive": contrastive.item()}


def train(model: LNDF, dataset: Sequence[OccupancySample], settings: TrainSettings, out_dir: Path) -> list[dict[str, float]]:
    """Train for `settings.steps` steps in total (resuming from `out_dir`); return the loss history."""
    out_dir.mkdir(parents=True, exist_ok=True)
    optimiser = torch.optim.Adam(model.parameters(), lr=settings.learning_rate)
    start, history = _resume(model, optimiser, out_dir)
    steps = tqdm(range(start, settings.steps), initial=start, total=settings.steps, disable=not settings.progress)
    with torch_threads(settings.num_threads):
        for step in steps:
            generator = torch.Generator().manual_seed(settings.seed * 1_000_003 + step)
            picks = torch.randint(len(dataset), (settings.batch_size,), generator=generator).tolist()
            record = train_step(model, optimiser, make_batch([dataset[i] for i in picks]), settings, generator)
            history.append({"step": step, **record})
            if (step + 1) % settings.checkpoint_every == 0 or step + 1 == settings.steps:
                _checkpoint(model, optimiser, step + 1, history, out_dir)
    model.eval()
    return history


def _resume(model: LNDF, optimiser: torch.optim.Optimizer, out_dir: Path) -> tuple[int, list[dict[str, float]]]:
    path = out_dir / "checkpoint.pt"
    if not path.exists():
        return 0, []
    state = torch.load(path, weights_only=True)
    model.load_state_dict(state["model"])
    optimiser.load_state_dict(state["optimiser"])
    return int(state["step"]), [dict(zip(state["history_keys"], row)) for row in state["history"]]


def _checkpoint(model: LNDF, optimiser: torch.optim.Optimizer, step: int, history: list[dict[str, float]], out_dir: Path) -> None:
    keys = list(history[0]) if history else []
    state = {
        "model": model.state_dict(),
        "optimiser": optimiser.state_dict(),
        "step": step,
        "history_keys": keys,
        "history": [[row[k] for k in keys] for row in history],
    }
    tmp = out_dir / "checkpoint.pt.tmp"
    torch.save(state, tmp)
    os.replace(tmp, out_dir / "checkpoint.pt")  # a crash mid-write leaves the old checkpoint
    with open(out_dir / "losses.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=keys)
        writer.writeheader()
        writer.writerows(history)
