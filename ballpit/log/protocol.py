"""What the recorder, the stages and replay need of an episode log, as typing protocols.

An `EpisodeSource` is anything a stage can gather its inputs from: a log being written (the
writer remembers what it wrote) or one being read (`ballpit.log.reader.EpisodeReader`). An
`EpisodeLog` is a source that is also written to (`ballpit.log.writer.EpisodeWriter`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Protocol

import numpy as np

from ballpit.log import types as t


class EpisodeSource(Protocol):
    """Typed values of one episode, by topic."""

    @property
    def card(self) -> t.EpisodeCard: ...

    def last(self, topic: str, default: Any = None) -> Any:
        """The last value on `topic`, or `default` when it has none."""
        ...

    def camera_frames(self, look: str = "camera") -> list[t.CameraFrame]:
        """Each camera's capture in `look` ("camera", or "held": the second look), reassembled
        from its image, calibration and /tf topics."""
        ...


class EpisodeLog(EpisodeSource, Protocol):
    """An episode log being written."""

    def write(self, topic: str, value: Any, stamp: float | None = None) -> None: ...

    def camera_frame(self, frame: t.CameraFrame, look: str = ...) -> None: ...

    def joint_sample(self, topic: str, names: list[str], stamp: float, positions: np.ndarray | Sequence[float],
                     velocities: np.ndarray | Sequence[float] | None = None,
                     efforts: np.ndarray | Sequence[float] | None = None) -> None: ...

    def attach(self, name: str, data: bytes, media_type: str = ..., stamp: float = ...) -> None: ...

    def metadata(self, name: str, data: dict[str, str]) -> None: ...

    def stage_boundary(self) -> None: ...
