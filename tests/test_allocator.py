"""`ballpit.allocator`: glibc's thresholds raised, so that a freed buffer of a few MB is reused.

Each claim runs in a fresh interpreter: a process's malloc settings are its own and cannot be put
back, and the claim is about what a process that just started does.
"""

from __future__ import annotations

import ctypes.util
import os
import subprocess
import sys

import pytest

BALLPIT = os.path.join(os.path.dirname(sys.executable), "ballpit")

# Allocates 4 MB (above glibc's starting mmap threshold of 128 KiB) and says whether it was
# served by a fresh mmap: `mallinfo2().hblks` counts the blocks glibc holds that way.
PROBE = """
import ctypes, ctypes.util, sys
class Info(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks",
                                                "fsmblks", "uordblks", "fordblks", "keepcost")]
libc = ctypes.CDLL(ctypes.util.find_library("c"))
libc.mallinfo2.restype = Info
libc.malloc.restype = ctypes.c_void_p
libc.malloc.argtypes = [ctypes.c_size_t]
libc.free.argtypes = [ctypes.c_void_p]
from ballpit import allocator
tuned = allocator.tune()
before = libc.mallinfo2().hblks
block = libc.malloc(4 << 20)
mapped = libc.mallinfo2().hblks - before
libc.free(block)
print(tuned, mapped)
"""


def _glibc_with_mallinfo2() -> bool:
    name = ctypes.util.find_library("c")
    return bool(name) and hasattr(ctypes.CDLL(name), "mallinfo2")


needs_glibc = pytest.mark.skipif(not _glibc_with_mallinfo2(), reason="glibc 2.33+ only (mallinfo2)")


def _probe(**env: str) -> list[str]:
    environ = {k: v for k, v in os.environ.items() if k != "BALLPIT_MALLOC"} | env
    proc = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, timeout=60, env=environ)
    assert proc.returncode == 0, proc.stderr
    return proc.stdout.split()


@needs_glibc
def test_a_tuned_process_serves_a_4mb_buffer_from_its_heap():
    assert _probe() == ["True", "0"]


@needs_glibc
def test_default_leaves_glibcs_settings_and_a_4mb_buffer_is_a_fresh_mapping():
    # The control: the probe can tell the two apart.
    assert _probe(BALLPIT_MALLOC="default") == ["False", "1"]


def test_the_command_refuses_a_bad_setting_on_one_line():
    environ = dict(os.environ, BALLPIT_MALLOC="fast")
    proc = subprocess.run([BALLPIT, "config", "show"], capture_output=True, text=True, timeout=120, env=environ)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        "ballpit: error: BALLPIT_MALLOC='fast': 'tuned' (the default) or 'default' (glibc's own settings)"]
    assert "Traceback" not in proc.stderr + proc.stdout


def _pool_probe(spec, config, resources, path):
    """A task for an evaluation's pool worker: whether a 4 MB buffer comes from a fresh mapping."""
    import ctypes

    class Info(ctypes.Structure):
        _fields_ = [(n, ctypes.c_size_t) for n in ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks",
                                                    "fsmblks", "uordblks", "fordblks", "keepcost")]

    libc = ctypes.CDLL(None)
    libc.mallinfo2.restype = Info
    libc.malloc.restype = ctypes.c_void_p
    libc.malloc.argtypes = [ctypes.c_size_t]
    libc.free.argtypes = [ctypes.c_void_p]
    before = libc.mallinfo2().hblks
    block = libc.malloc(4 << 20)
    mapped = libc.mallinfo2().hblks - before
    libc.free(block)
    return mapped


@needs_glibc
@pytest.mark.parametrize(("setting", "mapped"), [(None, 0), ("default", 1)])
def test_an_evaluations_pool_workers_are_tuned(setting, mapped, monkeypatch):
    """The workers `ballpit evaluate` records in are spawned: fresh processes with glibc's own
    settings until their initializer tunes them (and BALLPIT_MALLOC=default reaches them too)."""
    from ballpit.config import Config
    from ballpit.record.executors import ProcessExecutor

    if setting is None:
        monkeypatch.delenv("BALLPIT_MALLOC", raising=False)
    else:
        monkeypatch.setenv("BALLPIT_MALLOC", setting)
    assert list(ProcessExecutor(1).run(Config(), [(None, None)], task=_pool_probe)) == [mapped]
