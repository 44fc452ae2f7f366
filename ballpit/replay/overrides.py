"""A stage re-run's overrides, read and checked before anything heavy is imported (the stage
table imports the pipeline and torch: seconds), so that a mistyped key is refused at once.

    stage_overrides("grasping", ["iterations=50"])   # -> ["grasping.iterations=50"]
"""

from __future__ import annotations

from pydantic import BaseModel

from ballpit.config import Config
from ballpit.errors import ConfigError, UserError
from ballpit.stages.names import SECTIONS


def stage_overrides(stage: str, overrides: list[str]) -> list[str]:
    """Overrides of a stage re-run may omit the stage's section: `iterations=50` means
    `grasping.iterations=50`. Another section's keys are refused: a re-run changes only its stage."""
    section = SECTIONS.get(stage, stage)  # the section the stage is passed (`stages.table.STAGES`)
    out = []
    for item in overrides:
        head = item.split("=", 1)[0].strip().split(".")[0]
        if head == section:
            out.append(item)
        elif head in Config.model_fields:
            raise UserError(f"{item}: a {stage} re-run changes only {section}.* settings; {head}.* is the episode's "
                            "(`ballpit replay resim` re-simulates it with other settings)")
        else:
            read_as = f"{section}.{item}"
            unknown = _unknown_part(read_as.split("=", 1)[0].strip())
            if unknown:  # named as typed: "grasping.nosuch" was no key the user wrote
                raise ConfigError(f"{item.split('=', 1)[0].strip()} (read as {read_as.split('=', 1)[0].strip()}, a "
                                  f"{stage} re-run's key): unknown config key '{unknown}'")
            out.append(read_as)
    return out


def _unknown_part(key: str) -> str:
    """The first prefix of a dotted `key` that names no config field ("" when every part does,
    up to a setting: its value, and any rule between settings, is the config's to judge with the
    episode's recorded values)."""
    model: type[BaseModel] | None = Config
    parts = key.split(".")
    for i, part in enumerate(parts):
        if model is None or part not in model.model_fields:
            return ".".join(parts[: i + 1]) if model is not None else ""
        annotation = model.model_fields[part].annotation
        model = annotation if isinstance(annotation, type) and issubclass(annotation, BaseModel) else None
    return ""
