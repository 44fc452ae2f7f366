"""Outputs written whole: a file appears under its name complete, or not at all."""

from __future__ import annotations

import errno
import os
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from pathlib import Path

_WRITE_ERRORS = {errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EIO, errno.EROFS}


@contextmanager
def whole_file(path: str | Path) -> Iterator[Path]:
    """A new output written beside its place (`.NAME.partial`, yielded) and renamed into `path`
    once the block ends without error; on any error the partial file goes, so a failed write
    (a full disk) leaves nothing under the name, and a retry is not refused for a file that
    exists. For what is remade from its sources (recovered and derived logs, recordings); an
    episode's own log is written in place, so that a crash leaves what it had. Folders on the
    way are made."""
    path = Path(path)
    partial = path.with_name(f".{path.name}.partial")
    path.parent.mkdir(parents=True, exist_ok=True)
    partial.unlink(missing_ok=True)  # one left by a process killed mid-write
    try:
        yield partial
        os.replace(partial, path)
    except BaseException as err:
        with suppress(OSError):
            partial.unlink(missing_ok=True)
        # A full disk names no file: say which. Only a write's errors: an error of another kind
        # that names no file (a reader's FileNotFoundError without its path) is not the output's.
        if isinstance(err, OSError) and err.filename is None and err.errno in _WRITE_ERRORS:
            raise OSError(err.errno, err.strerror, str(path)) from err
        raise
