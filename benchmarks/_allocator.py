"""The benchmarks' call into `ballpit.allocator`, so that they time the stages as the `ballpit`
command runs them, tolerant of a checkout from before it (`benchmarks/ab.py --baseline OLD` runs
this tree's benchmarks on old code: there glibc's own settings stand, as they did)."""

from __future__ import annotations


def tune() -> bool:
    """`ballpit.allocator.tune()` where the package has it; False where it has not."""
    try:
        from ballpit import allocator
    except ImportError:
        return False
    return allocator.tune()
