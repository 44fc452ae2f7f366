"""The simulator's own instance mask as the segmentation: ground truth, an upper bound.

Which body is the container is an input of the stage (`target_body_id`, from the episode's
ground truth), not a config value, because body ids are assigned per simulated world. Its masks
and detections are marked as ground truth wherever they are logged.
"""

from __future__ import annotations

from ballpit.log.types import CameraFrame, Detection
from ballpit.pipeline.perception.crop import mask_box
from ballpit.pipeline.perception.segmentation import CameraSegmentation, PerceptionFailure

LABEL = "ground truth"


def segment(frames: list[CameraFrame], target_body_id: int | None) -> list[CameraSegmentation]:
    """Each camera's pixels of body `target_body_id`, from `CameraFrame.gt_mask`."""
    if target_body_id is None:
        raise PerceptionFailure("the oracle backend needs target_body_id (the container's body id)")
    missing = [frame.name for frame in frames if frame.gt_mask is None]
    if missing:
        raise PerceptionFailure(f"the oracle backend needs gt_mask, missing in camera(s) {', '.join(missing)}")
    out = []
    for frame in frames:
        mask = frame.body_mask(target_body_id)
        out.append(CameraSegmentation(mask, [Detection(mask_box(mask), LABEL, 1.0)] if mask.any() else []))
    if not any(seg.mask.any() for seg in out):
        raise PerceptionFailure(f"body {target_body_id} is not visible in any camera")
    return out
