"""Errors a user can act on, and the one error a scene can have.

A `UserError` is anything caused by what the user gave us (a bad config key, a missing or corrupt
file, an input a stage cannot work with). The CLI prints its message on one line and exits with
status 2; it never prints a traceback for one.
"""


class UserError(Exception):
    """A problem with the user's input, explained in one line."""

    exit_code = 2


class ConfigError(UserError):
    """A bad configuration key, type or value."""


class LogFormatError(UserError):
    """A file that is not an episode log of ours, or that cannot be read."""


class CorruptLogError(LogFormatError):
    """A log whose bytes were changed: a checksum fails or a record cannot be read. `damage`
    lists the damaged parts (`ballpit.log.integrity.Damage`)."""

    def __init__(self, message: str, damage: list | None = None) -> None:
        super().__init__(message)
        self.damage = list(damage or [])


class SceneError(Exception):
    """A scene that cannot be planned or built (a container mesh that does not decompose or has
    no cavity, no place for a ball, a container that falls over while settling): not the user's
    typo but one episode's failure, which the runner logs as `scene_invalid` and the run goes on."""


def first_line(err: BaseException) -> str:
    """The first non-blank line of an exception's message (a library's can run to a page), or
    its type's name: what fits in a one-line error."""
    return next((line.strip() for line in str(err).splitlines() if line.strip()), type(err).__name__)
