"""`ballpit datasets shapes` and `ballpit train lndf` as a user runs them: progress, checkpoints
at the interval asked for, a recipe kept beside the checkpoint, Ctrl-C, readable weights."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import torch

from ballpit.pipeline.grasping.config import LNDFConfig
from ballpit.pipeline.grasping.model import LNDF
from ballpit.training import lndf
from ballpit.training.synthetic import make_dataset

from conftest import refused, snapshot

BALLPIT = str(Path(sys.executable).with_name("ballpit"))


@pytest.fixture(scope="module")
def shapes(tmp_path_factory) -> Path:
    from ballpit.training.shapes import build_shapes

    out = tmp_path_factory.mktemp("data") / "shapes"
    build_shapes(out, count=4, seed=0)
    return out


def test_datasets_shapes_shows_progress_and_its_hash(cli, tmp_path):
    result = cli("datasets", "shapes", "--out", tmp_path / "s", "--count", "3")
    assert result.code == 0, result.err
    assert "3/3" in result.err and "sample" in result.err  # the progress bar
    assert "3 samples in 1 shard, sha256 " in result.out
    refused(cli("datasets", "shapes", "--out", tmp_path / "s", "--count", "4"), "holds a different data set")


def test_train_keeps_its_recipe_resumes_only_with_it_and_writes_readable_weights(cli, shapes, tmp_path):
    out = tmp_path / "lndf"
    first = cli("train", "lndf", "--data", shapes, "--out", out, "--steps", "3", "--checkpoint-every", "2")
    assert first.code == 0, first.err
    recipe = json.loads((out / "recipe.json").read_text())
    assert recipe["settings"]["steps"] == 3 and recipe["data"]["manifest"]["count"] == 4 and len(recipe["data"]["sha256"]) == 64
    assert torch.load(out / "checkpoint.pt", weights_only=True)["step"] == 3
    umask = os.umask(0)
    os.umask(umask)
    assert (out / "lndf.safetensors").stat().st_mode & 0o777 == 0o666 & ~umask  # was 0600
    before = snapshot(out)
    refused(cli("train", "lndf", "--data", shapes, "--out", out, "--steps", "4"), "another recipe (settings.steps 3 -> 4)")
    assert snapshot(out) == before
    again = cli("train", "lndf", "--data", shapes, "--out", out, "--steps", "3")
    assert again.code == 0 and "resuming" in again.err and "at step 3 of 3" in again.err
    assert first.out.split("sha256 ")[1].split()[0] == again.out.split("sha256 ")[1].split()[0]


def test_checkpoints_come_at_the_interval_asked_for(tmp_path, monkeypatch):
    written = []
    real = lndf._checkpoint

    def spy(model, optimiser, step, history, out_dir):
        written.append(step)
        real(model, optimiser, step, history, out_dir)

    monkeypatch.setattr(lndf, "_checkpoint", spy)
    torch.manual_seed(0)
    model = LNDF(LNDFConfig(resolution=8, unet_levels=1, latent_dim=8, encoder_hidden=8, decoder_hidden=8, decoder_blocks=1,
                            descriptor_layers=(0,), unet_channels=4))
    data = make_dataset(4, seed=0, cloud_points=100, query_points=100)
    lndf.train(model, data, lndf.TrainSettings(steps=5, batch_size=2, checkpoint_every=2, progress=False, num_threads=1), tmp_path)
    assert written == [2, 4, 5]


def _read_into(stream, buffer: list[str]) -> None:
    for chunk in iter(lambda: stream.read(1), ""):
        buffer.append(chunk)


def _start(args: list[str]) -> tuple[subprocess.Popen, list[str]]:
    proc = subprocess.Popen([BALLPIT, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    buffer: list[str] = []
    threading.Thread(target=_read_into, args=(proc.stderr, buffer), daemon=True).start()
    return proc, buffer


def _wait_for(buffer: list[str], needle: str, proc: subprocess.Popen, timeout_s: float = 300) -> None:
    deadline = time.monotonic() + timeout_s
    while needle not in "".join(buffer):
        assert proc.poll() is None, "".join(buffer)
        assert time.monotonic() < deadline, "".join(buffer)
        time.sleep(0.2)


@pytest.mark.slow
def test_ctrl_c_stops_with_a_checkpoint_and_says_how_to_resume(shapes, tmp_path):
    out = tmp_path / "lndf"
    args = ["train", "lndf", "--data", str(shapes), "--out", str(out), "--steps", "1000"]
    proc, err = _start(args)
    _wait_for(err, "2/1000", proc)  # two steps done (the default checkpoint interval is 100)
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=120) == 130
    text = "".join(err)
    assert "stopping after this step" in text and "the same command resumes it" in text
    step = int(text.split("interrupted at step ")[1].split()[0])
    assert step >= 2 and torch.load(out / "checkpoint.pt", weights_only=True)["step"] == step
    assert len((out / "losses.csv").read_text().splitlines()) == step + 1
    proc, err = _start(args)
    _wait_for(err, f"resuming {out} from its checkpoint at step {step} of 1000", proc)
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=120) == 130


def test_datasets_shapes_takes_the_size_ranges_and_keeps_data_sets_apart(cli, tmp_path):
    refused(cli("datasets", "shapes", "--out", tmp_path / "x", "--count", "2", "--sizes", "huge"), "--sizes huge")
    assert not (tmp_path / "x").exists()
    compact = cli("datasets", "shapes", "--out", tmp_path / "c", "--count", "2")
    real = cli("datasets", "shapes", "--out", tmp_path / "r", "--count", "2", "--sizes", "real")
    assert compact.code == 0 and real.code == 0, real.err
    assert compact.out.split("sha256 ")[1] != real.out.split("sha256 ")[1]  # other containers, other samples
    assert json.loads((tmp_path / "r" / "manifest.json").read_text())["settings"]["object_sizes"] == "real"
    refused(cli("datasets", "shapes", "--out", tmp_path / "r", "--count", "2"), "holds a different data set")
    # a manifest written before the key existed describes a compact data set: it resumes as one
    manifest = json.loads((tmp_path / "c" / "manifest.json").read_text())
    del manifest["settings"]["object_sizes"]
    (tmp_path / "c" / "manifest.json").write_text(json.dumps(manifest))
    again = cli("datasets", "shapes", "--out", tmp_path / "c", "--count", "2")
    assert again.code == 0 and again.out == compact.out
    refused(cli("datasets", "shapes", "--out", tmp_path / "c", "--count", "2", "--sizes", "real"), "holds a different data set")
