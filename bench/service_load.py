"""The league service under heavy reads: its page and ratings on a realistic league, and a write beside slow reads.

    python bench/service_load.py [--tournaments 200 --matches 64 --games 30]

Builds a league of ``--tournaments`` results tables of ``--matches`` matches of ``--games`` games each
(synthetic results among 40 snapshots of two runs, as a league of that many vs-history and cross
tournaments holds), serves it in this process on 127.0.0.1, and measures: GET / and GET
/api/ratings, the first request (the tables read, the ratings fitted) and the median of the next five
(nothing changed: served from what was computed); then, with a new table written so that every read
must fit the ratings again, the time an authenticated DELETE takes while 10 such GETs run. Prints
the figures in seconds (a measurement, no assertion).
"""

from __future__ import annotations

import argparse
import asyncio
import os
import statistics
import sys
import tempfile
import time

import numpy as np
import pyarrow as pa
from aiohttp import ClientSession, web

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from league.match import MatchResult, PlayerSpec  # noqa: E402
from league.results import results_table, save_results  # noqa: E402
from league.store import LeagueStore  # noqa: E402
from league.tournament import TournamentPlan  # noqa: E402
from services.league_service import LeagueIndex, make_app  # noqa: E402

TOKEN = "bench-token-0123456789abcdef"


def synthetic_results(tournament: int, matches: int, games: int, rng: np.random.Generator) -> pa.Table:
    """``matches`` synthetic results between snapshots of runs a and b (strength grows with the step), as
    ``league.results.results_table`` stores a tournament's."""
    results = []
    for _ in range(matches):
        a_step, b_step = (int(s) for s in rng.integers(1, 21, size=2) * 10_000)
        p = 1.0 / (1.0 + np.exp(-(a_step - b_step) / 50_000))
        wins = int(rng.binomial(games, p * 0.8))
        draws = int(rng.binomial(games - wins, 0.2))
        results.append(
            MatchResult(
                PlayerSpec("a", a_step),
                PlayerSpec("b", b_step),
                games,
                wins,
                draws,
                games - wins - draws,
                steps=0,
                seed=0,
                max_steps=500,
            )
        )
    return results_table(TournamentPlan(f"t{tournament:04d}", "cross", []), results)


async def measure(url: str, store: LeagueStore, args) -> dict:
    async with ClientSession() as client:

        async def get(path: str) -> float:
            begin = time.perf_counter()
            async with client.get(url + path) as response:
                await response.read()
                assert response.status == 200, (path, response.status)
            return time.perf_counter() - begin

        figures = {}
        for path in ("/", "/api/ratings"):
            first = await get(path)
            later = [await get(path) for _ in range(5)]
            figures[path] = (first, statistics.median(later))
        rng = np.random.default_rng(1)
        save_results(store, synthetic_results(args.tournaments, args.matches, args.games, rng))  # every read fits again
        reads = [asyncio.create_task(get("/")) for _ in range(10)]
        await asyncio.sleep(0.05)  # the reads under way
        begin = time.perf_counter()
        async with client.delete(
            url + "/api/tournaments/no-such-job", headers={"Authorization": f"Bearer {TOKEN}"}
        ) as response:
            await response.read()
            status = response.status
        figures["delete"] = (time.perf_counter() - begin, status)
        figures["slow reads"] = max(await asyncio.gather(*reads))
        return figures


async def serve_and_measure(store: LeagueStore, args) -> dict:
    app = make_app(LeagueIndex(store.uri), TOKEN)
    runner = web.AppRunner(app)
    await runner.setup()
    site = web.TCPSite(runner, "127.0.0.1", 0)
    await site.start()
    port = site._server.sockets[0].getsockname()[1]
    try:
        return await measure(f"http://127.0.0.1:{port}", store, args)
    finally:
        await runner.cleanup()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tournaments", type=int, default=200)
    parser.add_argument("--matches", type=int, default=64)
    parser.add_argument("--games", type=int, default=30)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as folder:
        store = LeagueStore(folder)
        for run in ("a", "b"):
            store.write_run_config(run, {"algo": "pc", "seed": 0})
        rng = np.random.default_rng(0)
        for t in range(args.tournaments):
            save_results(store, synthetic_results(t, args.matches, args.games, rng))
        figures = asyncio.run(serve_and_measure(store, args))
    print(f"league: {args.tournaments} tournaments x {args.matches} matches x {args.games} games")
    for path in ("/", "/api/ratings"):
        first, later = figures[path]
        print(f"GET {path}: first {first:.3f} s, then {later:.3f} s (median of 5)")
    seconds, status = figures["delete"]
    print(
        f"DELETE beside 10 GET / that fit the ratings again: {seconds:.3f} s (status {status}); "
        f"the slowest of those GETs {figures['slow reads']:.3f} s"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
