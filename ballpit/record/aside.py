"""Keeping what an episode cut short wrote, beside the log recorded again in its place.

A run started again sets aside the log of the episode that was cut (`ballpit.record.run`), and so
does a pool that re-runs the episodes a dead worker had in flight beside it
(`ballpit.record.executors.ProcessExecutor`): never deleted, never in the way of the new log.
"""

from __future__ import annotations

import os
from pathlib import Path

from ballpit.errors import UserError
from ballpit.log.integrity import MAGIC
from ballpit.log.recover import recover


def set_aside(path: Path) -> Path:
    """Keep what an interrupted or damaged episode wrote: recovered into a valid file beside it
    (`<id>.broken-<k>.mcap`). The original bytes are kept too (`<id>.broken-<k>.raw`) unless the
    log was merely cut short (the recovery dropped nothing and the file does not end as a
    finished one): a damaged log's recovery drops the chunks whose CRC fails, or all after a
    length the damage changed, and those bytes are the user's, not ours to delete."""
    k = 0
    while (kept := path.with_name(f"{path.stem}.broken-{k}.mcap")).exists() or kept.with_suffix(".raw").exists():
        k += 1
    try:
        report = recover(path, kept)
    except UserError:
        os.replace(path, kept.with_suffix(".raw"))  # not even a readable header: keep the bytes
    else:
        if report.dropped or _ends_written(path):
            os.replace(path, kept.with_suffix(".raw"))
        else:
            path.unlink()
    return kept


def _ends_written(path: Path) -> bool:
    """Whether the file ends as a finished MCAP file does (its closing magic): one that needs a
    recovery then was damaged, not cut, though the recovery may read it as cut short (a record
    length the damage pointed past the end)."""
    with open(path, "rb") as f:
        f.seek(0, os.SEEK_END)
        if f.tell() < len(MAGIC):
            return False
        f.seek(-len(MAGIC), os.SEEK_END)
        return f.read() == MAGIC
