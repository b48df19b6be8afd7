"""The self-play study's report: intervals over seeds, the Markdown tables, the plot, and the files written.

``Interval.of(values)`` is a mean over seeds with its two-sided Student's t interval (the seeds as
units; ``CONFIDENCE``); ``write_report`` writes what ``league.study.measure`` computed as
``report.md`` (``report_lines``), ``study.json`` and ``study.png`` (``plot``), each atomically.
"""

from __future__ import annotations

import dataclasses
import io
import json
import math
import os

import numpy as np
from scipy import stats

from league.store import write_file_atomically

CONFIDENCE = 0.95


@dataclasses.dataclass(frozen=True)
class Interval:
    """A mean over seeds and its two-sided Student's t interval (``n`` seeds; NaN bounds with one)."""

    mean: float
    low: float
    high: float
    n: int

    @classmethod
    def of(cls, values) -> "Interval":
        values = np.asarray([v for v in values if v is not None and not math.isnan(v)], dtype=float)
        if len(values) == 0:
            return cls(math.nan, math.nan, math.nan, 0)
        mean = float(values.mean())
        if len(values) < 2:
            return cls(mean, math.nan, math.nan, 1)
        half = float(stats.t.ppf(0.5 + CONFIDENCE / 2, len(values) - 1) * values.std(ddof=1) / math.sqrt(len(values)))
        return cls(mean, mean - half, mean + half, len(values))

    def __str__(self) -> str:
        if self.n == 0:
            return "-"
        if self.n < 2:
            return f"{self.mean:.2f} (n={self.n})"
        return f"{self.mean:.2f} [{self.low:.2f}, {self.high:.2f}] (n={self.n})"

    def excludes_zero(self) -> bool:
        return self.n >= 2 and (self.low > 0 or self.high < 0)


def interval_text(values: dict) -> str:
    return str(Interval(**values))


def report_lines(measures: dict) -> list[str]:
    """The measures as Markdown (what ``--out``'s report.md holds and the command prints)."""
    lines = [
        f"Stages: {', '.join(f'{s:,}' for s in measures['stages'])} (final {measures['final']:,}); "
        f"95 % intervals: Student's t over seeds.",
        "",
        "| algo | runs | vs still | vs random | closest approach to still | vs own history | trend with the "
        "opponent's age (per 1M steps) | rating growth, second half |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for algo, m in measures["by_algo"].items():
        lines.append(
            f"| {algo} | {len(measures['runs'][algo])} | "
            + " | ".join(
                interval_text(m[k])
                for k in ("vs_still", "vs_random", "approach", "vs_history", "history_slope", "rating_growth")
            )
            + " |"
        )
    for name, c in measures["cross"].items():
        lines += [
            "",
            f"Cross-play {name}, mean score over the stages {', '.join(f'{s:,}' for s in c['stages'])}: "
            f"{interval_text(c['interval'])}",
            "",
            "| pair | score |",
            "| --- | --- |",
        ]
        lines += [f"| {pair} | {score:.2f} |" for pair, score in c["pairs"].items()]
    lines += [
        "",
        "| run | vs still | approach | vs random | vs history | trend | rating at half | at final |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for run, g in measures["generalisation"].items():
        h = measures["history"][run]
        rating = dict((s, v) for s, v in measures["ratings"][run])
        lines.append(
            f"| {run} | {g['vs_still']:.2f} | {g['approach']:.2f} | {g['vs_random']:.2f} | {h['mean']:.2f} | "
            f"{h['slope_per_million_steps']:+.3f} | {rating.get(measures['half'], math.nan):.0f} | "
            f"{rating.get(measures['final'], math.nan):.0f} |"
        )
    curve = measures["curve"]
    games, max_steps = curve["rules"]
    spans = [f"{low / 1e6:.1f}-{high / 1e6:.1f}M" for low, high in zip(curve["bounds"], curve["bounds"][1:])]
    lines += [
        "",
        f"Every snapshot against still ({games} games of {max_steps} steps each), by fifth of the final; cells: "
        "mean score, wins/games, median closest approach:",
        "",
        "| run | " + " | ".join(spans) + " |",
        "| --- |" + " --- |" * len(spans),
    ]
    for run, c in curve["runs"].items():
        cells = [
            f"{p['score']:.2f}, {p['wins']}/{p['games']}, {p['closest_approach']:.2f}" if p["games"] else "-"
            for p in c["spans"]
        ]
        lines.append(f"| {run} | " + " | ".join(cells) + " |")
    lines += ["", "Its mean score per algorithm:", "", "| algo | " + " | ".join(spans) + " |"]
    lines.append("| --- |" + " --- |" * len(spans))
    for algo, m in measures["by_algo"].items():
        lines.append(f"| {algo} | " + " | ".join(interval_text(v) for v in m["curve_spans"]) + " |")
    lines += [
        "",
        "How the finals' games ended (against still, random and their history):",
        "",
        "| algo | games | wins: toppled / pushed out | losses: fell / stepped out | draws (frozen) |",
        "| --- | --- | --- | --- | --- |",
    ]
    for algo, e in measures["games_ended"].items():
        lines.append(
            f"| {algo} | {e['games']} | {e['wins']}: {e['opponent_falls']} / {e['opponent_outs']} | "
            f"{e['losses']}: {e['falls']} / {e['outs']} | {e['draws']} ({e['frozen_draws']}) |"
        )
    return lines


def plot(measures: dict) -> bytes:
    """Rating against training step per algorithm (mean and the band of its seeds), each run's score
    against its history by the opponent's step, and the score against still over training per algorithm
    (the mean of its seeds by fifth of the final, the band their range)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (left, right, still) = plt.subplots(1, 3, figsize=(15, 4), dpi=100)
    bounds = measures["curve"]["bounds"]
    middles = [(low + high) / 2 for low, high in zip(bounds, bounds[1:])]
    for algo, runs in measures["runs"].items():
        curves = [dict((s, v) for s, v in measures["ratings"][run]) for run in runs]
        steps = measures["stages"]
        values = np.array([[c.get(s, math.nan) for s in steps] for c in curves])
        (line,) = left.plot(steps, np.nanmean(values, axis=0), "o-", label=f"{algo} (mean of {len(runs)})")
        left.fill_between(
            steps, np.nanmin(values, axis=0), np.nanmax(values, axis=0), alpha=0.2, color=line.get_color()
        )
        for run in runs:
            curve = np.array(measures["history"][run]["curve"])
            right.plot(curve[:, 0], curve[:, 1], ".-", color=line.get_color(), alpha=0.7)
        spans = np.array(
            [[p["score"] for p in measures["curve"]["runs"][run]["spans"]] for run in runs], dtype=float
        )  # an empty fifth (None) is NaN
        still.plot(middles, np.nanmean(spans, axis=0), "o-", color=line.get_color(), label=algo)
        still.fill_between(
            middles, np.nanmin(spans, axis=0), np.nanmax(spans, axis=0), alpha=0.2, color=line.get_color()
        )
    for name, rating in measures["references"].items():
        left.axhline(rating, linestyle=":", color="grey")
        left.annotate(name, (0, rating), fontsize=8, color="grey")
    left.set(xlabel="training step", ylabel="rating (Bradley-Terry, Elo scale)", title="ratings, all runs together")
    left.legend(fontsize=8)
    right.axhline(0.5, linestyle=":", color="grey")
    right.set(
        xlabel="opponent's training step", ylabel="final's score", ylim=(0, 1), title="each final against its history"
    )
    still.axhline(0.5, linestyle=":", color="grey")
    still.set(
        xlabel="training step",
        ylabel="score against still",
        ylim=(0, 1),
        title="every snapshot against still, by fifth",
    )
    still.legend(fontsize=8)
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png")
    plt.close(fig)
    return buffer.getvalue()


def write_report(measures: dict, out: str) -> list[str]:
    os.makedirs(out, exist_ok=True)
    lines = report_lines(measures)
    write_file_atomically(os.path.join(out, "report.md"), ("\n".join(lines) + "\n").encode())
    write_file_atomically(os.path.join(out, "study.json"), json.dumps(measures, indent=1).encode())
    write_file_atomically(os.path.join(out, "study.png"), plot(measures))
    return lines
