"""Damaged logs: random bytes written over a real log are found and named, never read as whole.

Every command reads logs through `EpisodeReader` (info, view, rerun, resim, the analysis table,
a run's resumption) or `recover`; the property test checks those on a real recorded episode,
and the CLI tests below check that each command refuses a damaged log with one line.
"""

from __future__ import annotations

import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.writer import Writer

from ballpit.analysis.table import episode_row
from ballpit.config import Config
from ballpit.errors import CorruptLogError, LogFormatError, UserError
from ballpit.log import integrity
from ballpit.log.reader import RECOVERED, EpisodeReader
from ballpit.log.recover import recover
from ballpit.record.run import eval_specs
from ballpit.record.runner import run_episode

from conftest import tiny_resources, write_episode

BALLPIT = str(Path(sys.executable).with_name("ballpit"))
SHORT = ["episode.duration_s=2", "grasping.iterations=10", "grasping.num_query_points=100"]


@pytest.fixture(scope="module")
def real_log(tmp_path_factory) -> Path:
    """A recorded episode (real world, stages, writer), short."""
    path = tmp_path_factory.mktemp("real") / "episode.mcap"
    run_episode(eval_specs("mug", 1, seed=2)[0], Config().override(SHORT), tiny_resources(0, SHORT), path)
    return path


def contents(log: EpisodeReader):
    return [(c.topic, m.log_time, bytes(m.data)) for c, m in log.raw_messages()], log.metadata, log.attachments


def damaged(data: bytes, offset: int, noise: bytes) -> bytes:
    out = bytearray(data)
    out[offset:offset + len(noise)] = noise[: len(data) - offset]
    return bytes(out)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(where=st.floats(0.0, 1.0, exclude_max=True), noise=st.binary(min_size=1, max_size=1024))
@pytest.mark.slow
def test_random_damage_is_named_or_the_data_is_right(real_log, tmp_path, where, noise):
    """1 to 1024 random bytes anywhere: each reader gives exactly the original data (or, in
    recovery mode, a file whose footer was hit, only whole chunks of it), or refuses naming the
    damage; `recover` writes only what checks out, says what it dropped, or refuses."""
    data = real_log.read_bytes()
    messages, metadata, attachments = contents(EpisodeReader(real_log))
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(damaged(data, int(where * len(data)), noise))
    changed = bad.read_bytes() != data
    for mode in (False, True):
        try:
            log = EpisodeReader(bad, recover=mode)
            got = contents(log)
        except LogFormatError as err:
            assert changed and "\n" not in str(err)
            assert isinstance(err, CorruptLogError) or "truncated" in str(err) or "MCAP" in str(err) or "header" in str(err)
            continue
        if log.complete:
            assert got == (messages, metadata, attachments)
        else:  # only the footer's magic was hit: the data section checked out
            assert mode and set(got[0]) <= set(messages) and got[1] == metadata and got[2] == attachments
    try:
        row = episode_row(bad)
    except LogFormatError:
        assert changed
    else:
        assert row["episode_id"] == EpisodeReader(real_log).card.episode_id
    fixed = tmp_path / "fixed.mcap"
    fixed.unlink(missing_ok=True)
    try:
        report = recover(bad, fixed)
    except UserError as err:
        assert changed and "\n" not in str(err) and not fixed.exists()
        return
    log = EpisodeReader(fixed)
    got_messages, got_metadata, got_attachments = contents(log)
    note = got_metadata.pop(RECOVERED)
    assert set(got_messages) <= set(messages) and got_metadata == metadata
    assert all(attachments[name] == value for name, value in got_attachments.items())
    lost = len(got_messages) < len(messages) or len(got_attachments) < len(attachments)
    assert not lost or report.state != "intact"
    assert log.recovered["state"] == report.state and note


def _chunks(path: Path) -> list[integrity.Unit]:
    return [u for u in integrity.scan(path).units if u.kind == "chunk"]


@pytest.fixture
def chunk_damaged(real_log, tmp_path) -> Path:
    """1 KB of random bytes in the middle of the log's largest chunk."""
    chunk = max(_chunks(real_log), key=lambda u: u.end - u.start)
    bad = tmp_path / "chunk-damaged.mcap"
    middle = (chunk.start + chunk.end) // 2
    bad.write_bytes(damaged(real_log.read_bytes(), middle, np.random.default_rng(0).bytes(1024)))
    return bad


def run(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([BALLPIT, *map(str, args)], capture_output=True, text=True, timeout=300, cwd=cwd)


def one_line_error(proc: subprocess.CompletedProcess, *needles: str) -> None:
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    assert "Traceback" not in proc.stderr and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    for needle in needles:
        assert needle in proc.stderr, proc.stderr


@pytest.mark.slow
@pytest.mark.parametrize("command", [
    ["replay", "info", "{bad}"],
    ["replay", "view", "{bad}", "--save", "{out}.rrd"],
    ["replay", "rerun", "grasping", "{bad}", "--out", "{out}.mcap"],
    ["replay", "resim", "{bad}", "--out", "{out}.mcap"],
    ["analysis", "table", "{bad}"],
])
def test_every_command_refuses_a_damaged_chunk_naming_it(chunk_damaged, tmp_path, command):
    out = tmp_path / "out"
    proc = run(*(a.format(bad=chunk_damaged, out=out) for a in command))
    one_line_error(proc, "is damaged: chunk", "/stage/", "sim time", "replay recover")
    assert not list(tmp_path.glob("out*"))  # nothing written


def test_recover_drops_the_damaged_chunk_and_marks_the_file(chunk_damaged, real_log, tmp_path):
    fixed = tmp_path / "fixed.mcap"
    proc = run("replay", "recover", chunk_damaged, fixed)
    assert proc.returncode == 0, proc.stderr
    assert "dropped: chunk" in proc.stdout and "was damaged" in proc.stdout
    info = run("replay", "info", fixed)
    assert info.returncode == 0 and "recovered from chunk-damaged.mcap (damaged; dropped 1 damaged part(s): chunk" in info.stdout
    row = episode_row(fixed)
    assert row["recovered"] and row["complete"]
    # nothing re-signed: what came back is the original's, less the one chunk
    original = contents(EpisodeReader(real_log))[0]
    kept = contents(EpisodeReader(fixed))[0]
    assert set(kept) < set(original)
    assert not episode_row(real_log)["recovered"]


def test_a_damaged_summary_is_refused_and_recover_rebuilds_it(real_log, tmp_path):
    data = real_log.read_bytes()
    start = integrity.check_summary(real_log)
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(damaged(data, start + 40, b"\x00\xff" * 8))
    with pytest.raises(CorruptLogError, match="summary section"):
        EpisodeReader(bad, recover=True)
    report = recover(bad, tmp_path / "fixed.mcap")
    assert report.state == "damaged" and "rebuilt from the data" in report.dropped[0].problem
    assert contents(EpisodeReader(tmp_path / "fixed.mcap"))[0] == contents(EpisodeReader(real_log))[0]


def test_damaged_metadata_is_found_by_the_data_crc(real_log, tmp_path):
    """The card's seed changed from one digit to another: no record-level CRC sees it, the
    data-section CRC does, and recover refuses a file whose card cannot be trusted."""
    data = real_log.read_bytes()
    seed = EpisodeReader(real_log).metadata["episode"]["seed"].encode()
    digit = data.index(b"seed" + struct.pack("<I", len(seed)) + seed) + len(b"seed") + 4
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(data[:digit] + (b"1" if data[digit:digit + 1] != b"1" else b"2") + data[digit + 1:])
    with pytest.raises(CorruptLogError, match="header, metadata or indexes"):
        EpisodeReader(bad)
    with pytest.raises(UserError, match="carry no CRC"):
        recover(bad, tmp_path / "fixed.mcap")
    assert not (tmp_path / "fixed.mcap").exists()


def test_a_log_without_a_data_crc_still_has_its_chunks_checked(tmp_path, rng):
    """Logs written before the data-section CRC: a damaged chunk is found when it is read."""
    path = tmp_path / "old.mcap"
    write_episode(path, rng, chunk_size=8 * 1024)
    data = bytearray(path.read_bytes())
    found = integrity.scan(path)
    data_end = next(u for u in found.units if u.kind == "data_end")
    data[data_end.start + 9:data_end.start + 13] = b"\x00\x00\x00\x00"  # as an old writer left it
    old = tmp_path / "old-intact.mcap"
    old.write_bytes(bytes(data))
    assert len(contents(EpisodeReader(old))[0]) == len(contents(EpisodeReader(path))[0])
    chunk = max(_chunks(old), key=lambda u: u.end - u.start)
    broken = tmp_path / "old-damaged.mcap"
    broken.write_bytes(damaged(bytes(data), (chunk.start + chunk.end) // 2, b"\x55" * 64))
    log = EpisodeReader(broken)  # nothing at open says it is damaged...
    with pytest.raises(CorruptLogError, match="chunk"):
        list(log.messages())  # ...reading the chunk does


@pytest.mark.parametrize("content", [b"", b"\x89MCAP0\r\n" + bytes(range(256)) * 4])
def test_a_file_that_is_no_episode_log_is_refused_by_view_and_recover(tmp_path, content):
    bad = tmp_path / "nothing.mcap"
    bad.write_bytes(content)
    one_line_error(run("replay", "view", bad, "--save", tmp_path / "v.rrd"))
    one_line_error(run("replay", "recover", bad, tmp_path / "fixed.mcap"))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["nothing.mcap"]


def test_an_mcap_file_without_an_episode_card_is_refused(tmp_path):
    path = tmp_path / "cardless.mcap"
    with open(path, "wb") as f:
        writer = Writer(f)
        writer.start(profile="ballpit", library="test")
        writer.add_metadata("config", {"json": Config().to_json()})
        writer.finish()
    with pytest.raises(LogFormatError, match="no episode card"):
        EpisodeReader(path)
    with pytest.raises(LogFormatError, match="no episode card"):
        recover(path, tmp_path / "fixed.mcap")


def test_a_directory_is_named_as_such(tmp_path):
    one_line_error(run("replay", "info", tmp_path), "is a directory: give an episode log")
