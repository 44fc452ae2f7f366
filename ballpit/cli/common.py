"""What the sub-commands share: the option types of config files and overrides, how a flag
and a config key that say the same thing are reconciled (they must agree), and the check of an
output path before anything is computed."""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path
from typing import Annotated, Any

import typer

from ballpit.errors import UserError

ConfigFiles = Annotated[list[Path] | None, typer.Option("--config", "-c", help="YAML config file (repeatable, applied in order).")]


def refuse_repeated(overrides: list[str] | None) -> list[str] | None:
    """Refuse a config key the overrides set twice with different values (`a.b=1 a.b=2`), or a key
    beside a key inside it (`world.ball={radius: 0.02}` and `world.ball.radius=0.03`): applied in
    order, the last would win silently over what the user also typed. Repeating a setting to the
    same value says one thing, and is taken. (Config files are layers: a key a later file or an
    override sets again is not refused.)"""
    from ballpit.config import parse_value

    seen: dict[str, tuple[str, object]] = {}
    for item in overrides or []:
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or not key:
            continue  # malformed: `apply_overrides` says so
        parsed = parse_value(value)
        if key in seen and seen[key][1] != parsed:
            raise UserError(f"{seen[key][0]} and {item}: {key} is set twice; give it once")
        for other, (first, _) in seen.items():
            if other.startswith(key + ".") or key.startswith(other + "."):
                raise UserError(f"{first} and {item}: one sets a key inside the other; give one of them")
        seen.setdefault(key, (item, parsed))
    return overrides


Overrides = Annotated[list[str] | None, typer.Argument(help="key=value overrides, e.g. world.num_balls=7",
                                                       callback=refuse_repeated)]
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


# What a run sets for each of its episodes, and a re-simulation takes from the recorded one.
PER_EPISODE = ("world.object_class", "world.object_instance")


def refuse_keys(given: dict[str, tuple[Any, str]], keys: Iterable[str], why: str) -> None:
    """Refuse config keys that the command sets itself (silently overridden otherwise)."""
    for key in keys:
        if key in given:
            raise UserError(f"{given[key][1]}: {key} {why}")


def setting(words: dict[str, str], key: str, flag: str, given, kind: type = str):
    """A run setting (`evaluate`, `replay whatif`) from its flag or its bare word `key=...` (they
    must agree; None: neither)."""
    if key not in words:
        if isinstance(given, str) and not given.strip():  # `--executor ""` is no choice either
            raise UserError(f"{flag} {given!r}: give a value (or leave {flag} out for the default)")
        return given
    word = words[key]
    if not word.strip():  # `executor=` is no choice of executor, not the default one
        raise UserError(f"{key}=: give a value (or leave {key} out for the default)")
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
    settings: dict[str, str] = {}
    overrides: list[str] = []
    for arg in args:
        key, sep, value = arg.partition("=")
        if sep and "." not in key and key in keys:
            if key in settings and settings[key] != value:
                raise UserError(f"{key}={settings[key]} and {arg}: {key} is given twice; give it once")
            settings[key] = value
        elif sep and "." not in key:
            raise UserError(f"unknown {what} setting {key!r} (known: {', '.join(sorted(keys))}); config keys have dots")
        else:
            overrides.append(arg)
    refuse_repeated(overrides)
    return settings, overrides


def check_output(path: Path, flag: str, *, directory: bool = False, new: bool = False, force: bool | None = None) -> None:
    """Refuse, on one line, an output path the command could not create: a file where a folder
    is asked for or the other way round, one under a file, in a folder that cannot be written
    (read-only file system, no permission), or with a name longer than the file system takes.
    `new`: a file output must not exist yet, unless `force` (a command with `--force` passes its
    value; None: the command has no such flag). Whether an existing folder may be reused is the
    command's to say. (A disk that fills up while writing is the top-level `OSError` handler's:
    `ballpit.cli.main`.) Every output is first refused inside a run's own files
    (`check_not_in_run`), whatever `force` says."""
    check_not_in_run(path, flag)
    try:
        _check_output(path, flag, directory, new, force)
    except OSError as err:  # e.g. a name too long to even look up
        raise UserError(f"{flag} {path}: {err.strerror or err}") from None


def refuse_run_folder(out: Path, what: str) -> None:
    """Refuse an --out that is a recorded run's folder (it holds a run.json, which a run writes
    before anything else), for a command whose output is of another kind: `what` names it ("the
    shapes")."""
    if (out / "run.json").exists():
        raise UserError(f"--out {out} is a run directory: choose another folder for {what}")


def check_not_in_run(path: Path, flag: str) -> None:
    """Refuse an output that is, or (through a link) writes to, a run's own files: its run.json,
    its index.parquet, or anything in its episodes/ folder (the logs `evaluate`, `replay` and
    `analysis` read; a re-run written there was counted as an episode of the run). `--force`
    does not lift this: overwriting them loses the run."""
    try:
        resolved = path.resolve()
    except (OSError, RuntimeError) as err:  # RuntimeError: a loop of symbolic links (Python 3.11)
        raise UserError(f"{flag} {path}: {getattr(err, 'strerror', None) or 'a loop of symbolic links'}") from None
    for folder in resolved.parents:
        if not (folder / "run.json").is_file() or not (folder / "episodes").is_dir():
            continue
        inner = resolved.relative_to(folder).parts
        if inner[0] == "episodes" or inner in (("run.json",), ("index.parquet",)):
            raise UserError(f"{flag} {path} is {'in' if inner[0] == 'episodes' else 'one of'} the run {folder}'s own "
                            f"{'logs' if inner[0] == 'episodes' else 'files'} (what `evaluate`, `replay` and `analysis` "
                            "read): choose a path outside them")
        return


def _check_output(path: Path, flag: str, directory: bool, new: bool, force: bool | None) -> None:
    what = "folder" if directory else "file"
    if path.exists():
        if directory and not path.is_dir():
            raise UserError(f"{flag} {path} is a file: give a directory")
        if not directory and path.is_dir():
            raise UserError(f"{flag} {path} is a directory: give a file name")
        if new and not force:
            raise UserError(f"{path} exists already: choose another {flag}" + ("" if force is None else ", or --force to overwrite it"))
        # written in: the output folder itself, or an existing file's folder
        writable_in, missing = (path if path.is_dir() else path.parent), []
    else:
        ancestor, missing = path, []
        while not ancestor.exists() and ancestor.parent != ancestor:  # the nearest existing path above
            missing.append(ancestor.name)
            ancestor = ancestor.parent
        if not ancestor.is_dir():
            raise UserError(f"{flag} {path}: {ancestor} is a file, not a folder, so no {what} can be made under it")
        writable_in = ancestor
    if not os.access(writable_in, os.W_OK | os.X_OK):
        raise UserError(f"{flag} {path}: cannot write in {writable_in} (a read-only file system, or no permission)")
    if missing:
        try:
            longest = int(os.pathconf(writable_in, "PC_NAME_MAX"))
        except (OSError, ValueError):
            longest = 255
        for name in missing:
            if len(os.fsencode(name)) > longest:
                raise UserError(f"{flag} {path}: a name of {len(os.fsencode(name))} bytes is longer than the "
                                f"{longest} this file system takes")
