"""Proof that `episode.stop_when_settled` (or `stop_when_poured`, `stop_when_landed`) cannot change an outcome, from full-length episode logs.

    ballpit evaluate classes=mug,basket,bowl episodes=35 workers=2 episode.stop_when_settled=false episode.stop_when_poured=false --out runs/settle
    .venv/bin/python scripts/settle_check.py runs/settle
    .venv/bin/python scripts/settle_check.py runs/settle --event poured    # episode.stop_when_poured
    .venv/bin/python scripts/settle_check.py runs/t2 --event landed        # episode.stop_when_landed (a run with it off)

With `--event poured` the same checks are made at the `poured` event (the plan in `return`, the
container level again, every ball still for the window), which a run with
`episode.stop_when_poured=false` logs where it would have stopped and then runs on; with
`--event landed`, at the `landed` event (once the pour had begun, every ball in the pit, out of
the container, still for the window), which every run with `episode.stop_when_landed=false`
logs. The other stops' own events (`poured`, `settled`) after the instant are expected, not
counted as problems.

Every episode logs a `settled` event at the first look after its plan ended at which the
container, the balls and the arm had been at rest for `episode.settled_window_s`; a stopping
episode ends right there, having logged the same steps up to it. So from a log that ran on to
its duration this script reads what the stopped episode would have ended with, the balls' poses
that the look at the `settled` instant logged on `/sim/objects`, and checks, per episode, that

- the balls in the pit (the outcome's success and count, by the world's own test
  `record.config.in_ball_pit`) are the same there as at the end,
- no warning or error came after it, other than the stops' own events (so the failure-mode
  classifier, which reads the events and the outcome, sees the same; the plan's events, written
  when it was made and stamped when it gets there, are in a stopped log too). Info events after
  it are counted, not failed: `pour_tilt`, logged as the pour ends, comes at the stop instead in
  a log that stopped inside the pour (the tilt up to then), and
- how far each ball and the container moved after it (printed; a container still in the hand
  can creep a few millimetres below the rest speed).

An episode that never settled (no `settled` event) ran its whole duration either way; it is
counted, not checked. Exits 1 if any episode's outcome or events would differ.
"""

from __future__ import annotations

import argparse
import collections
import sys
from pathlib import Path

import numpy as np

from ballpit.analysis.table import log_paths
from ballpit.config import Config
from ballpit.log import events as ev
from ballpit.log import topics
from ballpit.log.reader import EpisodeReader
from ballpit.record.config import in_ball_pit

SETTLED = ev.SETTLED
STOPS = (ev.SETTLED, ev.POURED, ev.LANDED)  # the stops' own events


def check(path: Path, kind: str = SETTLED) -> tuple[dict, list[str]]:
    log = EpisodeReader(path)
    config = Config.from_json(log.config_json).world
    events = log.values(topics.EVENTS)
    stops = [e for e in events if e.kind == kind]
    name = log.card.episode_id
    if not stops:  # it never got there, so it ran its whole duration either way
        return {"episode": name, "class": log.card.object_class}, []
    at = stops[0].stamp
    objects = {m.time: m.value for m in log.messages(topics=[topics.OBJECTS])}
    then = objects.get(at)
    final, outcome = log.last(topics.FINAL_STATE), log.last(topics.OUTCOME)
    problems = []
    if then is None:
        return {"episode": name}, [f"{name}: no /sim/objects at the {kind} instant {at}"]
    positions = {c: p.position for c, p in zip(then.children, then.poses)}
    balls = [c for c in then.children if c.startswith("ball")]
    in_pit_then = in_ball_pit(np.array([positions[c] for c in balls]).reshape(-1, 3), config)
    would = (bool(len(balls) > 0 and in_pit_then.all()), int(in_pit_then.sum()))
    if would != (outcome.success, outcome.balls_in_pit):
        problems.append(f"{name}: outcome: at {at:.2f} s success, balls in pit {would}; at the end {(outcome.success, outcome.balls_in_pit)}")
    # What happened after the instant, which a stopped log lacks. The plan's events (a joint limit
    # during `return`) are not among them: the kinematics stage writes them when it plans, stamped
    # when the plan gets there, so a stopped log has them too.
    after = [e for e in events if e.stamp > at and e.kind not in STOPS and e.kind not in ev.PLANNED]
    later = [f"{e.kind}@{e.stamp:.2f}" for e in after if e.severity != "info"]
    if later:
        problems.append(f"{name}: events after the {kind} instant {at:.2f} s ({'a success' if outcome.success else 'a failure'}): {later}")
    end_positions = {c: p.position for c, p in zip(final.children, final.poses)}
    moved = {c: float(np.linalg.norm(end_positions[c] - positions[c])) for c in positions}
    row = {"episode": name, "class": log.card.object_class, "stop_s": at, "end_s": outcome.stamp,
           "success": outcome.success, "ball_moved_mm": 1000 * max((moved[c] for c in balls), default=0.0),
           "container_moved_mm": 1000 * moved.get("object", 0.0), "info_after": [e.kind for e in after if e.severity == "info"]}
    return row, problems


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="a run directory (or one log) recorded with the stop off")
    parser.add_argument("--event", choices=STOPS, default=SETTLED,
                        help="the stop to check: settled (stop_when_settled), poured (stop_when_poured) or landed (stop_when_landed)")
    args = parser.parse_args()
    rows, problems = [], []
    for path in log_paths(args.run):
        row, found = check(path, args.event)
        rows.append(row)
        problems += found
    for line in problems:
        print(line)
    done = [r for r in rows if "stop_s" in r]
    outcomes = sum(": outcome: " in line for line in problems)
    print(f"{len(rows)} episodes, {len(done)} reached {args.event!r} before their end (the rest ran their whole duration); "
          f"{outcomes} would have ended with another outcome, {len(problems) - outcomes} with other events")
    info = collections.Counter(kind for r in done for kind in r["info_after"])
    if info:
        print("info events after it (a stopped log has them at the stop, or not at all): "
              + ", ".join(f"{kind} in {n}" for kind, n in info.most_common()))
    for cls in sorted({r["class"] for r in done}):
        mine = [r for r in done if r["class"] == cls]
        saved = np.mean([r["end_s"] - r["stop_s"] for r in mine])
        print(f"{cls:<8} {len(mine):4d} episodes, success {sum(r['success'] for r in mine):3d}, {args.event} at "
              f"{np.median([r['stop_s'] for r in mine]):.1f} s median (max {max(r['stop_s'] for r in mine):.1f}), "
              f"{saved:.1f} s of sim before the log's end on average; after it balls moved <= "
              f"{max(r['ball_moved_mm'] for r in mine):.2f} mm, the container <= {max(r['container_moved_mm'] for r in mine):.2f} mm")
    sys.exit(1 if problems else 0)


if __name__ == "__main__":
    main()
