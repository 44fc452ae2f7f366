"""Reading an episode log back as the same typed values that were written.

    log = EpisodeReader(path)                      # a complete, intact file
    log = EpisodeReader(path, recover=True)        # also a file cut short (log.truncated says so)
    for m in log.messages(topics=["/grasp/pose"]):
        m.topic, m.time, m.value

Opening checks what MCAP's checksums can check (`ballpit.log.integrity`): a complete file's
summary and data-section CRCs at once, every chunk's CRC as it is decompressed. A file that fails
one is damaged, not cut short: `CorruptLogError` (exit status 2 at the command line) names the
damaged chunk, its topics and its sim-time range, in either mode; `ballpit replay recover` keeps
what checks out. A file with no episode card is not an episode log, and is refused.

A complete file is read through its index (only the chunks holding the asked-for topics are
decompressed). A file without a footer (the writer was killed) is read in recovery mode: records
are scanned from the start up to the one the cut runs through, so every message of the completed
chunks comes back and nothing of the chunk in flight. Messages come in the order they were
written.
"""

from __future__ import annotations

import difflib
import json
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from io import BytesIO
from pathlib import Path
from typing import Any

from mcap.data_stream import ReadDataStream
from mcap.reader import make_reader
from mcap.records import Attachment, Channel, Header, Message, Metadata, Schema

from ballpit.errors import CorruptLogError, LogFormatError
from ballpit.log import codec, integrity, topics
from ballpit.log import types as t
from ballpit.log.integrity import MAGIC
from ballpit.log.writer import PROFILE

RECOVERED = "recovered"  # the metadata record `ballpit replay recover` adds to what it writes


@dataclass(frozen=True)
class LoggedMessage:
    """One decoded message: its topic, its log time (sim time, integer ns) and its typed value."""

    topic: str
    log_time_ns: int
    value: Any

    @property
    def time(self) -> float:
        """The log time in seconds of sim time."""
        return codec.from_ns(self.log_time_ns)


@dataclass(frozen=True)
class TopicInfo:
    topic: str
    schema: str
    count: int
    start: float
    end: float


def check_log_file(path: Path) -> int:
    """Refuse what cannot be an episode log at all (missing, a directory, empty, not MCAP);
    return the file's size."""
    if path.is_dir():
        raise LogFormatError(f"{path} is a directory: give an episode log (.mcap)")
    if not path.is_file():
        raise LogFormatError(f"{path} is not a regular file (a FIFO or a device?): give an episode log (.mcap)"
                             if path.exists() else
                             f"{path} is a link to nothing (its target was removed, or a loop of links)"
                             if path.is_symlink() else f"{path}: no such file")
    size = path.stat().st_size
    if size == 0:
        raise LogFormatError(f"{path} is empty: not an episode log")
    with open(path, "rb") as f:
        head = f.read(len(MAGIC))
    if head != MAGIC:
        raise LogFormatError(f"{path} is not an MCAP file")
    return size


class EpisodeReader:
    """Typed access to one episode log (see the module docstring).

    Raises `LogFormatError` for a file that is missing, not MCAP, not ours or cut short (without
    `recover`), and `CorruptLogError` for a damaged one."""

    def __init__(self, path: str | Path, *, recover: bool = False) -> None:
        self.path = Path(path)
        size = check_log_file(self.path)
        with open(self.path, "rb") as f:
            f.seek(max(0, size - len(MAGIC)))
            tail = f.read()
        self.complete = tail == MAGIC and size > 2 * len(MAGIC)
        self._scan: integrity.Scan | None = None
        self._cached_records: dict[str, list[Any]] = {}
        # Chunk CRCs are checked as chunks are read, unless the data-section CRC covered every
        # byte of them already (what the writer records since it has one: the check costs ~1 ms
        # per MB of file, the chunks' ~1 ms per MB of their uncompressed records).
        self._check_chunks = True
        if self.complete:
            self._check_chunks = not integrity.check_complete(self.path)
            self._load_summary()
        else:
            if not recover:
                raise LogFormatError(
                    f"{self.path} is truncated (no footer): `ballpit replay recover {self.path} FIXED.mcap` "
                    "writes what it holds as a complete log (in Python: EpisodeReader(path, recover=True))"
                )
            self._scan = integrity.scan(self.path)
            self._schemas, self._channels = self._scan.schemas, self._scan.channels
            self._header = self._scan.header
        self._check_ours()
        self._card = self._read_card()

    @property
    def truncated(self) -> bool:
        """The file has no (usable) footer: it was cut short and is read in recovery mode."""
        return not self.complete

    def _load_summary(self) -> None:
        try:
            with open(self.path, "rb") as f:
                reader = make_reader(f)
                self._header = reader.get_header()
                summary = reader.get_summary()
        except Exception as err:  # noqa: BLE001 - any failure to parse a summary whose CRC passed
            raise CorruptLogError(f"{self.path} is damaged: its header or summary cannot be read ({type(err).__name__}): "
                                  f"`ballpit replay recover {self.path} FIXED.mcap` rebuilds it") from None
        if summary is None:  # no index to read through: scan it
            self._scan = integrity.scan(self.path)
            self._schemas, self._channels = self._scan.schemas, self._scan.channels
            return
        self._schemas, self._channels = summary.schemas, summary.channels
        self._attachment_index = list(summary.attachment_indexes)
        self._metadata_index = list(summary.metadata_indexes)

    def _check_ours(self) -> None:
        if self._header is None:
            raise LogFormatError(f"{self.path} has no MCAP header: not an episode log")
        if self._header.profile != PROFILE:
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

    def _damaged(self, err: Exception) -> LogFormatError:
        """The error to raise when reading a complete file's chunks failed: the damage, located."""
        found = integrity.scan(self.path, keep_going=True)
        if found.damage:
            return integrity.corrupt(self.path, found.damage)
        return LogFormatError(f"{self.path}: its messages cannot be read ({type(err).__name__}: {err})")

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
            reader = make_reader(f, validate_crcs=self._check_chunks)
            try:
                for _schema, channel, msg in reader.iter_messages(topics=wanted, log_time_order=False):
                    yield channel, msg
            except Exception as err:  # noqa: BLE001 - a CRC mismatch, a zstd error, a cut record: located below
                raise self._damaged(err) from None

    def _schema_name(self, channel: Channel) -> str:
        return self._schemas[channel.schema_id].name

    @property
    def header(self) -> Header | None:
        """The MCAP header record (profile and writing library)."""
        return self._header

    @property
    def schemas(self) -> dict[int, Schema]:
        """Schema records by id."""
        return dict(self._schemas)

    @property
    def channels(self) -> dict[int, Channel]:
        """Channel records by id (one per topic)."""
        return dict(self._channels)

    def metadata_records(self) -> list[Metadata]:
        """The metadata records as MCAP has them, in file order."""
        return self._records("metadata")

    def attachment_records(self) -> list[Attachment]:
        """The attachment records as MCAP has them (each one's CRC checked)."""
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
            if kind == "metadata":
                return [self._metadata_at(f, index.offset, index.length) for index in self._metadata_index]
            return [self._attachment_at(f, index.offset, index.length) for index in self._attachment_index]

    def _metadata_at(self, f, offset: int, length: int) -> Metadata:
        """The metadata record at `offset`, through the summary already read (the mcap reader
        would read the summary again)."""
        f.seek(offset)
        raw = f.read(length)
        try:
            if raw[:1] != b"\x0c":
                raise ValueError("not a metadata record")
            return Metadata.read(ReadDataStream(BytesIO(raw[9:])))
        except Exception:  # noqa: BLE001 - bytes that are not what the (checked) summary says
            raise integrity.corrupt(self.path, [integrity.Damage("metadata", offset, offset + length, "is not where the summary says")]) from None

    def _attachment_at(self, f, offset: int, length: int) -> Attachment:
        """The attachment record at `offset`, its CRC checked (the mcap reader skips it)."""
        f.seek(offset)
        raw = f.read(length)
        unit = integrity.read_attachment(raw[9:], offset, offset + length)
        if raw[:1] != b"\x09" or unit.state == "bad":
            raise integrity.corrupt(self.path, [integrity.Damage("attachment", offset, offset + length, unit.problem or "is not there")])
        return unit.record

    # -- typed access -----------------------------------------------------------------------

    def messages(self, topics: Iterable[str] | str | None = None) -> Iterator[LoggedMessage]:
        """Every message (of the given topics; None: all), decoded to the value that was written,
        in the order it was written. A topic this version does not know (a misspelt name) is
        refused with `ValueError`; a known topic the log does not hold yields nothing (a stage that
        never ran, a log cut short)."""
        wanted = {topics} if isinstance(topics, str) else (set(topics) if topics is not None else None)
        for name in sorted(wanted or ()):
            _check_topic_name(name)
        for channel, msg in self.raw_messages(wanted):
            try:
                value = codec.decode(self._schema_name(channel), msg.data, channel.metadata)
            except (ValueError, KeyError) as err:
                raise LogFormatError(f"{self.path}: bad message on {channel.topic}: {err}") from None
            yield LoggedMessage(channel.topic, msg.log_time, value)

    def values(self, topic: str) -> list[Any]:
        """The decoded values of every message on `topic`, in the order written ([] when the log
        has none; an unknown topic name raises `ValueError`)."""
        return [m.value for m in self.messages([topic])]

    def last(self, topic: str, default: Any = None) -> Any:
        """The last value written on `topic` (for most topics the only one), else `default`."""
        found = self.values(topic)
        return found[-1] if found else default

    def camera_frames(self, look: str = "camera") -> list[t.CameraFrame]:
        """The captures of `look` (`topics.LOOKS`: "camera", the first look; "held", the second),
        reassembled from their rgb, depth, calibration, extrinsics and gt mask."""
        parts: dict[tuple[str, int], dict[str, Any]] = {}
        names = [n.split("/")[2] for n in self.topic_names() if topics.spec_for(n).pattern == f"/{look}/{{name}}/rgb"]
        wanted = {f(n, look) for n in names for f in (topics.camera_rgb, topics.camera_depth, topics.camera_calibration)}
        if look == "camera":
            wanted |= {topics.camera_gt_mask(n) for n in names}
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
        """The metadata records by name: `episode` (the card), `config`, `versions`, `code`,
        `models` (weights and demo hashes), and `provenance` or `recovered` where a replay command
        or recovery wrote the file. Values are strings (JSON where structured)."""
        return {m.name: dict(m.metadata) for m in self._records("metadata")}

    def _read_card(self) -> t.EpisodeCard:
        meta = self.metadata.get("episode")
        if meta is None:
            raise LogFormatError(f"{self.path} has no episode card: not an episode log (or its start is lost)")
        try:
            fields = {k: json.loads(v) for k, v in meta.items() if k not in ("extra", "format_version")}
            extra = tuple(sorted(json.loads(meta.get("extra", "{}")).items()))
            return t.EpisodeCard(**fields, extra=extra)
        except (TypeError, ValueError) as err:
            raise LogFormatError(f"{self.path}: its episode card cannot be read ({err})") from None

    @property
    def card(self) -> t.EpisodeCard:
        """The episode card: id, kind, object class and instance, seed, yaw, number of balls."""
        return self._card

    @property
    def config_json(self) -> str:
        """The resolved config the episode ran with, as the JSON that was recorded."""
        meta = self.metadata.get("config")
        if meta is None:
            raise LogFormatError(f"{self.path} has no config record")
        return meta["json"]

    @property
    def config(self) -> dict[str, Any]:
        """The resolved config as a nested dict (`ballpit.config.Config.from_json(log.config_json)`
        gives the typed one)."""
        return json.loads(self.config_json)

    @property
    def attachments(self) -> dict[str, bytes]:
        """The attached files by name (`object/mesh.obj`, `robot/panda.urdf`)."""
        return {a.name: bytes(a.data) for a in self._records("attachments")}

    @property
    def recovered(self) -> dict[str, Any] | None:
        """What `ballpit replay recover` says it did to make this file (source, why, what it
        dropped), or None for a file the episode writer wrote itself."""
        meta = self.metadata.get(RECOVERED)
        if meta is None:
            return None
        return {k: json.loads(v) for k, v in meta.items()}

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
        """Where and why a recovery-mode read stopped ("" for a complete file)."""
        return self._scan.note if self._scan is not None and not self.complete else ""

    def topic_names(self) -> list[str]:
        """The topics the log has channels for, sorted."""
        return sorted({c.topic for c in self._channels.values()})



def _check_topic_name(name: str) -> None:
    try:
        topics.spec_for(name)
    except ValueError:
        close = difflib.get_close_matches(name, [s.pattern for s in topics.TOPICS], n=1)
        hint = f" (did you mean {close[0]}?)" if close else ""
        raise ValueError(f"unknown topic {name!r}{hint}: `python -m ballpit.log.doc` lists them") from None
