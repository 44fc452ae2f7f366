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
    trajectory."""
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
