"""The league service: one long-lived owner of a league for a cluster, with an HTTP API in front.

    python -m services.league_service --league s3://bucket/league --name league --http 0.0.0.0:8000

``LeagueIndex`` is the plain class: it keeps the index of runs, snapshots and tournament results
of a ``LeagueStore``, takes snapshot registrations from training runs (``train.py
--league-service NAME``), and schedules tournaments (as Ray tasks when Ray is running, else in
this process), on demand and, with ``auto_tournaments``, whenever a run adds a snapshot: the
newest snapshot against an even sample of its history. On Ray it runs as a named, detached actor
(``LeagueIndex`` wrapped by ``ray.remote``), so every driver of the cluster finds it by name.

The HTTP API (aiohttp), JSON unless said:

| method and path | what |
| --- | --- |
| GET /api/runs | runs with their algorithm, snapshot count and latest step |
| GET /api/runs/{run}/snapshots | the run's snapshot steps |
| POST /api/runs/{run}/snapshots | register a snapshot: ``{"step": N}`` (again: nothing new happens) |
| GET /api/tournaments | stored tournaments (id, kind, matches, mean score) and jobs |
| POST /api/tournaments | start one: ``{"kind": "vs_history", "run": R}``, ``{"kind": "cross", "run": A, "run_b": B}``, ``{"kind": "vs_random" or "vs_still", "run": R}``; optional games, max_steps, seed, policy_index, at, history_sample |
| GET /api/tournaments/{job} | a job's state and, when done, its results |
| DELETE /api/tournaments/{job} | cancel a running job |
| GET /api/ratings | Bradley-Terry ratings of every player over all results |
| GET /api/problems | entries of the store that were skipped (bad run names, unreadable files) |
| GET / | HTML: standings, the latest payoff matrix, the plots, skipped entries |
| GET /plots/{name}.png | a stored plot |

Every POST and DELETE needs the header ``Authorization: Bearer TOKEN`` (the token from the
environment variable ``LEAGUE_TOKEN``, or made at start and printed) and, with a body, the content
type ``application/json``: a web page cannot send those to another origin without the token and
a CORS preflight this server never grants. The GET endpoints and the page are open (read only).
Work is bounded: games per match, control steps per game, history sampled and tournaments
running at once are capped (``Limits``, flags ``--limit-*``). A bad request gets a 4xx status
with ``{"error": reason}``.
"""

from __future__ import annotations

import argparse
import asyncio
import concurrent.futures
import dataclasses
import hmac
import html
import json
import logging
import os
import secrets
import socket
import sys
import threading
import uuid

import numpy as np
import pyarrow.compute as pc
from aiohttp import web
from aiohttp.abc import AbstractAccessLogger

from league.arrays import CheckpointError, short
from league.match import REFERENCE_PLAYERS, MatchCancelled, MatchRules, PlayerSpec, load_player
from league.ratings import fit_ratings, plot_ratings
from league.store import LeagueStore, add_store_arguments
from league.tournament import (
    ResultsCache,
    TournamentError,
    plan_cross,
    plan_vs_history,
    plan_vs_reference,
    run_tournament,
    tournament_path,
)

KINDS = ("vs_history", "cross", *(f"vs_{player}" for player in REFERENCE_PLAYERS))
NAMESPACE = "sumo-pc"
"""Ray namespace of the league actor, so that every driver of the cluster finds it by name."""
TOKEN_VARIABLE = "LEAGUE_TOKEN"
"""The environment variable that holds the token of mutating requests."""
REQUEST_KEYS = {"kind", "run", "run_b", "games", "max_steps", "seed", "policy_index", "at", "history_sample"}
MAX_FINISHED_JOBS = 1000
"""Finished jobs kept for GET /api/tournaments/{job}; older ones are forgotten."""
_log = logging.getLogger("league_service")


@dataclasses.dataclass(frozen=True)
class Limits:
    """Bounds on the work one request may start (each a flag ``--limit-*`` of the command)."""

    games: int = 200
    """Games per match (the paper's tests: 30; each game holds a MuJoCo model in memory)."""
    max_steps: int = 20_000
    """Control steps per game (the paper's tests: 5000)."""
    history_sample: int = 64
    """Snapshots of history a vs-history tournament plays."""
    jobs: int = 2
    """Tournaments running at once; more are refused (429) until one ends or is cancelled."""

    def __post_init__(self):
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"--limit-{field.name.replace('_', '-')} must be an integer >= 1, got {value!r}")


class RequestError(ValueError):
    """A request the service refuses; ``status`` is the HTTP code to answer with."""

    def __init__(self, message: str, status: int = 400):
        super().__init__(message)
        self.status = status


class LeagueIndex:
    """Runs, snapshots and results of one league, and the tournaments played on it."""

    def __init__(
        self,
        uri: str,
        s3_endpoint: str = "",
        *,
        auto_tournaments: bool = False,
        history_sample: int = 8,
        auto_rules: dict | None = None,
        limits: Limits | None = None,
    ):
        self.store = LeagueStore(uri, s3_endpoint)
        self.s3_endpoint = s3_endpoint
        self.auto_tournaments = auto_tournaments
        self.history_sample = history_sample
        paper = MatchRules()
        self.auto_rules = {"games": paper.games, "max_steps": paper.max_steps, "seed": paper.seed, **(auto_rules or {})}
        self.limits = limits or Limits()
        self._lock = threading.Lock()
        self._snapshots: dict[str, set[int]] = {}
        self._registered: dict[str, set[int]] = {}
        """Steps registered by training runs (a second registration of one starts nothing)."""
        self._jobs: dict[str, dict] = {}
        self._cancel: dict[str, threading.Event] = {}
        self._results_cache = ResultsCache()
        """The results tables as last read, each read again only when its file changes."""
        self._ratings: tuple[tuple | None, list[dict]] = (None, [])
        """The ratings and the signature of the results they were fitted from."""
        self._problems: dict[str, None] = {}
        """Entries of the store that were skipped, in the order found (each logged once)."""
        self.refresh()

    # --- the index ------------------------------------------------------------------------
    def _report(self, problems: list[str]) -> None:
        """Keep and log (once each) the entries of the store that were skipped."""
        with self._lock:
            new = [p for p in problems if p not in self._problems]
            self._problems.update(dict.fromkeys(new))
        for problem in new:
            _log.warning("skipped: %s", problem)

    def problems(self) -> list[str]:
        """Every entry of the store skipped so far: a bad entry is reported, never fatal."""
        self.refresh()
        self._results()
        with self._lock:
            return list(self._problems)

    def refresh(self) -> None:
        """Re-read every run's snapshots from the store (what was written without registering)."""
        problems: list[str] = []
        found = {run: {s.step for s in self.store.snapshots(run)} for run in self.store.runs(problems)}
        self._report(problems)
        with self._lock:
            for run, steps in found.items():
                self._snapshots.setdefault(run, set()).update(steps)

    def runs(self) -> list[dict]:
        self.refresh()
        with self._lock:
            index = {run: sorted(steps) for run, steps in self._snapshots.items()}
        rows, problems = [], []
        for run, steps in sorted(index.items()):
            try:
                config = self.store.read_run_config(run)
            except CheckpointError as error:
                problems.append(f"run {run!r} skipped: {error}")
                continue
            rows.append(
                {
                    "run": run,
                    "algo": config.get("algo"),
                    "snapshots": len(steps),
                    "latest_step": steps[-1] if steps else None,
                }
            )
        self._report(problems)
        return rows

    def snapshots(self, run: str) -> list[int]:
        self._check_run(run)
        self.refresh()
        with self._lock:
            return sorted(self._snapshots.get(run, ()))

    def _check_run(self, run: str) -> None:
        try:
            known = self.store.has_run(run)
        except ValueError as error:
            raise RequestError(str(error)) from None
        if not known:
            raise RequestError(f"unknown run {run!r}", status=404)

    def register_snapshot(self, run: str, step: int) -> dict:
        """A training run saved a snapshot: index it (and start the automatic tournament).

        Idempotent: registering a step again (a retry, a replayed request) starts no new
        tournament, and neither does a step whose automatic tournament is stored already.
        """
        if isinstance(step, bool) or not isinstance(step, int) or not 0 <= step < 2**63:
            raise RequestError(f"step must be a non-negative integer, got {short(step)}")
        self._check_run(run)
        path = self.store.snapshot_path(run, step)
        if not self.store.exists(path):
            raise RequestError(f"run {run!r} has no snapshot file at step {step}", status=404)
        if not self.store.is_regular_file(path):
            raise RequestError(f"{path}: not a regular file (a link, a FIFO or a folder), not a snapshot", status=422)
        with self._lock:
            self._snapshots.setdefault(run, set()).add(step)
            count = len(self._snapshots[run])
            again = step in self._registered.setdefault(run, set())
            self._registered[run].add(step)
        job = skipped = None
        if self.auto_tournaments and count >= 2 and not again:
            request = {
                "kind": "vs_history",
                "run": run,
                "at": step,
                "history_sample": self.history_sample,
                **self.auto_rules,
            }
            try:
                plan = self.plan(request)
                if not self.store.exists(tournament_path(self.store, plan.tournament_id, "parquet")):
                    job = self.start_tournament(request)["job"]
            except RequestError as error:  # the league is busy, or a snapshot is damaged: training goes on
                skipped = str(error)
                _log.warning("no automatic tournament for %s at step %d: %s", run, step, error)
        return {
            "run": run,
            "step": step,
            "snapshots": count,
            "job": job,
            "registered_before": again,
            "tournament_skipped": skipped,
        }

    # --- tournaments --------------------------------------------------------------------
    def plan(self, request: dict):
        if not isinstance(request, dict):
            raise RequestError("the request body must be a JSON object")
        unknown = sorted(str(key) for key in request if key not in REQUEST_KEYS)
        if unknown:
            raise RequestError(f"unknown field {short(unknown[0])} (the fields: {', '.join(sorted(REQUEST_KEYS))})")
        kind = request.get("kind")
        if kind not in KINDS:
            raise RequestError(f"kind must be one of {', '.join(KINDS)}, got {short(kind)}")
        limits = self.limits
        rules = {}
        paper = MatchRules()
        for name, default, low, high in (
            ("games", paper.games, 1, limits.games),
            ("max_steps", paper.max_steps, 1, limits.max_steps),
            ("seed", paper.seed, 0, 2**63 - 1),
            ("policy_index", 0, 0, 63),
            ("history_sample", None, 1, limits.history_sample),
        ):
            value = request.get(name, default)
            if value is None and default is None:
                continue
            if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
                raise RequestError(f"{name} must be an integer in [{low}, {high}], got {short(value)}")
            rules[name] = value
        policy_index = rules.pop("policy_index")
        history_sample = rules.pop("history_sample", limits.history_sample)
        run = request.get("run")
        if not isinstance(run, str):
            raise RequestError("run (a run id) is required")
        at = request.get("at")
        if at is not None and (isinstance(at, bool) or not isinstance(at, int)):
            raise RequestError(f"at must be a snapshot step, got {short(at)}")
        if kind == "cross" and not isinstance(request.get("run_b"), str):
            raise RequestError("run_b is required for a cross tournament")
        if kind == "cross" and at is not None:
            raise RequestError(
                "at (one snapshot of the run) does not apply to a cross tournament, which plays "
                "the two runs' snapshots at equal stages"
            )
        try:
            if kind == "vs_history":
                plan = plan_vs_history(self.store, run, at, policy_index, history_sample, **rules)
            elif kind == "cross":
                plan = plan_cross(self.store, run, request["run_b"], policy_index, **rules)
            else:
                plan = plan_vs_reference(self.store, run, kind[len("vs_") :], policy_index, at, **rules)
            for player in sorted({p for pairing in plan.pairings for p in pairing}, key=lambda p: p.label):
                load_player(self.store, player)  # a damaged snapshot or a policy index it lacks is refused now
            return plan
        except TournamentError as error:
            raise RequestError(str(error), status=404 if "unknown run" in str(error) else 400) from None
        except CheckpointError as error:  # a damaged or foreign snapshot: named, and nothing is played
            raise RequestError(str(error), status=422) from None
        except ValueError as error:
            raise RequestError(str(error)) from None

    def start_tournament(self, request: dict) -> dict:
        """Plan now (refusing a bad request at once), play in the background; returns the job id."""
        plan = self.plan(request)
        job = uuid.uuid4().hex[:12]
        with self._lock:
            running = sum(j["state"] == "running" for j in self._jobs.values())
            if running >= self.limits.jobs:
                raise RequestError(
                    f"{running} tournaments are running, the most at once (--limit-jobs "
                    f"{self.limits.jobs}): wait for one to end, or cancel one",
                    status=429,
                )
            finished = [j for j, entry in self._jobs.items() if entry["state"] != "running"]
            for old in finished[: max(0, len(finished) - MAX_FINISHED_JOBS)]:
                del self._jobs[old]
            self._jobs[job] = {
                "job": job,
                "tournament": plan.tournament_id,
                "kind": plan.kind,
                "state": "running",
                "matches": len(plan.pairings),
            }
            self._cancel[job] = threading.Event()
        threading.Thread(target=self._play, args=(job, plan), daemon=True).start()
        return {"job": job, "tournament": plan.tournament_id, "matches": len(plan.pairings)}

    def cancel(self, job: str) -> dict:
        """Stop a running job (its matches are abandoned, nothing of it is stored); returns its state."""
        with self._lock:
            if job not in self._jobs:
                raise RequestError(f"unknown tournament job {short(job)}", status=404)
            if self._jobs[job]["state"] != "running":
                raise RequestError(f"tournament job {job} is {self._jobs[job]['state']}, not running", status=409)
            self._cancel[job].set()
        return self.wait(job, timeout=60.0)

    def _play(self, job: str, plan) -> None:
        try:
            import ray

            use_ray = ray.is_initialized()
        except ImportError:
            use_ray = False
        try:
            results, table_path, plot_path = run_tournament(
                self.store,
                plan,
                use_ray=use_ray,
                s3_endpoint=self.s3_endpoint,
                progress=False,
                should_stop=self._cancel[job].is_set,
            )
            update = {
                "state": "done",
                "results": [
                    {
                        "player": r.player.label,
                        "opponent": r.opponent.label,
                        "wins": r.wins,
                        "draws": r.draws,
                        "losses": r.losses,
                        "unstable": r.unstable,
                        "score": r.score,
                        "falls": r.falls,
                        "outs": r.outs,
                        "frozen_draws": r.frozen_draws,
                        "opponent_falls": r.opponent_falls,
                        "opponent_outs": r.opponent_outs,
                    }
                    for r in results
                ],
                "table": table_path,
                "plot": plot_path,
            }
            self._plot_ratings()
        except MatchCancelled as error:
            update = {"state": "cancelled", "error": str(error)}
        except Exception as error:  # noqa: BLE001 - the job reports whatever stopped it
            update = {"state": "failed", "error": f"{type(error).__name__}: {error}"}
        with self._lock:
            self._jobs[job].update(update)

    def job(self, job: str) -> dict:
        with self._lock:
            if job not in self._jobs:
                raise RequestError(f"unknown tournament job {short(job)}", status=404)
            return dict(self._jobs[job])

    def wait(self, job: str, timeout: float = 600.0) -> dict:
        """Block until the job is no longer running (for scripts and tests)."""
        import time

        deadline = time.monotonic() + timeout
        while self.job(job)["state"] == "running":
            if time.monotonic() > deadline:
                raise TimeoutError(f"tournament job {job} still running after {timeout} s")
            time.sleep(0.1)
        return self.job(job)

    def _results(self):
        """Every stored result (skipping, and reporting, files that are not results tables): only the files
        changed since the last request are read."""
        return self._results_signed()[0]

    def _results_signed(self):
        problems: list[str] = []
        table, signature = self._results_cache.load(self.store, problems)
        self._report(problems)
        return table, signature

    def tournaments(self) -> dict:
        table = self._results()
        stored = []
        if table is not None:
            rows = table.to_pylist()
            for tid in sorted({r["tournament"] for r in rows}):
                mine = [r for r in rows if r["tournament"] == tid]
                stored.append(
                    {
                        "tournament": tid,
                        "kind": mine[0]["kind"],
                        "matches": len(mine),
                        "mean_score": _mean([r["score"] for r in mine]),
                        "created_at": mine[0]["created_at"],
                    }
                )
        with self._lock:
            jobs = [{k: v for k, v in j.items() if k != "results"} for j in self._jobs.values()]
        return {"stored": stored, "jobs": jobs}

    # --- ratings and the page -----------------------------------------------------------
    def ratings(self) -> list[dict]:
        """The ratings of every player, fitted again only when the stored results changed."""
        table, signature = self._results_signed()
        with self._lock:
            if self._ratings[0] == signature:
                return list(self._ratings[1])
        ratings = (
            []
            if table is None
            else [
                {"run": r.run, "step": r.step, "policy_index": r.policy_index, "rating": r.rating, "games": r.games}
                for r in fit_ratings(table)
            ]
        )
        with self._lock:
            self._ratings = (signature, ratings)
        return list(ratings)

    def _plot_ratings(self) -> None:
        table = self._results()
        if table is not None:
            self.store.write_bytes(f"{self.store.root}/ratings.png", plot_ratings(fit_ratings(table)))

    def plot(self, name: str) -> bytes:
        if len(name) > 250 or not name.replace("-", "").replace("_", "").replace(".", "").isalnum():
            raise RequestError(f"bad plot name {short(name)}")
        path = f"{self.store.root}/ratings.png" if name == "ratings" else f"{self.store.root}/tournaments/{name}.png"
        try:
            return self.store.read_bytes(path)
        except CheckpointError:
            raise RequestError(f"no plot named {name!r}", status=404) from None

    def page(self) -> str:
        """The standings, the latest payoff matrix and the plots, as one HTML page."""
        ratings = sorted(self.ratings(), key=lambda r: -r["rating"])
        table = self._results()
        parts = [
            "<!doctype html><html><head><meta charset='utf-8'><title>sumo-pc league</title>",
            "<style>body{font-family:sans-serif;margin:2em}td,th{padding:2px 8px;text-align:right}"
            "th:first-child,td:first-child{text-align:left}</style></head><body>",
            f"<h1>League {html.escape(self.store.uri)}</h1><h2>Standings</h2>",
        ]
        if ratings:
            parts.append("<table><tr><th>player</th><th>step</th><th>rating</th><th>games</th></tr>")
            for r in ratings:
                name = PlayerSpec(r["run"], r["step"], r["policy_index"]).label
                parts.append(
                    f"<tr><td>{html.escape(name)}</td><td>{r['step']}</td><td>{r['rating']:.0f}</td>"
                    f"<td>{r['games']}</td></tr>"
                )
            parts.append("</table><p><img src='/plots/ratings.png' alt='ratings'></p>")
        else:
            parts.append("<p>No results yet.</p>")
        if table is not None and table.num_rows:
            created = table.column("created_at").to_pylist()
            latest = table.column("tournament")[created.index(max(created))].as_py()  # the newest table's rows
            mine = table.filter(pc.equal(table.column("tournament"), latest)).to_pylist()
            score = {(_spec(r, "player").label, _spec(r, "opponent").label): r["score"] for r in mine}
            order = {
                spec.label: (spec.run, spec.step, spec.policy_index)  # by run, then step as a number
                for r in mine
                for spec in (_spec(r, "player"), _spec(r, "opponent"))
            }
            players = sorted({p for p, _ in score}, key=order.get)
            opponents = sorted({o for _, o in score}, key=order.get)
            parts.append(f"<h2>Latest payoff matrix: {html.escape(latest)}</h2><table><tr><th>player \\ opponent</th>")
            parts += [f"<th>{html.escape(o)}</th>" for o in opponents] + ["</tr>"]
            for p in players:
                cells = "".join(f"<td>{score[(p, o)]:.2f}</td>" if (p, o) in score else "<td></td>" for o in opponents)
                parts.append(f"<tr><td>{html.escape(p)}</td>{cells}</tr>")
            parts.append(f"</table><p><img src='/plots/{html.escape(latest)}.png' alt='{html.escape(latest)}'></p>")
        problems = self.problems()
        if problems:
            parts.append(
                "<h2>Skipped entries</h2><p>These entries of the store could not be read and are left out:"
                "</p><ul>" + "".join(f"<li>{html.escape(p)}</li>" for p in problems) + "</ul>"
            )
        parts.append("</body></html>")
        return "".join(parts)


def _mean(values) -> float | None:
    """The mean of the numbers that are not NaN (a match whose every game was unstable has none); None if none."""
    numbers = [v for v in values if v == v]
    return float(np.mean(numbers)) if numbers else None


def _spec(row: dict, side: str) -> PlayerSpec:
    """The player (``side`` "player" or "opponent") of a stored results row."""
    return PlayerSpec(row[f"{side}_run"], row[f"{side}_step"], row[f"{side}_policy_index"])


# --- HTTP -----------------------------------------------------------------------------------------
WRITES = frozenset({"register_snapshot", "start_tournament", "cancel"})
"""The index's methods behind POST and DELETE: run on threads of their own, so that no number of slow reads
(the page, the ratings of a large league) holds one back."""


class _Direct:
    """Calls a ``LeagueIndex`` in this process, off the event loop: reads and writes on separate thread pools."""

    def __init__(self, index: LeagueIndex):
        self.index = index
        self.reads = concurrent.futures.ThreadPoolExecutor(max_workers=4, thread_name_prefix="league-read")
        self.writes = concurrent.futures.ThreadPoolExecutor(max_workers=2, thread_name_prefix="league-write")

    async def __call__(self, method: str, *args):
        pool = self.writes if method in WRITES else self.reads
        return await asyncio.get_running_loop().run_in_executor(pool, getattr(self.index, method), *args)


class _Actor:
    """Calls the ``LeagueIndex`` actor: its writes in a concurrency group of their own."""

    def __init__(self, actor):
        self.actor = actor

    async def __call__(self, method: str, *args):
        call = getattr(self.actor, method)
        if method in WRITES:
            call = call.options(concurrency_group="writes")
        return await call.remote(*args)


def _request_error(error: Exception) -> RequestError | None:
    """The ``RequestError`` behind an error, also when Ray wrapped it."""
    if isinstance(error, RequestError):
        return error
    cause = getattr(error, "cause", None)
    return cause if isinstance(cause, RequestError) else None


def _json_error(status: int, reason: str, **headers) -> web.Response:
    return web.json_response({"error": reason}, status=status, headers=headers)


class AccessLog(AbstractAccessLogger):
    """One line per request: the client, the method, the path without its query string, the status and
    the time. A token sent by mistake as ``?token=...`` (it is refused: the header is the only way) stays
    out of the log, which aiohttp's default format would write it to with the whole request line."""

    def log(self, request, response, time: float) -> None:
        self.logger.info('%s "%s %s" %d %.3fs', request.remote, request.method, request.path, response.status, time)


def make_app(target, token: str) -> web.Application:
    """The HTTP API over a ``LeagueIndex`` (in this process) or its Ray actor handle.

    ``token``: what every POST and DELETE must send as ``Authorization: Bearer TOKEN``.
    """
    if not isinstance(token, str) or len(token) < 16:
        raise ValueError("the service needs a token of at least 16 characters for its mutating requests")
    call = _Direct(target) if isinstance(target, LeagueIndex) else _Actor(target)
    expected = f"Bearer {token}".encode()

    @web.middleware
    async def guard(request: web.Request, handler):
        """Mutating requests: the token first, then a JSON body (a form or text/plain is refused)."""
        if request.method not in ("GET", "HEAD", "OPTIONS"):
            # bytes a client sent that are not UTF-8 come back as they were sent, and compare unequal
            given = request.headers.get("Authorization", "").encode("utf-8", errors="surrogateescape")
            if not hmac.compare_digest(given, expected):
                return _json_error(
                    401,
                    "this request needs the header Authorization: Bearer TOKEN "
                    f"(the service's token, ${TOKEN_VARIABLE})",
                    **{"WWW-Authenticate": "Bearer"},
                )
            if request.method == "POST" and request.content_type != "application/json":
                return _json_error(
                    415, f"the body must be JSON with Content-Type: application/json, got {short(request.content_type)}"
                )
        return await handler(request)

    async def answer(method: str, *args, kind="json"):
        try:
            value = await call(method, *args)
        except Exception as error:  # noqa: BLE001
            refused = _request_error(error)
            if refused is None:
                raise
            return _json_error(refused.status, str(refused))
        if kind == "html":
            return web.Response(text=value, content_type="text/html")
        if kind == "png":
            return web.Response(body=value, content_type="image/png")
        return web.json_response(value)

    async def body(request: web.Request):
        try:
            return await request.json()
        except (json.JSONDecodeError, UnicodeDecodeError):
            raise web.HTTPBadRequest(
                text=json.dumps({"error": "the body is not JSON"}), content_type="application/json"
            ) from None
        except ValueError:  # Python refuses integers of more than 4,300 digits
            raise web.HTTPBadRequest(
                text=json.dumps({"error": "the body holds a number too long to read"}), content_type="application/json"
            ) from None
        except RecursionError:
            raise web.HTTPBadRequest(
                text=json.dumps({"error": "the body is nested too deeply"}), content_type="application/json"
            ) from None

    routes = web.RouteTableDef()

    @routes.get("/")
    async def index_page(request):
        return await answer("page", kind="html")

    @routes.get("/api/runs")
    async def runs(request):
        return await answer("runs")

    @routes.get("/api/runs/{run}/snapshots")
    async def snapshots(request):
        return await answer("snapshots", request.match_info["run"])

    @routes.post("/api/runs/{run}/snapshots")
    async def register(request):
        data = await body(request)
        if not isinstance(data, dict) or set(data) != {"step"}:
            return _json_error(400, 'the body must be {"step": N}')
        return await answer("register_snapshot", request.match_info["run"], data["step"])

    @routes.get("/api/tournaments")
    async def tournaments(request):
        return await answer("tournaments")

    @routes.post("/api/tournaments")
    async def start(request):
        response = await answer("start_tournament", await body(request))
        if response.status == 200:
            response.set_status(202)
        return response

    @routes.get("/api/tournaments/{job}")
    async def job(request):
        return await answer("job", request.match_info["job"])

    @routes.delete("/api/tournaments/{job}")
    async def cancel(request):
        return await answer("cancel", request.match_info["job"])

    @routes.get("/api/ratings")
    async def ratings(request):
        return await answer("ratings")

    @routes.get("/api/problems")
    async def problems(request):
        return await answer("problems")

    @routes.get("/plots/{name}.png")
    async def plot(request):
        return await answer("plot", request.match_info["name"], kind="png")

    app = web.Application(middlewares=[guard])
    app.add_routes(routes)
    return app


def start_actor(name: str, uri: str, s3_endpoint: str = "", **options):
    """The named league actor of the cluster (created if it does not exist yet)."""
    import ray

    # reads share the default group's 16 threads; POST and DELETE have 4 of their own (``WRITES``)
    actor = ray.remote(max_concurrency=16, concurrency_groups={"writes": 4})(LeagueIndex)
    return actor.options(name=name, namespace=NAMESPACE, lifetime="detached", get_if_exists=True, num_cpus=0).remote(
        uri, s3_endpoint, **options
    )


def listen(host: str, port: int) -> socket.socket:
    """The server's listening socket, bound now: a port in use is an error before any work starts."""
    family = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)[0][0]
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError:
        sock.close()
        raise
    return sock


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m services.league_service", description=__doc__.split("\n\n")[0])
    add_store_arguments(parser)
    parser.add_argument("--name", default="league", help="name of the Ray actor (train.py --league-service NAME)")
    parser.add_argument(
        "--http", default="127.0.0.1:8000", help="HOST:PORT of the HTTP API (default: this machine only)"
    )
    parser.add_argument(
        "--auto-tournaments",
        action="store_true",
        help="on each registered snapshot, play it against a sample of its history",
    )
    parser.add_argument("--history-sample", type=int, default=8, help="snapshots of history per automatic tournament")
    parser.add_argument("--games", type=int, default=MatchRules.games, help="games per match of automatic tournaments")
    parser.add_argument(
        "--max-steps", type=int, default=MatchRules.max_steps, help="step limit of automatic tournaments"
    )
    defaults = Limits()
    for field in dataclasses.fields(Limits):
        parser.add_argument(
            f"--limit-{field.name.replace('_', '-')}",
            type=int,
            default=getattr(defaults, field.name),
            dest=f"limit_{field.name}",
            help=f"the most {field.name.replace('_', ' ')} a request may ask for (default: %(default)s)",
        )
    parser.add_argument("--no-ray", action="store_true", help="serve a league in this process, without Ray")
    args = parser.parse_args(argv)
    host, _, port = args.http.rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        parser.error(f"--http must be HOST:PORT, got {args.http!r}")
    try:
        limits = Limits(**{f.name: getattr(args, f"limit_{f.name}") for f in dataclasses.fields(Limits)})
    except ValueError as error:
        parser.error(str(error))
    for name, limit in (
        ("history_sample", limits.history_sample),
        ("games", limits.games),
        ("max_steps", limits.max_steps),
    ):
        if not 1 <= getattr(args, name) <= limit:
            parser.error(
                f"--{name.replace('_', '-')} must be between 1 and --limit-{name.replace('_', '-')} "
                f"({limit}), got {getattr(args, name)}"
            )
    token = os.environ.get(TOKEN_VARIABLE, "")
    if token and len(token) < 16:
        parser.error(f"${TOKEN_VARIABLE} must be at least 16 characters (e.g. from openssl rand -hex 32)")
    try:
        sock = listen(host, int(port))
    except OSError as error:
        parser.error(f"--http {args.http}: cannot listen there: {error.strerror or error}")
    options = dict(
        auto_tournaments=args.auto_tournaments,
        history_sample=args.history_sample,
        auto_rules=dict(games=args.games, max_steps=args.max_steps),
        limits=limits,
    )
    try:
        if args.no_ray:
            target = LeagueIndex(args.league, args.s3_endpoint, **options)
        else:
            import ray

            ray.init(log_to_driver=False)  # RAY_ADDRESS, or a local Ray
            target = start_actor(args.name, args.league, args.s3_endpoint, **options)
            ray.get(target.refresh.remote())
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(f"league service {args.name!r} on {args.league}: http://{host}:{port}/", flush=True)
    if token:
        print(f"POST and DELETE requests need the header Authorization: Bearer ${TOKEN_VARIABLE}", flush=True)
    else:
        token = secrets.token_hex(32)
        print(
            f"POST and DELETE requests need the header Authorization: Bearer {token}\n"
            f"(a token made for this start; set ${TOKEN_VARIABLE} to choose one)",
            flush=True,
        )
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    web.run_app(make_app(target, token), sock=sock, print=None, access_log_class=AccessLog)
    return 0


if __name__ == "__main__":
    sys.exit(main())
