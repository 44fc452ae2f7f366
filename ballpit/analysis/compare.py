"""Paired comparison of two runs on the same episodes: what B fixed, what it broke, and whether that is chance.

    result = compare_runs("runs/eval", "runs/eval-pour140")     # A, then B
    result.pairs          # one row per paired episode: both runs' columns (_a, _b) and the flip
    result.by_class       # per class and overall: fixed, broken, kept, still failing, McNemar, the change
    write_comparison(result, "runs/cmp")                         # report.md and plots

Episodes pair by id, or, for a what-if run (`ballpit replay whatif`), by the source episode each
of its logs names. An episode in one run only is listed, not dropped. Per class and overall:
`fixed` failed in A and succeeded in B, `broken` the reverse, `kept` succeeded in both,
`still_failing` failed in both; the exact McNemar test on the discordant pairs (fixed vs broken:
`stats.mcnemar_exact`); the change in success rate, B - A, with Newcombe's paired score interval
(`stats.paired_difference_interval`). Two independent evaluations (two code versions, two
configs, the same seeds) pair the same way; whether the scenes matched (the same container
instance, seed, yaw, balls, and the same world settings, from which the scene is planned) is
checked per pair and reported.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
from matplotlib.figure import Figure

from ballpit.analysis.failures import MODES
from ballpit.analysis.stats import mcnemar_exact, paired_difference_interval
from ballpit.analysis.table import episode_table, unfinished_note
from ballpit.errors import UserError
from ballpit.log.runs import check_run_dir

OVERALL = "all"
PLOT = "comparison_by_class.png"
PLANNED = ("object_instance", "seed", "yaw", "num_balls")  # the same container, pose and balls
SCENE = (*PLANNED, "world_sha256")  # what a scene is planned from: those and the world's settings
FLIPS = ("fixed", "broken", "kept", "still_failing")


def flip(a: bool, b: bool) -> str:
    return {(False, True): "fixed", (True, False): "broken", (True, True): "kept", (False, False): "still_failing"}[(a, b)]


@dataclass
class Comparison:
    """Two runs, paired (see the module docstring)."""

    run_a: Path
    run_b: Path
    pairs: pd.DataFrame  # episode, object_class, success_a/b, failure_mode_a/b, flip, scene_matches, path_a/b, ...
    only_a: pd.DataFrame  # episodes of A that B does not have
    only_b: pd.DataFrame
    by_class: pd.DataFrame
    modes: pd.DataFrame  # failure mode -> failed episodes in A and in B (the paired ones)
    timing: pd.DataFrame  # stage -> median wall time in A and in B (reused stages left out)

    @property
    def unfinished(self) -> list[tuple[str, str]]:
        """("A" or "B", note) for each run that holds fewer episodes than its run.json plans."""
        counts = {"A": len(self.pairs) + len(self.only_a), "B": len(self.pairs) + len(self.only_b)}
        notes = [(side, unfinished_note(run, counts[side])) for side, run in (("A", self.run_a), ("B", self.run_b))]
        return [(side, note) for side, note in notes if note]

    @property
    def flipped(self) -> pd.DataFrame:
        """The pairs whose outcome flipped, broken ones first."""
        flipped = self.pairs[self.pairs["flip"].isin(("broken", "fixed"))]
        return flipped.sort_values("flip", key=lambda s: s.map({"broken": 0, "fixed": 1}), kind="stable")


def _counts(pairs: pd.DataFrame, name: str) -> dict:
    counts = {k: int((pairs["flip"] == k).sum()) for k in FLIPS}
    difference, low, high = paired_difference_interval(counts["kept"], counts["broken"], counts["fixed"], counts["still_failing"])
    n = len(pairs)
    return {"object_class": name, "pairs": n, "success_a": int(pairs["success_a"].sum()), "success_b": int(pairs["success_b"].sum()),
            **counts, "mcnemar_p": mcnemar_exact(counts["fixed"], counts["broken"]),
            "change": difference, "change_low": low, "change_high": high}


def _stage_times(table: pd.DataFrame) -> dict[str, float]:
    out = {}
    for column in (c for c in table.columns if c.startswith("time_") and c.endswith("_s")):
        stage = column.removeprefix("time_").removesuffix("_s")
        reused = table["reused_stages"].str.split(",").apply(lambda names, s=stage: s in names)
        times = table.loc[~reused, column].dropna()
        out[stage] = float(np.median(times)) if len(times) else float("nan")
    return out


def compare_tables(a: pd.DataFrame, b: pd.DataFrame, run_a: Path, run_b: Path) -> Comparison:
    """Pair two episode tables (`table.episode_table`) and count (see the module docstring)."""
    a = a.assign(pair_key=a["episode_id"])
    b = b.assign(pair_key=np.where(b["source_episode"] != "", b["source_episode"], b["episode_id"]))
    if a["pair_key"].duplicated().any() or b["pair_key"].duplicated().any():
        raise UserError("a run lists an episode twice: cannot pair")
    pairs = a.merge(b, on="pair_key", suffixes=("_a", "_b"))
    pairs = pairs.rename(columns={"pair_key": "episode", "object_class_a": "object_class"})
    pairs["flip"] = [flip(bool(x), bool(y)) for x, y in zip(pairs["success_a"], pairs["success_b"])]
    # A what-if of a world key (friction, mass, gripper force) keeps the container, its pose and
    # the balls, and changes the world's settings: the report says so rather than "other scenes".
    planned = np.logical_and.reduce([pairs[f"{c}_a"] == pairs[f"{c}_b"] for c in PLANNED]) if len(pairs) else np.array([], bool)
    pairs["planned_matches"] = np.asarray(planned, bool)
    pairs["scene_matches"] = pairs["planned_matches"] & (pairs["world_sha256_a"] == pairs["world_sha256_b"])
    only_a = a[~a["pair_key"].isin(set(b["pair_key"]))][["episode_id", "object_class", "success", "path"]]
    only_b = b[~b["pair_key"].isin(set(a["pair_key"]))][["episode_id", "object_class", "success", "path"]]
    classes = list(dict.fromkeys(pairs["object_class"]))
    by_class = pd.DataFrame([*(_counts(pairs[pairs["object_class"] == c], c) for c in classes), _counts(pairs, OVERALL)])
    modes = pd.DataFrame({"a": pairs.loc[~pairs["success_a"], "failure_mode_a"].value_counts(),
                          "b": pairs.loc[~pairs["success_b"], "failure_mode_b"].value_counts()}).fillna(0).astype(int)
    modes = modes.reindex([m for m in MODES if m in modes.index])
    ta, tb = _stage_times(a), _stage_times(b)
    timing = pd.DataFrame({"a_median_s": pd.Series(ta), "b_median_s": pd.Series(tb)})
    return Comparison(Path(run_a), Path(run_b), pairs.reset_index(drop=True), only_a.reset_index(drop=True),
                      only_b.reset_index(drop=True), by_class, modes, timing)


def compare_runs(run_a: str | Path, run_b: str | Path, *, workers: int = 1) -> Comparison:
    """Read both runs' episode tables and pair them."""
    tables = []
    for run in (run_a, run_b):
        check_run_dir(run)
        table = episode_table(run, workers=workers)
        if table.empty:
            raise UserError(f"{run}: no episode logs (*.mcap) found")
        tables.append(table)
    result = compare_tables(tables[0], tables[1], Path(run_a), Path(run_b))
    if result.pairs.empty:  # nothing to count: a report of NaN changes says nothing
        raise UserError(f"no episode of {run_b} pairs with one of {run_a} (by episode id, or a what-if's source "
                        "episode): compare a run with a what-if or a re-run of it, or two runs of the same seed")
    return result


def _percent(x: float) -> str:
    return "-" if np.isnan(x) else f"{100 * x:+.1f}"


def _seconds(x: float) -> str:
    return "reused" if np.isnan(x) else f"{x:.2f}"


def _markdown(header: list[str], rows: list[list]) -> str:
    return "\n".join(["| " + " | ".join(header) + " |", "|" + "---|" * len(header),
                      *("| " + " | ".join(str(v) for v in row) + " |" for row in rows)])


def plot_comparison(c: Comparison, path: Path) -> None:
    """Success rate per class in A and in B, with the fixed and broken counts over each pair of bars."""
    fig = Figure(figsize=(7, 4), dpi=100, layout="constrained")
    ax = fig.subplots()
    rows = c.by_class
    x = np.arange(len(rows))
    rate_a, rate_b = 100 * rows["success_a"] / rows["pairs"], 100 * rows["success_b"] / rows["pairs"]
    ax.bar(x - 0.2, rate_a, 0.4, label=f"A: {c.run_a.name}", color="tab:gray")
    ax.bar(x + 0.2, rate_b, 0.4, label=f"B: {c.run_b.name}", color="tab:blue")
    for k, row in enumerate(rows.itertuples()):
        ax.annotate(f"+{row.fixed} / -{row.broken}", (k, max(rate_a.iloc[k], rate_b.iloc[k]) + 2), ha="center", fontsize=9)
    ax.set_xticks(x, rows["object_class"])
    ax.set(ylim=(0, 115), ylabel="success rate (%)", title="A vs B on the same episodes (fixed / broken)")
    ax.legend(fontsize=8, loc="lower right")
    fig.savefig(path)


def render_comparison(c: Comparison, out_dir: Path, recordings: list[str] | None = None) -> Path:
    """Write report.md (and its plot) for a comparison into `out_dir`; `recordings` are the
    Rerun recordings of the flipped pairs, listed in it."""
    out_dir.mkdir(parents=True, exist_ok=True)
    plot_comparison(c, out_dir / PLOT)
    rows = [[f"`{r.object_class}`" if r.object_class != OVERALL else OVERALL, r.pairs, r.success_a, r.success_b, r.fixed,
             r.broken, r.kept, r.still_failing, f"{r.mcnemar_p:.3g}",
             f"{_percent(r.change)} [{_percent(r.change_low)}, {_percent(r.change_high)}]"] for r in c.by_class.itertuples()]
    other = c.pairs[~c.pairs["planned_matches"]]
    world = c.pairs[c.pairs["planned_matches"] & ~c.pairs["scene_matches"]]
    notes = [f"**{len(other)} pair(s) had different scenes**: " + ", ".join(other["episode"])] if len(other) else []
    if len(world):
        notes.append(f"{len(world)} pair(s) had the same container, seed, yaw and balls in other world settings "
                     "(`world.*`), as a what-if of a world key has: " + ", ".join(world["episode"]))
    scenes = " ".join(notes) or "Every pair's scene matched (the same container instance, seed, yaw, balls and world settings)."
    flipped = [f"- **{r.flip}** `{r.episode}` `{r.object_class}`: {r.failure_mode_a or 'success'} -> {r.failure_mode_b or 'success'}"
               f" ({r.evidence_b or r.evidence_a})" for r in c.flipped.itertuples()]
    unfinished = [f"**Unfinished run ({side}).** {note.removeprefix('note: ')}." for side, note in c.unfinished]
    sections = [
        f"# Comparison: {c.run_a.name} (A) vs {c.run_b.name} (B)",
        f"{len(c.pairs)} paired episodes from `{c.run_a}` and `{c.run_b}`. {scenes}",
        *unfinished,
        "## Outcomes (paired)",
        _markdown(["Object class", "Pairs", "Success A", "Success B", "Fixed", "Broken", "Kept", "Still failing",
                   "McNemar p (exact)", "Change B - A (%) [95 % CI]"], rows),
        ("Fixed: failed in A, succeeded in B; broken: the reverse. The p-value is the exact McNemar test on the "
        "discordant pairs; the interval is Newcombe's paired score interval."),
        f"![comparison by class]({PLOT})",
        "## Failure modes (primary) before and after",
        _markdown(["Mode", "A", "B"], [[f"`{m}`", int(r.a), int(r.b)] for m, r in c.modes.iterrows()]) if len(c.modes) else "No failures.",
        "## Stage timing (median wall clock, s; stages a what-if reused are left out)",
        _markdown(["Stage", "A", "B"], [[s, _seconds(r.a_median_s), _seconds(r.b_median_s)] for s, r in c.timing.iterrows()]),
        f"## Flipped episodes ({len(flipped)}), broken first", "\n".join(flipped) or "None.",
    ]
    if recordings:
        sections += ["Side by side in Rerun (A left, B right):", "\n".join(f"- `{r}`" for r in recordings)]
    for name, only in (("A", c.only_a), ("B", c.only_b)):
        if len(only):
            sections += [f"## Only in {name} ({len(only)})", ", ".join(f"`{e}`" for e in only["episode_id"])]
    path = out_dir / "report.md"
    path.write_text("\n\n".join(sections) + "\n")
    return path
