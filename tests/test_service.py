"""The league service: its index, its HTTP API and refusals, concurrent writers, and the Ray actor."""

import asyncio
import json
import os
import subprocess
import sys
import threading
import urllib.error
import urllib.request

import pytest
import ray
from aiohttp import web
from aiohttp.test_utils import TestClient, TestServer
from servers import free_port, wait_for_http
from test_league import make_run

from league.store import LeagueStore
from selfplay.presets import preset
from services.league_service import LeagueIndex, make_app, start_actor

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
QUICK = {"games": 2, "max_steps": 25}
TOKEN = "test-token-0123456789abcdef"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


@pytest.fixture
def index(tmp_path):
    store = LeagueStore(str(tmp_path / "league"))
    make_run(store, "pc-a", [100, 200, 300], seed=1)
    make_run(store, "clip-b", [100, 200, 300], seed=2, algo="clip")
    return LeagueIndex(store.uri)


def call(app, steps):
    """Run ``steps(client)`` against ``app`` in a test server; returns what it returns."""

    async def go():
        async with TestClient(TestServer(app)) as client:
            return await steps(client)

    return asyncio.run(go())


def test_api_serves_the_league(index):
    async def steps(client):
        runs = await (await client.get("/api/runs")).json()
        assert [(r["run"], r["algo"], r["snapshots"], r["latest_step"]) for r in runs] == [
            ("clip-b", "clip", 3, 300),
            ("pc-a", "pc", 3, 300),
        ]
        assert await (await client.get("/api/runs/pc-a/snapshots")).json() == [100, 200, 300]
        started = await client.post(
            "/api/tournaments", json={"kind": "vs_history", "run": "pc-a", **QUICK}, headers=AUTH
        )
        assert started.status == 202
        job = (await started.json())["job"]
        await asyncio.get_running_loop().run_in_executor(None, index.wait, job)
        done = await (await client.get(f"/api/tournaments/{job}")).json()
        assert done["state"] == "done" and [r["opponent"] for r in done["results"]] == ["pc-a@100", "pc-a@200"]
        cross = await client.post(
            "/api/tournaments", json={"kind": "cross", "run": "pc-a", "run_b": "clip-b", **QUICK}, headers=AUTH
        )
        await asyncio.get_running_loop().run_in_executor(None, index.wait, (await cross.json())["job"])
        listing = await (await client.get("/api/tournaments")).json()
        assert {t["kind"] for t in listing["stored"]} == {"vs_history", "cross"}
        ratings = await (await client.get("/api/ratings")).json()
        assert {(r["run"], r["step"]) for r in ratings} >= {("pc-a", 300), ("clip-b", 100)}
        page = await client.get("/")
        text = await page.text()
        assert page.content_type == "text/html" and "Standings" in text and "payoff matrix" in text
        plot = await client.get("/plots/ratings.png")
        assert plot.status == 200 and (await plot.read()).startswith(b"\x89PNG")
        tid = done["tournament"]
        assert (await client.get(f"/plots/{tid}.png")).status == 200

    call(make_app(index, TOKEN), steps)


def test_the_payoff_matrix_orders_steps_as_numbers(tmp_path):
    from league.tournament import plan_cross, run_tournament

    store = LeagueStore(str(tmp_path / "league"))
    make_run(store, "pc-a", [2048, 10240], seed=1)
    make_run(store, "clip-b", [2048, 10240], seed=2, algo="clip")
    run_tournament(store, plan_cross(store, "pc-a", "clip-b", games=2, max_steps=10), progress=False)
    page = LeagueIndex(store.uri).page()
    matrix = page[page.index("payoff matrix") :]
    assert matrix.index("pc-a@2048") < matrix.index("pc-a@10240")  # as strings, 10240 came first
    assert matrix.index("clip-b@2048") < matrix.index("clip-b@10240")


@pytest.mark.parametrize(
    "method, path, body, status, reason",
    [
        ("get", "/api/runs/nope/snapshots", None, 404, "unknown run"),
        ("post", "/api/runs/pc-a/snapshots", {"step": "ten"}, 400, "step must be"),
        ("post", "/api/runs/pc-a/snapshots", {"steps": 3}, 400, "step"),
        ("post", "/api/runs/pc-a/snapshots", {"step": 150}, 404, "no snapshot file"),
        ("post", "/api/tournaments", {"kind": "royal-rumble", "run": "pc-a"}, 400, "kind must be"),
        ("post", "/api/tournaments", {"kind": "vs_history", "run": "ghost"}, 404, "unknown run"),
        ("post", "/api/tournaments", {"kind": "vs_history", "run": "pc-a", "at": 100}, 400, "history is empty"),
        ("post", "/api/tournaments", {"kind": "cross", "run": "pc-a"}, 400, "run_b"),
        ("post", "/api/tournaments", {"kind": "vs_still", "run": "pc-a", "games": 0}, 400, "games must be"),
        ("post", "/api/tournaments", {"kind": "vs_still", "run": "clip-b", "policy_index": 5}, 400, "policy"),
        ("post", "/api/tournaments", [1, 2], 400, "JSON object"),
        ("get", "/api/tournaments/abc", None, 404, "unknown tournament job"),
        ("get", "/plots/none.png", None, 404, "no plot"),
        ("post", "/api/tournaments", {"kind": "vs_still", "run": "pc-a", "at": 1024}, 400, "no snapshot at step 1024"),
        ("post", "/api/tournaments", {"kind": "vs_random", "run": "pc-a", "at": -5}, 400, "no snapshot at step -5"),
        (
            "post",
            "/api/tournaments",
            {"kind": "cross", "run": "pc-a", "run_b": "clip-b", "at": 100},
            400,
            "does not apply to a cross",
        ),
    ],
)
def test_bad_requests_get_4xx_with_a_reason(index, method, path, body, status, reason):
    async def steps(client):
        response = (
            await getattr(client, method)(path, json=body, headers=AUTH)
            if body is not None
            else await getattr(client, method)(path, headers=AUTH)
        )
        assert response.status == status
        assert reason in (await response.json())["error"]

    call(make_app(index, TOKEN), steps)


def test_a_body_that_is_not_json_is_refused(index):
    async def steps(client):
        response = await client.post(
            "/api/tournaments", data=b"{not json", headers=dict(AUTH, **{"Content-Type": "application/json"})
        )
        assert response.status == 400 and "not JSON" in (await response.json())["error"]

    call(make_app(index, TOKEN), steps)


def serve_in_thread(app):
    """The app on a free port of 127.0.0.1 in a background thread; returns (url, stop)."""
    port = free_port()
    loop = asyncio.new_event_loop()
    runner = web.AppRunner(app)
    loop.run_until_complete(runner.setup())
    loop.run_until_complete(web.TCPSite(runner, "127.0.0.1", port).start())
    thread = threading.Thread(target=loop.run_forever, daemon=True)
    thread.start()

    def stop():
        asyncio.run_coroutine_threadsafe(runner.cleanup(), loop).result(timeout=10)
        loop.call_soon_threadsafe(loop.stop)
        thread.join(timeout=10)

    return f"http://127.0.0.1:{port}", stop


@pytest.mark.multiprocess
def test_two_writers_of_one_run_register_every_snapshot_with_one_service(index, tmp_path):
    """Two processes save the odd and the even steps of one run at once, each registering with one service.

    The snapshot files are then moved away, so that the service's listing comes from the
    registrations alone (it also re-reads the store): a registration lost in a race would show.
    """
    url, stop = serve_in_thread(make_app(index, TOKEN))
    store = index.store
    config = preset("clip").replace(run_id="shared")
    store.write_run_config("shared", config.to_dict())
    script = f"""
import json, sys, urllib.request
sys.path.insert(0, {ROOT!r})
from league.store import LeagueStore
from selfplay.config import TrainConfig
from selfplay.presets import preset
from selfplay.learner import Learner
first = int(sys.argv[1])
store = LeagueStore({store.uri!r})
learner = Learner(preset("clip").replace(run_id="shared"))
counts = []
for step in range(first, 51, 2):
    store.save_snapshot("shared", step, learner.weights(), dict(learner.model_metadata(), algo="clip", step=step))
    request = urllib.request.Request({url!r} + "/api/runs/shared/snapshots", data=json.dumps({{"step": step}}).encode(),
                                     headers={{"Content-Type": "application/json", **{AUTH!r}}}, method="POST")
    counts.append(json.load(urllib.request.urlopen(request))["snapshots"])
print(json.dumps(counts))
"""
    try:
        writers = [
            subprocess.Popen([sys.executable, "-c", script, first], stdout=subprocess.PIPE, text=True)
            for first in ("1", "2")
        ]
        outputs = [w.communicate(timeout=300)[0] for w in writers]
        assert [w.returncode for w in writers] == [0, 0]
        counts = sorted(c for out in outputs for c in json.loads(out))
        assert counts == list(range(1, 51))  # each registration counted once, none lost or doubled
        snapshots = os.path.join(store.run_path("shared"), "snapshots")
        os.rename(snapshots, str(tmp_path / "moved-away"))
        assert index.snapshots("shared") == list(range(1, 51))
    finally:
        stop()


@pytest.mark.ray
def test_the_service_as_a_named_ray_actor_with_training_runs_registering(connected, tmp_path):
    league = str(tmp_path / "league")
    store = LeagueStore(league)
    actor = start_actor("test-league", league, auto_tournaments=True, history_sample=2, auto_rules=QUICK)
    try:
        assert ray.get(actor.runs.remote()) == []
        env = dict(connected["env"], RAY_ADDRESS=connected["address"])
        command = [
            sys.executable,
            os.path.join(ROOT, "selfplay", "train.py"),
            "--algo",
            "clip",
            "--num-envs",
            "2",
            "--num-workers",
            "1",
            "--horizon",
            "64",
            "--minibatches",
            "2",
            "--epochs",
            "1",
            "--total-steps",
            "384",
            "--save-every",
            "1",
            "--league",
            league,
            "--run-id",
            "served",
            "--league-service",
            "test-league",
        ]
        done = subprocess.run(command, env=env, capture_output=True, text=True, timeout=300)
        assert done.returncode == 0, done.stdout + done.stderr
        assert ray.get(actor.snapshots.remote("served")) == [128, 256, 384]
        jobs = ray.get(actor.tournaments.remote())["jobs"]
        assert len(jobs) == 2  # one automatic vs-history per snapshot after the first
        for job in jobs:
            assert ray.get(actor.wait.remote(job["job"]))["state"] == "done"
        same = ray.get_actor("test-league", namespace="sumo-pc")  # found by name from any driver
        assert ray.get(same.runs.remote())[0]["snapshots"] == 3

        async def steps(client):
            assert (await (await client.get("/api/runs/served/snapshots")).json()) == [128, 256, 384]
            refused = await client.get("/api/runs/ghost/snapshots")
            assert refused.status == 404 and "unknown run" in (await refused.json())["error"]

        call(make_app(actor, TOKEN), steps)
        missing = subprocess.run(
            command[:-1] + ["no-such-service"], env=env, capture_output=True, text=True, timeout=300
        )
        assert missing.returncode == 2 and "no actor named" in missing.stderr
        assert store.runs() == ["served"]
    finally:
        ray.kill(actor)


@pytest.mark.multiprocess
def test_the_command_serves_a_league_without_ray(index, tmp_path):
    port = free_port()
    env = {k: v for k, v in os.environ.items() if k != "LEAGUE_TOKEN"}
    log = open(tmp_path / "service.log", "w")
    process = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "services.league_service",
            "--no-ray",
            "--league",
            index.store.uri,
            "--http",
            f"127.0.0.1:{port}",
        ],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=log,
        text=True,
    )
    try:
        wait_for_http(f"http://127.0.0.1:{port}/api/runs", process, 60, "the league service")
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/api/runs", timeout=10) as response:
            assert [r["run"] for r in json.loads(response.read())] == ["clip-b", "pc-a"]
        process.stdout.readline()
        token = process.stdout.readline().split("Authorization: Bearer ")[1].strip()  # made at start, printed
        register = f"http://127.0.0.1:{port}/api/runs/pc-a/snapshots"
        for headers, status in (({}, 401), ({"Authorization": f"Bearer {token}"}, 200)):
            request = urllib.request.Request(
                register, data=b'{"step": 100}', method="POST", headers={"Content-Type": "application/json", **headers}
            )
            try:
                answer = urllib.request.urlopen(request, timeout=10).status
            except urllib.error.HTTPError as error:
                answer = error.code
            assert answer == status
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/api/runs?token=SECRET-IN-QUERY", timeout=10):
            pass  # a token put in the query by mistake (the header is the only way)
    finally:
        process.terminate()
        process.wait(timeout=30)
        log.close()
    written = (tmp_path / "service.log").read_text()
    assert '"GET /api/runs" 200' in written and "SECRET-IN-QUERY" not in written  # the access log, without queries


# --- hostile requests and entries ---------------------------------------------------------------
def test_mutating_requests_need_the_token_and_a_json_body(index):
    request = {"kind": "vs_still", "run": "pc-a", **QUICK}

    async def steps(client):
        for headers in ({}, {"Authorization": "Bearer wrong-token-0123456789"}, {"Authorization": TOKEN}):
            refused = await client.post("/api/tournaments", json=request, headers=headers)
            assert refused.status == 401 and "Authorization: Bearer" in (await refused.json())["error"]
            assert refused.headers["WWW-Authenticate"] == "Bearer"
        assert (await client.delete("/api/tournaments/abc")).status == 401
        for content_type in ("text/plain", "application/x-www-form-urlencoded", None):
            headers = dict(AUTH, **({"Content-Type": content_type} if content_type else {}))
            refused = await client.post("/api/tournaments", data=json.dumps(request).encode(), headers=headers)
            assert refused.status == 415 and "application/json" in (await refused.json())["error"]
        assert index.tournaments()["jobs"] == []  # nothing of those started
        assert (await client.get("/api/runs")).status == 200  # reading needs no token
        started = await client.post("/api/tournaments", json=request, headers=AUTH)
        assert started.status == 202
        await asyncio.get_running_loop().run_in_executor(None, index.wait, (await started.json())["job"])

    call(make_app(index, TOKEN), steps)
    with pytest.raises(ValueError, match="token"):
        make_app(index, "")


@pytest.mark.parametrize(
    "body, reason",
    [
        ({"kind": "vs_still", "run": "pc-a", "games": 3000}, "games must be an integer in [1, 200], got 3000"),
        ({"kind": "vs_still", "run": "pc-a", "max_steps": 10**12}, "max_steps must be an integer in [1, 20000]"),
        ({"kind": "vs_history", "run": "pc-a", "history_sample": "abc"}, "history_sample must be an integer"),
        (
            {"kind": "vs_history", "run": "pc-a", "history_sample": 10**6},
            "history_sample must be an integer in [1, 64]",
        ),
        ({"kind": "vs_still", "run": "pc-a", "seed": -1}, "seed must be an integer in [0,"),
        ({"kind": "vs_still", "run": "x" * 5000}, "bad run id 'xxxx"),
        ({"kind": "vs_still", "run": "pc-a", "game": 3}, "unknown field 'game'"),
    ],
)
def test_requests_beyond_the_limits_are_refused(index, body, reason):
    async def steps(client):
        response = await client.post("/api/tournaments", json=body, headers=AUTH)
        assert response.status == 400
        error = (await response.json())["error"]
        assert reason in error and len(error) < 400

    call(make_app(index, TOKEN), steps)


def test_deep_json_and_long_names_get_4xx(index):
    async def steps(client):
        deep = await client.post(
            "/api/tournaments",
            data=b"[" * 100_000 + b"]" * 100_000,
            headers=dict(AUTH, **{"Content-Type": "application/json"}),
        )
        assert deep.status == 400 and "nested" in (await deep.json())["error"]
        assert (await client.get("/api/runs/" + "r" * 5000 + "/snapshots")).status == 400
        assert (await client.get("/plots/" + "p" * 5000 + ".png")).status == 400
        huge = await client.post(
            "/api/tournaments",
            data=b'{"games": ' + b"9" * 5000 + b"}",
            headers=dict(AUTH, **{"Content-Type": "application/json"}),
        )
        assert huge.status == 400 and "number too long" in (await huge.json())["error"]

    call(make_app(index, TOKEN), steps)


LONG_JOB = {"kind": "vs_still", "run": "pc-a", "games": 200, "max_steps": 20_000}
"""A tournament that runs for minutes, for the tests that must find it running: make_run's random player steps
out after about 1,300 steps a game, so two games end in seconds (on a loaded machine, before the test's next
request; 200 games, the most a request may ask, take about a hundred times as long); the tests cancel it."""


def test_running_jobs_are_capped_and_can_be_cancelled(tmp_path):
    from services.requests import Limits

    store = LeagueStore(str(tmp_path / "league"))
    make_run(store, "pc-a", [100], seed=1)
    index = LeagueIndex(store.uri, limits=Limits(jobs=1))
    endless = LONG_JOB

    async def steps(client):
        job = (await (await client.post("/api/tournaments", json=endless, headers=AUTH)).json())["job"]
        second = await client.post("/api/tournaments", json=endless, headers=AUTH)
        assert second.status == 429, f"the first job should still run: {index.job(job)}"  # its state, if it ended
        assert "--limit-jobs 1" in (await second.json())["error"]
        cancelled = await client.delete(f"/api/tournaments/{job}", headers=AUTH)
        assert cancelled.status == 200 and (await cancelled.json())["state"] == "cancelled"
        again = await client.delete(f"/api/tournaments/{job}", headers=AUTH)
        assert again.status == 409 and "cancelled, not running" in (await again.json())["error"]
        assert (await client.delete("/api/tournaments/nope", headers=AUTH)).status == 404
        assert not store.exists(f"{store.root}/tournaments")  # nothing of the cancelled job was stored
        short = await client.post("/api/tournaments", json=dict(endless, max_steps=20), headers=AUTH)
        assert short.status == 202  # the slot is free again
        await asyncio.get_running_loop().run_in_executor(None, index.wait, (await short.json())["job"])

    call(make_app(index, TOKEN), steps)


def test_registering_a_snapshot_again_starts_nothing_new(tmp_path):
    store = LeagueStore(str(tmp_path / "league"))
    make_run(store, "pc-a", [100, 200], seed=1)
    index = LeagueIndex(store.uri, auto_tournaments=True, history_sample=2, auto_rules=QUICK)
    first = index.register_snapshot("pc-a", 200)
    assert first["job"] is not None and index.wait(first["job"])["state"] == "done"
    again = index.register_snapshot("pc-a", 200)
    assert again["job"] is None and again["registered_before"]
    restarted = LeagueIndex(store.uri, auto_tournaments=True, history_sample=2, auto_rules=QUICK)
    assert restarted.register_snapshot("pc-a", 200)["job"] is None  # its tournament is stored already
    assert len(index.tournaments()["jobs"]) == 1 and restarted.tournaments()["jobs"] == []
    make_run(store, "pc-a", [300], seed=1)
    from services.requests import Limits

    busy = LeagueIndex(
        store.uri,
        auto_tournaments=True,
        history_sample=2,
        limits=Limits(jobs=1),
        auto_rules={"games": 2, "max_steps": 20_000},
    )
    busy.start_tournament(LONG_JOB)
    registered = busy.register_snapshot("pc-a", 300)  # the league is busy: the training run is not refused
    assert registered["job"] is None and "--limit-jobs 1" in registered["tournament_skipped"]
    for job in busy.tournaments()["jobs"]:
        busy.cancel(job["job"])


def test_bad_entries_are_skipped_and_reported_not_fatal(tmp_path):
    store = LeagueStore(str(tmp_path / "league"))
    make_run(store, "pc-a", [100, 200], seed=1)
    make_run(store, "broken", [100], seed=2)
    root = tmp_path / "league"
    os.makedirs(root / "bad name")
    (root / "bad name" / "run.json").write_text("{}")
    (root / "broken" / "run.json").write_text("{not json")
    os.makedirs(root / "tournaments")
    (root / "tournaments" / "junk.parquet").write_bytes(b"not parquet at all")
    index = LeagueIndex(store.uri)  # starts despite them
    index.plan({"kind": "vs_history", "run": "pc-a", **QUICK})
    index.wait(index.start_tournament({"kind": "vs_history", "run": "pc-a", **QUICK})["job"])

    async def steps(client):
        runs = await client.get("/api/runs")
        assert runs.status == 200 and [r["run"] for r in await runs.json()] == ["pc-a"]
        for path in ("/api/ratings", "/api/tournaments", "/"):
            assert (await client.get(path)).status == 200, path
        problems = await (await client.get("/api/problems")).json()
        assert len(problems) == 3
        assert any("bad name" in p for p in problems) and any("junk.parquet" in p for p in problems)
        assert any("broken" in p and "not valid JSON" in p for p in problems)
        page = await (await client.get("/")).text()
        assert "Skipped entries" in page and "junk.parquet" in page and "Standings" in page

    call(make_app(index, TOKEN), steps)
    from league import ratings

    assert ratings.main(["--league", store.uri]) == 0


@pytest.mark.multiprocess
def test_a_damaged_snapshot_is_refused_by_name_and_the_service_lives_on(index):
    path = index.store.snapshot_path("pc-a", 300)
    data = bytearray(open(path, "rb").read())
    data[len(data) // 2] ^= 0xFF
    open(path, "wb").write(bytes(data))

    async def steps(client):
        refused = await client.post("/api/tournaments", json={"kind": "vs_still", "run": "pc-a", **QUICK}, headers=AUTH)
        assert refused.status == 422 and "step-000000000300.arrow" in (await refused.json())["error"]
        assert (await client.get("/api/runs")).status == 200

    call(make_app(index, TOKEN), steps)
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "league.tournament",
            "--opponent",
            "still",
            "--run",
            "pc-a",
            "--league",
            index.store.uri,
            "--quiet",
            "--games",
            "2",
            "--max-steps",
            "5",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 2 and "step-000000000300.arrow" in done.stderr, done.stderr


@pytest.mark.multiprocess
def test_a_port_in_use_is_refused_before_any_work(index):
    import socket

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        done = subprocess.run(
            [
                sys.executable,
                "-m",
                "services.league_service",
                "--no-ray",
                "--league",
                index.store.uri,
                "--http",
                f"127.0.0.1:{port}",
            ],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=120,
        )
    assert done.returncode == 2 and "cannot listen there" in done.stderr and "Traceback" not in done.stderr


def test_links_and_fifos_in_the_store_are_not_read(index, tmp_path):
    """A link may point anywhere (here /etc/passwd); opening a FIFO waits for a writer for ever."""
    tournaments = tmp_path / "league" / "tournaments"
    tournaments.mkdir(exist_ok=True)
    secret = tmp_path / "secret.txt"
    secret.write_text("root:x:0:0")
    os.symlink(secret, tournaments / "leak.png")
    os.mkfifo(tournaments / "x.parquet")

    async def steps(client):
        leak = await client.get("/plots/leak.png")
        assert leak.status == 404 and b"root:x" not in await leak.read()
        listing = await asyncio.wait_for(client.get("/api/tournaments"), timeout=60)
        assert listing.status == 200
        problems = await asyncio.wait_for(client.get("/api/problems"), timeout=60)
        assert "x.parquet" in json.dumps(await problems.json()) and "not a regular file" in json.dumps(
            await problems.json()
        )

    call(make_app(index, TOKEN), steps)


def test_an_authorization_header_that_is_not_utf8_is_refused_with_401(index):
    async def steps(client):
        reader, writer = await asyncio.open_connection(client.host, client.port)
        writer.write(
            b"POST /api/tournaments HTTP/1.1\r\nHost: localhost\r\nAuthorization: Bearer \xff\xfe\r\n"
            b"Content-Type: application/json\r\nContent-Length: 2\r\nConnection: close\r\n\r\n{}"
        )
        await writer.drain()
        status = await asyncio.wait_for(reader.readline(), timeout=30)
        writer.close()
        assert status.split()[1] == b"401", status

    call(make_app(index, TOKEN), steps)


def test_a_reference_tournament_at_one_step_plays_that_snapshot_only(index):
    async def steps(client):
        started = await client.post(
            "/api/tournaments", json={"kind": "vs_still", "run": "pc-a", "at": 200, **QUICK}, headers=AUTH
        )
        assert started.status == 202
        job = (await started.json())["job"]
        await asyncio.get_running_loop().run_in_executor(None, index.wait, job)
        done = await (await client.get(f"/api/tournaments/{job}")).json()
        assert done["state"] == "done" and [r["player"] for r in done["results"]] == ["pc-a@200"]

    call(make_app(index, TOKEN), steps)


@pytest.mark.parametrize("offset", ["[1]", "NaN", '"low"'])
def test_a_run_json_whose_fall_rule_is_not_a_number_is_refused_naming_it(index, tmp_path, offset):
    path = tmp_path / "league" / "pc-a" / "run.json"
    config = path.read_text()
    path.write_text(
        config.replace(config[config.index('"fall_z_offset"') :].split(",")[0], f'"fall_z_offset": {offset}')
        if '"fall_z_offset"' in config
        else config.rstrip().rstrip("}") + f', "fall_z_offset": {offset}}}'
    )

    async def steps(client):
        refused = await client.post("/api/tournaments", json={"kind": "vs_still", "run": "pc-a", **QUICK}, headers=AUTH)
        assert refused.status == 400, await refused.text()
        assert "fall_z_offset must be a finite number" in (await refused.json())["error"]

    call(make_app(index, TOKEN), steps)


@pytest.mark.parametrize("entry", ["fifo", "folder"])
def test_a_snapshot_that_is_a_fifo_or_a_folder_is_neither_registered_nor_listed(index, tmp_path, entry):
    path = tmp_path / "league" / "pc-a" / "snapshots" / "step-000000000400.arrow"
    os.mkfifo(path) if entry == "fifo" else path.mkdir()

    async def steps(client):
        refused = await client.post("/api/runs/pc-a/snapshots", json={"step": 400}, headers=AUTH)
        assert refused.status == 422 and "not a regular file" in (await refused.json())["error"]
        assert await (await client.get("/api/runs/pc-a/snapshots")).json() == [100, 200, 300]

    call(make_app(index, TOKEN), steps)


def test_ratings_and_tables_are_computed_again_only_when_the_results_change(index, monkeypatch):
    from league import results, tournament
    from services import index as league_index

    fits, reads = [], []
    fit = league_index.fit_ratings
    monkeypatch.setattr(league_index, "fit_ratings", lambda table: fits.append(1) or fit(table))
    read = results.ResultsCache._read
    monkeypatch.setattr(
        results.ResultsCache, "_read", staticmethod(lambda store, path: reads.append(path) or read(store, path))
    )
    plan = tournament.plan_vs_reference(index.store, "pc-a", "still", games=2, max_steps=10)
    tournament.run_tournament(index.store, plan, progress=False)
    first = index.ratings()
    assert index.ratings() == first and index.page() and len(fits) == 1 and len(reads) == 1  # read and fitted once
    tournament.run_tournament(
        index.store, tournament.plan_vs_reference(index.store, "clip-b", "still", games=2, max_steps=10), progress=False
    )
    assert {r["run"] for r in index.ratings()} == {"pc-a", "clip-b", "still"}
    assert len(fits) == 2 and len(reads) == 2  # the new table alone was read


def test_a_request_is_parsed_into_a_typed_value_or_refused_naming_the_field():
    from services.requests import Limits, RequestError, TournamentRequest

    limits = Limits(games=50)
    request = TournamentRequest.parse({"kind": "cross", "run": "a", "run_b": "b", "games": 10}, limits)
    assert request == TournamentRequest(kind="cross", run="a", run_b="b", games=10)
    assert request.rules == {"games": 10, "max_steps": 5000, "seed": 0}
    assert TournamentRequest.parse(request, limits) == request  # a parsed request passes again unchanged
    for body, named in (
        ({"kind": "cross", "run": "a", "run_b": "b", "games": 51}, r"games must be an integer in \[1, 50\]"),
        ({"kind": "vs_still", "run": "a", "run_b": "b"}, "run_b"),
        ({"kind": "vs_history", "run": "a", "seed": True}, "seed"),
        ({"kind": "vs_history", "run": "a", "colour": 1}, "unknown field 'colour'"),
        (["vs_history"], "JSON object"),
    ):
        with pytest.raises(RequestError, match=named):
            TournamentRequest.parse(body, limits)


def test_a_job_that_fails_says_why_and_one_that_ends_cannot_be_cancelled():
    import threading

    from services.jobs import JobRunner
    from services.requests import RequestError

    runner = JobRunner(max_running=1)
    release = threading.Event()
    slow = runner.submit({"kind": "slow"}, lambda should_stop: release.wait(10) and {"results": [1]})
    with pytest.raises(RequestError, match="--limit-jobs 1") as refused:
        runner.submit({"kind": "second"}, lambda should_stop: {})
    assert refused.value.status == 429
    with pytest.raises(TimeoutError):
        runner.wait(slow, timeout=0.05)
    release.set()
    assert runner.wait(slow) == {"job": slow, "kind": "slow", "state": "done", "results": [1]}
    assert runner.jobs() == [{"job": slow, "kind": "slow", "state": "done"}]  # the list leaves results out
    with pytest.raises(RequestError, match="is done, not running") as late:
        runner.cancel(slow)
    assert late.value.status == 409

    def broken(should_stop):
        raise OSError("disk full")

    failed = runner.wait(runner.submit({"kind": "broken"}, broken))
    assert failed["state"] == "failed" and failed["error"] == "OSError: disk full"
    with pytest.raises(RequestError, match="unknown tournament job") as unknown:
        runner.job("nope")
    assert unknown.value.status == 404
