"""The league service: one long-lived owner of a league for a cluster, with an HTTP API in front.

    python -m services.league_service --league s3://bucket/league --name league --http 0.0.0.0:8000

``services.index.LeagueIndex`` is the plain class that owns the league (its index, snapshot
registrations from training runs, tournaments on demand and automatic ones); this module serves it
over HTTP, in this process (``--no-ray``) or as a named, detached Ray actor (``LeagueIndex`` wrapped
by ``ray.remote``), so every driver of the cluster finds it by name. Requests are checked by
``services.requests``, jobs run by ``services.jobs``, the page drawn by ``services.page``.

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
import json
import logging
import os
import secrets
import socket
import sys

from aiohttp import web
from aiohttp.abc import AbstractAccessLogger

from league.arrays import short
from league.match import MatchRules
from league.store import add_store_arguments
from services.index import LeagueIndex
from services.requests import Limits, RequestError

NAMESPACE = "sumo-pc"
"""Ray namespace of the league actor, so that every driver of the cluster finds it by name."""
TOKEN_VARIABLE = "LEAGUE_TOKEN"
"""The environment variable that holds the token of mutating requests."""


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
