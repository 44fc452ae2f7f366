"""Is an episode log intact, and if not, where is it damaged: the checksums MCAP carries, checked.

An MCAP file has a CRC-32 over the uncompressed records of each chunk, one per attachment, one
over the whole data section (in the `DataEnd` record; the episode writer turns it on) and one over
the summary section and footer. `check_complete` checks the file-level ones of a complete file
(two passes of `zlib.crc32` over the file, a few milliseconds for an episode) and names what
is damaged when one fails; `scan` reads a file record by record, as recovery does, checking
each chunk and attachment as it goes.

A file cut short (the writer was killed) is not damaged: its last record runs past the end of
the file and everything before it checks out. Damage is anything else: a chunk whose CRC fails
or that does not decompress, an attachment whose CRC fails, a record that cannot be parsed though
all its bytes are there, a data-section or summary CRC that does not match. Header and metadata
records carry no CRC of their own; only the data-section CRC covers them, so in a file without
one (written before the writer turned it on) their damage cannot be seen.
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path
from typing import Any

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, Chunk, DataEnd, Footer, Header, Message, MessageIndex, Metadata, Schema
from mcap.stream_reader import CRCValidationError, breakup_chunk

from ballpit.errors import CorruptLogError

MAGIC = b"\x89MCAP0\r\n"
_RECORD_HEAD = 9  # opcode (1) + length (8)
_FOOTER_RECORD = _RECORD_HEAD + 8 + 8 + 4
_DATA_END_RECORD = _RECORD_HEAD + 4
_BLOCK = 1 << 20


@dataclass(frozen=True)
class Damage:
    """One damaged part of a file: what it is, where (bytes), what is wrong, what it held."""

    what: str  # "chunk 3", "attachment 'object/mesh.obj'", "summary section", ...
    start: int
    end: int
    problem: str
    topics: tuple[str, ...] = ()
    time_ns: tuple[int, int] | None = None

    def describe(self) -> str:
        held = []
        if self.topics:
            held.append(", ".join(self.topics))
        if self.time_ns is not None:
            held.append(f"sim time {self.time_ns[0] / 1e9:.3f}-{self.time_ns[1] / 1e9:.3f} s")
        inside = f"; {'; '.join(held)}" if held else ""
        return f"{self.what} (bytes {self.start}-{self.end}{inside}) {self.problem}"

    def as_dict(self) -> dict[str, Any]:
        return {"what": self.what, "start": self.start, "end": self.end, "problem": self.problem,
                "topics": list(self.topics), "time_ns": list(self.time_ns) if self.time_ns else None}


def corrupt(path: Path, damage: list[Damage]) -> CorruptLogError:
    more = f" (and {len(damage) - 1} more damaged part{'s' if len(damage) > 2 else ''})" if len(damage) > 1 else ""
    return CorruptLogError(
        f"{path} is damaged: {damage[0].describe()}{more}; "
        f"`ballpit replay recover {path} FIXED.mcap` keeps the parts that check out, if any do", damage
    )


@dataclass
class Unit:
    """One top-level record of the data section: its kind, bytes, and whether it checked out
    ("ok": its CRC matched; "bad": it did not; "unchecked": it carries no CRC)."""

    kind: str
    start: int
    end: int
    state: str
    record: Any = None
    problem: str = ""


@dataclass
class Scan:
    """What a record-by-record read of a file found."""

    units: list[Unit] = field(default_factory=list)
    header: Header | None = None
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    messages: list[Message] = field(default_factory=list)
    metadata: list[Metadata] = field(default_factory=list)
    attachments: list[Attachment] = field(default_factory=list)
    damage: list[Damage] = field(default_factory=list)
    reached_data_end: bool = False  # the data section is all there
    cut_at: int | None = None  # where a record ran past the end of the file
    data_crc: str = "none"  # none (not in the file or not reached), ok, bad

    @property
    def note(self) -> str:
        """Why reading stopped, in words."""
        if self.cut_at is not None:
            return f"cut short at byte {self.cut_at}: the record there runs past the end of the file"
        if self.reached_data_end:
            return "the data section is complete, the summary or footer after it is not"
        return ""


def _crc_of_range(f, start: int, end: int) -> int:
    f.seek(start)
    crc, left = 0, end - start
    while left > 0:
        block = f.read(min(_BLOCK, left))
        if not block:
            break
        crc = zlib.crc32(block, crc)
        left -= len(block)
    return crc


def check_complete(path: Path) -> bool:
    """Check a file that ends in the MCAP magic: its summary CRC and its data-section CRC (when
    the file has them). Raises `CorruptLogError` naming the damage; returns whether the data
    section had a CRC (then every byte of every chunk is checked already)."""
    data_end = check_summary(path) - _DATA_END_RECORD
    with open(path, "rb") as f:
        f.seek(data_end)
        raw = f.read(_DATA_END_RECORD)
        opcode, length = struct.unpack("<BQ", raw[:_RECORD_HEAD])
        if opcode != Opcode.DATA_END or length != 4:
            raise corrupt(path, [Damage("data end record", data_end, data_end + _DATA_END_RECORD, "is not where the footer says")])
        expected = DataEnd.read(ReadDataStream(BytesIO(raw[_RECORD_HEAD:]))).data_section_crc
        if expected and _crc_of_range(f, 0, data_end) != expected:
            found = scan(path, keep_going=True)
            raise corrupt(path, found.damage or [_unexplained(data_end)])
    return bool(expected)


def check_summary(path: Path) -> int:
    """Check the footer and the summary section's CRC of a file that ends in the MCAP magic;
    return where the summary starts (the end of the data section)."""
    size = path.stat().st_size
    footer_start = size - len(MAGIC) - _FOOTER_RECORD
    with open(path, "rb") as f:
        f.seek(max(0, size - len(MAGIC)))
        if f.read() != MAGIC:
            raise corrupt(path, [Damage("footer", max(0, footer_start), size, "does not end in the MCAP magic")])
    if footer_start < len(MAGIC) + _DATA_END_RECORD:
        raise corrupt(path, [Damage("file", 0, size, "is too short for an MCAP file with a footer")])
    with open(path, "rb") as f:
        f.seek(footer_start)
        raw = f.read(_FOOTER_RECORD)
        opcode, length = struct.unpack("<BQ", raw[:_RECORD_HEAD])
        if opcode != Opcode.FOOTER or length != _FOOTER_RECORD - _RECORD_HEAD:
            raise corrupt(path, [Damage("footer", footer_start, size, "is not a footer record")])
        footer = Footer.read(ReadDataStream(BytesIO(raw[_RECORD_HEAD:])))
        summary_start = footer.summary_start or footer_start
        if not len(MAGIC) + _DATA_END_RECORD <= summary_start <= footer_start:
            raise corrupt(path, [Damage("footer", footer_start, size, f"points at a summary at byte {summary_start}, outside the file")])
        if footer.summary_crc and _crc_of_range(f, summary_start, size - len(MAGIC) - 4) != footer.summary_crc:
            raise corrupt(path, [Damage("summary section", summary_start, size, "fails its CRC (the index of chunks, attachments and metadata)")])
    return summary_start


def _data_crc_by_footer(path: Path) -> str:
    """Whether the data-section CRC holds, from the DataEnd record the footer locates (none: no
    trustworthy footer, or no CRC)."""
    try:
        data_end = check_summary(path) - _DATA_END_RECORD
    except CorruptLogError:
        return "none"
    with open(path, "rb") as f:
        f.seek(data_end)
        raw = f.read(_DATA_END_RECORD)
        if raw[:1] != bytes([Opcode.DATA_END]) or len(raw) != _DATA_END_RECORD:
            return "none"
        expected = struct.unpack("<I", raw[_RECORD_HEAD:])[0]
        return "none" if not expected else "ok" if _crc_of_range(f, 0, data_end) == expected else "bad"


def summary_records(path: Path) -> tuple[dict[int, Schema], dict[int, Channel]]:
    """The schemas and channels of the file's summary section, if it has one whose CRC holds
    (else none): what defines a channel whose own chunk is damaged."""
    from mcap.reader import make_reader

    try:
        check_summary(path)
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
    except Exception:  # noqa: BLE001 - a summary that cannot be trusted defines nothing
        return {}, {}
    return (dict(summary.schemas), dict(summary.channels)) if summary is not None else ({}, {})


def _unexplained(data_end: int) -> Damage:
    return Damage("data section", 0, data_end, "fails its CRC, but every chunk and attachment checks out: "
                  "the damage is in the header, metadata or indexes, which carry no CRC of their own")


def scan(path: Path, *, keep_going: bool = False) -> Scan:
    """Read the data section record by record, checking every chunk's and attachment's CRC.

    Stops at the end of the data section, or where a record runs past the end of the file (a
    file cut short: `cut_at`). Damage raises `CorruptLogError` naming every damaged record, or
    with `keep_going` is listed in `damage` (the damaged record is skipped; a record that cannot
    even be framed ends the scan there). With `keep_going`, a data-section CRC that fails though every checked record
    passed is noted too, and so are header and metadata records that the damage may have reached
    (`suspects`)."""
    out = Scan()
    size = path.stat().st_size
    with open(path, "rb") as f:
        if f.read(len(MAGIC)) != MAGIC:
            raise corrupt(path, [Damage("file", 0, size, "does not start with the MCAP magic")])
        pos = len(MAGIC)
        while True:
            head = f.read(_RECORD_HEAD)
            if len(head) < _RECORD_HEAD:
                out.cut_at = pos
                break
            opcode, length = struct.unpack("<BQ", head)
            if length > size - pos - _RECORD_HEAD:
                out.cut_at = pos
                break
            body = f.read(length)
            end = pos + _RECORD_HEAD + length
            if opcode == Opcode.DATA_END:
                out.units.append(Unit("data_end", pos, end, "unchecked"))
                out.reached_data_end = True
                expected = DataEnd.read(ReadDataStream(BytesIO(body))).data_section_crc if length == 4 else 0
                if expected:
                    actual = _crc_of_range(f, 0, pos)
                    out.data_crc = "ok" if actual == expected else "bad"
                break
            unit = _read_unit(opcode, body, pos, end, pos == len(MAGIC))
            if unit.kind == "unknown":
                # Not an opcode our writer puts in a data section: the framing is lost (a damaged
                # length before it, or damage here), so nothing after it can be trusted to start a record.
                out.damage.append(Damage(f"record at byte {pos}", pos, size, f"{unit.problem}: nothing after it can be read"))
                break
            out.units.append(unit)
            if unit.state == "bad":
                out.damage.append(_damage_of(unit, out))
            else:
                _take(out, unit)
            pos = end
    _describe_bad_chunks(out, path)
    if out.data_crc == "none" and out.damage:
        out.data_crc = _data_crc_by_footer(path)  # the scan stopped short of the DataEnd record
    if out.data_crc == "bad" and not out.damage:
        out.damage.append(_unexplained(out.units[-1].start))
    if out.damage and not keep_going:
        raise corrupt(path, out.damage)
    return out


def suspects(found: Scan) -> list[Unit]:
    """Header and metadata records (no CRC of their own) that the damage may have reached: those
    not separated from a damaged record by one that checked out. Exact for one damaged region
    of contiguous bytes (several damaged regions: every unchecked record is a suspect). Only a
    file with a data-section CRC that failed has any: without one, nothing says they are hurt."""
    if found.data_crc != "bad":
        return []
    critical = [i for i, u in enumerate(found.units) if u.kind in ("header", "metadata", "schema", "channel")]
    bad = [i for i, u in enumerate(found.units) if u.state == "bad"]
    if not bad:
        return [found.units[i] for i in critical]
    if any(found.units[i].state == "ok" for i in range(bad[0], bad[-1])):
        return [found.units[i] for i in critical]  # more than one region
    lo = max((i for i in range(bad[0]) if found.units[i].state == "ok"), default=-1)
    hi = min((i for i in range(bad[-1] + 1, len(found.units)) if found.units[i].state == "ok"), default=len(found.units))
    return [found.units[i] for i in critical if lo < i < hi]


_KINDS: dict[int, str] = {
    Opcode.HEADER: "header", Opcode.METADATA: "metadata", Opcode.ATTACHMENT: "attachment", Opcode.SCHEMA: "schema",
    Opcode.CHANNEL: "channel", Opcode.CHUNK: "chunk", Opcode.MESSAGE_INDEX: "message_index",
}


def _read_unit(opcode: int, body: bytes, start: int, end: int, first: bool) -> Unit:
    """Parse and check one top-level record of the data section (only what our writer puts there)."""
    kind = _KINDS.get(opcode)
    if kind is None or first != (kind == "header"):
        where = "where the header belongs" if first else "in the data section"
        return Unit("unknown", start, end, "bad", problem=f"opcode 0x{opcode:02x} is not a record that belongs {where}")
    stream = ReadDataStream(BytesIO(body))
    try:
        if kind == "chunk":
            return _read_chunk(Chunk.read(stream), start, end)
        if kind == "attachment":
            return read_attachment(body, start, end)
        readers: dict[str, Any] = {"header": Header, "metadata": Metadata, "schema": Schema, "channel": Channel, "message_index": MessageIndex}
        record = readers[kind].read(stream)
        if stream.count != len(body) and kind != "message_index":
            raise ValueError(f"{len(body) - stream.count} bytes left over")
    except Exception as err:  # noqa: BLE001 - any parse failure of bytes that are all there is damage
        return Unit(kind, start, end, "bad", problem=f"cannot be parsed ({type(err).__name__})")
    return Unit(kind, start, end, "unchecked", record)


def read_attachment(body: bytes, start: int, end: int) -> Unit:
    """An attachment record, its CRC checked (the mcap reader skips it)."""
    try:
        record = Attachment.read(ReadDataStream(BytesIO(body)))
    except Exception as err:  # noqa: BLE001 - bytes that are all there but do not parse
        return Unit("attachment", start, end, "bad", problem=f"cannot be parsed ({type(err).__name__})")
    crc = struct.unpack("<I", body[-4:])[0]
    if crc and zlib.crc32(body[:-4]) != crc:
        return Unit("attachment", start, end, "bad", record, f"fails its CRC (attachment {record.name!r})")
    return Unit("attachment", start, end, "ok", record)


def _read_chunk(chunk: Chunk, start: int, end: int) -> Unit:
    try:
        records = breakup_chunk(chunk, validate_crc=True)
    except CRCValidationError:
        return Unit("chunk", start, end, "bad", chunk, "fails its CRC")
    except Exception as err:  # noqa: BLE001 - a zstd error, a bad record inside
        return Unit("chunk", start, end, "bad", chunk, f"cannot be decompressed or parsed ({type(err).__name__})")
    times = [r.log_time for r in records if isinstance(r, Message)]
    if not chunk.uncompressed_crc or (times and (min(times), max(times)) != (chunk.message_start_time, chunk.message_end_time)):
        # no CRC to check, or a header that disagrees with what the chunk holds
        return Unit("chunk", start, end, "unchecked" if not chunk.uncompressed_crc else "bad", records,
                    "" if not chunk.uncompressed_crc else "has a time range that its messages do not have")
    return Unit("chunk", start, end, "ok", records)


def _take(out: Scan, unit: Unit) -> None:
    if unit.kind == "chunk":
        for r in unit.record:
            if isinstance(r, Message):
                out.messages.append(r)
            elif isinstance(r, Channel):
                out.channels[r.id] = r
            elif isinstance(r, Schema):
                out.schemas[r.id] = r
    elif unit.kind == "header":
        out.header = unit.record
    elif unit.kind == "metadata":
        out.metadata.append(unit.record)
    elif unit.kind == "attachment":
        out.attachments.append(unit.record)
    elif unit.kind == "schema":
        out.schemas[unit.record.id] = unit.record
    elif unit.kind == "channel":
        out.channels[unit.record.id] = unit.record


def _damage_of(unit: Unit, out: Scan) -> Damage:
    what = f"chunk {sum(u.kind == 'chunk' for u in out.units)}" if unit.kind == "chunk" else unit.kind
    time_ns = (unit.record.message_start_time, unit.record.message_end_time) if unit.kind == "chunk" and isinstance(unit.record, Chunk) else None
    return Damage(what, unit.start, unit.end, unit.problem, (), time_ns)


def _describe_bad_chunks(out: Scan, path: Path) -> None:
    """Name the topics a damaged chunk held, from the message indexes written after it (and the
    summary's channels, for those the damaged chunk itself defined)."""
    named: dict[int, Channel] | None = None
    for k, damage in enumerate(out.damage):
        if not damage.what.startswith("chunk "):
            continue
        i = next(i for i, u in enumerate(out.units) if u.start == damage.start)
        ids = []
        for u in out.units[i + 1:]:
            if u.kind != "message_index" or u.state == "bad":
                break
            ids.append(u.record.channel_id)
        if named is None and any(c not in out.channels for c in ids):
            named = summary_records(path)[1]
        channels = {**(named or {}), **out.channels}
        names = tuple(channels[c].topic if c in channels else f"channel {c}" for c in ids)
        out.damage[k] = Damage(damage.what, damage.start, damage.end, damage.problem, names, damage.time_ns)
