"""The base of every config section: typed, frozen, no unknown keys.

Each sub-package declares its own section (for example `ballpit.record.config.WorldConfig`) as a
subclass of `Section`; `ballpit.config` composes them into the one root `Config`. Sections are
pydantic models so that types and ranges are checked when a config is built, and so that the
resolved config serialises to JSON for the episode log.
"""

import json
import types
import typing
from typing import Any

from pydantic import BaseModel, ConfigDict, ValidationInfo, field_validator


def _numeric(annotation: Any) -> bool:
    """Whether a field of this type holds numbers (int or float, optional or in a tuple) and not
    booleans."""
    if annotation in (int, float):
        return True
    args = typing.get_args(annotation)
    if typing.get_origin(annotation) in (typing.Union, types.UnionType):
        return bool not in args and any(_numeric(a) for a in args)
    if typing.get_origin(annotation) is tuple:
        return bool(args) and all(_numeric(a) for a in args if a is not Ellipsis)
    return False


class Section(BaseModel):
    """A config section. Fields carry their defaults and ranges (`Field(ge=..., le=...)`)."""

    # allow_inf_nan=False: a NaN or an infinity is no setting (a NaN position passed every range
    # check and crashed the episode it reached).
    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True, allow_inf_nan=False)

    @field_validator("*", mode="before")
    @classmethod
    def _no_booleans_for_numbers(cls, value: Any, info: ValidationInfo) -> Any:
        """pydantic takes `true` for 1 in a number field: `world.num_balls=true` is a mistake,
        not one ball."""
        if info.field_name is None or not _numeric(cls.model_fields[info.field_name].annotation):
            return value
        items = value if isinstance(value, (list, tuple)) else (value,)
        if any(isinstance(v, bool) for v in items):
            raise ValueError("a boolean is not a number")
        return value


# Keys added after logs were first recorded whose default is not what those logs ran with: a
# recorded config that lacks one ran with the value here. (Keys whose default kept the old
# behaviour need no entry.)
RECORDED_BEFORE: dict[tuple[str, ...], Any] = {
    ("world", "object_sizes"): "compact",  # the container library before it was widened
    ("grasping", "feasibility", "max_points_beyond"): None,  # before the rule (session 15)
    ("grasping", "feasibility", "max_fraction_beyond"): None,  # before the rule (session 16)
    ("episode", "stop_when_landed"): False,  # before the stop (session 17)
    ("kinematics", "hanging_pour_lead"): None,  # before a hanging container's own lead (session 23): pour_lead
    ("grasping", "feasibility", "approach_distance"): 0.0,  # before the approach was judged (session 32)
    ("kinematics", "hanging_pour_angle_deg"): None,  # before a hanging container's own tilt (session 33): pour_angle_deg
}


def as_recorded(data: dict[str, Any]) -> dict[str, Any]:
    """A config dict as recorded in a log or run (`EpisodeReader.config`, run.json), with every
    key of `RECORDED_BEFORE` it lacks set to the value it ran with, so that a replay of an old
    log rebuilds the episode it recorded, not today's default one."""
    out = json.loads(json.dumps(data))
    for path, value in RECORDED_BEFORE.items():
        node = out
        for part in path[:-1]:
            child = node.get(part)
            if not isinstance(child, dict):
                break
            node = child
        else:
            node.setdefault(path[-1], value)
    return out
