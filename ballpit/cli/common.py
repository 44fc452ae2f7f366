"""What the sub-commands share: the option types of config files and overrides, and how a flag
and a config key that say the same thing are reconciled (they must agree)."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Annotated, Any

import typer

from ballpit.errors import UserError

ConfigFiles = Annotated[list[Path] | None, typer.Option("--config", "-c", help="YAML config file (repeatable, applied in order).")]
Overrides = Annotated[list[str] | None, typer.Argument(help="key=value overrides, e.g. world.num_balls=7")]
Force = Annotated[bool, typer.Option("--force", help="Overwrite the output if it exists.")]
# The executor of a command that runs episodes (`evaluate`, `replay whatif`), also taken as words.
ExecutorKind = Annotated[str | None, typer.Option("--executor", help="process (default), serial or ray.")]
RayAddress = Annotated[str | None, typer.Option("--ray-address", help="A Ray cluster to join (auto, HOST:PORT, ray://HOST:PORT).")]


def _flatten(data: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in data.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(_flatten(value, f"{name}."))
        else:
            out[name] = value
    return out


def given_keys(files: Iterable[Path], overrides: Iterable[str]) -> dict[str, tuple[Any, str]]:
    """The dotted config keys the user set, with their (parsed) values and where they were set
    (the last setting of a key wins, as in `load_config`)."""
    from ballpit.config import parse_value, read_yaml

    given: dict[str, tuple[Any, str]] = {}
    for path in files:
        given.update({k: (v, str(path)) for k, v in _flatten(read_yaml(path)).items()})
    for item in overrides:
        key, sep, value = item.partition("=")
        if sep:
            given[key.strip()] = (parse_value(value), item)
    return given


def refuse_disagreement(given: dict[str, tuple[Any, str]], key: str, value: Any, flag: str) -> None:
    """A flag sets `key` to `value`: refuse a config file or override that sets it otherwise."""
    if key in given and given[key][0] != value:
        raise UserError(f"{flag} and {given[key][1]} disagree ({key}): give one of them")


def refuse_keys(given: dict[str, tuple[Any, str]], keys: Iterable[str], why: str) -> None:
    """Refuse config keys that the command sets itself (silently overridden otherwise)."""
    for key in keys:
        if key in given:
            raise UserError(f"{given[key][1]}: {key} {why}")


def setting(words: dict[str, str], key: str, flag: str, given, kind: type = str):
    """A run setting (`evaluate`, `replay whatif`) from its flag or its bare word `key=...` (they
    must agree; None: neither)."""
    if key not in words:
        return given
    word = words[key]
    try:
        value = kind(word)
    except ValueError:
        raise UserError(f"{key}={word}: expected a whole number") from None
    if given is not None and given != value:
        raise UserError(f"{flag} {given} and {key}={word} disagree: give one of them")
    return value


def split_settings(args: list[str], keys: set[str], what: str) -> tuple[dict[str, str], list[str]]:
    """Bare `key=value` words naming one of a command's settings `keys` (no dot), and the config
    overrides (dotted keys); a bare word that is neither is refused, naming `what` it would be."""
    settings, overrides = {}, []
    for arg in args:
        key, sep, value = arg.partition("=")
        if sep and "." not in key and key in keys:
            settings[key] = value
        elif sep and "." not in key:
            raise UserError(f"unknown {what} setting {key!r} (known: {', '.join(sorted(keys))}); config keys have dots")
        else:
            overrides.append(arg)
    return settings, overrides
