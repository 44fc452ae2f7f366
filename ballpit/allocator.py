"""Process-wide tuning of the C allocator (glibc's malloc) for the pipeline's short-lived buffers.

Every descent step of the grasp stage allocates and frees dozens of tensors of 0.1-3 MB (the
decoder's activations for 40 candidates x 126 query points x 128 channels are 2.6 MB), and
every episode does the same with images and clouds. glibc serves a request of at least its
mmap threshold (128 KiB at start, raised on the fly up to 32 MiB as large blocks are freed) with a fresh
`mmap` and returns it to the kernel when freed, and it hands the top of its heap back to the
kernel whenever more than twice that threshold is free. Either way the next buffer of that
size is new memory, which the kernel must fault in and zero page by page: on this project's
2-core machine that made a descent step at 40 candidates cost 2.6x one at 20 (13.1 against
5.1 ms), not 2x (8.2 against 4.2 ms with `tune()`)
(`benchmarks/ab.py --baseline . --baseline-env BALLPIT_MALLOC=default -- grasp_speed.py --no-reference`).

`tune()` raises both thresholds (`mallopt` `M_MMAP_THRESHOLD`, `M_TRIM_THRESHOLD`), so that
freed buffers stay in the process and are reused. It changes where values live, never what
they are: every stage's output is the same bits (a Table II of 300 episodes recorded with and
without it gave the same logs; `scripts/log_digests.py --check` passes either way). The price
is memory: freed heap is kept for reuse (the free top of the heap up to `TRIM_THRESHOLD`, and
buffers up to `MMAP_THRESHOLD` that were mappings before); measured, the largest process of a
Table II run 795 against 791 MB.

Called by the entry points that run stages (the `ballpit` command, the evaluation's and the
re-run's worker processes, the benchmarks, the tests); a program that imports the package as a
library calls it itself if it wants it. `BALLPIT_MALLOC=default` leaves the allocator as glibc
sets it (for a comparison, or a process that must give memory back); where there is no glibc
(macOS, musl) there is nothing to tune and `tune()` says so by returning False.
"""

from __future__ import annotations

import ctypes
import functools
import os

ENV = "BALLPIT_MALLOC"
# Bytes: a request below this comes from the heap, not a fresh mmap (glibc's own ceiling for its
# moving threshold); and the free top of the heap kept before any is returned to the kernel.
# Measured on the grasp stage (through glibc's MALLOC_*_ environment settings): 32 / 64 MiB as
# fast as 256 / 512 MiB.
MMAP_THRESHOLD = 32 << 20
TRIM_THRESHOLD = 64 << 20

_M_TRIM_THRESHOLD = -1  # glibc's <malloc.h>
_M_MMAP_THRESHOLD = -3

@functools.cache
def tune() -> bool:
    """Raise glibc's mmap and trim thresholds for this process, once (later calls return the
    first one's answer; a refusal is raised again); True if both are set, False where
    `BALLPIT_MALLOC=default` asks for glibc's own settings, or where the C library has no
    `mallopt` (not glibc)."""
    mode = os.environ.get(ENV, "tuned").strip().lower()
    if mode not in ("tuned", "default"):
        from ballpit.errors import UserError

        raise UserError(f"{ENV}={os.environ[ENV]!r}: 'tuned' (the default) or 'default' (glibc's own settings)")
    if mode == "default":
        return False
    try:
        # The C library this process already has (no search for it on disk); macOS's has no
        # mallopt, and Windows has no such handle.
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError, TypeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD))
