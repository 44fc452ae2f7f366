"""Rewrite a log cut short or damaged as a valid, complete file holding everything that checks out.

Records are copied as they are (no re-encoding), so the recovered file's messages are byte for
byte those of the broken one's intact chunks. What cannot be trusted is dropped, never re-signed:
a chunk or attachment whose CRC fails, and everything after a record that cannot be framed. A
damaged file whose header or metadata the damage may have reached (they carry no CRC of their
own; `ballpit.log.integrity.suspects`) is refused: what the episode was cannot be told.

The new file carries a `recovered` metadata record (source file and its sha256, why it was
recovered, what was dropped), so `replay info` and the analysis table show it for what it is.
It is written beside its final name and renamed into place at the end: an interrupted recovery
leaves no half-written file.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path

from mcap.writer import CompressionType, Writer

from ballpit.errors import CorruptLogError, LogFormatError, UserError
from ballpit.log import integrity
from ballpit.log.files import whole_file
from ballpit.log.reader import RECOVERED, check_log_file
from ballpit.log.writer import PROFILE


@dataclass(frozen=True)
class RecoveryReport:
    messages: int
    metadata: int
    attachments: int
    was_truncated: bool
    stopped_by: str
    dropped: list[integrity.Damage] = field(default_factory=list)

    @property
    def state(self) -> str:
        """What the source was: damaged, cut short, or complete and intact."""
        return "damaged" if self.dropped else "cut short" if self.was_truncated else "intact"


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(1 << 20):
            h.update(block)
    return h.hexdigest()


def recover(broken: str | Path, fixed: str | Path, *, overwrite: bool = False) -> RecoveryReport:
    broken, fixed = Path(broken), Path(fixed)
    if fixed.resolve() == broken.resolve():
        raise UserError("recover writes a new file: give an output path other than the input")
    if fixed.exists() and not overwrite:
        raise UserError(f"{fixed} exists already: choose another output path")
    check_log_file(broken)
    found = integrity.scan(broken, keep_going=True)
    hurt = sorted({u.kind for u in found.units if u.state == "bad" and u.kind in ("header", "metadata")})
    if hurt:
        raise LogFormatError(f"{broken} is damaged in its {' and '.join(hurt)} (what the episode was): nothing recovered")
    suspect = integrity.suspects(found)
    if suspect:
        kinds = ", ".join(sorted({u.kind for u in suspect}))
        raise LogFormatError(f"{broken} is damaged where nothing can be checked: its data CRC fails and the damage may reach "
                             f"its {kinds} record(s), which carry no CRC of their own; nothing recovered")
    header = found.header
    if header is None:
        raise LogFormatError(f"{broken}: its header is damaged or missing: cannot tell it is an episode log; nothing recovered")
    if header.profile != PROFILE:
        raise LogFormatError(f"{broken} is an MCAP file but not a ballpit episode log (profile {header.profile!r})")
    damage = list(found.damage)
    if found.reached_data_end:
        try:
            integrity.check_summary(broken)
        except CorruptLogError as err:  # the index after the data: rebuilt, nothing of it is kept
            damage += [integrity.Damage(d.what, d.start, d.end, f"{d.problem}; rebuilt from the data") for d in err.damage]
    metadata = [m for m in found.metadata if m.name != RECOVERED]
    if not any(m.name == "episode" for m in metadata):
        raise LogFormatError(f"{broken} has no episode card: not an episode log (or its start is lost); nothing recovered")
    # A channel is defined in the first chunk that used it: if that chunk was dropped, the
    # summary (when its CRC holds) still defines it; messages of a channel defined nowhere go.
    schemas, channels = integrity.summary_records(broken)
    schemas, channels = {**schemas, **found.schemas}, {**channels, **found.channels}
    channels = {cid: c for cid, c in channels.items() if c.schema_id in schemas}
    kept = [m for m in found.messages if m.channel_id in channels]
    orphans = len(found.messages) - len(kept)
    earlier = next((dict(m.metadata) for m in found.metadata if m.name == RECOVERED), None)
    report = RecoveryReport(len(kept), len(metadata) + 1, len(found.attachments), not found.reached_data_end,
                            found.note if not found.reached_data_end else "", damage)
    note = {
        "source": broken.name,
        "source_sha256": _sha256(broken),
        "state": report.state,
        "stopped_by": report.stopped_by,
        "dropped": [d.as_dict() for d in damage],
        "messages": len(kept),
    }
    if orphans:
        note["orphan_messages_dropped"] = orphans
    if earlier is not None:
        note["earlier"] = earlier
    with whole_file(fixed) as partial, open(partial, "wb") as f:
        writer = Writer(f, compression=CompressionType.ZSTD, enable_data_crcs=True)
        writer.start(profile=header.profile, library=header.library)
        for meta in metadata:
            writer.add_metadata(meta.name, dict(meta.metadata))
        writer.add_metadata(RECOVERED, {k: json.dumps(v) for k, v in note.items()})
        for att in found.attachments:
            writer.add_attachment(att.create_time, att.log_time, att.name, att.media_type, att.data)
        schema_ids = {sid: writer.register_schema(s.name, s.encoding, s.data) for sid, s in schemas.items()}
        channel_ids = {
            cid: writer.register_channel(c.topic, c.message_encoding, schema_ids[c.schema_id], dict(c.metadata))
            for cid, c in channels.items()
        }
        for msg in kept:
            writer.add_message(channel_ids[msg.channel_id], msg.log_time, msg.data, msg.publish_time, msg.sequence)
        writer.finish()
    return report
