"""The run lease: one trainer at a time writes a run.

A trainer takes the lease of its run (``RunLease``: ``<run>/owner.json``, renewed by a thread
while held) before it writes anything, and the store checks it before each write into the run, so
that a second trainer of the same run, on this machine or another, is refused with
``RunBusyError`` naming the holder, and a trainer that lost its lease stops before it writes.

The lease is apart from ``league.store`` because it is a protocol of its own (lock or settle, claim,
check, renew, lapse) with its own timings, written on top of the store's raw reads and writes; the
store imports it, and it imports nothing of the store but, for its type hints, the name
``LeagueStore``.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import math
import os
import socket
import threading
import time
import uuid
from typing import TYPE_CHECKING

from league.arrays import CheckpointError

if TYPE_CHECKING:
    from league.store import LeagueStore


class RunBusyError(RuntimeError):
    """Another process holds the run's lease: it is training the run now."""

    def __init__(self, message: str, run_id: str):
        super().__init__(message)
        self.run_id = run_id
        """The run another process holds."""

    def __reduce__(self):  # so that it crosses a process boundary (Ray) whole
        return RunBusyError, (str(self), self.run_id)


LEASE_SECONDS = 60.0
"""A lease not renewed for this long has lapsed (its holder renews it every quarter of this)."""
LEASE_SETTLE_SECONDS = 0.25
"""On S3, after claiming a lease, wait at least this long (and twice the claim's write) and read it back, so
that of two claims at once one gives way."""


def _process_alive(pid) -> bool:
    if isinstance(pid, bool) or not isinstance(pid, int) or pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # someone else's process
    return True


class RunLease:
    """The right to write one run: ``<run>/owner.json``, renewed while held, checked before each write.

    Claims and renewals are decided from the owner file under a lock where the store can lock:

    - **local store**: the claim (read the owner, decide, write) and every renewal (check the token,
      rewrite) hold an exclusive ``flock`` on ``<run>/owner.lock``, so two claims cannot interleave
      however slow their writes, and a holder that was paused and resumes finds the new owner's token
      under the lock and stops, instead of writing its own back;
    - **S3** (neither pyarrow's S3 filesystem nor every S3-compatible server offers a lock or an atomic
      create-if-absent): the trainer writes its random token, waits at least twice as long as that write
      took (and ``LEASE_SETTLE_SECONDS``), and reads it back: of two claims at once, the one written last
      wins and the other is refused. A renewal checks the token, then writes: a holder paused exactly
      between the two can still write its claim back once (docs/security.md says what is not guaranteed).

    Every write the store makes into the run first checks that the owner file still holds this
    lease's token (``check``), so a trainer that lost the run stops before its next write. Ages come
    from the store's clock: the owner file's modification time against that of a probe the claimant
    writes (a host whose clock is off neither takes a live lease nor blocks a lapsed one). A lease
    lapses when it was not renewed for ``seconds``, or at once when its holder was a process of this
    host that is gone (a trainer killed before it saved anything does not block the run).
    """

    def __init__(self, store: "LeagueStore", run_id: str, seconds: float = LEASE_SECONDS):
        self.store, self.run_id, self.seconds = store, run_id, float(seconds)
        self.folder = store.run_path(run_id)
        self.path = f"{self.folder}/owner.json"
        self.token = uuid.uuid4().hex
        self.lost: dict | None = None
        """The holder that took the run over, once seen."""
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # --- the owner file and the store's clock ---------------------------------------------------
    def _holder(self, aged: bool = False) -> dict | None:
        """The owner file's content, with ``aged`` its age by the store's clock (``age``, seconds); None when
        there is none (a damaged one counts as a lapsed lease)."""
        try:
            holder = json.loads(self.store.read_bytes(self.path))
        except CheckpointError:
            return None
        except ValueError:
            return {"token": None, "age": math.inf}
        if not isinstance(holder, dict):
            return {"token": None, "age": math.inf}
        if aged:
            holder["age"] = self._age(self.path)
        return holder

    def _modified(self, path: str) -> float | None:
        info = self.store.fs.get_file_info(path)
        return None if info.mtime_ns is None else info.mtime_ns / 1e9

    def _age(self, path: str) -> float:
        """How long ago ``path`` was written, by the store's clock: a probe written now against its time."""
        written = self._modified(path)
        if written is None:
            return 0.0
        probe = f"{self.folder}/.clock-{self.token}"
        self.store.fs.create_dir(self.folder, recursive=True)
        with self.store.fs.open_output_stream(probe):  # written directly: no temporary another claim could clear
            pass
        now = self._modified(probe)
        try:
            self.store.fs.delete_file(probe)
        except (FileNotFoundError, OSError):
            pass
        return 0.0 if now is None else max(0.0, now - written)

    def _write_claim(self) -> float:
        """Write this lease's owner file; returns the seconds the write took."""
        begin = time.monotonic()
        mine = {
            "token": self.token,
            "host": socket.gethostname(),
            "pid": os.getpid(),
            "renewed": time.time(),
            "seconds": self.seconds,
        }
        self.store.put_bytes(self.path, json.dumps(mine).encode())
        return time.monotonic() - begin

    @contextlib.contextmanager
    def _locked(self):
        """The run's claim lock: an exclusive flock on a local store (waiting at most a quarter of the lease);
        nothing on S3."""
        if not self.store.is_local:
            yield
            return
        os.makedirs(self.folder, exist_ok=True)
        with open(f"{self.folder}/owner.lock", "a+b") as lock:
            deadline = time.monotonic() + self.seconds / 4
            while True:
                try:
                    fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    break
                except BlockingIOError:
                    if time.monotonic() > deadline:
                        raise RunBusyError(
                            f"run {self.run_id!r}: its lease lock ({self.folder}/owner.lock) was held "
                            f"for {self.seconds / 4:.0f} s by another process",
                            self.run_id,
                        ) from None
                    time.sleep(0.01)
            try:
                yield
            finally:
                fcntl.flock(lock, fcntl.LOCK_UN)

    def _lapsed(self, holder: dict) -> bool:
        """Not renewed within the holder's own lease (``seconds`` in its file; this one's for older files), or
        held by a process of this host that is gone."""
        seconds = holder.get("seconds")
        seconds = seconds if isinstance(seconds, (int, float)) and 0 < seconds < math.inf else self.seconds
        if holder["age"] > seconds:
            return True
        return holder.get("host") == socket.gethostname() and not _process_alive(holder.get("pid"))

    def _busy(self, holder: dict, what: str) -> RunBusyError:
        age = f", lease renewed {holder['age']:.0f} s ago" if "age" in holder else ""
        return RunBusyError(
            f"run {self.run_id!r} {what} another trainer (process {holder.get('pid')} on {holder.get('host')}"
            f"{age}, in {self.path}); wait for it to stop, or choose another --run-id "
            f"(a lease not renewed for {self.seconds:.0f} s lapses)",
            self.run_id,
        )

    # --- claim, check, renew, release -------------------------------------------------------------
    def acquire(self) -> "RunLease":
        with self._locked():
            holder = self._holder(aged=True)
            if holder is not None and holder.get("token") != self.token and not self._lapsed(holder):
                raise self._busy(holder, "is being trained by")
            took = self._write_claim()
            if not self.store.is_local:  # no lock: let a slower claim written at the same moment land, then look
                time.sleep(max(LEASE_SETTLE_SECONDS, 2.0 * took))
                holder = self._holder()
                if holder is None or holder.get("token") != self.token:
                    raise self._busy(holder or {}, "was claimed at the same moment by")
        self.store.leases[self.folder] = self
        self._thread = threading.Thread(target=self._renew, name=f"lease-{self.run_id}", daemon=True)
        self._thread.start()
        return self

    def check(self) -> None:
        """Raise ``RunBusyError`` if another trainer holds the run now (an absent owner file is claimed again)."""
        if self.lost is None:
            holder = self._holder()
            if holder is None:
                self._write_claim()
            elif holder.get("token") != self.token:
                self.lost = holder
        if self.lost is not None:
            raise self._busy(self.lost, "was taken over by")

    def renew(self) -> None:
        """Check the token and rewrite the owner file (under the claim lock on a local store)."""
        with self._locked():
            self.check()
            self._write_claim()

    def _renew(self) -> None:
        while not self._stop.wait(self.seconds / 4):
            try:
                self.renew()
            except RunBusyError:
                if self.lost is not None:
                    return  # taken over: every later write is refused by check()
            except Exception:  # noqa: BLE001 - the store failed for a moment: renewed at the next beat
                pass

    def release(self) -> None:
        """Stop renewing and remove the owner file if it is still this lease's."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=30)
        self.store.leases.pop(self.folder, None)
        with self._locked():
            holder = self._holder()
            if holder is not None and holder.get("token") == self.token:
                try:
                    self.store.fs.delete_file(self.path)
                except FileNotFoundError:
                    pass
