"""What a segmentation backend returns, and how any step says that perception found nothing.

A backend maps the frames to one `CameraSegmentation` per camera, in the frames' order. When the
input holds nothing it can work with (no valid depth, a prompt that matches nothing), a step
raises `PerceptionFailure`; the stage turns it into a failed result with that reason, because a
failed perception is an outcome to log and analyse, not a crash.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ballpit.log.types import Detection


class PerceptionFailure(Exception):
    """Perception found no usable container; the message is the logged reason."""


@dataclass(eq=False)
class CameraSegmentation:
    """One camera's container mask (H, W) bool and the detections behind it, best first.

    The first detection's box, when there is one, bounds the crop (see `crop.crop_camera`).
    """

    mask: np.ndarray
    detections: list[Detection] = field(default_factory=list)
