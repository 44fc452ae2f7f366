"""Our logs open in Rerun's own MCAP loader, and the Foxglove schemas land as Rerun archetypes."""

from __future__ import annotations

import subprocess
import sys
from collections import defaultdict
from pathlib import Path

from rerun.chunk import RrdReader

RERUN = str(Path(sys.executable).with_name("rerun"))


def test_rerun_mcap_convert(episode_file, tmp_path):
    out = tmp_path / "episode.rrd"
    proc = subprocess.run([RERUN, "mcap", "convert", str(episode_file), "-o", str(out)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert " ERROR " not in proc.stderr
    columns: dict[str, set[str]] = defaultdict(set)
    rows: dict[str, int] = defaultdict(int)
    for chunk in RrdReader(out).stream().to_chunks():
        names = {f.name for f in chunk.to_record_batch().schema}
        columns[chunk.entity_path] |= names
        if "message_log_time" in names:
            rows[chunk.entity_path] += chunk.num_rows
    for cam in ("left", "front", "right"):
        assert "Image:buffer" in columns[f"/camera/{cam}/rgb"]
        assert "Image:buffer" in columns[f"/camera/{cam}/depth"]
    assert "Points3D:positions" in columns["/perception/cloud"]
    assert "Transform3D:translation" in columns["/tf"]
    assert rows["/tf"] == 3
    assert "InstancePoses3D:translations" in columns["/grasp/pose"]
    # project schemas arrive as generic protobuf structs, one row per message
    assert rows["/robot/joint_state"] == 4
    assert any(c.startswith("ballpit.StageRecord") for c in columns["/stage/perception"])
