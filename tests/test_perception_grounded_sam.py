"""The grounded_sam backend end to end with tiny, randomly initialised models.

No model hub is reachable, so the test builds Grounding DINO and SAM from their real config and
processor classes at toy sizes, saves them to a directory, and loads them back through
`load_models` exactly as real weights would be loaded (`local_files_only`). With random weights
the boxes mean nothing: the test checks the plumbing (prompt -> boxes -> masks -> crop -> cloud),
and forces boxes through by setting the thresholds to 0.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from transformers import (
    BertConfig,
    BertTokenizer,
    GroundingDinoConfig,
    GroundingDinoForObjectDetection,
    GroundingDinoImageProcessorPil,
    GroundingDinoProcessor,
    SamConfig,
    SamImageProcessorPil,
    SamMaskDecoderConfig,
    SamModel,
    SamProcessor,
    SamPromptEncoderConfig,
    SamVisionConfig,
    SwinConfig,
)

from ballpit.errors import UserError
from ballpit.log.types import CameraFrame, CameraIntrinsics, Pose
from ballpit.pipeline.perception.backends.grounded_sam import detector_text, load_models
from ballpit.pipeline.perception.config import PerceptionConfig
from ballpit.pipeline.perception.geometry import deproject
from ballpit.pipeline.perception.stage import perceive

PROMPT = "A coffee mug with a handle"
VOCAB = ["[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]", ".", "a", "coffee", "mug", "with", "handle"]


def _save_detector(path) -> None:
    (path / "vocab.txt").write_text("\n".join(VOCAB) + "\n")
    tokenizer = BertTokenizer(vocab=str(path / "vocab.txt"))
    config = GroundingDinoConfig(
        backbone_config=SwinConfig(embed_dim=8, depths=[1, 1, 1, 1], num_heads=[1, 1, 1, 1], window_size=4, image_size=64, out_indices=[2, 3, 4]),
        text_config=BertConfig(
            vocab_size=len(VOCAB), hidden_size=16, num_hidden_layers=1, num_attention_heads=2, intermediate_size=16,
            max_position_embeddings=64,
        ),
        d_model=32,  # the smallest the model's GroupNorm(32, d_model) allows
        encoder_layers=1,
        decoder_layers=2,  # box heads of decoder layers 1.. are tied to layer 0's: at least two
        encoder_attention_heads=2,
        decoder_attention_heads=2,
        encoder_ffn_dim=32,
        decoder_ffn_dim=32,
        num_queries=8,
        encoder_n_points=1,
        decoder_n_points=1,
        max_text_len=32,
    )
    GroundingDinoForObjectDetection(config).save_pretrained(path)
    image_processor = GroundingDinoImageProcessorPil(size={"shortest_edge": 64, "longest_edge": 96})
    GroundingDinoProcessor(image_processor=image_processor, tokenizer=tokenizer).save_pretrained(path)


def _save_segmenter(path) -> None:
    config = SamConfig(
        vision_config=SamVisionConfig(
            hidden_size=16, num_hidden_layers=1, num_attention_heads=2, mlp_dim=16, image_size=64, patch_size=16,
            output_channels=8, num_pos_feats=4, global_attn_indexes=[0], window_size=2,
        ),
        prompt_encoder_config=SamPromptEncoderConfig(hidden_size=8, image_size=64, patch_size=16, mask_input_channels=4),
        mask_decoder_config=SamMaskDecoderConfig(hidden_size=8, num_hidden_layers=1, num_attention_heads=2, mlp_dim=16, iou_head_hidden_dim=8),
    )
    SamModel(config).save_pretrained(path)
    image_processor = SamImageProcessorPil(size={"longest_edge": 64}, pad_size={"height": 64, "width": 64})
    SamProcessor(image_processor=image_processor).save_pretrained(path)


@pytest.fixture(scope="module")
def model_dirs(tmp_path_factory):
    root = tmp_path_factory.mktemp("models")
    detector, segmenter = root / "grounding-dino-toy", root / "sam-toy"
    detector.mkdir(), segmenter.mkdir()
    with torch.random.fork_rng():  # fixed random weights without touching the caller's torch RNG
        torch.manual_seed(0)
        _save_detector(detector)
        _save_segmenter(segmenter)
    return str(detector), str(segmenter)


def _config(model_dirs, **overrides) -> PerceptionConfig:
    detector, segmenter = model_dirs
    return PerceptionConfig(**{"backend": "grounded_sam", "detector": detector, "segmenter": segmenter, **overrides})


def _frames(rng: np.random.Generator, w: int = 96, h: int = 72) -> list[CameraFrame]:
    """Two cameras looking straight down at a floor 1 m below with a raised block in view."""
    depth = np.full((h, w), 1.0, np.float32)
    depth[20:50, 30:70] = 0.9
    looking_down = Pose([0.5, 0.0, 1.0], [1.0, 0.0, 0.0, 0.0])  # optical z along world -z
    intrinsics = CameraIntrinsics(w, h, 80.0, 80.0, w / 2, h / 2 - 1, 0.1, 10.0)
    return [CameraFrame(name, rng.integers(0, 256, (h, w, 3), dtype=np.uint8), depth, intrinsics, looking_down) for name in ("a", "b")]


@pytest.fixture(scope="module")
def models(model_dirs):
    return load_models(_config(model_dirs))


def test_prompt_to_boxes_to_masks_to_cloud(model_dirs, models):
    frames = _frames(np.random.default_rng(0))
    config = _config(model_dirs, box_threshold=0.0, text_threshold=0.0, min_points=1, num_points=64)
    result = perceive(frames, PROMPT, config, seed=0, models=models)
    assert result.ok, result.reason
    assert not result.ground_truth
    for frame, dets, mask, cloud in zip(frames, result.detections, result.masks, result.camera_clouds):
        assert dets.detections and all(d.prompt == PROMPT for d in dets.detections)
        scores = [d.score for d in dets.detections]
        assert scores == sorted(scores, reverse=True) and 0.0 <= scores[-1] <= scores[0] <= 1.0
        x0, y0, x1, y1 = dets.detections[0].box
        assert 0 <= x0 <= x1 <= frame.intrinsics.width - 1 and 0 <= y0 <= y1 <= frame.intrinsics.height - 1
        assert mask.labels.shape == frame.depth.shape and not mask.ground_truth
        # The camera's cloud is made of the mask's own pixels.
        assert np.all(mask.labels.ravel()[cloud.fields["pixel"]] == 1)
        masked, _ = deproject(frame, mask.labels > 0)
        assert len(cloud) <= len(masked)
    assert len(result.cloud) == sum(len(c) for c in result.camera_clouds) > 0
    assert result.sample.xyz.shape == (64, 3)


def test_the_same_inputs_give_the_same_result(model_dirs, models):
    config = _config(model_dirs, box_threshold=0.0, text_threshold=0.0, min_points=1, num_points=64)
    a = perceive(_frames(np.random.default_rng(1)), PROMPT, config, seed=5, models=models)
    b = perceive(_frames(np.random.default_rng(1)), PROMPT, config, seed=5, models=models)
    assert a.detections[0].detections == b.detections[0].detections
    np.testing.assert_array_equal(a.sample.xyz, b.sample.xyz)


def test_a_prompt_that_finds_nothing_fails_with_a_reason(model_dirs, models):
    # No sigmoid score reaches 1: nothing passes this box threshold.
    result = perceive(_frames(np.random.default_rng(0)), PROMPT, _config(model_dirs, box_threshold=1.0), seed=0, models=models)
    assert result.status == "failed" and "found nothing" in result.reason and PROMPT in result.reason
    assert result.masks == [] and len(result.sample) == 0


def test_missing_weights_say_what_to_fetch(tmp_path, model_dirs):
    with pytest.raises(UserError) as err:
        load_models(_config(model_dirs, detector="ballpit-tests/absent-model"))
    message = str(err.value)
    assert "\n" not in message and "ballpit-tests/absent-model" in message and "perception.detector" in message
    with pytest.raises(UserError, match="perception.segmenter"):
        load_models(_config(model_dirs, segmenter=str(tmp_path / "empty")))


def test_grounded_sam_without_models_is_a_programming_error(model_dirs):
    with pytest.raises(ValueError, match="load_models"):
        perceive(_frames(np.random.default_rng(0)), PROMPT, _config(model_dirs), seed=0)


def test_detector_text_is_lower_case_with_a_final_period():
    assert detector_text(" A Coffee Mug ") == "a coffee mug."
    assert detector_text("a bowl.") == "a bowl."
