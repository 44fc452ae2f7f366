"""The paper's promptable segmentation: Grounding DINO boxes from the prompt, SAM masks from a box.

Models come from `transformers`. `load_models` is the only part that touches the disk (or, when
`perception.allow_download` is set, the network); the stage receives the loaded models, so that it
stays a pure function of its inputs. Processors are the PIL/numpy ones: they need no torchvision.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from huggingface_hub.errors import HFValidationError
from transformers import GroundingDinoForObjectDetection, GroundingDinoProcessor, SamModel, SamProcessor

from ballpit.errors import UserError
from ballpit.log.types import CameraFrame, Detection
from ballpit.pipeline.perception.config import PerceptionConfig
from ballpit.pipeline.perception.segmentation import CameraSegmentation, PerceptionFailure


@dataclass(frozen=True, eq=False)
class GroundedSamModels:
    """Grounding DINO and SAM with their processors, on `device`."""

    detector: GroundingDinoForObjectDetection
    detector_processor: GroundingDinoProcessor
    segmenter: SamModel
    segmenter_processor: SamProcessor
    device: str


def _load(kind: str, key: str, name: str, allow_download: bool, model_cls, processor_cls):
    try:
        processor = processor_cls.from_pretrained(name, local_files_only=not allow_download)
        model = model_cls.from_pretrained(name, local_files_only=not allow_download)
    # A missing directory that is not a valid model id either gives HFValidationError.
    except (OSError, HFValidationError):
        raise UserError(
            f"{kind} weights '{name}' are not available locally: fetch them with `hf download {name}` "
            f"(into the Hugging Face cache) or save them to a directory and set {key}=DIR, "
            f"or set perception.allow_download=true"
        ) from None
    return model.eval(), processor


def load_models(config: PerceptionConfig) -> GroundedSamModels:
    """Load the detector and the segmenter named by the config; `UserError` when missing."""
    detector, detector_processor = _load(
        "Grounding DINO", "perception.detector", config.detector, config.allow_download, GroundingDinoForObjectDetection, GroundingDinoProcessor
    )
    segmenter, segmenter_processor = _load("SAM", "perception.segmenter", config.segmenter, config.allow_download, SamModel, SamProcessor)
    return GroundedSamModels(detector.to(config.device), detector_processor, segmenter.to(config.device), segmenter_processor, config.device)


def detector_text(prompt: str) -> str:
    """Grounding DINO's expected form of a prompt: lower case, each phrase ending in a period."""
    text = prompt.strip().lower()
    return text if text.endswith(".") else text + "."


def detect(frame: CameraFrame, prompt: str, models: GroundedSamModels, config: PerceptionConfig) -> list[Detection]:
    """Boxes above the box and text thresholds, best first, clipped to the image."""
    processor = models.detector_processor
    inputs = processor(images=frame.rgb, text=detector_text(prompt), return_tensors="pt").to(models.device)
    with torch.inference_mode():
        outputs = models.detector(**inputs)
    found = processor.post_process_grounded_object_detection(
        outputs, inputs.input_ids, threshold=config.box_threshold, text_threshold=config.text_threshold, target_sizes=[frame.rgb.shape[:2]]
    )[0]
    limit = np.array([frame.intrinsics.width - 1, frame.intrinsics.height - 1] * 2, dtype=np.float64)
    boxes = np.clip(found["boxes"].cpu().numpy().astype(np.float64), 0.0, limit)
    scores = found["scores"].cpu().numpy()
    return [Detection(tuple(boxes[i].tolist()), found["text_labels"][i], float(scores[i]), prompt) for i in np.argsort(-scores, kind="stable")]


def segment_box(frame: CameraFrame, box: tuple[float, float, float, float], models: GroundedSamModels) -> np.ndarray:
    """SAM's single best mask (H, W) bool for a pixel box."""
    processor = models.segmenter_processor
    inputs = processor(images=frame.rgb, input_boxes=[[list(box)]], return_tensors="pt").to(models.device)
    with torch.inference_mode():
        outputs = models.segmenter(pixel_values=inputs["pixel_values"], input_boxes=inputs["input_boxes"], multimask_output=False)
    masks = processor.image_processor.post_process_masks(
        outputs.pred_masks.cpu(), inputs["original_sizes"].cpu(), inputs["reshaped_input_sizes"].cpu()
    )
    return masks[0][0, 0].numpy().astype(bool)


def segment(frames: list[CameraFrame], prompt: str, config: PerceptionConfig, models: GroundedSamModels) -> list[CameraSegmentation]:
    """Per camera: the best box for the prompt, and SAM's mask inside it (empty without a box)."""
    out = []
    for frame in frames:
        detections = detect(frame, prompt, models, config)
        mask = segment_box(frame, detections[0].box, models) if detections else np.zeros(frame.depth.shape, dtype=bool)
        out.append(CameraSegmentation(mask, detections))
    if not any(seg.detections for seg in out):
        raise PerceptionFailure(
            f"the prompt '{prompt}' found nothing in any camera "
            f"(box threshold {config.box_threshold}, text threshold {config.text_threshold})"
        )
    return out
