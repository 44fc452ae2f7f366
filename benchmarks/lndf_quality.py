"""Reconstruction and descriptor quality of an occupancy network on held-out containers.

    python benchmarks/lndf_quality.py                           # shipped weights, 10 per class
    python benchmarks/lndf_quality.py --weights runs/x/lndf.safetensors --png out.png

Instances are the eval split's mugs, baskets and bowls (never trained on), each in random yaw at
the world's container position, seen as the training data is (`training.shapes.perceived_cloud`:
the world's three cameras, ray-cast at their resolution). Per class, means of:

- occupancy IoU over uniform points in the container's padded box (logit > 0 against
  `Container.occupancy`): thin walls make it harsh;
- surface F-score at 5 mm: marching cubes of the predicted logits (level 0) on a lattice against
  the true surface, both sampled by area; precision = share of predicted-surface points within
  5 mm of the true surface, recall the converse;
- descriptor consistency under rotation: the same instance turned by a random yaw about the
  vertical through its position and seen again by the cameras; the mean cosine similarity of
  the descriptors at corresponding true-surface points of the two scenes ("re-seen"); and, for
  reference, with the first cloud rotated rigidly instead of re-seen ("rigid").

`--png` draws a few reconstructions (partial cloud, prediction, truth) side by side.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass

import numpy as np
import torch
import trimesh
from scipy.spatial import cKDTree
from skimage.measure import marching_cubes

from ballpit.datasets.containers import Container
from ballpit.datasets.splits import split_container
from ballpit.pipeline.grasping.model import LNDF, load_model
from ballpit.pipeline.grasping.optimize import torch_threads
from ballpit.stages.resources import DEFAULT_WEIGHTS
from ballpit.training.shapes import (
    ShapesSettings,
    jittered_cameras,
    perceived_cloud,
    random_pose,
    surface_samples,
    transform,
)

import _allocator

CLASSES = ("mug", "basket", "bowl")
F_THRESHOLD = 0.005  # metres
LATTICE = 0.0025  # metres between marching-cubes samples
SURFACE_POINTS = 20_000
IOU_POINTS = 100_000
CHUNK = 50_000  # decoder points per call, to bound memory


@dataclass
class Scores:
    object_class: str
    iou: float
    fscore: float
    precision: float
    recall: float
    consistency_reseen: float
    consistency_rigid: float


def yaw_about(position: np.ndarray, angle: float) -> np.ndarray:
    """A world transform turning by `angle` about the vertical through `position`."""
    c, s = np.cos(angle), np.sin(angle)
    turn = np.eye(4)
    turn[:2, :2] = [[c, -s], [s, c]]
    shift = np.eye(4)
    shift[:3, 3] = position
    return shift @ turn @ np.linalg.inv(shift)


def _tensor(points: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(points, dtype=np.float32))[None]


def logits_at(model: LNDF, grid, points: np.ndarray) -> np.ndarray:
    return np.concatenate([model.occupancy_logits(grid, _tensor(points[i:i + CHUNK]))[0].numpy()
                           for i in range(0, len(points), CHUNK)])


def descriptors_at(model: LNDF, cloud: np.ndarray, points: np.ndarray) -> np.ndarray:
    return model.descriptors(model.encode(_tensor(cloud)), _tensor(points))[0].numpy()


def bounds(container: Container, pose: np.ndarray, pad: float) -> tuple[np.ndarray, np.ndarray]:
    corners = transform(pose, np.concatenate([piece.vertices for piece in container.pieces]))
    return corners.min(0) - pad, corners.max(0) + pad


def reconstruct(model: LNDF, grid, lo: np.ndarray, hi: np.ndarray, spacing: float) -> trimesh.Trimesh | None:
    """Marching cubes of the predicted logits at level 0 on a lattice over [lo, hi]; None when
    the prediction has no surface there."""
    axes = [np.arange(a, b, spacing) for a, b in zip(lo, hi)]
    lattice = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    volume = logits_at(model, grid, lattice).reshape([len(a) for a in axes])
    if volume.min() >= 0 or volume.max() <= 0:
        return None
    vertices, faces, _, _ = marching_cubes(volume, level=0.0, spacing=(spacing,) * 3)
    return trimesh.Trimesh(vertices + lo, faces, process=False)


def fscore(predicted: trimesh.Trimesh | None, truth: np.ndarray, rng: np.random.Generator) -> tuple[float, float, float]:
    """(F, precision, recall) at `F_THRESHOLD` between a predicted mesh and true surface points."""
    if predicted is None or predicted.area == 0:
        return 0.0, 0.0, 0.0
    pred, _ = trimesh.sample.sample_surface(predicted, len(truth), seed=int(rng.integers(2**31)))
    precision = float(np.mean(cKDTree(truth).query(pred)[0] < F_THRESHOLD))
    recall = float(np.mean(cKDTree(pred).query(truth)[0] < F_THRESHOLD))
    f = 0.0 if precision + recall == 0 else 2 * precision * recall / (precision + recall)
    return f, precision, recall


def cosine(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.mean(np.sum(a * b, axis=1)))  # descriptors are unit vectors


def evaluate(model: LNDF, object_class: str, index: int, settings: ShapesSettings) -> tuple[Scores, dict]:
    """Scores of one eval instance, and what a picture of it needs."""
    container = split_container("eval", object_class, index)
    rng = np.random.default_rng([container.seed, 7])
    pose = random_pose(container, rng, max_tilt_deg=0.0)
    cloud = perceived_cloud(container, pose, jittered_cameras(rng, 0.0), rng, settings)
    surface_object = surface_samples(container, SURFACE_POINTS, rng)
    surface = transform(pose, surface_object)
    grid = model.encode(_tensor(cloud))

    lo, hi = bounds(container, pose, 0.02)
    uniform = rng.uniform(lo, hi, size=(IOU_POINTS, 3))
    truth = container.occupancy(transform(np.linalg.inv(pose), uniform))
    predicted = logits_at(model, grid, uniform) > 0
    iou = float((truth & predicted).sum() / max(1, (truth | predicted).sum()))
    mesh = reconstruct(model, grid, lo, hi, LATTICE)
    f, precision, recall = fscore(mesh, surface, rng)

    turn = yaw_about(pose[:3, 3], rng.uniform(-np.pi, np.pi))
    turned_pose = turn @ pose
    reseen = perceived_cloud(container, turned_pose, jittered_cameras(rng, 0.0), rng, settings)
    d_first = descriptors_at(model, cloud, surface)
    d_reseen = descriptors_at(model, reseen, transform(turned_pose, surface_object))
    d_rigid = descriptors_at(model, transform(turn, cloud), transform(turned_pose, surface_object))
    scores = Scores(object_class, iou, f, precision, recall, cosine(d_first, d_reseen), cosine(d_first, d_rigid))
    return scores, {"cloud": cloud, "mesh": mesh, "truth": container.visual_mesh().apply_transform(pose)}


def draw(pictures: list[tuple[str, dict]], path: str) -> None:
    """Rows of (partial cloud, reconstruction, truth)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    fig = plt.figure(figsize=(9, 3 * len(pictures)))
    for row, (name, picture) in enumerate(pictures):
        truth = picture["truth"]
        lo, hi = truth.bounds
        panels = (("partial cloud", None), ("reconstruction", picture["mesh"]), ("truth", truth))
        for col, (title, mesh) in enumerate(panels):
            ax = fig.add_subplot(len(pictures), 3, 3 * row + col + 1, projection="3d")
            if col == 0:
                ax.scatter(*picture["cloud"].T, s=0.5, c=picture["cloud"][:, 2], cmap="viridis")
            elif mesh is not None:
                ax.add_collection3d(Poly3DCollection(mesh.triangles, facecolors="tab:orange", edgecolors="tab:orange", linewidths=0.0,
                                                     alpha=0.9, shade=True))
            ax.set_xlim(lo[0], hi[0]), ax.set_ylim(lo[1], hi[1]), ax.set_zlim(lo[2], hi[2])
            ax.set_box_aspect(hi - lo)
            ax.view_init(elev=35, azim=-60)
            ax.set_axis_off()
            ax.set_title(f"{name}: {title}", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--weights", default=str(DEFAULT_WEIGHTS))
    parser.add_argument("--per-class", type=int, default=10)
    parser.add_argument("--png", help="write a picture of the first instance of each class here")
    args = parser.parse_args()
    _allocator.tune()  # as the `ballpit` command does (BALLPIT_MALLOC=default: glibc's own settings)
    model, sha = load_model(args.weights)
    settings = ShapesSettings()
    results: list[Scores] = []
    pictures = []
    with torch_threads(1), torch.no_grad():
        for object_class in CLASSES:
            for index in range(args.per_class):
                scores, picture = evaluate(model, object_class, index, settings)
                results.append(scores)
                if index == 0:
                    pictures.append((f"{object_class} {index}", picture))
    print(f"weights {args.weights} sha256 {sha[:16]}, {args.per_class} eval instances per class")
    print(f"{'class':8s} {'IoU':>6s} {'F@5mm':>6s} {'prec':>6s} {'recall':>6s} {'cos re-seen':>12s} {'cos rigid':>10s}")
    for object_class in (*CLASSES, "all"):
        rows = [r for r in results if object_class in ("all", r.object_class)]
        mean = {k: np.mean([getattr(r, k) for r in rows]) for k in
                ("iou", "fscore", "precision", "recall", "consistency_reseen", "consistency_rigid")}
        print(f"{object_class:8s} {mean['iou']:6.3f} {mean['fscore']:6.3f} {mean['precision']:6.3f} "
              f"{mean['recall']:6.3f} {mean['consistency_reseen']:12.3f} {mean['consistency_rigid']:10.3f}")
    if args.png:
        draw(pictures, args.png)


if __name__ == "__main__":
    main()
