"""Comparison speed: `ballpit analysis compare` of two 300-episode runs (budget 30 s).

    .venv/bin/python benchmarks/compare_speed.py [--workers 1 2] [--keep DIR]
    .venv/bin/python -m cProfile -s cumtime -m ballpit.cli analysis compare A B --out C   # where it goes

Run A is `tests/failure_episodes.make_failed_run`: 300 episodes, 12 real recorded failures (every
failure mode) and copies of one recorded success under their own ids. Run B is A evaluated again
(`replay whatif A kinematics.pour_angle_deg=120 --failed`: 12 real re-simulations, the two pours
that missed among them) plus the same 288 successes copied under the same ids: 300 pairs, the 12
what-if episodes paired by their source episode. Timed: `compare_runs` in this process for each
`--workers`, then the command in a fresh process with its default of one worker (imports, both
tables, the statistics, the plot, report.md, pairs.parquet and a side-by-side recording of each
flipped pair).
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pandas as pd

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from ballpit.analysis.compare import compare_runs  # noqa: E402
from ballpit.analysis.select import Selection  # noqa: E402
from ballpit.config import Config  # noqa: E402
from ballpit.record.run import index_row, write_index  # noqa: E402
from ballpit.replay.whatif import whatif_run  # noqa: E402
from ballpit.stages.resources import Resources  # noqa: E402

import _allocator
from failure_episodes import copy_as, make_failed_run  # noqa: E402

BUDGET_S = 30.0
BALLPIT = str(Path(sys.executable).with_name("ballpit"))


def make_runs(root: Path) -> tuple[Path, Path]:
    a, b = root / "a", root / "b"
    if not (b / "index.parquet").exists():
        resources = Resources.load(Config())
        start = time.perf_counter()
        if not (a / "index.parquet").exists():
            make_failed_run(a, resources)
        whatif_run(a, ["kinematics.pour_angle_deg=120"], b, Selection("failed"), resources=resources, progress=False)
        rows = pd.read_parquet(b / "index.parquet").to_dict("records")
        for row in pd.read_parquet(a / "index.parquet").itertuples():
            if row.success:
                rows.append(index_row(copy_as(a / row.path, b / row.path, row.episode_id)))
        write_index(b, rows)
        print(f"made runs A and B in {time.perf_counter() - start:.0f} s")
    return a, b


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--keep", type=Path, help="keep (and reuse) the two runs here")
    args = parser.parse_args()
    _allocator.tune()  # as the `ballpit` command does (BALLPIT_MALLOC=default: glibc's own settings)
    with tempfile.TemporaryDirectory() as tmp:
        a, b = make_runs(args.keep or Path(tmp))
        for workers in args.workers:
            start = time.perf_counter()
            result = compare_runs(a, b, workers=workers)
            seconds = time.perf_counter() - start
            overall = result.by_class.iloc[-1]
            print(f"compare_runs, workers={workers}: {seconds:6.2f} s for {len(result.pairs)} pairs "
                  f"(fixed {overall['fixed']}, broken {overall['broken']})")
        out = Path(tmp) / "cmp"
        shutil.rmtree(out, ignore_errors=True)
        start = time.perf_counter()
        subprocess.run([BALLPIT, "analysis", "compare", str(a), str(b), "--out", str(out)], check=True, stdout=subprocess.DEVNULL)
        seconds = time.perf_counter() - start
        print(f"ballpit analysis compare (fresh process, its default of one worker): {seconds:6.2f} s "
              f"(budget {BUDGET_S:g} s: {'ok' if seconds <= BUDGET_S else 'OVER'})")


if __name__ == "__main__":
    main()
