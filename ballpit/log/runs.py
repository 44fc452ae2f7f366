"""A run directory's record, `run.json`, read the one way every command reads it.

The commands that record runs (`record eval`, `evaluate`, `replay whatif`) write it as
`{"config": {...}, ["whatif": {...},] "episodes": [{field of an episode card: value}, ...]}`
beside the run's `index.parquet` and `episodes/`. A recording resumes from it (and refuses one
that is not a run's), a what-if takes its source's config from it, and the analysis reads the
episodes it plans; each judges the parts it uses, and all of them the shape here.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from ballpit.errors import UserError


class RunRecordError(ValueError):
    """A run.json that is not a run's record; its text says what is wrong, to follow the path."""


def read_run_json(path: str | Path) -> dict[str, Any]:
    """The record in the run.json `path`: a JSON object with a "config" object and an "episodes"
    list of objects. A missing file raises FileNotFoundError (a folder that is not a run yet);
    one that cannot be read or parsed, or is of another shape, `RunRecordError`."""
    try:
        record = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise RunRecordError(f"is unreadable ({err})") from None
    if not isinstance(record, dict) or not isinstance(record.get("config"), dict) or not isinstance(record.get("episodes"), list):
        raise RunRecordError("is not a run record (no config and episode list)")
    if not all(isinstance(entry, dict) for entry in record["episodes"]):
        raise RunRecordError("is not a run record (an episode entry that is not an object)")
    return record


def check_run_dir(run: str | Path, flag: str = "") -> Path:
    """`run` as a Path, refused (`UserError`, naming `flag` when given) unless it is a folder: a
    file given for a run is told apart from a path with nothing there."""
    path, named = Path(run), f"{flag} {run}" if flag else str(run)
    if path.is_file():
        raise UserError(f"{named} is a file, not a run directory (give the folder a recording wrote)")
    if not path.is_dir():
        raise UserError(f"{named}: no such run directory")
    return path
