"""External meshes: how CoACD and VHACD decompose the real-style corpus, and how it pours.

    .venv/bin/python benchmarks/external_meshes.py --out runs/external [--episodes 5] [--methods coacd vhacd]
        [--workers 2] [--only mug-large,pybullet-mug] [key=value ...]

Writes the corpus of `ballpit.datasets.corpus` (real-style meshes: single-surface walls, open
tops, flipped and duplicate faces, a separate handle, y up, 10-33 cm; plus pybullet_data's
`objects/mug.urdf`) into `OUT/corpus`, and for each mesh and decomposition method prints:

- pieces: convex pieces, and the decomposition's wall time when it was computed (the cache file
  keeps it; `OUT/cache` is this benchmark's own cache, so a first run computes everything);
- load: the wall time of a second `load_external` (from the cache: floor 0.5 s);
- cavity kept: the cavity left once the pieces are in it, over the cavity of the mesh alone
  (both by ray casts, `ballpit.datasets.cavity`);
- holds a ball: a ball dropped into the settled container (the world's own scene) is still in
  its cavity after 3 s;
- success: poured episodes over `--episodes` evaluation episodes (random yaw, one ball, the full
  default pipeline: geometric perception, L-NDF grasp with the shipped mug-handle demos), with
  the failure modes; only with the first method unless `--episodes-all`.

The episodes are a run per mesh and method in `OUT/runs/<method>/<mesh>` (resumable, with its
report). Profile a load with `python -m cProfile -s cumtime benchmarks/external_meshes.py --episodes 0`.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from ballpit.record.quiet import import_pybullet_quietly

# Before the imports below bring PyBullet in with its banner: here, and in every worker the pool
# spawns (a spawned worker imports this script again).
import_pybullet_quietly()

from ballpit.analysis.stats import wilson_interval  # noqa: E402
from ballpit.config import Config  # noqa: E402
from ballpit.datasets.cavity import cavity_from_mesh  # noqa: E402
from ballpit.datasets.corpus import write_corpus  # noqa: E402
from ballpit.datasets.external import cavity_voxel, decompose, load_external  # noqa: E402
from ballpit.errors import SceneError, UserError  # noqa: E402
from ballpit.record.world import World  # noqa: E402

import _allocator  # noqa: E402


def _row(entry, method: str, config: Config) -> dict:
    world = config.world
    options = {"up_axis": world.object_up_axis, "coacd_threshold": world.coacd_threshold,
               "vhacd_resolution": world.vhacd_resolution}
    row = {"mesh": entry.name, "class": entry.object_class, "method": method, "size_cm": 100 * entry.size_m}
    try:
        container = load_external(entry.path, decomposition=method, **options)
    except SceneError as err:
        return {**row, "error": str(err)}
    start = time.perf_counter()
    container = load_external(entry.path, decomposition=method, **options)
    row["load_s"] = time.perf_counter() - start
    mesh = container.visual_mesh()
    parts = decompose(mesh, method, coacd_threshold=world.coacd_threshold, vhacd_resolution=world.vhacd_resolution)
    alone = cavity_from_mesh(mesh, cavity_voxel(mesh))
    row.update(pieces=len(container.pieces), decomposition_s=parts.seconds, cavity_ml=container.cavity.volume * 1e6,
               cavity_kept=container.cavity.volume / max(alone.volume, 1e-12), up_axis=dict(container.info)["up_axis"])
    try:
        with World.build(world.model_copy(update={"num_balls": 1}), container, 0) as w:
            w.settle(max_s=3.0)
            row["holds_ball"] = bool(w.balls_in_container().all())
    except SceneError as err:
        row["holds_ball"], row["error"] = False, str(err)
    return row


def _episodes(entry, method: str, config: Config, args, out: Path) -> dict:
    from ballpit.analysis.table import episode_table
    from ballpit.record.executors import make_executor
    from ballpit.record.run import eval_specs, record_run

    overrides = [*entry.overrides(), f"world.decomposition={method}"]
    cfg = config.override(overrides)
    specs = eval_specs(entry.object_class, args.episodes, args.seed, kind="external")
    run = out / "runs" / method / entry.name
    record_run(run, cfg, specs, executor=make_executor("process" if args.workers > 1 else "serial", args.workers, None),
               progress=False)
    table = episode_table(run)
    modes = collections.Counter(m for m in table["failure_mode"] if m)
    return {"success": int(table["success"].sum()), "episodes": len(table), "modes": dict(modes),
            "grasp_mm": float(np.nanmedian(table["grasp_distance_mm"])) if table["grasp_distance_mm"].notna().any() else None}


def main() -> int:
    try:
        _main()
    except UserError as err:  # a bad override, an unreadable mesh, workers that died: one line, as `ballpit` says it
        print(f"external_meshes: error: {err}", file=sys.stderr)
        return err.exit_code
    return 0


def _main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("runs/external"))
    parser.add_argument("--episodes", type=int, default=5, help="per mesh (0: geometry only)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--methods", nargs="+", default=["coacd", "vhacd"])
    parser.add_argument("--episodes-all", action="store_true", help="episodes with every method, not the first only")
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--only", default="", help="comma-separated mesh names")
    parser.add_argument("overrides", nargs="*")
    args = parser.parse_args()
    _allocator.tune()  # as the `ballpit` command does (BALLPIT_MALLOC=default: glibc's own settings)
    os.environ.setdefault("BALLPIT_CACHE_DIR", str((args.out / "cache").resolve()))
    config = Config().override(args.overrides)
    entries = [e for e in write_corpus(args.out / "corpus") if not args.only or e.name in args.only.split(",")]
    rows = []
    print(f"{'mesh':<14}{'class':<7}{'cm':>5} {'method':<6}{'pieces':>7}{'decomp s':>9}{'load s':>8}"
          f"{'cavity ml':>10}{'kept':>6}  {'up':<14}{'ball':<5}{'success':>8}  modes")
    for entry in entries:
        for k, method in enumerate(args.methods):
            row = _row(entry, method, config)
            if args.episodes and (k == 0 or args.episodes_all):
                row.update(_episodes(entry, method, config, args, args.out))
            rows.append(row)
            if "pieces" not in row:
                print(f"{entry.name:<14}{entry.object_class:<7}{row['size_cm']:>5.0f} {method:<6} {row['error']}")
                continue
            success = f"{row['success']}/{row['episodes']}" if "success" in row else "-"
            print(f"{entry.name:<14}{entry.object_class:<7}{row['size_cm']:>5.0f} {method:<6}{row['pieces']:>7}"
                  f"{row['decomposition_s']:>9.1f}{row['load_s']:>8.3f}{row['cavity_ml']:>10.0f}{row['cavity_kept']:>6.2f}"
                  f"  {row['up_axis']:<14}{'yes' if row['holds_ball'] else 'NO':<5}{success:>8}  "
                  f"{row.get('modes', '')} {row.get('error', '')}", flush=True)
    by_class: dict[tuple[str, str], list[int]] = {}
    for row in rows:
        if "success" in row:
            total = by_class.setdefault((row["method"], row["class"]), [0, 0])
            total[0] += row["success"]
            total[1] += row["episodes"]
    for (method, cls), (ok, n) in sorted(by_class.items()):
        low, high = wilson_interval(ok, n)
        print(f"{method} {cls}: {ok}/{n} poured ({100 * ok / n:.0f} %, Wilson 95 % [{100 * low:.1f}, {100 * high:.1f}] %)")
    loads = [row["load_s"] for row in rows if "load_s" in row]
    if loads:
        print(f"second load: max {max(loads):.3f} s (floor 0.5 s)")
    (args.out / "external_meshes.json").write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    sys.exit(main())
