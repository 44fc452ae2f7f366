"""Rewrite the shipped demo set's header (the config that made it) with the recipe's, keeping
its arrays: what a new grasping config field needs on a machine where the recipe does not
remake the file bit for bit (`ballpit/assets/demos/mug_handle.machine`), as in 86b92d6 and
9d6ad67. Elsewhere, `regenerate_default_demos()` remakes the whole file instead.

    .venv/bin/python scripts/rewrite_demo_header.py

It regenerates the set in a temporary directory, puts that header on the shipped arrays, and
refuses (exit 1, shipped file untouched) unless the result's header equals the regenerated one
and every array equals the shipped one.
"""

from __future__ import annotations

import dataclasses
import sys
import tempfile
from pathlib import Path

import numpy as np

from ballpit.datasets.demos import DemoSet, default_demo_path
from ballpit.record.demonstrator import regenerate_default_demos


def main() -> int:
    shipped = default_demo_path()
    with tempfile.TemporaryDirectory() as tmp:
        again_path, out_path = Path(tmp) / "again.npz", Path(tmp) / "out.npz"
        regenerated, _ = regenerate_default_demos(again_path)
        old = DemoSet.load(shipped)
        if (old.instances, old.seeds) != (regenerated.instances, regenerated.seeds):
            print("the recipe now makes other demos (instances or seeds): regenerate the set instead")
            return 1
        dataclasses.replace(old, meta=regenerated.meta).save(out_path)
        out, again, before = np.load(out_path), np.load(again_path), np.load(shipped)
        if not np.array_equal(out["header"], again["header"]):
            print("the rewritten header differs from the recipe's")
            return 1
        changed = [k for k in before.files if k != "header" and not np.array_equal(out[k], before[k])]
        if changed:
            print(f"arrays would change: {', '.join(changed)}")
            return 1
        shipped.write_bytes(out_path.read_bytes())
    print(f"{shipped}: header rewritten, arrays unchanged")
    return 0


if __name__ == "__main__":
    sys.exit(main())
