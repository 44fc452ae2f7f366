"""The one root config: typed defaults, YAML files, `key=value` overrides, validation.

    cfg = load_config(["my.yaml"], ["perception.backend=oracle", "world.num_balls=7"])

Defaults live in the section classes (each sub-package owns its own); a run is configured by
YAML files applied in order, then `key=value` overrides with dotted keys. Values are parsed as
YAML (`7`, `0.5`, `true`, `[0.5, 0, 0]`, `mug`). Every problem (unknown key, wrong type, value out
of range, unreadable file) raises `ConfigError` with a one-line message naming the key.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import yaml
from pydantic import BaseModel, Field, ValidationError, model_validator

from ballpit.configbase import RECORDED_BEFORE, Section, as_recorded  # noqa: F401 (re-exported: replay's entry points)
from ballpit.errors import ConfigError
from ballpit.pipeline.grasping.config import GraspingConfig
from ballpit.pipeline.held.config import HeldConfig
from ballpit.pipeline.kinematics.config import KinematicsConfig
from ballpit.pipeline.perception.config import PerceptionConfig
from ballpit.record.config import CamerasConfig, DemonstrationConfig, EpisodeConfig, WorldConfig

# Keys that follow another unless given: (key, the key it follows). The geometric backend's
# workspace prior follows `world`, so that moving the container or resizing the balls does not
# leave perception looking elsewhere; the grasp check's way in follows the kinematics stage's
# back-off, so that a longer approach is also judged clear of the cloud.
FOLLOWS: tuple[tuple[tuple[str, ...], tuple[str, ...]], ...] = (
    (("perception", "geometric", "expected_position"), ("world", "container_position")),
    (("perception", "geometric", "ball_radius"), ("world", "ball_radius")),
    (("grasping", "feasibility", "approach_distance"), ("kinematics", "pregrasp_distance")),
)
_MISSING = object()


def _lookup(node: Any, path: tuple[str, ...]) -> Any:
    """The value at `path` in a raw config (sections given as dicts or models), or `_MISSING`."""
    for part in path:
        if isinstance(node, BaseModel):
            node = node.model_dump()
        if not isinstance(node, dict) or part not in node:
            return _MISSING
        node = node[part]
    return node


def _with_default(node: Any, path: tuple[str, ...], value: Any) -> Any:
    """`node` with `value` at `path` where nothing is there (copies along the path, never
    mutates); a section given as something other than a dict is left to validation."""
    if not isinstance(node, dict):
        return node
    head, rest = path[0], path[1:]
    if not rest:
        return node if head in node else {**node, head: value}
    child = node.get(head) or {}
    changed = _with_default(child, rest, value)
    return node if changed is child else {**node, head: changed}


class Config(Section):
    world: WorldConfig = Field(default_factory=WorldConfig)
    cameras: CamerasConfig = Field(default_factory=CamerasConfig)
    episode: EpisodeConfig = Field(default_factory=EpisodeConfig)
    perception: PerceptionConfig = Field(default_factory=PerceptionConfig)
    grasping: GraspingConfig = Field(default_factory=GraspingConfig)
    kinematics: KinematicsConfig = Field(default_factory=KinematicsConfig)
    held: HeldConfig = Field(default_factory=HeldConfig)
    demo: DemonstrationConfig = Field(default_factory=DemonstrationConfig)

    @model_validator(mode="before")
    @classmethod
    def _keys_follow(cls, data: Any) -> Any:
        """Each key of `FOLLOWS` takes the value of the key it follows unless it is given
        explicitly (a config read back from a log or a run holds both, so it keeps what it
        recorded)."""
        for key, source in FOLLOWS:
            value = _lookup(data, source)
            if value is not _MISSING:
                data = _with_default(data, key, value)
        return data

    def to_json(self) -> str:
        return self.model_dump_json()

    @staticmethod
    def from_json(text: str) -> Config:
        return build_config(json.loads(text))

    def override(self, overrides: Iterable[str]) -> Config:
        """A copy with `key=value` overrides applied (validated like any other config)."""
        return build_config(apply_overrides(self.model_dump(mode="json"), overrides))


def _format_error(err: ValidationError) -> str:
    first = err.errors()[0]
    key = ".".join(str(p) for p in first["loc"]) or "<root>"
    kind = first["type"]
    if kind == "extra_forbidden":
        return f"unknown config key '{key}'"
    if kind == "model_type":
        return f"config key '{key}' is a section, not a value: set its keys ({key}.NAME=VALUE)"
    given = first.get("input")
    if kind in ("tuple_type", "list_type") and isinstance(given, dict) and given and all(str(k).isdigit() for k in given):
        return (f"config key '{key}' is a list: its items cannot be set by index ({key}.{next(iter(given))}...); "
                f"give the whole list ({key}=[...])")
    given_text = f" (got {_shortened(repr(given))})" if not isinstance(given, dict) else ""
    return f"config key '{key}': {first['msg'].lower()}{given_text}"


class _DuplicateKey(yaml.YAMLError):
    """A mapping that gives one key twice (`_Loader.flatten_mapping`)."""


class _Loader(yaml.SafeLoader):
    """YAML as a config reads it: PyYAML's safe loader with YAML 1.2's booleans, `true` and
    `false` only. PyYAML (YAML 1.1) also reads `on`, `off`, `yes` and `no` as booleans, which
    turned `kinematics.exit_aim=off` (one of "off", "hanging", "all") into False and refused it;
    here they stay words, which a true/false key still takes (pydantic reads "off" and "yes" as
    booleans) and a key of words takes as itself. A mapping that gives a key twice is refused
    (PyYAML kept the last one, silently)."""

    def __init__(self, stream: str) -> None:
        super().__init__(stream)
        self._checked: set[int] = set()

    def flatten_mapping(self, node: yaml.MappingNode) -> None:
        # Checked here, once per node and before PyYAML rewrites it in place: flattening puts a
        # merge's keys (`<<: *base`) beside the node's own, which may override them. A node
        # merged somewhere before it is built itself is flattened (and checked) then.
        if id(node) not in self._checked:
            self._checked.add(id(node))
            seen = set()
            for key_node, _ in node.value:
                if isinstance(key_node, yaml.ScalarNode) and key_node.tag != "tag:yaml.org,2002:merge":
                    key = (key_node.tag, key_node.value)
                    if key in seen:
                        raise _DuplicateKey(f"key {key_node.value!r} is given twice (line {key_node.start_mark.line + 1})")
                    seen.add(key)
        super().flatten_mapping(node)


_Loader.yaml_implicit_resolvers = {
    first: [(tag, regexp) for tag, regexp in resolvers if tag != "tag:yaml.org,2002:bool"]
    for first, resolvers in yaml.SafeLoader.yaml_implicit_resolvers.items()
}
_Loader.add_implicit_resolver("tag:yaml.org,2002:bool", re.compile(r"^(?:true|True|TRUE|false|False|FALSE)$"), list("tTfF"))


MAX_VALUES = 100_000  # strings, numbers, lists and mappings in one file or override, aliases counted each time
MAX_CONFIG_BYTES = 1 << 20  # a config file is a few kB


def _shortened(text: str, limit: int = 80) -> str:
    """`text` cut to `limit` characters for a one-line message, saying how long it was."""
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"


def _load_yaml(text: str) -> Any:
    data = yaml.load(text, Loader=_Loader)  # a SafeLoader: plain data only
    _check_size(data)
    return data


def _check_size(data: Any) -> None:
    """Refuse YAML that holds more than `MAX_VALUES` values once its aliases are expanded: a
    few hundred bytes of nested aliases (`&a [*b, *b, ...]`) stand for billions of values, which
    validating (or printing) would take minutes and gigabytes to spell out. Counted once per
    distinct list or mapping, so the count itself is cheap; an alias that holds itself is a
    `ValueError` and nesting past Python's recursion limit a `RecursionError` (not plain data)."""
    sizes: dict[int, int] = {}
    active: set[int] = set()

    def size(value: Any) -> int:
        if not isinstance(value, (dict, list)):
            return 1
        key = id(value)
        if key in sizes:
            return sizes[key]
        if key in active:
            raise ValueError("an alias that holds itself")
        active.add(key)
        children = [*value.keys(), *value.values()] if isinstance(value, dict) else value
        total = 1 + sum(size(child) for child in children)
        active.discard(key)
        if total > MAX_VALUES:
            raise _TooLarge
        sizes[key] = total
        return total

    size(data)


class _TooLarge(ValueError):
    """YAML past `MAX_VALUES` values (`_check_size`)."""


def build_config(data: dict[str, Any] | None = None) -> Config:
    """Validate a nested dict into a Config; one-line `ConfigError` on any problem."""
    try:
        return Config.model_validate(data or {})
    except ValidationError as err:
        raise ConfigError(_format_error(err)) from None


def parse_value(text: str) -> Any:
    """An override's value as YAML reads it (`7`, `0.5`, `true`, `[0.5, 0, 0]`; else the text)."""
    try:
        value = _load_yaml(text) if text.strip() else ""
        json.dumps(value)  # plain data, as a config file must hold (`read_yaml`)
        return value
    except _DuplicateKey as err:
        raise ConfigError(f"override value {_shortened(repr(text))}: {err}") from None
    except (yaml.YAMLError, TypeError):  # not YAML, or YAML's date or binary: the text itself
        return text
    except _TooLarge:
        raise ConfigError(f"override value {_shortened(repr(text))} holds more than {MAX_VALUES} values "
                          "(aliases expanded): a config value is a number, a word or a short list") from None
    except (ValueError, RecursionError):
        raise ConfigError(f"override value {_shortened(repr(text))} is not plain data "
                          "(an alias that holds itself, or nesting too deep)") from None


def apply_overrides(data: dict[str, Any], overrides: Iterable[str]) -> dict[str, Any]:
    """Apply `a.b.c=value` overrides to a nested dict (a new dict is returned)."""
    out = json.loads(json.dumps(data))
    for item in overrides:
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ConfigError(f"override '{item}' is not of the form key=value")
        node = out
        parts = key.split(".")
        for i, part in enumerate(parts[:-1]):
            child = node.get(part)
            if child is None:
                child = node[part] = {}
            elif not isinstance(child, dict):
                raise ConfigError(f"config key '{'.'.join(parts[: i + 1])}' has no sub-keys")
            node = child
        node[parts[-1]] = parse_value(value)
    return out


def _deep_merge(base: dict[str, Any], update: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in update.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _deep_merge(out[key], value)
        else:
            out[key] = value
    return out


def read_yaml(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    piped = str(path) == "/dev/stdin" or str(path).startswith("/dev/fd/")  # a pipe: `-c <(...)`, `-c /dev/stdin`
    if path.exists() and not path.is_file() and not piped:
        # a directory, or a named FIFO or a device, which reading would wait on for ever
        raise ConfigError(f"config file {path} is not a regular file (give a file, or a pipe as /dev/stdin)")
    try:
        with open(path, "rb") as f:
            raw = f.read(MAX_CONFIG_BYTES + 1)
        if len(raw) > MAX_CONFIG_BYTES:
            raise ConfigError(f"config file {path} is over {MAX_CONFIG_BYTES >> 20} MB: a config file is a few kB")
        data = _load_yaml(raw.decode())
        json.dumps(data)  # plain data: no date or binary value (`_check_size` has refused aliases and nesting)
    except FileNotFoundError:
        raise ConfigError(f"config file not found: {path}") from None
    except (OSError, UnicodeDecodeError) as err:
        raise ConfigError(f"cannot read config file {path}: {err}") from None
    except _TooLarge:
        raise ConfigError(f"config file {path} holds more than {MAX_VALUES} values once its aliases are expanded: "
                          "a config file holds settings, not data") from None
    except (ValueError, TypeError, RecursionError):
        raise ConfigError(f"config file {path} is not plain data: an alias that holds itself, a value that is "
                          "not a string, number, list or mapping, or nesting too deep") from None
    except _DuplicateKey as err:
        raise ConfigError(f"config file {path}: {err}") from None
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark else ""
        raise ConfigError(f"config file {path} is not valid YAML{where}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"config file {path} must hold a mapping of keys, not {type(data).__name__}")
    return data


def load_config(
    files: Iterable[str | Path] = (), overrides: Iterable[str] = (), base: dict[str, Any] | None = None
) -> Config:
    """Defaults (or `base`), then each YAML file in order, then the `key=value` overrides."""
    data: dict[str, Any] = dict(base or {})
    for f in files:
        data = _deep_merge(data, read_yaml(f))
    return build_config(apply_overrides(data, overrides))
