"""The weights README's commands reproduce the hashes it prints: its small-size check, run here
command for command, must print exactly the lines the README shows (the data set's sha256 and
the weights' sha256); its full-size commands are the same commands at the shipped size."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

README = Path(__file__).resolve().parent.parent / "ballpit" / "assets" / "weights" / "README.md"


def transcript(section: str) -> list[tuple[list[str], str]]:
    """The `$ ballpit ...` lines of a README section's indented transcript, each with the line
    of output that follows it."""
    text = README.read_text()
    body = text.split(f"### {section}\n", 1)[1].split("\n#", 1)[0]
    lines = [line[4:] for line in body.splitlines() if line.startswith("    ")]
    pairs = []
    for command, output in zip(lines, lines[1:]):
        if command.startswith("$ ballpit "):
            pairs.append((shlex.split(command[2:])[1:], output))
    return pairs


@pytest.mark.slow
def test_the_small_build_and_training_print_the_readme_hashes(cli, tmp_path, monkeypatch):
    """Exactly the README's lines: those recorded for this machine (`versions.machine`) where it
    has them, else the first transcript's (the machine of sessions 1-5, its line unrecorded)."""
    from ballpit.log.versions import machine

    here = f"Checked in CI, at small size, on {machine()}"
    steps = transcript(here if f"### {here}\n" in README.read_text() else "Checked in CI, at small size")
    assert [args[:2] for args, _ in steps] == [["datasets", "shapes"], ["train", "lndf"]]
    monkeypatch.chdir(tmp_path)
    for args, expected in steps:
        result = cli(*args)
        assert result.code == 0, result.err
        assert result.out.strip().splitlines()[-1] == expected  # the hash, bit for bit


def test_the_full_size_commands_are_the_checked_ones_at_the_shipped_size():
    small, full = transcript("Checked in CI, at small size"), transcript("The commands")
    assert [args[:2] for args, _ in full] == [args[:2] for args, _ in small]
    data, train = (args for args, _ in full)
    assert data[data.index("--count") + 1] == "3250" and data[data.index("--seed") + 1] == "0"
    assert "--steps" not in train  # the shipped recipe's 2400
    for _, output in full:
        assert re.search(r"sha256 [0-9a-f]{64}", output)
