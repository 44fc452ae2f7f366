"""What made a log: package versions and the code revision, recorded in every file."""

from __future__ import annotations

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
