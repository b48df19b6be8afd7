"""Helpers for tests that start servers on 127.0.0.1 (and stop them by their own process ids)."""

import signal
import socket
import subprocess
import time
import urllib.error
import urllib.request


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def node_ports() -> list[str]:
    """``ray start`` flags that give a node free ports where Ray's default is fixed.

    The dashboard agent listens on 52365 by default: with several Ray nodes on one machine (a test's
    head and worker, another user's cluster) only the first gets it, and jobs submitted to a node
    whose agent lost fail with "No available agent to submit job".
    """
    return ["--dashboard-agent-listen-port", str(free_port())]


def stop_process(process: subprocess.Popen, timeout: float = 60) -> None:
    """SIGTERM to a process this test started, then SIGKILL if it has not exited within ``timeout``."""
    process.send_signal(signal.SIGTERM)
    try:
        process.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()


def wait_for_http(url: str, process: subprocess.Popen, timeout: float, what: str) -> None:
    """Return once ``url`` answers (any HTTP status); fail if ``process`` exits or time runs out."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            urllib.request.urlopen(url, timeout=2)
            return
        except urllib.error.HTTPError:
            return  # it answers, if only to ask for credentials: it is up
        except OSError:
            if time.monotonic() > deadline or process.poll() is not None:
                raise RuntimeError(f"{what} did not start")
            time.sleep(0.3)


def wait_for_port(port: int, process: subprocess.Popen, timeout: float, what: str) -> None:
    """Return once 127.0.0.1:``port`` accepts a connection; fail if ``process`` exits or time runs out."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=2).close()
            return
        except OSError:
            if time.monotonic() > deadline or process.poll() is not None:
                raise RuntimeError(f"{what} did not start")
            time.sleep(0.3)


def run_ray_job(command: list[str], env: dict, timeout: float) -> subprocess.CompletedProcess:
    """``ray job submit ...``, tried again while the head's job agent is still starting."""
    deadline = time.monotonic() + 120
    while True:
        done = subprocess.run(command, env=env, capture_output=True, text=True, timeout=timeout)
        if done.returncode == 0 or "No available agent" not in done.stdout + done.stderr:
            return done
        if time.monotonic() > deadline:
            return done
        time.sleep(2)
