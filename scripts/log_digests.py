"""Digests of the logs of a fixed set of episodes: proof that a change changed no behaviour.

    .venv/bin/python scripts/log_digests.py                      # print one digest per episode
    .venv/bin/python scripts/log_digests.py --check scripts/log_digests.expected
    .venv/bin/python scripts/log_digests.py --write scripts/log_digests.expected

Records the episodes of `EPISODES` (every class, five balls, the ground-truth grasp, oracle
perception) with the shipped weights and demos, then digests each log: every message's topic,
log time and payload bytes, in file order, plus the metadata records and attachments. Left out
are only what says when or by which checkout a log was made, not what happened in it: the
`code` and `versions` metadata records and, in stage records, `wall_time_s` and `code_version`.
Every stage of every episode is also re-run from its log (`replay rerun` with no overrides) and
must come back identical; its verdict is printed beside the digest.

`--check FILE` exits 1 when any digest or re-run verdict differs from the file's. Digests are
per machine: numpy's and torch's kernels depend on the CPU's instruction set, and a chaotic
simulation turns a last-bit difference into another trajectory (measured: the file written on
session 5's machine differs on all 9 episodes on an AVX2-only AMD EPYC, one outcome included).
So the file's first line names the machine it was written on (`machine_line`), and `--check`
on another machine says so and exits 3 without comparing: write a baseline at the old commit on
this machine first (`--write` in a worktree, or `--keep` and `--compare`). A change meant
to change behaviour says which episodes changed and why in its commit and note, and rewrites
the file with `--write`. To see what changed, keep the logs of both versions (`--keep DIR`, run
once in a worktree of the old commit) and compare them topic by topic:

    .venv/bin/python scripts/log_digests.py --compare OLD_DIR NEW_DIR

The first line carries the CPU's family and model since session 23 (`versions.cpu_id`: two
machines gave the same machine line and other bits), so a file written by a checkout before
that reads as another machine's: compare with `--keep` and `--compare` across that change.
The episodes run with the `ballpit` command's allocator settings (`ballpit.allocator`, which
changes no bit: `BALLPIT_MALLOC=default` gives the same digests).

`--set KEY=VALUE` (repeatable) applies a config override to every episode, after the case's own:
the proof that a new setting's old value is the old behaviour (`--keep NEW --set
world.object_sizes=compact`, then `--compare OLD NEW`: only `metadata:config` may differ).
"""

from __future__ import annotations

import argparse
import hashlib
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

from mcap.reader import make_reader

from ballpit import allocator
from ballpit.config import Config
from ballpit.log import topics
from ballpit.log.proto import ballpit_pb2 as pb
from ballpit.log.versions import cpu_id, machine
from ballpit.record.run import eval_specs
from ballpit.record.runner import run_episode
from ballpit.replay.rerun import rerun_stage
from ballpit.stages.resources import Resources

# Metadata that says when and by which checkout a log was made, not what happened in it.
UNDIGESTED_METADATA = {"code", "versions"}
STAGES = ("perception", "grasping", "kinematics")


@dataclass(frozen=True)
class Case:
    label: str
    object_class: str
    index: int  # which episode of `eval_specs(object_class, ..., seed)`
    seed: int
    overrides: tuple[str, ...] = ()


EPISODES = (
    Case("mug-0", "mug", 0, 11),
    Case("mug-1", "mug", 1, 11),
    Case("basket-0", "basket", 0, 11),
    Case("basket-1", "basket", 1, 11),
    Case("bowl-0", "bowl", 0, 11),
    Case("bowl-1", "bowl", 1, 11),
    Case("mug-5balls", "mug", 2, 11, ("world.num_balls=5",)),
    Case("basket-gtgrasp", "basket", 2, 11, ("episode.grasp=ground_truth",)),
    Case("bowl-oracle", "bowl", 2, 11, ("perception.backend=oracle",)),
)


def _stage_payload(data: bytes) -> bytes:
    """A stage record without its wall time and code revision."""
    msg = pb.StageRecord.FromString(data)
    msg.wall_time_s = 0.0
    msg.code_version = ""
    return msg.SerializeToString(deterministic=True)


def log_digest(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        reader = make_reader(f)
        for meta in sorted(reader.iter_metadata(), key=lambda m: m.name):
            if meta.name in UNDIGESTED_METADATA:
                continue
            h.update(b"M" + meta.name.encode() + repr(sorted(meta.metadata.items())).encode())
        for att in sorted(reader.iter_attachments(), key=lambda a: a.name):
            h.update(b"A" + att.name.encode() + att.media_type.encode() + hashlib.sha256(att.data).digest())
        for schema, channel, msg in reader.iter_messages(log_time_order=False):
            data = msg.data
            if topics.spec_for(channel.topic).pattern == "/stage/{name}":
                data = _stage_payload(data)
            h.update(b"T" + channel.topic.encode() + schema.name.encode() + repr(sorted(channel.metadata.items())).encode())
            h.update(msg.log_time.to_bytes(8, "little") + len(data).to_bytes(8, "little") + data)
    return h.hexdigest()


def _payloads(path: Path) -> dict[str, list[tuple[int, bytes]]]:
    """Per topic (and per metadata record, as "metadata:NAME"), what `log_digest` covers."""
    out: dict[str, list[tuple[int, bytes]]] = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        for meta in reader.iter_metadata():
            if meta.name not in UNDIGESTED_METADATA:
                out[f"metadata:{meta.name}"] = [(0, repr(sorted(meta.metadata.items())).encode())]
        for _schema, channel, msg in reader.iter_messages(log_time_order=False):
            data = msg.data
            if topics.spec_for(channel.topic).pattern == "/stage/{name}":
                data = _stage_payload(data)
            out.setdefault(channel.topic, []).append((msg.log_time, data))
    return out


def compare(old_dir: Path, new_dir: Path) -> int:
    """Print, per episode, the topics whose messages differ between two `--keep` directories."""
    differ = 0
    for old in sorted(old_dir.glob("*.mcap")):
        if old.name.count(".") > 1:  # a re-run's derived log
            continue
        new = new_dir / old.name
        a, b = _payloads(old), _payloads(new)
        changed = sorted(k for k in a.keys() | b.keys() if a.get(k) != b.get(k))
        differ += bool(changed)
        print(f"{old.stem:<15} {'same' if not changed else 'differs on ' + ', '.join(changed)}")
    return 1 if differ else 0


def machine_line() -> str:
    """The digest file's first line: the machine it was written on (`versions.machine` and
    `versions.cpu_id`: the line alone named two machines with other bits the same)."""
    return f"# machine: {machine()}, cpu {cpu_id()}"


def digests(cases: tuple[Case, ...] = EPISODES, keep: Path | None = None, extra: tuple[str, ...] = ()) -> list[str]:
    """One line per episode: label, log digest, and the re-run verdict of each stage; `extra`
    overrides apply to every episode after its case's own."""
    lines = []
    resources = Resources.load(Config())
    with tempfile.TemporaryDirectory(prefix="ballpit-digests-") as scratch:
        tmp = keep or Path(scratch)
        tmp.mkdir(parents=True, exist_ok=True)
        for case in cases:
            config = Config().override((*case.overrides, *extra))
            spec = eval_specs(case.object_class, case.index + 1, case.seed)[case.index]
            path = Path(tmp) / f"{case.label}.mcap"
            summary = run_episode(spec, config, resources, path)
            reruns = []
            for stage in STAGES:
                try:
                    report = rerun_stage(path, stage, [], Path(tmp) / f"{case.label}.{stage}.mcap", resources=resources)
                except Exception as err:  # noqa: BLE001 (a re-run that crashes is a verdict too)
                    reruns.append(f"{stage}=ERROR({type(err).__name__})")
                    continue
                reruns.append(f"{stage}={'identical' if report.identical else 'CHANGED'}")
            verdict = "success" if summary.outcome.success else "failure"
            line = f"{case.label:<15} {log_digest(path)} {verdict:<7} {' '.join(reruns)}"
            print(line, flush=True)
            lines.append(line)
    return lines


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--check", type=Path, help="compare with the digests in this file; exit 1 on any difference")
    group.add_argument("--write", type=Path, help="write the digests to this file")
    group.add_argument("--compare", type=Path, nargs=2, metavar=("OLD", "NEW"),
                       help="compare the logs kept in two directories topic by topic, record nothing")
    parser.add_argument("--keep", type=Path, help="keep the logs in this (new or empty) directory")
    parser.add_argument("--set", dest="extra", action="append", default=[], metavar="KEY=VALUE",
                        help="a config override for every episode (repeatable); not with --check or --write")
    args = parser.parse_args()
    allocator.tune()  # as the `ballpit` command does
    if args.extra and (args.check or args.write):
        parser.error("--set records other episodes than the digest file's: use it with --keep and --compare")
    if args.compare:
        return compare(*args.compare)
    here = machine_line()
    if args.check:
        expected = args.check.read_text().splitlines()
        there = expected[0] if expected and expected[0].startswith("# machine:") else "# machine: unrecorded"
        if there != here:
            print(f"{args.check} was written on another machine, its digests are not comparable here:\n"
                  f"  file: {there[2:]}\n  here: {here[2:]}\n"
                  "write a baseline at the old commit on this machine (--write in a worktree of it), then check against it")
            return 3
        expected = expected[1:]
    lines = digests(keep=args.keep, extra=tuple(args.extra))
    if args.write:
        args.write.write_text("\n".join([here, *lines]) + "\n")
        print(f"wrote {args.write}")
    if args.check:
        differ = [f"  expected {a}\n  got      {b}" for a, b in zip(expected, lines) if a != b]
        if differ or len(expected) != len(lines):
            print(f"{len(differ)} episode(s) differ from {args.check}:\n" + "\n".join(differ))
            return 1
        print(f"all {len(lines)} episodes equal {args.check}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
