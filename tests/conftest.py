"""Shared test set-up: a Ray head for the tests that need one, and the check that those are marked ``ray``.

Rendering needs nothing here: ``make test`` sets ``MUJOCO_GL=osmesa`` (after installing OSMesa when
it is missing); run bare, pytest lets ``envs.render`` choose the backend.
"""

import os
import secrets
import shutil
import subprocess
import sys
import tempfile

import pytest
import torch
from servers import free_port, node_ports, stop_process, wait_for_http, wait_for_port

BIN = os.path.dirname(sys.executable)

# Torch on one thread in the test process: the tests' tensors are tiny, and a second thread only
# adds synchronisation; on the shared 2-core machine one bandit test took 135 s with two threads
# and 20 s with one. (Processes the tests start keep torch's default, or their --torch-threads.)
torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def quick_leases(monkeypatch):
    """A lease claimed in the test process is read back after 10 ms, not 0.25 s: the settle only decides between
    two claims at the same moment, which no test makes, and the tests claim hundreds of leases."""
    import league.lease

    monkeypatch.setattr(league.lease, "LEASE_SETTLE_SECONDS", 0.01)


def pytest_collection_modifyitems(config, items):
    """Refuse a test that uses the Ray head without the ``ray`` marker: ``make test-fast`` must not start Ray."""
    unmarked = [item.nodeid for item in items if "head" in item.fixturenames and item.get_closest_marker("ray") is None]
    if unmarked:
        raise pytest.UsageError(
            "these tests use the Ray head but are not marked @pytest.mark.ray: " + ", ".join(unmarked)
        )


HEAD_START_TRIES = 3
"""How many times the Ray head is started before its tests fail (see ``head``)."""


@pytest.fixture(scope="session")
def head():
    """A Ray head on 127.0.0.1 with token authentication, started and stopped (by its process id) here.

    The head is ready once its dashboard answers and its Ray Client server listens. That server
    starts beside the raylet and exits when the raylet has not registered within 30 s, which happens
    on a loaded machine; ``ray start --block`` then takes the whole head down, and a driver connected
    to it dies with it (it once crashed a pytest-xdist worker). A head that goes down while starting
    is started again, up to ``HEAD_START_TRIES`` times.
    """
    env = dict(os.environ, RAY_AUTH_TOKEN=secrets.token_hex(32), PATH=BIN + os.pathsep + os.environ["PATH"])
    env.pop("RAY_ADDRESS", None)
    for attempt in range(HEAD_START_TRIES):
        port, dashboard, client = free_port(), free_port(), free_port()
        temp_dir = tempfile.mkdtemp(prefix="ray", dir="/tmp")
        process = subprocess.Popen(
            [
                os.path.join(BIN, "ray"),
                "start",
                "--head",
                "--block",
                "--node-ip-address",
                "127.0.0.1",
                "--port",
                str(port),
                "--dashboard-host",
                "127.0.0.1",
                "--dashboard-port",
                str(dashboard),
                "--ray-client-server-port",
                str(client),
                "--num-cpus",
                "4",
                "--temp-dir",
                temp_dir,
                "--disable-usage-stats",
                *node_ports(),
            ],
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        try:
            wait_for_http(f"http://127.0.0.1:{dashboard}/api/version", process, 120, "the Ray head")
            wait_for_port(client, process, 120, "the Ray head's client server")
            break
        except RuntimeError:
            stop_process(process)
            shutil.rmtree(temp_dir, ignore_errors=True)
            if attempt == HEAD_START_TRIES - 1:
                raise
    try:
        yield {"address": f"127.0.0.1:{port}", "dashboard": f"http://127.0.0.1:{dashboard}", "env": env}
    finally:
        stop_process(process)
        shutil.rmtree(temp_dir, ignore_errors=True)


@pytest.fixture
def connected(head):
    """This test process as a Ray driver on the head."""
    token = os.environ.get("RAY_AUTH_TOKEN")
    os.environ["RAY_AUTH_TOKEN"] = head["env"]["RAY_AUTH_TOKEN"]
    import ray

    ray.init(address=head["address"], log_to_driver=False, _node_ip_address="127.0.0.1")
    try:
        yield head
    finally:
        ray.shutdown()
        if token is None:
            os.environ.pop("RAY_AUTH_TOKEN", None)
        else:
            os.environ["RAY_AUTH_TOKEN"] = token
