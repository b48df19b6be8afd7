"""docker-compose.yml's commands are the ones that work: they run here, on 127.0.0.1, without Docker.

Docker does not run on this machine, so the test reads the compose file, resolves its variables
as Compose does (``${VAR:-default}``, ``${VAR:?message}``), and runs the commands of its services
as processes: the Ray head, one Ray worker, the league service, and moto's S3 server in MinIO's
place. It then submits a short training job (registering its snapshots with the league service)
and a tournament through them, and stops every process it started by its id.
"""

import json
import os
import re
import secrets
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import urllib.request

import pytest
import yaml
from servers import free_port, node_ports, run_ray_job, wait_for_http, wait_for_port

from league.store import LeagueStore

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BIN = os.path.dirname(sys.executable)
VARIABLE = re.compile(r"\$\{(\w+)(?::([-?])([^}]*))?\}")


def interpolate(text: str, env: dict) -> str:
    """Compose's variable substitution (the forms this file uses)."""

    def value(match):
        name, kind, rest = match.groups()
        if env.get(name):
            return env[name]
        if kind == "?":
            raise KeyError(f"{name}: {rest}")
        return rest if kind == "-" else ""

    return VARIABLE.sub(value, text)


def test_compose_file_declares_the_services_on_one_image():
    compose = yaml.safe_load(open(os.path.join(ROOT, "docker-compose.yml")))
    services = compose["services"]
    assert set(services) == {"minio", "ray-head", "ray-worker", "league"}
    for name in ("ray-head", "ray-worker", "league"):
        assert services[name]["image"] == "sumo-pc:latest" and services[name]["build"] == "."
        assert services[name]["shm_size"] == "4gb"
    assert "8265" in interpolate(services["ray-head"]["ports"][0], {})
    for name, service in services.items():  # published on this machine only, unless BIND_ADDRESS says otherwise
        for mapping in service.get("ports", []):
            assert interpolate(mapping, {}).startswith("127.0.0.1:"), (name, mapping)
            assert interpolate(mapping, {"BIND_ADDRESS": "0.0.0.0"}).startswith("0.0.0.0:")
    secrets_needed = {"minio": ("MINIO_USER", "MINIO_PASSWORD"), "league": ("LEAGUE_TOKEN", "MINIO_PASSWORD")}
    for name, variables in secrets_needed.items():  # no default credentials: compose refuses without them
        for variable in variables:
            given = {v: "x" * 32 for v in ("RAY_AUTH_TOKEN", "MINIO_USER", "MINIO_PASSWORD", "LEAGUE_TOKEN")}
            del given[variable]
            with pytest.raises(KeyError, match=variable):
                [interpolate(str(v), given) for v in services[name]["environment"].values()]
    assert services["ray-worker"]["deploy"]["replicas"] >= 1
    dockerfile = open(os.path.join(ROOT, "Dockerfile")).read()
    pinned = re.search(r'"ray\[default\]==([\d.]+)"', open(os.path.join(ROOT, "pyproject.toml")).read()).group(1)
    assert f"ARG RAY_VERSION={pinned}" in dockerfile and "FROM rayproject/ray:${RAY_VERSION}" in dockerfile
    with pytest.raises(KeyError, match="RAY_AUTH_TOKEN"):
        interpolate(services["ray-head"]["environment"]["RAY_AUTH_TOKEN"], {})


def command(service: dict, env: dict) -> list[str]:
    """A service's command, resolved, with ``ray`` and ``python`` those of this environment."""
    words = shlex.split(interpolate(service["command"], env))
    program = {"ray": os.path.join(BIN, "ray"), "python": sys.executable}
    return [program.get(words[0], words[0])] + words[1:]


def environment(service: dict, env: dict) -> dict:
    return {k: interpolate(str(v), env) for k, v in service.get("environment", {}).items()}


def http_json(url: str, body=None, token: str = ""):
    data = None if body is None else json.dumps(body).encode()
    request = urllib.request.Request(
        url,
        data=data,
        headers={"Content-Type": "application/json", "Authorization": f"Bearer {token}"},
        method="GET" if body is None else "POST",
    )
    with urllib.request.urlopen(request, timeout=30) as response:
        return json.loads(response.read())


@pytest.mark.compose
def test_compose_commands_run_a_cluster_that_trains_and_plays(tmp_path):
    compose = yaml.safe_load(open(os.path.join(ROOT, "docker-compose.yml")))["services"]
    temp_dir = tempfile.mkdtemp(prefix="ray", dir="/tmp")
    worker_temp_dir = tempfile.mkdtemp(prefix="ray", dir="/tmp")  # two nodes on one machine: apart
    variables = {
        "RAY_AUTH_TOKEN": secrets.token_hex(32),
        "RAY_HEAD_HOST": "127.0.0.1",
        "RAY_PORT": str(free_port()),
        "RAY_DASHBOARD_HOST": "127.0.0.1",
        "RAY_DASHBOARD_PORT": str(free_port()),
        "MINIO_HOST": "127.0.0.1",
        "MINIO_PORT": str(free_port()),
        "LEAGUE_HOST": "127.0.0.1",
        "LEAGUE_PORT": str(free_port()),
        "HEAD_CPUS": "2",
        "WORKER_CPUS": "1",
        "AUTO_GAMES": "2",
        "AUTO_MAX_STEPS": "30",
        "LEAGUE_TOKEN": secrets.token_hex(32),
        "MINIO_USER": "sumo-test",
        "MINIO_PASSWORD": secrets.token_hex(24),
    }
    base = dict(os.environ, PATH=BIN + os.pathsep + os.environ["PATH"])
    base.pop("RAY_ADDRESS", None)
    started = []

    def start(name, argv, extra_env):
        log = open(tmp_path / f"{name}.log", "w")
        # The image's WORKDIR holds the project: run from its root, as the containers do.
        process = subprocess.Popen(argv, env=dict(base, **extra_env), stdout=log, stderr=subprocess.STDOUT, cwd=ROOT)
        started.append(process)
        return process

    try:
        moto = start("minio", [os.path.join(BIN, "moto_server"), "-H", "127.0.0.1", "-p", variables["MINIO_PORT"]], {})
        wait_for_http(f"http://127.0.0.1:{variables['MINIO_PORT']}/", moto, 60, "moto (MinIO's place)")
        head_env = environment(compose["ray-head"], variables)
        client_port = free_port()  # the Ray Client server's, 10001 by default: apart from other heads here
        head_argv = command(compose["ray-head"], variables) + [
            "--temp-dir",
            temp_dir,
            *node_ports(),
            "--ray-client-server-port",
            str(client_port),
        ]
        head = start("ray-head", head_argv, head_env)
        dashboard = f"http://127.0.0.1:{variables['RAY_DASHBOARD_PORT']}"
        wait_for_http(f"{dashboard}/api/version", head, 120, "the Ray head")
        wait_for_port(client_port, head, 120, "the Ray head's client server")  # its start can take the head down
        # Two nodes on one machine need their own temp dirs and agent ports (containers have theirs).
        start(
            "ray-worker",
            command(compose["ray-worker"], variables) + ["--temp-dir", worker_temp_dir, *node_ports()],
            environment(compose["ray-worker"], variables),
        )
        league_env = environment(compose["league"], variables)
        league = start("league", command(compose["league"], variables), league_env)
        api = f"http://127.0.0.1:{variables['LEAGUE_PORT']}"
        wait_for_http(f"{api}/api/runs", league, 120, "the league service")

        # A short training job, submitted as the compose file's comment says, registering with the league.
        s3 = ["--league", "s3://league/league", "--s3-endpoint", f"127.0.0.1:{variables['MINIO_PORT']}"]
        job = [
            os.path.join(BIN, "ray"),
            "job",
            "submit",
            "--address",
            dashboard,
            "--",
            "python",
            "selfplay/train.py",
            "--algo",
            "clip",
            "--num-envs",
            "2",
            "--num-workers",
            "2",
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
            "--run-id",
            "compose-run",
            "--league-service",
            "league",
            "--logdir",
            str(tmp_path / "tb"),
            *s3,
        ]
        done = run_ray_job(job, dict(base, **head_env), timeout=600)
        assert done.returncode == 0, done.stdout + done.stderr
        assert http_json(f"{api}/api/runs/compose-run/snapshots") == [128, 256, 384]
        # A tournament through the service's API, played on the cluster, once the automatic ones are done
        # (two at once is the service's limit).
        deadline = time.monotonic() + 300
        while any(j["state"] == "running" for j in http_json(f"{api}/api/tournaments")["jobs"]):
            assert time.monotonic() < deadline
            time.sleep(0.5)
        job_id = http_json(
            f"{api}/api/tournaments",
            {"kind": "vs_history", "run": "compose-run", "games": 2, "max_steps": 30},
            token=variables["LEAGUE_TOKEN"],
        )["job"]
        deadline = time.monotonic() + 300
        while (state := http_json(f"{api}/api/tournaments/{job_id}"))["state"] == "running":
            assert time.monotonic() < deadline
            time.sleep(0.5)
        assert state["state"] == "done", state
        assert [r["opponent"] for r in state["results"]] == ["compose-run@128", "compose-run@256"]
        os.environ.update({k: league_env[k] for k in ("AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY")})
        store = LeagueStore("s3://league/league", s3_endpoint=f"127.0.0.1:{variables['MINIO_PORT']}")
        assert [s.step for s in store.snapshots("compose-run")] == [128, 256, 384]
        assert "Standings" in urllib.request.urlopen(f"{api}/", timeout=30).read().decode()
    finally:
        for process in reversed(started):
            process.send_signal(signal.SIGTERM)
        for process in reversed(started):
            try:
                process.wait(timeout=60)
            except subprocess.TimeoutExpired:
                process.kill()
        shutil.rmtree(temp_dir, ignore_errors=True)
        shutil.rmtree(worker_temp_dir, ignore_errors=True)
