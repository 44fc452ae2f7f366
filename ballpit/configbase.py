"""The base of every config section: typed, frozen, no unknown keys.

Each sub-package declares its own section (for example `ballpit.record.config.WorldConfig`) as a
subclass of `Section`; `ballpit.config` composes them into the one root `Config`. Sections are
pydantic models so that types and ranges are checked when a config is built, and so that the
resolved config serialises to JSON for the episode log.
"""

from pydantic import BaseModel, ConfigDict


class Section(BaseModel):
    """A config section. Fields carry their defaults and ranges (`Field(ge=..., le=...)`)."""

    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True)
