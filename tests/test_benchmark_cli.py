"""The benchmarks a user runs answer a wrong argument as `ballpit` does: one line, status 2, no traceback."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

BENCHMARKS = Path(__file__).resolve().parent.parent / "benchmarks"


@pytest.mark.parametrize("override, says", [("nonsense.key=3", "unknown config key 'nonsense'"),
                                            ("grasping.align.min_elongation=0.5", "greater than or equal to 1")])
def test_external_meshes_refuses_a_bad_override_in_one_line(tmp_path, override, says):
    done = subprocess.run([sys.executable, str(BENCHMARKS / "external_meshes.py"), "--out", str(tmp_path / "out"),
                           "--episodes", "1", override], capture_output=True, text=True, timeout=300,
                          env={**os.environ, "BALLPIT_CACHE_DIR": str(tmp_path / "cache")})
    lines = [line for line in done.stderr.splitlines() if line]
    assert done.returncode == 2 and len(lines) == 1, done.stderr  # PyBullet's banner (on stderr) would be a second
    assert lines[0].startswith("external_meshes: error: ") and says in lines[0]
    assert not (tmp_path / "out").exists()  # refused before anything is written
