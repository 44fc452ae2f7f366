"""A log cut at any byte still yields exactly the messages of its completed chunks."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import StreamReader, breakup_chunk

from ballpit.errors import LogFormatError
from ballpit.log.reader import EpisodeReader
from ballpit.log.recover import recover

from conftest import make_card, write_episode


@pytest.fixture(scope="module")
def multi_chunk(tmp_path_factory):
    path = tmp_path_factory.mktemp("rec") / "episode.mcap"
    write_episode(path, np.random.default_rng(5), steps=400, chunk_size=8 * 1024)
    return path


def chunk_messages(path):
    """[(chunk end offset, [(channel topic, log_time, data), ...]), ...] of a complete file."""
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    indexes = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    with open(path, "rb") as f:
        chunks = [r for r in StreamReader(f, emit_chunks=True).records if isinstance(r, Chunk)]
    assert len(chunks) == len(indexes)
    out = []
    for idx, chunk in zip(indexes, chunks):
        msgs = [
            (summary.channels[r.channel_id].topic, r.log_time, bytes(r.data))
            for r in breakup_chunk(chunk)
            if isinstance(r, Message)
        ]
        out.append((idx.chunk_start_offset + idx.chunk_length, msgs))
    return out


def recovered(path):
    log = EpisodeReader(path, recover=True)
    return log, [(c.topic, m.log_time, bytes(m.data)) for c, m in log.raw_messages()]


def test_file_has_many_chunks(multi_chunk):
    assert len(chunk_messages(multi_chunk)) >= 10


def test_truncation_at_random_offsets(multi_chunk, tmp_path):
    data = multi_chunk.read_bytes()
    chunks = chunk_messages(multi_chunk)
    cuts = np.random.default_rng(0).integers(1, len(data), 50)
    for cut in cuts:
        broken = tmp_path / "cut.mcap"
        broken.write_bytes(data[:cut])
        log, got = recovered(broken)
        want = [m for end, msgs in chunks if end <= cut for m in msgs]
        assert got == want, f"cut at {cut}"
        assert log.truncated


def test_cut_file_needs_recover_flag(multi_chunk, tmp_path):
    broken = tmp_path / "cut.mcap"
    broken.write_bytes(multi_chunk.read_bytes()[: multi_chunk.stat().st_size // 2])
    with pytest.raises(LogFormatError, match="truncated"):
        EpisodeReader(broken)
    log = EpisodeReader(broken, recover=True)
    assert log.card == make_card()  # metadata precedes every chunk


def test_recover_writes_a_valid_file(multi_chunk, tmp_path):
    broken = tmp_path / "cut.mcap"
    cut = int(multi_chunk.stat().st_size * 0.7)
    broken.write_bytes(multi_chunk.read_bytes()[:cut])
    fixed = tmp_path / "fixed.mcap"
    report = recover(broken, fixed)
    log = EpisodeReader(fixed)
    assert log.complete
    assert report.messages == len(recovered(broken)[1]) > 0
    assert [(c.topic, m.log_time, bytes(m.data)) for c, m in log.raw_messages()] == recovered(broken)[1]
    assert log.card == make_card()
    with pytest.raises(Exception, match="exists already"):
        recover(broken, fixed)


def test_process_killed_mid_write(tmp_path):
    """A real kill: the child writes, flushes at a stage boundary, then dies without closing."""
    path = tmp_path / "killed.mcap"
    code = f"""
import os, numpy as np
from conftest import make_card
from ballpit.config import Config
from ballpit.log import topics, types as t
from ballpit.log.writer import EpisodeWriter
w = EpisodeWriter({str(path)!r}, make_card(), Config().to_json())
w.write(topics.GRASP_POSE, t.Pose([1, 2, 3], [0, 0, 0, 1]), 1.0)
w.stage_boundary()
w.write(topics.GRASP_POSE, t.Pose([4, 5, 6], [0, 0, 0, 1]), 2.0)
os._exit(9)
"""
    subprocess.run([sys.executable, "-c", code], cwd=str(__import__("pathlib").Path(__file__).parent), check=False)
    log = EpisodeReader(path, recover=True)
    assert log.truncated
    assert [m.value.position.tolist() for m in log.messages()] == [[1.0, 2.0, 3.0]]


def test_not_mcap_and_not_ours(tmp_path):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"hello, this is not an mcap file at all")
    with pytest.raises(LogFormatError, match="not an MCAP file"):
        EpisodeReader(junk, recover=True)
    from mcap.writer import Writer

    other = tmp_path / "other.mcap"
    with open(other, "wb") as f:
        w = Writer(f)
        w.start(profile="ros2", library="x")
        w.finish()
    with pytest.raises(LogFormatError, match="not a ballpit episode log"):
        EpisodeReader(other)


@pytest.mark.parametrize("interval", [1.0, 0.5])
def test_a_crash_during_execution_loses_at_most_a_chunk_interval(tmp_path, interval):
    """Chunks close every `chunk_interval_s` of sim time, not only at stage boundaries: a file
    left as it was on disk mid-execution (no close, as after a simulator crash) yields the
    joints up to about one interval (plus one buffered joint block) before the crash."""
    from ballpit.config import Config
    from ballpit.log import topics
    from ballpit.log import types as t
    from ballpit.log.writer import EpisodeWriter

    path = tmp_path / "crashed.mcap"
    w = EpisodeWriter(path, make_card(), Config().to_json(), chunk_interval_s=interval)
    names = [f"panda_joint{i}" for i in range(1, 8)]
    rng = np.random.default_rng(0)
    w.stage_boundary()
    crash_at = 12.0
    for k in range(int(crash_at * 240)):
        stamp = 1.0 + k / 240
        q = rng.normal(size=7)
        w.joint_sample(topics.JOINT_STATE, names, stamp, q, q, q)
        if k % 8 == 0:
            w.write(topics.EVENTS, t.Event("tick", "", "info", (), stamp))
    on_disk = tmp_path / "copy.mcap"
    on_disk.write_bytes(path.read_bytes())  # what a crash would leave: the writer never closed
    log = EpisodeReader(on_disk, recover=True)
    assert log.truncated
    last = max(m.time for m in log.messages(topics=[topics.JOINT_STATE]))
    end = 1.0 + crash_at
    block = 60 / 240
    assert end - last <= interval + 2 * block, (end, last)
    w.close()
    with open(path, "rb") as f:
        spans = [(c.message_end_time - c.message_start_time) / 1e9 for c in make_reader(f).get_summary().chunk_indexes]
    assert len(spans) >= crash_at / interval - 1 and max(spans) <= interval + block
