"""A benchmark of this tree against another checkout of ballpit, interleaved, in one run.

    python benchmarks/ab.py --baseline /path/to/old/checkout [--rounds 3] -- grasp_speed.py --repeats 5
    python benchmarks/ab.py --baseline ../main -- episode_speed.py --episodes 1
    python benchmarks/ab.py --baseline . --baseline-env BALLPIT_MALLOC=default -- grasp_speed.py --no-reference

Runs the named benchmark of *this* tree once per round on each side, alternating which side goes
first, with `PYTHONPATH` set to the side's checkout: the same benchmark code times the old
package and the new one, so the two sides differ only in the code under test (the benchmark
may only use what both have). Each run writes its figures with `--json`; the table prints, per
figure, the median over rounds on each side and new / old, with the load average before and
after. On a machine other jobs share, interleaving makes both sides see the same load; CPU
times (`*_cpu_s` figures) are steadier than wall times there. `--baseline-env KEY=VALUE` sets an
environment variable on the old side only: with `--baseline .` it compares one setting of the
same code (`BALLPIT_MALLOC=default`: glibc's own allocator settings, `ballpit.allocator`).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent


def run_side(checkout: Path, script: Path, args: list[str], out: Path, extra_env: dict[str, str]) -> dict[str, float]:
    env = dict(os.environ, PYTHONPATH=str(checkout), **extra_env)
    subprocess.run([sys.executable, str(script), *args, "--json", str(out)], env=env, check=True,
                   stdout=subprocess.DEVNULL)
    return {k: float(v) for k, v in json.loads(out.read_text()).items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", type=Path, required=True, help="checkout of the code to compare with")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--baseline-env", metavar="KEY=VALUE", action="append", default=[],
                        help="an environment variable for the old side only (repeatable)")
    parser.add_argument("benchmark", help="a script in benchmarks/ that takes --json")
    parser.add_argument("args", nargs=argparse.REMAINDER)
    a = parser.parse_args()
    if any("=" not in kv or not kv.split("=", 1)[0] or kv.startswith("PYTHONPATH=") for kv in a.baseline_env):
        parser.error("--baseline-env takes KEY=VALUE, a key other than PYTHONPATH (the side's checkout sets it)")
    envs = {"old": dict(kv.split("=", 1) for kv in a.baseline_env), "new": {}}
    script = HERE / a.benchmark
    args = [x for x in a.args if x != "--"]
    sides = {"old": a.baseline.resolve(), "new": ROOT}
    figures: dict[str, dict[str, list[float]]] = {"old": {}, "new": {}}
    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(a.rounds):
            order = ("old", "new") if r % 2 == 0 else ("new", "old")
            for side in order:
                result = run_side(sides[side], script, args, Path(tmp) / f"{side}{r}.json", envs[side])
                for key, value in result.items():
                    figures[side].setdefault(key, []).append(value)
            print(f"round {r + 1} of {a.rounds} done", file=sys.stderr, flush=True)
    load_after = os.getloadavg()
    print(f"{a.benchmark} {' '.join(args)}: {a.rounds} rounds, old = {sides['old']}{''.join(' ' + kv for kv in a.baseline_env)}, new = {sides['new']}")
    print(f"load average (1 min) {load_before[0]:.1f} before, {load_after[0]:.1f} after, on {os.cpu_count()} cores")
    print(f"{'figure':<34}{'old':>12}{'new':>12}{'new/old':>9}")
    for key in figures["new"]:
        if key not in figures["old"]:
            continue
        old, new = statistics.median(figures["old"][key]), statistics.median(figures["new"][key])
        ratio = f"{new / old:9.2f}" if old else f"{'':>9}"
        print(f"{key:<34}{old:12.4g}{new:12.4g}{ratio}")


if __name__ == "__main__":
    main()
