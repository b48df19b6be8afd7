"""Tournaments played in the background: a bounded job runner on ``concurrent.futures``.

Each job is a future of a thread pool as wide as the jobs allowed at once; its state is read from
the future (running, done, cancelled, failed), ``wait`` is the future's own wait, and a cancel sets
the job's stop flag, which the tournament's matches poll between control steps (a running match
cannot be interrupted otherwise), then waits for the future to end.
"""

from __future__ import annotations

import concurrent.futures
import threading
import uuid
from collections.abc import Callable

from league.arrays import short
from league.match import MatchCancelled
from services.requests import RequestError

MAX_FINISHED_JOBS = 1000
"""Finished jobs kept for GET /api/tournaments/{job}; older ones are forgotten."""


class JobRunner:
    """At most ``max_running`` jobs at once; each job's description, future and stop flag, by id."""

    def __init__(self, max_running: int, keep_finished: int = MAX_FINISHED_JOBS):
        self.max_running = int(max_running)
        self.keep_finished = int(keep_finished)
        self._pool = concurrent.futures.ThreadPoolExecutor(max_workers=self.max_running, thread_name_prefix="job")
        self._lock = threading.Lock()
        self._jobs: dict[str, tuple[dict, concurrent.futures.Future, threading.Event]] = {}

    def submit(self, description: dict, work: Callable[[Callable[[], bool]], dict]) -> str:
        """Start ``work(should_stop)`` in the background; returns the job's id. ``work`` returns what the
        finished job reports beside ``description``; ``MatchCancelled`` from it means it stopped when asked.
        Refused (429) while ``max_running`` jobs run."""
        job = uuid.uuid4().hex[:12]
        stop = threading.Event()
        with self._lock:
            running = sum(not future.done() for _, future, _ in self._jobs.values())
            if running >= self.max_running:
                raise RequestError(
                    f"{running} tournaments are running, the most at once (--limit-jobs "
                    f"{self.max_running}): wait for one to end, or cancel one",
                    status=429,
                )
            finished = [j for j, (_, future, _) in self._jobs.items() if future.done()]
            for old in finished[: max(0, len(finished) - self.keep_finished)]:
                del self._jobs[old]
            self._jobs[job] = ({"job": job, **description}, self._pool.submit(work, stop.is_set), stop)
        return job

    def _entry(self, job: str):
        with self._lock:
            if job not in self._jobs:
                raise RequestError(f"unknown tournament job {short(job)}", status=404)
            return self._jobs[job]

    def job(self, job: str) -> dict:
        """The job's description and state; when done, what it reported; when it failed, why."""
        description, future, _ = self._entry(job)
        return {**description, **self._outcome(future)}

    @staticmethod
    def _outcome(future: concurrent.futures.Future) -> dict:
        if not future.done():
            return {"state": "running"}
        error = future.exception()
        if error is None:
            return {"state": "done", **future.result()}
        if isinstance(error, MatchCancelled):
            return {"state": "cancelled", "error": str(error)}
        return {"state": "failed", "error": f"{type(error).__name__}: {error}"}

    def jobs(self) -> list[dict]:
        """Every job kept, without the finished ones' results."""
        with self._lock:
            entries = list(self._jobs.values())
        return [{**d, **{k: v for k, v in self._outcome(f).items() if k != "results"}} for d, f, _ in entries]

    def wait(self, job: str, timeout: float = 600.0) -> dict:
        """Block until the job is no longer running (for scripts and tests); ``TimeoutError`` after ``timeout``."""
        _, future, _ = self._entry(job)
        done, _ = concurrent.futures.wait([future], timeout=timeout)
        if not done:
            raise TimeoutError(f"tournament job {job} still running after {timeout} s")
        return self.job(job)

    def cancel(self, job: str, timeout: float = 60.0) -> dict:
        """Stop a running job (its matches are abandoned, nothing of it is stored); returns its state."""
        _, future, stop = self._entry(job)
        if future.done():
            raise RequestError(f"tournament job {job} is {self._outcome(future)['state']}, not running", status=409)
        stop.set()
        return self.wait(job, timeout)
