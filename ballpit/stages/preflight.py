"""What can be checked of a config before anything runs or is written: the files it names.

    check_files(config)       # weights, demos, object mesh, detector, segmenter
    check_stage_files(stage, config)   # those one stage loads (a re-run of it)

A command that runs episodes calls it (and `ballpit.record.run.check_classes`) before it creates its run directory, so a wrong path
or class is refused in a second with one line, and leaves nothing behind (not minutes later, when
the first episode loads it, with a run.json that then refuses the corrected command). Only
what a file is (there, of the right kind, with the header it should have) is checked here, fast:
no model is built and nothing is imported that a command would not import anyway.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path

from ballpit.config import Config
from ballpit.datasets.demos import DemoSet, DemoSetError, default_demo_path
from ballpit.errors import ConfigError, UserError
from ballpit.pipeline.grasping.config import LNDFConfig

WEIGHTS_DIR = Path(__file__).resolve().parent.parent / "assets" / "weights"
DEFAULT_WEIGHTS = WEIGHTS_DIR / "lndf.safetensors"
MESH_SUFFIXES = (".obj", ".stl", ".urdf")
_MAX_SAFETENSORS_HEADER = 100 * 1024 * 1024  # the format's own limit


def weights_path(name: str) -> Path:
    """The weights file `grasping.weights` names ("default": the shipped one)."""
    path = DEFAULT_WEIGHTS if name == "default" else Path(name)
    if not path.is_file():
        hint = " (the package ships none yet: train them with `ballpit train lndf`)" if name == "default" else ""
        raise UserError(f"grasping.weights: no weights file at {path}{hint}")
    return path


def demos_path(name: str) -> Path:
    """The demo set `grasping.demos` names ("default": the shipped mug-handle demos)."""
    path = default_demo_path() if name == "default" else Path(name)
    if not path.is_file():
        raise UserError(f"grasping.demos: no demo set at {path} (`ballpit record demos --out DIR` makes one: DIR/mug_handle.npz)")
    return path


def check_weights(path: Path) -> None:
    """A safetensors file whose metadata holds an L-NDF architecture (what `save_model` writes)."""
    why = ""
    with open(path, "rb") as f:
        head = f.read(8)
        size = struct.unpack("<Q", head)[0] if len(head) == 8 else -1
        if not 2 <= size <= min(_MAX_SAFETENSORS_HEADER, path.stat().st_size - 8):
            why = "it is not a safetensors file"
        else:
            try:
                header = json.loads(f.read(size))
                architecture = header["__metadata__"]["lndf_config"]
                LNDFConfig.model_validate_json(architecture)
            except (ValueError, KeyError, TypeError):
                why = "it is a safetensors file without an L-NDF architecture in its metadata"
    if why:
        raise UserError(f"grasping.weights: {path}: {why} (`ballpit train lndf` writes weights of ours)")


def check_files(config: Config) -> None:
    """Every file the config names is there and of its kind; raises `UserError` naming the key."""
    check_stage_files("grasping", config)
    mesh = config.world.object_mesh
    if mesh:
        path = Path(mesh)
        if not path.is_file():
            raise ConfigError(f"world.object_mesh: no mesh file at {path}")
        if path.suffix.lower() not in MESH_SUFFIXES:
            raise ConfigError(f"world.object_mesh: {path} is not a mesh of a kind we read ({', '.join(MESH_SUFFIXES)})")
    check_stage_files("perception", config)


def check_stage_files(stage: str, config: Config) -> None:
    """The files `stage` loads (`ballpit.stages.resources`) are there and of their kind: the
    grasp stage's weights and demos, the perception stage's detector and segmenter (grounded_sam)
    and its device; the other stages load none. For a re-run of one stage, which needs no mesh
    file (the log holds the container's)."""
    if stage == "grasping":
        check_weights(weights_path(config.grasping.weights))
        try:
            DemoSet.load(demos_path(config.grasping.demos))
        except DemoSetError as err:
            raise DemoSetError(f"grasping.demos: {err}") from None
    if stage == "perception" and config.perception.backend == "grounded_sam":
        for key, name in (("detector", config.perception.detector), ("segmenter", config.perception.segmenter)):
            _check_model(f"perception.{key}", name, config.perception.allow_download)
        _check_device(config.perception.device)


def _check_device(device: str) -> None:
    """The grounded_sam models' device is one this machine has: asked of `torch.<kind>` (its
    device count) where torch has one, else an empty tensor is made on it (torch is imported:
    the stage imports it anyway)."""
    kind, _, index = device.partition(":")
    if kind == "cpu":
        return
    import torch

    if kind == "meta":
        raise ConfigError("perception.device: meta tensors hold no data: the models cannot run there; "
                          "perception.device=cpu runs anywhere")
    try:
        backend = getattr(torch, kind, None)  # torch.hpu and the like import on first use, and may not be there
    except ImportError:
        backend = None
    counts = getattr(backend, "device_count", None)
    available = getattr(backend, "is_available", None)
    if callable(counts) and callable(available):
        # Asked, not used: a tensor made on a CUDA device would hold a context for the whole run.
        count = int(counts()) if available() else 0
        if count == 0 or (index and int(index) >= count):
            have = f"{count} {kind} device{'s' if count != 1 else ''}" if count else f"no {kind} device"
            raise ConfigError(f"perception.device: {device} is not on this machine (it has {have}); "
                              "perception.device=cpu runs anywhere")
        return
    try:
        torch.empty(0, device=device)
    except (RuntimeError, AssertionError, ValueError, ImportError) as err:
        why = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise ConfigError(f"perception.device: {device} is not usable on this machine ({why[:80]}); "
                          "perception.device=cpu runs anywhere") from None


def _check_model(key: str, name: str, allow_download: bool) -> None:
    """A local model directory (with its config.json), or a model id in the Hugging Face cache
    (or one that may be downloaded)."""
    path = Path(name).expanduser()
    if path.exists() or name.startswith((".", "/", "~")) or name.count("/") > 1:
        if not (path / "config.json").is_file():
            raise ConfigError(f"{key}: {path} is not a model directory (no config.json in it)")
        try:
            json.loads((path / "config.json").read_bytes())
        except (UnicodeDecodeError, json.JSONDecodeError) as err:
            raise ConfigError(f"{key}: {path / 'config.json'} is not a model's config ({err})") from None
        return
    if allow_download:
        return
    from huggingface_hub import try_to_load_from_cache

    if not isinstance(try_to_load_from_cache(name, "config.json"), str):
        raise ConfigError(f"{key}: model '{name}' is not in the local Hugging Face cache: fetch it with `hf download {name}`, "
                          f"or save it to a directory and set {key}=DIR, or set perception.allow_download=true")
