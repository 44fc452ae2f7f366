"""Reading an episode log back as the same typed values that were written.

    log = EpisodeReader(path)                      # a complete file
    log = EpisodeReader(path, recover=True)        # also a file cut short (log.truncated says so)
    for m in log.messages(topics=["/grasp/pose"]):
        m.topic, m.time, m.value

A complete file is read through its index (only the chunks holding the asked-for topics are
decompressed). A file without a footer (the writer was killed) is read in recovery mode: records
are scanned from the start and reading stops at the first one that is cut or corrupt, so every
message of the completed chunks comes back and nothing of the chunk in flight. Messages come
in the order they were written.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.reader import make_reader
from mcap.records import Attachment, Channel, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

from ballpit.errors import LogFormatError
from ballpit.log import codec, topics
from ballpit.log import types as t
from ballpit.log.writer import PROFILE

MAGIC = b"\x89MCAP0\r\n"


@dataclass(frozen=True)
class LoggedMessage:
    topic: str
    log_time_ns: int
    value: Any

    @property
    def time(self) -> float:
        return codec.from_ns(self.log_time_ns)


@dataclass(frozen=True)
class TopicInfo:
    topic: str
    schema: str
    count: int
    start: float
    end: float


@dataclass
class _Scan:
    """Everything a sequential scan of a (possibly cut) file found."""

    header: Header | None = None
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    messages: list[Message] = field(default_factory=list)
    metadata: list[Metadata] = field(default_factory=list)
    attachments: list[Attachment] = field(default_factory=list)
    complete: bool = False
    stopped_by: str = ""


def _scan(path: Path) -> _Scan:
    out = _Scan()
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f, record_size_limit=path.stat().st_size).records:
                if isinstance(record, Message):
                    out.messages.append(record)
                elif isinstance(record, Channel):
                    out.channels[record.id] = record
                elif isinstance(record, Schema):
                    out.schemas[record.id] = record
                elif isinstance(record, Metadata):
                    out.metadata.append(record)
                elif isinstance(record, Attachment):
                    out.attachments.append(record)
                elif isinstance(record, Header):
                    out.header = record
            out.complete = True
        # A cut or corrupt record can fail in many ways (short read, bad length, zstd, struct):
        # every one of them means "the readable part ends here", which is what recovery wants.
        except Exception as err:  # noqa: BLE001
            out.stopped_by = f"{type(err).__name__}: {err}"
    return out


def _is_mcap_prefix(head: bytes) -> bool:
    return head[: len(MAGIC)] == MAGIC[: len(head)]


class EpisodeReader:
    """Typed access to one episode log (see the module docstring)."""

    def __init__(self, path: str | Path, *, recover: bool = False) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise LogFormatError(f"{self.path}: no such file")
        with open(self.path, "rb") as f:
            head = f.read(len(MAGIC))
            f.seek(max(0, self.path.stat().st_size - len(MAGIC)))
            tail = f.read()
        if not _is_mcap_prefix(head) or (len(head) < len(MAGIC) and not recover):
            raise LogFormatError(f"{self.path} is not an MCAP file")
        self.complete = tail == MAGIC and len(head) == len(MAGIC)
        self._scan: _Scan | None = None
        self._cached_records: dict[str, list[Any]] = {}
        if self.complete:
            self._load_summary()
        if not self.complete:
            if not recover:
                raise LogFormatError(
                    f"{self.path} is truncated (no footer): open it with recover=True "
                    f"or run `ballpit replay recover {self.path} FIXED.mcap`"
                )
            self._scan = _scan(self.path)
            self._schemas, self._channels = self._scan.schemas, self._scan.channels
            self._header = self._scan.header
        self._check_ours()

    @property
    def truncated(self) -> bool:
        return not self.complete

    def _load_summary(self) -> None:
        try:
            with open(self.path, "rb") as f:
                reader = make_reader(f)
                self._header = reader.get_header()
                summary = reader.get_summary()
        except Exception:  # noqa: BLE001 (any failure to read the summary: treat as truncated)
            self.complete = False
            return
        if summary is None:
            self.complete = False
            return
        self._schemas, self._channels = summary.schemas, summary.channels
        self._counts = dict(summary.statistics.channel_message_counts) if summary.statistics else None

    def _check_ours(self) -> None:
        if self._header is not None and self._header.profile != PROFILE:
            raise LogFormatError(f"{self.path} is an MCAP file but not a ballpit episode log (profile {self._header.profile!r})")
        for schema in self._schemas.values():
            if schema.name not in codec.BY_SCHEMA:
                raise LogFormatError(f"{self.path} has schema {schema.name!r}, which is not a ballpit schema")
        for channel in self._channels.values():
            try:
                want = codec.BY_TYPE[topics.spec_for(channel.topic).value_type].schema_name
            except ValueError:
                raise LogFormatError(f"{self.path} has topic {channel.topic!r}, which this version does not know") from None
            got = self._schemas[channel.schema_id].name
            if got != want:
                raise LogFormatError(
                    f"{self.path}: topic {channel.topic} holds {got}, this version expects {want} "
                    "(the log was written by another version of ballpit)"
                )

    # -- raw records ------------------------------------------------------------------------

    def raw_messages(self, wanted: set[str] | None = None) -> Iterator[tuple[Channel, Message]]:
        """Undecoded (channel, message) records, in file order."""
        if self._scan is not None:
            for msg in self._scan.messages:
                channel = self._channels[msg.channel_id]
                if wanted is None or channel.topic in wanted:
                    yield channel, msg
            return
        with open(self.path, "rb") as f:
            reader = make_reader(f)
            for _schema, channel, msg in reader.iter_messages(topics=wanted, log_time_order=False):
                yield channel, msg

    def _schema_name(self, channel: Channel) -> str:
        return self._schemas[channel.schema_id].name

    @property
    def header(self) -> Header | None:
        return self._header

    @property
    def schemas(self) -> dict[int, Schema]:
        return dict(self._schemas)

    @property
    def channels(self) -> dict[int, Channel]:
        return dict(self._channels)

    def metadata_records(self) -> list[Metadata]:
        return self._records("metadata")

    def attachment_records(self) -> list[Attachment]:
        return self._records("attachments")

    def _records(self, kind: str) -> list[Any]:
        """Metadata or attachment records, read once: `card`, `config` and `metadata` all ask."""
        if kind not in self._cached_records:
            self._cached_records[kind] = self._read_records(kind)
        return self._cached_records[kind]

    def _read_records(self, kind: str) -> list[Any]:
        if self._scan is not None:
            return list(self._scan.metadata if kind == "metadata" else self._scan.attachments)
        with open(self.path, "rb") as f:
            reader = make_reader(f)
            return list(reader.iter_metadata() if kind == "metadata" else reader.iter_attachments())

    # -- typed access -----------------------------------------------------------------------

    def messages(self, topics: Iterable[str] | str | None = None) -> Iterator[LoggedMessage]:
        """Every message (of the given topics), decoded, in the order it was written."""
        wanted = {topics} if isinstance(topics, str) else (set(topics) if topics is not None else None)
        for channel, msg in self.raw_messages(wanted):
            try:
                value = codec.decode(self._schema_name(channel), msg.data, channel.metadata)
            except (ValueError, KeyError) as err:
                raise LogFormatError(f"{self.path}: bad message on {channel.topic}: {err}") from None
            yield LoggedMessage(channel.topic, msg.log_time, value)

    def values(self, topic: str) -> list[Any]:
        return [m.value for m in self.messages([topic])]

    def last(self, topic: str, default: Any = None) -> Any:
        found = self.values(topic)
        return found[-1] if found else default

    def camera_frames(self) -> list[t.CameraFrame]:
        """The captures, reassembled from their rgb, depth, calibration, extrinsics and gt mask."""
        parts: dict[tuple[str, int], dict[str, Any]] = {}
        names = [n.split("/")[2] for n in self.topic_names() if topics.spec_for(n).pattern == "/camera/{name}/rgb"]
        wanted = {f(n) for n in names for f in (topics.camera_rgb, topics.camera_depth, topics.camera_calibration, topics.camera_gt_mask)}
        extrinsics: dict[tuple[str, int], t.Pose] = {}
        for m in self.messages(wanted | {topics.TF}):
            if m.topic == topics.TF:
                for child, pose in zip(m.value.children, m.value.poses):
                    if child.startswith("camera/"):
                        extrinsics[(child.split("/", 1)[1], m.log_time_ns)] = pose
                continue
            camera, kind = m.topic.split("/")[2], m.topic.split("/")[3]
            parts.setdefault((camera, m.log_time_ns), {})[kind] = m.value
        frames = []
        for (camera, ns), p in parts.items():
            if not {"rgb", "depth", "calibration"} <= p.keys() or (camera, ns) not in extrinsics:
                continue
            gt = p.get("gt_mask")
            frames.append(
                t.CameraFrame(
                    name=camera,
                    rgb=p["rgb"].data,
                    depth=p["depth"].data,
                    intrinsics=p["calibration"],
                    extrinsics=extrinsics[(camera, ns)],
                    stamp=codec.from_ns(ns),
                    gt_mask=gt.labels if gt is not None else None,
                )
            )
        return frames

    # -- metadata ---------------------------------------------------------------------------

    @property
    def metadata(self) -> dict[str, dict[str, str]]:
        return {m.name: dict(m.metadata) for m in self._records("metadata")}

    @property
    def card(self) -> t.EpisodeCard:
        meta = self.metadata.get("episode")
        if meta is None:
            raise LogFormatError(f"{self.path} has no episode card")
        fields = {k: json.loads(v) for k, v in meta.items() if k not in ("extra", "format_version")}
        extra = tuple(sorted(json.loads(meta.get("extra", "{}")).items()))
        return t.EpisodeCard(**fields, extra=extra)

    @property
    def config_json(self) -> str:
        meta = self.metadata.get("config")
        if meta is None:
            raise LogFormatError(f"{self.path} has no config record")
        return meta["json"]

    @property
    def config(self) -> dict[str, Any]:
        return json.loads(self.config_json)

    @property
    def attachments(self) -> dict[str, bytes]:
        return {a.name: bytes(a.data) for a in self._records("attachments")}

    def topic_names(self) -> list[str]:
        return sorted({c.topic for c in self._channels.values()})

    def topics(self) -> list[TopicInfo]:
        """Per topic: schema, message count and sim-time range."""
        stats: dict[str, list[int]] = {}
        for channel, msg in self.raw_messages(None):
            s = stats.setdefault(channel.topic, [0, msg.log_time, msg.log_time])
            s[0] += 1
            s[1], s[2] = min(s[1], msg.log_time), max(s[2], msg.log_time)
        by_topic = {c.topic: c for c in self._channels.values()}
        return [
            TopicInfo(topic, self._schema_name(by_topic[topic]), n, codec.from_ns(lo), codec.from_ns(hi))
            for topic, (n, lo, hi) in sorted(stats.items())
        ]

    @property
    def recovery_note(self) -> str:
        return self._scan.stopped_by if self._scan is not None else ""
