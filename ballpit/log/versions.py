"""What made a log: package versions and the code revision, recorded in every file."""

from __future__ import annotations

import platform
import subprocess
from functools import lru_cache
from importlib import metadata
from pathlib import Path

PACKAGES = (
    "ballpit", "numpy", "torch", "pybullet", "mcap", "protobuf", "open3d",
    "transformers", "pytorch-kinematics", "rerun-sdk",
)


@lru_cache(maxsize=1)
def package_versions() -> dict[str, str]:
    out = {}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


@lru_cache(maxsize=1)
def code_revision() -> dict[str, str]:
    """The git commit of the package's checkout (and whether it had local changes), if any."""
    root = Path(__file__).resolve().parents[2]

    def git(*args: str) -> str:
        return subprocess.run(
            ["git", "-C", str(root), *args], capture_output=True, text=True, timeout=5, check=True
        ).stdout.strip()

    try:
        revision = git("rev-parse", "HEAD")
        dirty = bool(git("status", "--porcelain", "--untracked-files=no", "--", "ballpit"))
    except (OSError, subprocess.SubprocessError):
        return {"revision": "unknown", "dirty": "unknown", "version": package_versions()["ballpit"]}
    return {"revision": revision, "dirty": str(dirty).lower(), "version": package_versions()["ballpit"]}


@lru_cache(maxsize=1)
def machine() -> str:
    """What decides the last bits of the numbers on this machine: the architecture, the CPU
    model, torch's kernel level and numpy's enabled SIMD extensions. A simulated episode (and
    anything made from one, such as the shipped demo set) is bit for bit the same only between
    machines with the same line: a chaotic simulation turns a last-bit difference into another
    trajectory. The line is not enough (`cpu_id`): a virtual CPU's model name can hide its
    generation."""
    import numpy as np
    import torch
    from numpy._core._multiarray_umath import __cpu_features__ as features

    model = platform.processor() or platform.machine()
    try:
        names = [line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                 if line.startswith("model name")]
        model = names[0] if names else model
    except OSError:
        pass
    simd = ",".join(sorted(k for k, on in features.items() if on and k.startswith(("AVX", "X86_V", "ASIMD", "SVE"))))
    return (f"{platform.machine()}, {model}, torch {torch.backends.cpu.get_cpu_capability()}, "
            f"numpy {np.__version__} SIMD {simd or 'none'}")


@lru_cache(maxsize=1)
def cpu_id() -> str:
    """The CPU's vendor, family and model numbers (`/proc/cpuinfo`), e.g. "AuthenticAMD family 26
    model 2"; "unknown" where the system does not say. Two machines with the same `machine()` line
    can still differ in the simulation's last bits (measured: two cloud VMs that name themselves
    "AMD EPYC" with the same line, session 23's on family 26 and sessions 16-22's, whose numbers
    went unrecorded, gave other demo arrays and episode logs); this tells them apart."""
    try:
        fields = dict(line.split(":", 1) for line in Path("/proc/cpuinfo").read_text().splitlines() if ":" in line)
    except OSError:
        return "unknown"
    fields = {k.strip(): v.strip() for k, v in fields.items()}
    if not {"vendor_id", "cpu family", "model"} <= fields.keys():
        return "unknown"
    return f"{fields['vendor_id']} family {fields['cpu family']} model {fields['model']}"
