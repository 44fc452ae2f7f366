"""What-if speed: a what-if that changes only grasping or kinematics, against recording the same
episodes afresh (budget: at most 60 % of it), measured in one run on the same machine.

    .venv/bin/python benchmarks/whatif_speed.py [--per-class 2] [--keep DIR]
    .venv/bin/python -m cProfile -s cumtime benchmarks/whatif_speed.py --per-class 1   # where it goes

Records `--per-class` evaluation episodes of each class with the full default pipeline (shipped
weights and demos, 40 s each; one episode first, not timed, so that every measured episode finds
the weights loaded and the demos encoded), then evaluates the same run again three ways:
changing grasping (`grasping.iterations=90`: perception and the cameras reused, grasping,
kinematics and the simulation run again), changing kinematics (`kinematics.pour_angle_deg=125`:
perception and grasping reused), and changing nothing (everything reused but the plan and the
simulation). All in this process, serially, with the resources loaded once; the figures are
wall time per episode (the run's wall time over its episodes; a what-if's includes checking
every episode against its source) and the ratio to recording afresh.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from ballpit.config import Config
from ballpit.record.run import eval_specs, record_run
from ballpit.replay.whatif import whatif_run
from ballpit.stages.resources import Resources

import _allocator

BUDGET = 0.60
CHANGES = {"grasping": ["grasping.iterations=90"], "kinematics": ["kinematics.pour_angle_deg=125"], "nothing": []}


def timed(what, *args, **kwargs) -> float:
    start = time.perf_counter()
    what(*args, **kwargs)
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--per-class", type=int, default=2)
    parser.add_argument("--keep", type=Path, help="keep the runs here")
    parser.add_argument("--json", type=Path, help="write the figures here (benchmarks/ab.py reads them)")
    args = parser.parse_args()
    _allocator.tune()  # as the `ballpit` command does (BALLPIT_MALLOC=default: glibc's own settings)
    config = Config()
    resources = Resources.load(config)
    with tempfile.TemporaryDirectory() as tmp:
        root = args.keep or Path(tmp)
        record_run(root / "warmup", config, eval_specs("mug", 1, seed=99), progress=False, resources=resources)
        specs = [s for cls in ("mug", "basket", "bowl") for s in eval_specs(cls, args.per_class, seed=41)]
        fresh = timed(record_run, root / "fresh", config, specs, progress=False, resources=resources) / len(specs)
        print(f"{len(specs)} episodes ({args.per_class} per class, 40 s, default pipeline)")
        print(f"recorded afresh       {fresh:6.2f} s per episode")
        figures = {"afresh_s": fresh}
        for name, overrides in CHANGES.items():
            seconds = timed(whatif_run, root / "fresh", overrides, root / f"whatif-{name}", resources=resources, progress=False)
            per = seconds / len(specs)
            verdict = "" if name == "nothing" else f"  (budget {100 * BUDGET:.0f} %: {'ok' if per <= BUDGET * fresh else 'OVER'})"
            print(f"what-if: {name:<12} {per:6.2f} s per episode = {100 * per / fresh:5.1f} % of recording afresh{verdict}")
            figures.update({f"whatif_{name}_s": per, f"whatif_{name}_ratio": per / fresh})
    if args.json is not None:
        args.json.write_text(json.dumps(figures))


if __name__ == "__main__":
    main()
