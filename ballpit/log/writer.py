"""Writing an episode log: one MCAP file per episode.

    with EpisodeWriter(path, card, config) as log:
        log.camera_frame(frame)
        log.write(topics.PERCEPTION_CLOUD, cloud)
        log.stage_boundary()          # flushes a chunk: a crash now loses nothing before it

Messages go into zstd chunks; `stage_boundary()` closes the chunk in flight and flushes the
file, so a process killed later leaves a file whose completed chunks the reader can recover.
Between boundaries a chunk is also closed once it spans `chunk_interval_s` of sim time (1 s) or
`chunk_size` bytes (4 MB): a simulator crash in a long execution loses about a second of it, not
all of it.
The file starts with metadata records (episode card, resolved config, package versions, code
revision) written before any chunk, so even a file cut short says what it was.

A writer also remembers the last value written on each topic and the last capture of each
camera (`last`, `camera_frames`, as a reader has them): the stages gather their inputs from the
log they are writing, the same way replay gathers them from a log it reads. With `path=None`
it writes no file and only remembers (logging off, for benchmarks). It is an
`ballpit.log.protocol.EpisodeLog`.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import build_file_descriptor_set

from ballpit.errors import UserError
from ballpit.log import codec, topics
from ballpit.log import types as t
from ballpit.log.versions import code_revision, package_versions

PROFILE = "ballpit"
JOINT_BLOCK_SIZE = 60  # samples per joint block: 0.25 s at 240 Hz
_JOINT_KINDS = {topics.JOINT_COMMAND: "commanded", topics.JOINT_STATE: "measured"}
FORMAT_VERSION = "1"
DEFAULT_CHUNK_SIZE = 4 * 1024 * 1024


def card_to_metadata(card: t.EpisodeCard) -> dict[str, str]:
    data = asdict(card)
    extra = dict(data.pop("extra"))
    out = {k: json.dumps(v) for k, v in data.items()}
    out["extra"] = json.dumps(extra)
    out["format_version"] = FORMAT_VERSION
    return out


DEFAULT_CHUNK_INTERVAL_S = 1.0


@dataclass
class _JointBlock:
    names: list[str]
    has_velocities: bool
    has_efforts: bool
    times: list[float] = field(default_factory=list)
    positions: list[np.ndarray | Sequence[float]] = field(default_factory=list)
    velocities: list[np.ndarray | Sequence[float]] = field(default_factory=list)
    efforts: list[np.ndarray | Sequence[float]] = field(default_factory=list)


class EpisodeWriter:
    """Writes typed values to an episode log (see the module docstring). Refuses to overwrite an
    existing file; `path=None` writes nothing and keeps only the memory of what was written."""

    def __init__(
        self,
        path: str | Path | None,
        card: t.EpisodeCard,
        config_json: str,
        *,
        overwrite: bool = False,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        chunk_interval_s: float | None = DEFAULT_CHUNK_INTERVAL_S,
        compression: str = "zstd",
        joint_block_size: int = JOINT_BLOCK_SIZE,
    ) -> None:
        self.path = Path(path) if path is not None else None
        self.card = card
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, tuple[int, dict[str, str], type]] = {}
        self._closed = False
        self._joint_blocks: dict[str, _JointBlock] = {}
        self._joint_block_size = joint_block_size
        self._last: dict[str, Any] = {}
        self._frames: dict[str, dict[str, t.CameraFrame]] = {}  # look -> camera -> its last capture
        self.bytes_payload = 0
        self._mcap: Writer | None = None
        # A chunk is closed once a message's log time is this far past the first of the chunk.
        self._chunk_interval_ns = None if chunk_interval_s is None else codec.to_ns(chunk_interval_s)
        self._chunk_start_ns: int | None = None
        if self.path is None:
            return
        if self.path.exists() and not overwrite:
            raise UserError(f"{self.path} exists already: choose another path or remove it first")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}[compression]
        self._file = open(self.path, "wb")  # noqa: SIM115 (closed in close())
        # enable_data_crcs: the DataEnd record carries a CRC of the whole data section, the one
        # check that covers the header and metadata records (ballpit.log.integrity)
        self._mcap = Writer(self._file, chunk_size=chunk_size, compression=comp, enable_data_crcs=True)
        self._mcap.start(profile=PROFILE, library=f"ballpit {package_versions().get('ballpit', '?')}")
        self._mcap.add_metadata("episode", card_to_metadata(card))
        self._mcap.add_metadata("config", {"json": config_json})
        self._mcap.add_metadata("versions", package_versions())
        self._mcap.add_metadata("code", code_revision())
        self._mcap.flush()

    # -- channels ---------------------------------------------------------------------------

    def _channel(self, mcap: Writer, topic: str, value: Any, c: codec.Codec) -> int:
        meta = c.channel_metadata(value)
        known = self._channels.get(topic)
        if known is not None:
            if known[2] is not type(value):
                raise TypeError(f"{topic} carries {known[2].__name__}, not {type(value).__name__}")
            if known[1] != meta:
                raise ValueError(f"{topic}: channel metadata changed from {known[1]} to {meta}")
            return known[0]
        spec = topics.spec_for(topic)
        if spec.value_type is not type(value):
            raise TypeError(f"{topic} carries {spec.value_type.__name__}, not {type(value).__name__}")
        schema_id = self._schemas.get(c.schema_name)
        if schema_id is None:
            fds = build_file_descriptor_set(c.message_class).SerializeToString()
            schema_id = mcap.register_schema(c.schema_name, "protobuf", fds)
            self._schemas[c.schema_name] = schema_id
        channel_id = mcap.register_channel(topic, "protobuf", schema_id, meta)
        self._channels[topic] = (channel_id, meta, type(value))
        return channel_id

    # -- writing ----------------------------------------------------------------------------

    def write(self, topic: str, value: Any, stamp: float | None = None) -> None:
        """Log `value` on `topic` at sim time `stamp` (default: the value's own stamp)."""
        if self._closed:
            raise RuntimeError(f"{self.path} is closed")
        self._last[topic] = value
        if self._mcap is None:
            return
        c = codec.codec_for_value(value)
        when = stamp if stamp is not None else getattr(value, "stamp", 0.0)
        msg = c.encode(value, {"stamp": when, "topic": topic})
        data = msg.SerializeToString()
        self.bytes_payload += len(data)
        ns = codec.to_ns(when)
        self._mcap.add_message(self._channel(self._mcap, topic, value, c), log_time=ns, data=data, publish_time=ns)
        if self._chunk_start_ns is None:
            self._chunk_start_ns = ns
        elif self._chunk_interval_ns is not None and ns - self._chunk_start_ns >= self._chunk_interval_ns:
            self._close_chunk()

    def camera_frame(self, frame: t.CameraFrame, look: str = "camera") -> None:
        """Log a capture as its rgb, depth, calibration, extrinsics (on /tf) and gt mask; `look`
        "held" logs the second look's on its own topics (`topics.LOOKS`), without the gt mask."""
        self._frames.setdefault(look, {})[frame.name] = frame
        if self._mcap is None:
            return
        name, s = frame.name, frame.stamp
        optical = topics.camera_frame_id(name)
        self.write(topics.camera_rgb(name, look), t.Image(optical, frame.rgb, s))
        self.write(topics.camera_depth(name, look), t.Image(optical, np.asarray(frame.depth, np.float32), s))
        self.write(topics.camera_calibration(name, look), frame.intrinsics, s)
        self.write(topics.TF, t.Transforms([optical], [frame.extrinsics], s))
        if frame.gt_mask is not None and look == "camera":
            self.write(topics.camera_gt_mask(name), t.Mask(name, frame.gt_mask, ground_truth=True, stamp=s))

    def joint_sample(
        self,
        topic: str,
        names: list[str],
        stamp: float,
        positions: np.ndarray | Sequence[float],
        velocities: np.ndarray | Sequence[float] | None = None,
        efforts: np.ndarray | Sequence[float] | None = None,
    ) -> None:
        """Buffer one sample of the commanded or measured joints; written in blocks.

        Thousands of one-sample messages would cost more than the data is worth (the per-message
        overhead dwarfs nine doubles), so samples go out as `JointTrajectory` blocks of
        `joint_block_size`, and at every stage boundary.
        """
        block = self._joint_blocks.get(topic)
        has_velocities, has_efforts = velocities is not None, efforts is not None
        # Called at every sim step: the same names list, usually (`is` before `==`).
        if (block is None or (names is not block.names and names != block.names)
                or has_velocities is not block.has_velocities or has_efforts is not block.has_efforts):
            if topic not in _JOINT_KINDS:
                raise ValueError(f"joint samples go to {sorted(_JOINT_KINDS)}, not {topic}")
            if self._mcap is None:
                return
            if block is not None:
                self._flush_joint_block(topic)
            block = self._joint_blocks[topic] = _JointBlock(list(names), has_velocities, has_efforts)
        # Kept as given (arrays or lists of floats) and made one array per block at the flush:
        # this runs at every sim step, where each NumPy call is slow.
        block.times.append(stamp)
        block.positions.append(positions)
        if velocities is not None:
            block.velocities.append(velocities)
        if efforts is not None:
            block.efforts.append(efforts)
        if len(block.times) >= self._joint_block_size:
            self._flush_joint_block(topic)

    def _flush_joint_block(self, topic: str) -> None:
        block = self._joint_blocks.pop(topic, None)
        if block is None or not block.times:
            return
        self.write(
            topic,
            t.JointTrajectory(
                kind=_JOINT_KINDS[topic],
                names=block.names,
                times=np.array(block.times, dtype=np.float64),
                # np.array, not np.stack: the same (n, joints) array, without np.stack's per-row
                # Python overhead (this runs 80 times per second of execution).
                positions=np.array(block.positions, dtype=np.float64),
                velocities=np.array(block.velocities, dtype=np.float64) if block.has_velocities else None,
                efforts=np.array(block.efforts, dtype=np.float64) if block.has_efforts else None,
                stamp=block.times[0],
            ),
        )

    def _flush_joint_blocks(self) -> None:
        for topic in list(self._joint_blocks):
            self._flush_joint_block(topic)

    def attach(self, name: str, data: bytes, media_type: str = "application/octet-stream", stamp: float = 0.0) -> None:
        """Store a file that replay needs to stand alone (object mesh, robot description)."""
        if self._mcap is None:
            return
        ns = codec.to_ns(stamp)
        self._mcap.add_attachment(create_time=ns, log_time=ns, name=name, media_type=media_type, data=bytes(data))

    def metadata(self, name: str, data: dict[str, str]) -> None:
        if self._mcap is not None:
            self._mcap.add_metadata(name, {str(k): str(v) for k, v in data.items()})

    def stage_boundary(self) -> None:
        """Write buffered joint blocks, close the chunk in flight, flush the file to the OS."""
        if self._mcap is not None:
            self._flush_joint_blocks()
            self._close_chunk()

    def _close_chunk(self) -> None:
        """Close the chunk in flight and flush the file to the OS."""
        assert self._mcap is not None
        self._mcap.flush()
        self._chunk_start_ns = None

    # -- what was written -------------------------------------------------------------------

    def last(self, topic: str, default: Any = None) -> Any:
        """The last value written on `topic` (the object itself), or `default`."""
        return self._last.get(topic, default)

    def camera_frames(self, look: str = "camera") -> list[t.CameraFrame]:
        """The last capture of each camera in `look`, in the order the cameras were first logged."""
        return list(self._frames.get(look, {}).values())

    def close(self) -> None:
        if self._closed:
            return
        if self._mcap is not None:
            self._flush_joint_blocks()
        self._closed = True
        if self._mcap is not None:
            self._mcap.finish()
            self._file.close()

    def __enter__(self) -> EpisodeWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
