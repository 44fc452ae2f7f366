"""Rewrite a log cut short (no footer) as a valid, complete file holding everything readable.

Records are copied as they are (no re-encoding), so the recovered file's messages are byte for
byte those of the completed chunks of the broken one. The output is written beside its final
name and renamed into place at the end: an interrupted recovery leaves no half-written file.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from mcap.writer import CompressionType, Writer

from ballpit.errors import UserError
from ballpit.log.reader import EpisodeReader
from ballpit.log.writer import PROFILE


@dataclass(frozen=True)
class RecoveryReport:
    messages: int
    metadata: int
    attachments: int
    was_truncated: bool
    stopped_by: str


def recover(broken: str | Path, fixed: str | Path, *, overwrite: bool = False) -> RecoveryReport:
    broken, fixed = Path(broken), Path(fixed)
    if fixed.resolve() == broken.resolve():
        raise UserError("recover writes a new file: give an output path other than the input")
    if fixed.exists() and not overwrite:
        raise UserError(f"{fixed} exists already: choose another output path")
    log = EpisodeReader(broken, recover=True)
    tmp = fixed.with_name(fixed.name + ".partial")
    fixed.parent.mkdir(parents=True, exist_ok=True)
    with open(tmp, "wb") as f:
        writer = Writer(f, compression=CompressionType.ZSTD)
        header = log.header
        writer.start(profile=header.profile if header else PROFILE, library=header.library if header else "ballpit recover")
        for meta in log.metadata_records():
            writer.add_metadata(meta.name, dict(meta.metadata))
        for att in log.attachment_records():
            writer.add_attachment(att.create_time, att.log_time, att.name, att.media_type, att.data)
        schema_ids = {sid: writer.register_schema(s.name, s.encoding, s.data) for sid, s in log.schemas.items()}
        channel_ids = {
            cid: writer.register_channel(c.topic, c.message_encoding, schema_ids.get(c.schema_id, 0), dict(c.metadata))
            for cid, c in log.channels.items()
        }
        count = 0
        for channel, msg in log.raw_messages():
            writer.add_message(channel_ids[channel.id], msg.log_time, msg.data, msg.publish_time, msg.sequence)
            count += 1
        writer.finish()
    os.replace(tmp, fixed)
    return RecoveryReport(
        messages=count,
        metadata=len(log.metadata_records()),
        attachments=len(log.attachment_records()),
        was_truncated=log.truncated,
        stopped_by=log.recovery_note,
    )
