"""Ratings of every player over all stored results: a Bradley-Terry fit, on the Elo scale.

    python -m league.ratings [--league URI]

Each game of every stored tournament counts: a win as one comparison won, a draw as one won each
way (half a win each). The strengths are fitted as ``choix.opt_pairwise`` fits them (maximum a
posteriori, a small L2 prior so that players never beaten or never winning stay finite; ``bradley_terry``
counts each pair's wins once) and shown as Elo-like
ratings, 1500 for the mean player and 400 points for odds of 10 to 1. The ratings are printed per
run against training steps and drawn as a PNG in the league (``<league>/ratings.png``).
"""

from __future__ import annotations

import argparse
import dataclasses
import io
import math
import sys

import numpy as np
import pyarrow as pa
from rich.console import Console
from rich.table import Table
from scipy import optimize, special

from league.store import LeagueStore, add_store_arguments

ELO_SCALE = 400.0 / math.log(10.0)


@dataclasses.dataclass(frozen=True)
class Rating:
    run: str
    step: int
    policy_index: int
    rating: float
    games: int


def fit_ratings(results: pa.Table, alpha: float = 0.01) -> list[Rating]:
    """Bradley-Terry ratings of every player in ``results`` (rows as ``league.tournament`` stores them)."""
    rows = results.to_pylist()
    players: dict[tuple, int] = {}
    games: dict[tuple, int] = {}

    def index(key) -> int:
        return players.setdefault(key, len(players))

    wins: dict[tuple[int, int], float] = {}
    for row in rows:
        keys = [
            (row[f"{side}_run"], int(row[f"{side}_step"]), int(row[f"{side}_policy_index"]))
            for side in ("player", "opponent")
        ]
        p, o = index(keys[0]), index(keys[1])
        wins[(p, o)] = wins.get((p, o), 0.0) + row["wins"] + row["draws"]  # a draw: one won each way
        wins[(o, p)] = wins.get((o, p), 0.0) + row["losses"] + row["draws"]
        for key in keys:
            games[key] = games.get(key, 0) + row["games"]
    if not players:
        return []
    pairs = [(winner, loser, count) for (winner, loser), count in wins.items() if count > 0]
    winners, losers, counts = (np.array(column) for column in zip(*pairs)) if pairs else (np.zeros(0, int),) * 3
    strengths = bradley_terry(len(players), winners.astype(int), losers.astype(int), counts.astype(float), alpha)
    strengths = strengths - strengths.mean()
    ratings = [
        Rating(run, step, pi, 1500.0 + ELO_SCALE * float(strengths[i]), games[(run, step, pi)])
        for (run, step, pi), i in players.items()
    ]
    return sorted(ratings, key=lambda r: (r.run, r.policy_index, r.step))


def bradley_terry(n: int, winners: np.ndarray, losers: np.ndarray, counts: np.ndarray, alpha: float) -> np.ndarray:
    """The MAP strengths of ``n`` players from ``counts[k]`` wins of ``winners[k]`` over ``losers[k]``.

    The objective and optimiser of ``choix.opt_pairwise`` (the negative log-likelihood plus
    ``alpha * sum(theta^2)``, Newton-CG, ``xtol`` 1e-5), with each pair's wins counted once instead of
    listed one comparison per game: choix evaluates its objective, gradient and Hessian in a Python loop
    over every game, which took seconds for a league of 200 tournaments and could exhaust memory on a
    table claiming 2^40 wins; here their cost is one vector operation over the pairs that played."""

    def margins(theta):
        return theta[winners] - theta[losers]

    def objective(theta):
        return alpha * np.sum(theta**2) + np.sum(counts * np.logaddexp(0.0, -margins(theta)))

    def gradient(theta):
        z = counts * special.expit(-margins(theta))  # d/d(margin) of the pair's term, with the sign
        grad = 2.0 * alpha * theta
        np.add.at(grad, winners, -z)
        np.add.at(grad, losers, z)
        return grad

    def hessian(theta):
        p = special.expit(margins(theta))
        value = counts * p * (1.0 - p)
        hess = 2.0 * alpha * np.identity(n)
        np.add.at(hess, (winners, losers), -value)
        np.add.at(hess, (losers, winners), -value)
        np.add.at(hess, (winners, winners), value)
        np.add.at(hess, (losers, losers), value)
        return hess

    result = optimize.minimize(
        objective, np.zeros(n), method="Newton-CG", jac=gradient, hess=hessian, options={"xtol": 1e-5}
    )
    return result.x


def plot_ratings(ratings: list[Rating]) -> bytes:
    """Rating against training step, one line per run (and hidden policy)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4), dpi=100)
    series: dict[str, list[Rating]] = {}
    for r in ratings:
        label = r.run if r.policy_index == 0 else f"{r.run} pi{r.policy_index + 1}"
        series.setdefault(label, []).append(r)
    for label, points in sorted(series.items()):
        points.sort(key=lambda r: r.step)
        if points[0].step < 0:  # a reference player: a level line
            ax.axhline(points[0].rating, linestyle=":", color="grey")
            ax.annotate(label, (0, points[0].rating), fontsize=8, color="grey")
        else:
            ax.plot([r.step for r in points], [r.rating for r in points], "o-", label=label)
    ax.set_xlabel("training step")
    ax.set_ylabel("rating (Bradley-Terry, Elo scale)")
    ax.set_title("ratings over all stored results")
    if any(p[0].step >= 0 for p in series.values()):
        ax.legend(fontsize=8)
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png")
    plt.close(fig)
    return buffer.getvalue()


def main(argv=None) -> int:
    from league.results import load_all_results

    parser = argparse.ArgumentParser(prog="python -m league.ratings", description=__doc__.split("\n\n")[0])
    add_store_arguments(parser)
    args = parser.parse_args(argv)
    try:
        store = LeagueStore(args.league, args.s3_endpoint)
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    problems: list[str] = []
    results = load_all_results(store, problems)
    for problem in problems:
        print(f"warning: {problem}", file=sys.stderr)
    if results is None or results.num_rows == 0:
        print(
            f"error: no tournament results in the league {args.league!r}: run python -m league.tournament first",
            file=sys.stderr,
        )
        return 2
    ratings = fit_ratings(results)
    table = Table(title=f"ratings from {results.num_rows} matches")
    for column in ("player", "step", "rating", "games"):
        table.add_column(column, justify="left" if column == "player" else "right")
    for r in ratings:
        name = r.run if r.policy_index == 0 else f"{r.run} (pi{r.policy_index + 1})"
        table.add_row(name, "-" if r.step < 0 else str(r.step), f"{r.rating:.0f}", str(r.games))
    Console().print(table)
    path = f"{store.root}/ratings.png"
    store.write_bytes(path, plot_ratings(ratings))
    print(f"plot: {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
