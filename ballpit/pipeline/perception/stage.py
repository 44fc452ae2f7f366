"""The perception stage: camera frames and a prompt in, the container's partial cloud out.

    result = perceive(frames, config.prompt("mug"), config, seed)
    if result.ok: grasp(result.sample, ...)

A pure function of its inputs: no simulator, no files (grounded_sam's models are loaded by
`backends.grounded_sam.load_models` and passed in), randomness only from `seed`. Steps: segment
each camera with the configured backend, crop each camera's mask to a cloud (`crop.crop_camera`),
merge, optionally thin by voxels, and draw the fixed-size sample for grasping. A perception that
finds nothing returns `status == "failed"` with a reason instead of raising. The stage record
(config, inputs digest) is the recorder's job: it wraps this call.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from ballpit.log.types import CameraFrame, Detections, Mask, PointCloud
from ballpit.pipeline.perception.backends import geometric, oracle
from ballpit.pipeline.perception.config import PerceptionConfig
from ballpit.pipeline.perception.crop import OutlierStats, crop_camera
from ballpit.pipeline.perception.geometry import valid_depth
from ballpit.pipeline.perception.segmentation import CameraSegmentation, PerceptionFailure

if TYPE_CHECKING:
    from ballpit.pipeline.perception.backends.grounded_sam import GroundedSamModels


def _empty_cloud(stamp: float = 0.0) -> PointCloud:
    return PointCloud(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8), {"camera": np.zeros(0, np.int32)}, "world", stamp)


@dataclass(eq=False)
class PerceptionResult:
    """Everything the stage produced, per camera in the frames' order where it is per camera.

    `ground_truth` is true for the oracle backend: its masks are the simulator's. `cloud` is the
    merged cloud (after the optional voxel thinning; field "camera" is the index of the camera
    each point came from) and `sample` the `num_points` points of it handed to grasping. On
    failure `reason` says why, and what was computed before the failure is kept.
    """

    backend: str
    status: str = "ok"
    reason: str = ""
    ground_truth: bool = False
    warnings: list[str] = field(default_factory=list)
    detections: list[Detections] = field(default_factory=list)
    masks: list[Mask] = field(default_factory=list)
    camera_clouds: list[PointCloud] = field(default_factory=list)
    outliers: list[OutlierStats] = field(default_factory=list)
    cloud: PointCloud = field(default_factory=_empty_cloud)
    sample: PointCloud = field(default_factory=_empty_cloud)
    wall_time_s: float = 0.0

    @property
    def ok(self) -> bool:
        return self.status == "ok"


def perceive(
    frames: list[CameraFrame],
    prompt: str,
    config: PerceptionConfig,
    seed: int,
    models: GroundedSamModels | None = None,
    target_body_id: int | None = None,
) -> PerceptionResult:
    """Segment, crop and merge the container's partial cloud.

    `models` are needed by the grounded_sam backend, `target_body_id` (the container's body id in
    the frames' `gt_mask`) by the oracle; the other backends ignore them.
    """
    start = time.perf_counter()
    result = PerceptionResult(config.backend, ground_truth=config.backend == "oracle")
    try:
        _run(frames, prompt, config, np.random.default_rng(seed), models, target_body_id, result)
    except PerceptionFailure as failure:
        result.status, result.reason = "failed", str(failure)
    result.wall_time_s = time.perf_counter() - start
    return result


def _check_frames(frames: list[CameraFrame], result: PerceptionResult) -> None:
    if not frames:
        raise PerceptionFailure("no camera frames")
    for frame in frames:
        shape = (frame.intrinsics.height, frame.intrinsics.width)
        if frame.depth.shape != shape:
            raise PerceptionFailure(f"camera {frame.name}: depth image of shape {frame.depth.shape}, intrinsics say {shape}")
        if not valid_depth(frame).any():
            result.warnings.append(f"camera {frame.name}: no valid depth")
    if len(result.warnings) == len(frames):
        raise PerceptionFailure("no valid depth in any camera")


def _segment(frames, prompt, config, rng, models, target_body_id) -> list[CameraSegmentation]:
    match config.backend:
        case "geometric":
            return geometric.segment(frames, config.geometric, rng)
        case "oracle":
            return oracle.segment(frames, target_body_id)
        case "grounded_sam":
            if models is None:
                raise ValueError("the grounded_sam backend needs models=backends.grounded_sam.load_models(config)")
            # Imported here: torch and transformers cost seconds to import and only this backend needs them.
            from ballpit.pipeline.perception.backends import grounded_sam

            return grounded_sam.segment(frames, prompt, config, models)
    raise ValueError(f"unknown perception backend '{config.backend}'")


def _run(frames, prompt, config, rng, models, target_body_id, result: PerceptionResult) -> None:
    _check_frames(frames, result)
    segmentations = _segment(frames, prompt, config, rng, models, target_body_id)
    for frame, seg in zip(frames, segmentations, strict=True):
        result.detections.append(Detections(frame.name, seg.detections, frame.stamp))
        result.masks.append(Mask(frame.name, seg.mask.astype(np.int32), result.ground_truth, frame.stamp))
        box = seg.detections[0].box if seg.detections else None
        cloud, stats = crop_camera(
            frame, seg.mask, box, neighbors=config.outlier_neighbors, std_ratio=config.outlier_std_ratio,
            max_points=config.outlier_max_points, rng=rng,
        )
        result.camera_clouds.append(cloud)
        result.outliers.append(stats)
    result.cloud = voxel_thin(merge(result.camera_clouds, frames[0].stamp), config.voxel_size)
    if len(result.cloud) < config.min_points:
        raise PerceptionFailure(f"too few points: {len(result.cloud)} in the merged cloud, at least {config.min_points} needed")
    result.sample = fixed_size_sample(result.cloud, config.num_points, rng)


def merge(clouds: list[PointCloud], stamp: float) -> PointCloud:
    """One world cloud of the cameras' clouds; field "camera" holds each point's camera index."""
    camera = np.concatenate([np.full(len(c), k, dtype=np.int32) for k, c in enumerate(clouds)])
    return PointCloud(np.concatenate([c.xyz for c in clouds]), np.concatenate([c.rgb for c in clouds]), {"camera": camera}, "world", stamp)


def _select(cloud: PointCloud, index: np.ndarray) -> PointCloud:
    fields = {name: values[index] for name, values in cloud.fields.items()}
    rgb = cloud.rgb[index] if cloud.rgb is not None else None
    return PointCloud(cloud.xyz[index], rgb, fields, cloud.frame_id, cloud.stamp)


def voxel_thin(cloud: PointCloud, voxel_size: float) -> PointCloud:
    """One point per occupied voxel (the first in the cloud's order); `voxel_size` 0 keeps all.

    A measured point stands for its voxel, rather than the voxel's mean, so that every point of
    the cloud is one the cameras saw.
    """
    if voxel_size == 0.0 or len(cloud) == 0:
        return cloud
    keys = np.floor(cloud.xyz / voxel_size).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    return _select(cloud, np.sort(first))


def fixed_size_sample(cloud: PointCloud, count: int, rng: np.random.Generator) -> PointCloud:
    """`count` points drawn from the cloud: without replacement when it has enough, else all of
    them plus repeats drawn at random."""
    n = len(cloud)
    if n >= count:
        index = rng.choice(n, count, replace=False)
    else:
        index = np.concatenate([rng.permutation(n), rng.choice(n, count - n)])
    return _select(cloud, index)
