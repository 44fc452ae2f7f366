"""The evaluation report of a run: the paper's Table II, failure modes, stage timing, plots, and
the command that replays each failure in Rerun.

    path = write_report("runs/eval", "runs/eval/report")     # -> runs/eval/report/report.md

`out_dir` receives `report.md` and the two plots it shows, `success_by_class.png` (success rate
per class with its Wilson 95 % interval) and `failure_modes_by_class.png` (primary failure modes,
stacked). Classes appear in the order of the run's episodes (`table.log_paths`). The summaries are also functions of
the episode table (`success_by_class`, `failure_modes_by_class`, `grasp_accuracy`, `stage_timing`), for
notebooks.
"""

from __future__ import annotations

import os
import shlex
import urllib.parse
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

from ballpit.analysis.failures import MODES, POUR_MISSED_PIT
from ballpit.analysis.stats import wilson_interval
from ballpit.analysis.table import episode_table, unfinished_note
from ballpit.errors import UserError

AVERAGE = "average"  # Table II's last row: every episode of the run pooled, as in the paper
SUCCESS_PLOT = "success_by_class.png"
FAILURE_PLOT = "failure_modes_by_class.png"


def _classes(table: pd.DataFrame) -> list[str]:
    return list(dict.fromkeys(table["object_class"]))


def _rate_row(name: str, success: pd.Series) -> dict[str, object]:
    n, k = len(success), int(success.sum())
    low, high = wilson_interval(k, n)
    return {"object_class": name, "episodes": n, "successes": k, "success_rate": k / n, "ci_low": low, "ci_high": high}


def success_by_class(table: pd.DataFrame) -> pd.DataFrame:
    """Table II: per class, episodes, successes, success rate and its Wilson 95 % interval (as
    fractions), and the `average` row over all episodes."""
    rows = [_rate_row(c, table.loc[table["object_class"] == c, "success"]) for c in _classes(table)]
    return pd.DataFrame([*rows, _rate_row(AVERAGE, table["success"])])


def failure_modes_by_class(table: pd.DataFrame) -> pd.DataFrame:
    """Failed episodes per class (rows) and primary mode (columns, those that occur, in rule
    order), with a `failures` column."""
    failed = table[~table["success"]]
    classes = _classes(table)
    counts = pd.DataFrame(
        {m: [int(((failed["object_class"] == c) & (failed["failure_mode"] == m)).sum()) for c in classes]
         for m in MODES if m in set(failed["failure_mode"])},
        index=pd.Index(classes, name="object_class"),
    )
    return counts.assign(failures=counts.sum(axis=1))


POUR_MISSES = ("beside_pit", "bounced_out", "stayed_in", "over_pit", "unknown")  # `pour_miss`, in its order


def pour_misses_by_class(table: pd.DataFrame) -> pd.DataFrame:
    """The `pour_missed_pit` episodes per class (rows) by what became of their balls (columns,
    those that occur, in `POUR_MISSES` order; `ballpit.analysis.table`'s `pour_miss`). Empty
    when no pour missed, or for a table from before the column."""
    if "pour_miss" not in table:
        return pd.DataFrame()
    missed = table[table["failure_mode"] == POUR_MISSED_PIT]
    classes = [c for c in _classes(table) if (missed["object_class"] == c).any()]
    return pd.DataFrame(
        {k: [int(((missed["object_class"] == c) & (missed["pour_miss"] == k)).sum()) for c in classes]
         for k in POUR_MISSES if k in set(missed["pour_miss"])},
        index=pd.Index(classes, name="object_class"),
    )


def grasp_accuracy(table: pd.DataFrame) -> pd.DataFrame:
    """Per class and outcome (successes, failures): episodes with a ground-truth handle grasp to
    measure against, the median and 90th percentile of the chosen grasp's distance (mm) and angle
    (deg) to the nearest one, and the mean fraction of the balls poured."""
    rows = []
    for cls in _classes(table):
        for label, ok in (("success", True), ("failure", False)):
            part = table[(table["object_class"] == cls) & (table["success"] == ok)]
            measured = part.dropna(subset=["grasp_distance_mm"])
            if not len(part):
                continue
            poured = (part["balls_in_pit"] / part["balls_total"].where(part["balls_total"] > 0)).mean()
            row = {"object_class": cls, "outcome": label, "episodes": len(part), "measured": len(measured),
                   "poured_fraction": float(poured)}
            for column, name in (("grasp_distance_mm", "distance_mm"), ("grasp_angle_deg", "angle_deg")):
                values = measured[column].dropna()
                row[f"{name}_median"] = float(np.median(values)) if len(values) else float("nan")
                row[f"{name}_p90"] = float(np.percentile(values, 90)) if len(values) else float("nan")
            rows.append(row)
    return pd.DataFrame(rows)


def stage_timing(table: pd.DataFrame) -> pd.DataFrame:
    """Per stage: episodes that ran it, and the median and 90th percentile of its wall time (s)."""
    rows = []
    for column in (c for c in table.columns if c.startswith("time_") and c.endswith("_s")):
        times = table[column].dropna()
        if len(times):
            rows.append({"stage": column.removeprefix("time_").removesuffix("_s"), "episodes": len(times),
                         "median_s": float(np.median(times)), "p90_s": float(np.percentile(times, 90))})
    return pd.DataFrame(rows, columns=["stage", "episodes", "median_s", "p90_s"])


def _markdown(header: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(v) for v in row) + " |" for row in rows]
    return "\n".join(lines)


def _percent(x: float) -> str:
    return f"{100 * x:.1f}"


def _table_ii(rates: pd.DataFrame) -> str:
    rows = [(f"`{r.object_class}`" if r.object_class != AVERAGE else AVERAGE, r.episodes, r.successes,
             _percent(r.success_rate), f"[{_percent(r.ci_low)}, {_percent(r.ci_high)}]") for r in rates.itertuples()]
    return _markdown(["Object class", "Episodes", "Successes", "Success rate (%)", "Wilson 95 % CI (%)"], rows)


def _failure_section(modes: pd.DataFrame) -> str:
    header = ["Object class", *(f"`{m}`" for m in modes.columns[:-1]), "failures"]
    rows = [(f"`{name}`", *(int(v) for v in counts)) for name, counts in modes.iterrows()]
    return _markdown(header, rows)


def _pour_miss_section(misses: pd.DataFrame) -> list[str]:
    if misses.empty:
        return []
    rows = [(f"`{name}`", *(int(v) for v in counts)) for name, counts in misses.iterrows()]
    return ["### Missed pours: where the balls went",
            ("Of the balls not in the pit: `beside_pit`, one left the container beside the pit's footprint (the "
             "aim); `bounced_out`, one landed in the pit and bounced out; `stayed_in`, one never left the container "
             "(it came short of the planned tilt, or held the ball); `over_pit`, one left it over the pit and never "
             "landed in it; `unknown`, a log that does not say where balls left. The first that applies, per "
             "episode."),
            _markdown(["Object class", *(f"`{k}`" for k in misses.columns)], rows)]


def _grasp_section(accuracy: pd.DataFrame) -> str:
    rows = [(f"`{r.object_class}`", r.outcome, r.episodes, f"{r.distance_mm_median:.1f} / {r.distance_mm_p90:.1f}",
             f"{r.angle_deg_median:.1f} / {r.angle_deg_p90:.1f}", f"{r.poured_fraction:.2f}") for r in accuracy.itertuples()]
    return _markdown(["Object class", "Outcome", "Episodes", "Grasp distance mm (median / p90)",
                      "Grasp angle deg (median / p90)", "Balls poured (mean fraction)"], rows)


def _timing_section(timing: pd.DataFrame) -> str:
    rows = [(r.stage, r.episodes, f"{r.median_s:.2f}", f"{r.p90_s:.2f}") for r in timing.itertuples()]
    return _markdown(["Stage", "Episodes", "Median (s)", "p90 (s)"], rows)


def replay_command(run_dir: Path, episode_id: str) -> str:
    """The command that opens one episode of a run in Rerun (with its verdict), saved to
    `<episode_id>.rrd`."""
    return f"ballpit replay view {shlex.quote(str(run_dir))} --episodes {shlex.quote(episode_id)} --save {shlex.quote(episode_id + '.rrd')}"


def replay_failures_command(run_dir: Path, mode: str | None = None) -> str:
    """The command that opens a run's failures (of one mode) in one recording, a tab each."""
    which = f"--mode {mode}" if mode else "--failed"
    return f"ballpit replay view {shlex.quote(str(run_dir))} {which} --serve-web"


def _failure_lines(table: pd.DataFrame, run_dir: Path, out_dir: Path) -> list[str]:
    failed = table[~table["success"]]
    if failed.empty:
        return []
    lines = [f"All of them in Rerun, a tab each: `{replay_failures_command(run_dir)}`; one mode: "
             + ", ".join(f"`{replay_failures_command(run_dir, m)}`" for m in MODES if m in set(failed["failure_mode"])), ""]
    for row in failed.itertuples():
        also = f" (also: {row.secondary.replace(',', ', ')})" if row.secondary else ""
        when = f" at {row.cause_time_s:.2f} s" if np.isfinite(row.cause_time_s) else ""
        # percent-encoded: a Markdown link's target ends at a space (a run folder named "my run")
        link = urllib.parse.quote(Path(os.path.relpath(Path(row.path).resolve(), out_dir.resolve())).as_posix())
        lines.append(f"- [{row.episode_id}]({link}) `{row.object_class}` {row.object_instance}: "
                     f"**{row.failure_mode}**{when}{also}: {row.evidence}. Replay: `{replay_command(run_dir, row.episode_id)}`")
    return lines


def plot_success(rates: pd.DataFrame, path: Path) -> None:
    """Bars of the success rate per class and on average, with their Wilson intervals."""
    fig = Figure(figsize=(6, 4), dpi=100, layout="constrained")
    ax = fig.subplots()
    pct = 100 * rates[["success_rate", "ci_low", "ci_high"]].to_numpy()
    colours = ["tab:blue" if c != AVERAGE else "tab:gray" for c in rates["object_class"]]
    yerr = np.vstack([pct[:, 0] - pct[:, 1], pct[:, 2] - pct[:, 0]])
    ax.bar(rates["object_class"], pct[:, 0], color=colours, yerr=yerr, capsize=6)
    for x, (rate, high, n) in enumerate(zip(pct[:, 0], pct[:, 2], rates["episodes"])):
        ax.annotate(f"{rate:.0f} % (n={n})", (x, high + 2), ha="center", fontsize=9)
    ax.set(ylim=(0, 112), ylabel="pouring success rate (%)", title="Success by class (Wilson 95 % interval)")
    fig.savefig(path)


def plot_failures(modes: pd.DataFrame, path: Path) -> None:
    """Stacked bars: per class, its failed episodes by primary mode."""
    fig = Figure(figsize=(7, 4), dpi=100, layout="constrained")  # makes room for the legend
    ax = fig.subplots()
    bottom = np.zeros(len(modes))
    for mode in modes.columns[:-1]:
        colour = f"C{MODES.index(mode)}"  # one colour per mode, the same in every report
        ax.bar(modes.index.astype(str), modes[mode], bottom=bottom, label=mode, color=colour)
        bottom += modes[mode].to_numpy()
    if len(modes.columns) > 1:
        ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    ax.yaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set(ylabel="failed episodes", title="Failure modes by class (primary)")
    fig.savefig(path)


def _provenance(table: pd.DataFrame, run_dir: Path) -> str:
    revisions = ", ".join(f"`{r[:12]}`" for r in dict.fromkeys(table["code_revision"]) if r) or "unknown"
    weights = ", ".join(f"`{w[:12]}`" for w in dict.fromkeys(table["weights_sha256"]) if w) or "unknown"
    cut, recovered = int((~table["complete"]).sum()), int(table["recovered"].sum())
    note = f"; {cut} log(s) cut short, read in recovery mode" if cut else ""
    note += f"; {recovered} log(s) rewritten by `ballpit replay recover`" if recovered else ""
    unfinished = unfinished_note(run_dir, len(table))
    warning = f"\n\n**Unfinished run.** {unfinished.removeprefix('note: ')}." if unfinished else ""
    return f"{len(table)} episodes from `{run_dir}`; code {revisions}; L-NDF weights {weights}{note}.{warning}"


def render_report(table: pd.DataFrame, run_dir: Path, out_dir: Path) -> Path:
    """Write report.md and its plots for an episode table (`episode_table`) into `out_dir`."""
    out_dir.mkdir(parents=True, exist_ok=True)
    rates, modes, timing = success_by_class(table), failure_modes_by_class(table), stage_timing(table)
    plot_success(rates, out_dir / SUCCESS_PLOT)
    plot_failures(modes, out_dir / FAILURE_PLOT)
    failures = _failure_lines(table, run_dir, out_dir)
    sections = [
        f"# Evaluation report: {run_dir.name}", _provenance(table, run_dir),
        "## Pouring results (Table II)", _table_ii(rates),
        f"The `{AVERAGE}` row pools every episode of the run, as the paper's does.",
        f"![success by class]({SUCCESS_PLOT})",
        "## Failure modes by class",
        "Primary modes (the earliest cause; the rules are in `ballpit.analysis.failures`).",
        _failure_section(modes), f"![failure modes by class]({FAILURE_PLOT})",
        *_pour_miss_section(pour_misses_by_class(table)),
        "## Grasp accuracy",
        ("The chosen grasp against the nearest ground-truth handle grasp (distance between their "
        "origins, and the rotation to the nearest symmetric equivalent), by class and outcome."),
        _grasp_section(grasp_accuracy(table)),
        "## Stage timing (wall clock)", _timing_section(timing),
        f"## Failed episodes ({int((~table['success']).sum())})", "\n".join(failures) or "None.",
    ]
    path = out_dir / "report.md"
    path.write_text("\n\n".join(sections) + "\n")
    return path


def check_report_dir(out_dir: Path, *, overwrite: bool = False) -> None:
    """Refuse an `out_dir` that is a file, or that holds a report already (unless `overwrite`)."""
    if out_dir.exists() and not out_dir.is_dir():
        raise UserError(f"--out {out_dir} is a file: give a directory for the report")
    held = [n for n in ("report.md", SUCCESS_PLOT, FAILURE_PLOT) if (out_dir / n).exists()]
    if held and not overwrite:
        raise UserError(f"{out_dir / held[0]} exists already: choose another --out, or --force to overwrite the report")


def write_report(run_dir: str | Path, out_dir: str | Path, *, workers: int = 1, overwrite: bool = False) -> Path:
    """Read every episode of `run_dir` (`episode_table`) and write its report into `out_dir`;
    returns the path of report.md. `workers` > 1 reads the logs in that many processes. A
    directory that holds a report already is refused unless `overwrite`."""
    run_dir, out_dir = Path(run_dir), Path(out_dir)
    check_report_dir(out_dir, overwrite=overwrite)
    table = episode_table(run_dir, workers=workers)
    if table.empty:
        raise UserError(f"{run_dir}: no episode logs (*.mcap) to report on")
    return render_report(table, run_dir, out_dir)
