"""Where derived files (collision meshes, convex decompositions) are cached.

The cache is content-addressed: a file's name is a digest of what it was made from, so entries
never go stale and concurrent writers agree. The directory is `$BALLPIT_CACHE_DIR` when set, else
`~/.cache/ballpit`; every function that writes to it also takes an explicit directory.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path


def default_cache_dir() -> Path:
    return Path(os.environ.get("BALLPIT_CACHE_DIR") or Path.home() / ".cache" / "ballpit")


def digest(*parts: bytes | str) -> str:
    h = hashlib.sha256()
    for part in parts:
        h.update(part.encode() if isinstance(part, str) else part)
        h.update(b"\0")
    return h.hexdigest()[:24]


def write_once(path: Path, data: bytes) -> Path:
    """Write `data` to `path` unless it exists; atomic, so a reader never sees half a file."""
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        tmp.write_bytes(data)
        os.replace(tmp, path)
    return path
