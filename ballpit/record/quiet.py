"""Importing PyBullet without its banner: it prints its build time on stderr when first imported,
in the command's process and in every worker a pool spawns, where it says nothing the user needs."""

from __future__ import annotations

import os


def import_pybullet_quietly() -> None:
    """Import pybullet once with stderr (the file descriptor, which its C code writes to) closed."""
    saved, devnull = os.dup(2), os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 2)
    try:
        import pybullet  # noqa: F401
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(devnull)
