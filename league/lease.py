"""The run lease: one trainer at a time writes a run.

A trainer takes the lease of its run (``RunLease``: ``<run>/owner.json``, renewed by a thread
while held) before it writes anything, and the store checks it before each write into the run, so
that a second trainer of the same run, on this machine or another, is refused with
``RunBusyError`` naming the holder, and a trainer that lost its lease stops before it writes.

The lease is apart from ``league.store`` because it is a protocol of its own (claim, settle, read
back, renew, lapse) with its own timings, written on top of the store's raw reads and writes; the
store imports it, and it imports nothing of the store but, for its type hints, the name
``LeagueStore``.
"""

from __future__ import annotations

import json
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
"""After claiming a lease, wait this long and read it back, so that of two claims at once one gives way."""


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

    Neither pyarrow's S3 filesystem nor every S3-compatible server offers an atomic
    create-if-absent, so the same protocol serves both filesystems: a trainer claims the run by
    writing its random token into the owner file, waits a moment, and reads it back (of two claims
    at once, the one written last wins and the other is refused); while it holds the lease a
    thread renews it, and every write the store makes into the run first checks that the owner
    file still holds its token, so a trainer that lost the run stops before it writes. A lease
    lapses when it is not renewed for ``seconds``, or at once when its holder was a process of
    this host that is gone (a trainer killed before it saved anything does not block the run).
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

    def _holder(self) -> dict | None:
        """The owner file's content; None when there is none (a damaged one counts as a lapsed lease)."""
        try:
            holder = json.loads(self.store.read_bytes(self.path))
        except CheckpointError:
            return None
        except ValueError:
            return {"token": None, "renewed": 0.0}
        if not isinstance(holder, dict) or not isinstance(holder.get("renewed"), (int, float)):
            return {"token": None, "renewed": 0.0}
        return holder

    def _claim(self) -> None:
        mine = {"token": self.token, "host": socket.gethostname(), "pid": os.getpid(), "renewed": time.time()}
        self.store.put_bytes(self.path, json.dumps(mine).encode())

    def _lapsed(self, holder: dict) -> bool:
        if time.time() - holder["renewed"] > self.seconds:
            return True
        return holder.get("host") == socket.gethostname() and not _process_alive(holder.get("pid"))

    def _busy(self, holder: dict, what: str) -> RunBusyError:
        age = time.time() - holder["renewed"]
        return RunBusyError(
            f"run {self.run_id!r} {what} another trainer (process {holder.get('pid')} on {holder.get('host')}, "
            f"lease renewed {age:.0f} s ago, in {self.path}); wait for it to stop, or choose another --run-id "
            f"(a lease not renewed for {self.seconds:.0f} s lapses)", self.run_id)

    def acquire(self) -> "RunLease":
        holder = self._holder()
        if holder is not None and holder.get("token") != self.token and not self._lapsed(holder):
            raise self._busy(holder, "is being trained by")
        self._claim()
        time.sleep(LEASE_SETTLE_SECONDS)
        holder = self._holder()
        if holder is None or holder.get("token") != self.token:
            raise self._busy(holder or {"renewed": time.time()}, "was claimed at the same moment by")
        self.store.leases[self.folder] = self
        self._thread = threading.Thread(target=self._renew, name=f"lease-{self.run_id}", daemon=True)
        self._thread.start()
        return self

    def check(self) -> None:
        """Raise ``RunBusyError`` if another trainer holds the run now (an absent owner file is claimed again)."""
        if self.lost is None:
            holder = self._holder()
            if holder is None:
                self._claim()
            elif holder.get("token") != self.token:
                self.lost = holder
        if self.lost is not None:
            raise self._busy(self.lost, "was taken over by")

    def _renew(self) -> None:
        while not self._stop.wait(self.seconds / 4):
            try:
                self.check()
                self._claim()
            except RunBusyError:
                return
            except Exception:  # noqa: BLE001 - the store failed for a moment: renewed at the next beat
                pass

    def release(self) -> None:
        """Stop renewing and remove the owner file if it is still this lease's."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=30)
        self.store.leases.pop(self.folder, None)
        holder = self._holder()
        if holder is not None and holder.get("token") == self.token:
            try:
                self.store.fs.delete_file(self.path)
            except FileNotFoundError:
                pass
