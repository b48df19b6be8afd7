"""The league's web page: the standings, the latest payoff matrix, the plots and the skipped entries.

One ``string.Template`` holds the page; each section is a small function of the data it shows, and
every text that comes from the store (run ids, tournament ids, problems) is escaped.
"""

from __future__ import annotations

import html
import string

import pyarrow as pa
import pyarrow.compute as pc

from league.match import PlayerSpec

PAGE = string.Template(
    """<!doctype html><html><head><meta charset='utf-8'><title>sumo-pc league</title>
<style>body{font-family:sans-serif;margin:2em}td,th{padding:2px 8px;text-align:right}
th:first-child,td:first-child{text-align:left}</style></head><body>
<h1>League $uri</h1>
<h2>Standings</h2>
$standings
$matrix
$problems
</body></html>"""
)


def spec(row: dict, side: str) -> PlayerSpec:
    """The player (``side`` "player" or "opponent") of a stored results row."""
    return PlayerSpec(row[f"{side}_run"], row[f"{side}_step"], row[f"{side}_policy_index"])


def standings(ratings: list[dict]) -> str:
    """The players by rating, best first, and the ratings plot."""
    if not ratings:
        return "<p>No results yet.</p>"
    rows = "".join(
        f"<tr><td>{html.escape(PlayerSpec(r['run'], r['step'], r['policy_index']).label)}</td><td>{r['step']}</td>"
        f"<td>{r['rating']:.0f}</td><td>{r['games']}</td></tr>"
        for r in sorted(ratings, key=lambda r: -r["rating"])
    )
    return (
        f"<table><tr><th>player</th><th>step</th><th>rating</th><th>games</th></tr>{rows}</table>"
        "<p><img src='/plots/ratings.png' alt='ratings'></p>"
    )


def payoff_matrix(table: pa.Table | None) -> str:
    """The newest tournament's scores, players by run and then by step as a number, and its plot."""
    if table is None or not table.num_rows:
        return ""
    created = table.column("created_at").to_pylist()
    latest = table.column("tournament")[created.index(max(created))].as_py()  # the newest table's rows
    mine = table.filter(pc.equal(table.column("tournament"), latest)).to_pylist()
    score = {(spec(r, "player").label, spec(r, "opponent").label): r["score"] for r in mine}
    order = {s.label: (s.run, s.step, s.policy_index) for r in mine for s in (spec(r, "player"), spec(r, "opponent"))}
    players = sorted({p for p, _ in score}, key=order.get)
    opponents = sorted({o for _, o in score}, key=order.get)
    header = "".join(f"<th>{html.escape(o)}</th>" for o in opponents)
    rows = "".join(
        f"<tr><td>{html.escape(p)}</td>"
        + "".join(f"<td>{score[(p, o)]:.2f}</td>" if (p, o) in score else "<td></td>" for o in opponents)
        + "</tr>"
        for p in players
    )
    name = html.escape(latest)
    return (
        f"<h2>Latest payoff matrix: {name}</h2><table><tr><th>player \\ opponent</th>{header}</tr>{rows}</table>"
        f"<p><img src='/plots/{name}.png' alt='{name}'></p>"
    )


def skipped(problems: list[str]) -> str:
    if not problems:
        return ""
    items = "".join(f"<li>{html.escape(p)}</li>" for p in problems)
    return (
        f"<h2>Skipped entries</h2><p>These entries of the store could not be read and are left out:</p><ul>{items}</ul>"
    )


def render_page(uri: str, ratings: list[dict], table: pa.Table | None, problems: list[str]) -> str:
    """The whole page of a league at ``uri``."""
    return PAGE.substitute(
        uri=html.escape(uri), standings=standings(ratings), matrix=payoff_matrix(table), problems=skipped(problems)
    )
