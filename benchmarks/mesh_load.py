"""A big mesh loaded again: what each episode pays for a user's scan (issue 15's floor: a second
load within 0.5 s).

    .venv/bin/python benchmarks/mesh_load.py [--subdivisions 4] [--repeats 3]

The mesh is the corpus's large mug (`ballpit.datasets.corpus`) with every triangle split in four
`--subdivisions` times (4: 626 k faces, a 27 MB OBJ, the size of a scan), written as an open
shell, Y-up. Decomposed once (CoACD; about a minute at 4) into a fresh cache, then timed in the
same run: the file parsed and checked as every episode did before the read was cached
(`read_turned`), the cached read (`read_turned_cached`), the whole second load
(`load_external`), and the visual mesh's OBJ text the world writes for PyBullet at each episode
(`shapes.obj_text`; session 27 measured the line-at-a-time writer it replaced, the same text, at
2.72 s against 0.60 s). Medians of `--repeats`.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import trimesh

from ballpit.datasets import external, shapes
from ballpit.datasets.corpus import make_mesh

BUDGET_S = 0.5


def _median_s(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--subdivisions", type=int, default=4)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    mesh = make_mesh("mug-large")[0]
    vertices, faces = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    for _ in range(args.subdivisions):
        vertices, faces = trimesh.remesh.subdivide(vertices, faces)
    with tempfile.TemporaryDirectory() as tmp:
        path, cache = Path(tmp) / "scan.obj", Path(tmp) / "cache"
        path.write_text(trimesh.exchange.obj.export_obj(trimesh.Trimesh(vertices, faces, process=False), include_normals=False))
        print(f"mesh: {len(faces)} faces, {path.stat().st_size / 1e6:.1f} MB OBJ")
        start = time.perf_counter()
        container = external.load_external(path, up_axis="+y", cache_dir=cache)
        print(f"first load (parse, checks, CoACD, cavity): {time.perf_counter() - start:.1f} s, "
              f"{len(container.pieces)} pieces")
        parsed = _median_s(lambda: external.read_turned(path), args.repeats)
        cached = _median_s(lambda: external.read_turned_cached(path, cache_dir=cache), args.repeats)
        second = _median_s(lambda: external.load_external(path, up_axis="+y", cache_dir=cache), args.repeats)
        print(f"read and checked, as every episode did before: {parsed:.3f} s")
        print(f"read from the cache:                           {cached:.3f} s  ({parsed / cached:.0f}x faster)")
        print(f"second load, all of it:                        {second:.3f} s  (budget {BUDGET_S} s: "
              f"{'met' if second <= BUDGET_S else 'NOT met'})")
        visual = container.visual_mesh()
        both_ways = trimesh.Trimesh(visual.vertices, np.vstack([visual.faces, visual.faces[:, ::-1]]), process=False)
        now = _median_s(lambda: shapes.obj_text([both_ways]), args.repeats)
        print(f"visual OBJ text ({len(both_ways.faces)} faces): {now:.2f} s")


if __name__ == "__main__":
    main()
