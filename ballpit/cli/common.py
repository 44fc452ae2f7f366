"""What the sub-commands share: the option types of config files and overrides."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

ConfigFiles = Annotated[list[Path] | None, typer.Option("--config", "-c", help="YAML config file (repeatable).")]
Overrides = Annotated[list[str] | None, typer.Argument(help="key=value overrides, e.g. world.num_balls=7")]
