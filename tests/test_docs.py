"""Docs that are generated from code stay in step with it."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from ballpit.log.doc import topics_markdown

ROOT = Path(__file__).resolve().parent.parent


def test_readme_topic_table_matches_the_registry():
    readme = (ROOT / "README.md").read_text()
    table = readme.split("<!-- topics:begin -->\n", 1)[1].split("\n<!-- topics:end -->", 1)[0]
    assert table == topics_markdown(), "run `python -m ballpit.log.doc` and paste it into README.md"


def test_generated_protobuf_module_is_fresh():
    proc = subprocess.run([sys.executable, str(ROOT / "scripts" / "gen_proto.py"), "--check"], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr
