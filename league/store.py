"""The checkpoint store: snapshots and training state of runs, on any ``pyarrow.fs`` filesystem.

A store is addressed by URI: a plain path or ``file://...`` (the local disk), or
``s3://bucket/prefix`` (with ``s3_endpoint`` for an S3-compatible server such as MinIO or moto;
credentials from the usual AWS environment variables). Layout::

    <root>/<run_id>/run.json                            the run's configuration
    <root>/<run_id>/snapshots/step-000000131072.arrow   one per saved stage of training
    <root>/<run_id>/training-state.arrow                everything --resume needs
    <root>/<run_id>/owner.json                          the lease of the trainer writing the run

Every ``.arrow`` file is in the checked format of ``league.arrays`` (``encode_arrays``,
``decode_arrays``): this module decides where the files lie and which run and step they must
name, not what their bytes are. Files are written atomically: on a local disk to a temporary name
then renamed; on S3 to a temporary key then copied server-side (an upload cut short would
otherwise still complete, partial). One trainer at a time writes a run (``league.lease.RunLease``),
and removes the temporary files a killed writer left in it.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import stat
import uuid
from collections.abc import Callable, Collection
from urllib.parse import urlparse

import pyarrow as pa
import pyarrow.fs as pafs

from league.arrays import (
    MAX_FILE_BYTES,
    CheckpointError,
    decode_arrays,
    encode_arrays,
    flatten_state,
    short,
    unflatten_state,
)
from league.lease import LEASE_SECONDS, RunLease

_SNAPSHOT_NAME = re.compile(r"step-(\d{12})\.arrow")


def add_store_arguments(parser, default: str = "runs") -> None:
    """The command-line flags that address a store: ``--league URI`` and ``--s3-endpoint``."""
    parser.add_argument(
        "--league", default=default, help=f"the store: a folder, file:// or s3:// URI (default: {default})"
    )
    parser.add_argument("--s3-endpoint", default="", help="S3 endpoint (host:port or URL) of an S3-compatible server")


@dataclasses.dataclass(frozen=True)
class SnapshotInfo:
    run_id: str
    step: int
    path: str


def open_filesystem(uri: str, s3_endpoint: str = "") -> tuple[pafs.FileSystem, str]:
    """A pyarrow filesystem and the root path inside it, for a folder, file:// or s3:// URI."""
    if not uri:
        raise ValueError("the store URI is empty")
    parsed = urlparse(uri)
    if parsed.scheme in ("", "file"):
        path = parsed.path if parsed.scheme == "file" else uri
        return pafs.LocalFileSystem(), os.path.abspath(path)
    if parsed.scheme == "s3":
        if not parsed.netloc:
            raise ValueError(f"S3 URI {uri!r} names no bucket (s3://bucket/prefix)")
        if s3_endpoint:
            endpoint = s3_endpoint if "://" in s3_endpoint else "http://" + s3_endpoint
            ep = urlparse(endpoint)
            fs = pafs.S3FileSystem(
                endpoint_override=ep.netloc,
                scheme=ep.scheme,
                region=os.environ.get("AWS_DEFAULT_REGION", "us-east-1"),
                allow_bucket_creation=True,
            )
            return fs, (parsed.netloc + parsed.path).rstrip("/")
        fs, path = pafs.FileSystem.from_uri(uri)
        return fs, path.rstrip("/")
    try:
        fs, path = pafs.FileSystem.from_uri(uri)
    except (pa.ArrowInvalid, ValueError) as error:
        raise ValueError(f"unsupported store URI {uri!r}: {error}") from None
    return fs, path.rstrip("/")


RUN_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,99}")
"""A run id: 1 to 100 letters, digits, '.', '_' or '-', not starting with a punctuation mark."""
MAX_RUN_CONFIG_BYTES = 2**20
"""The largest run.json read (a run's is about 2 kB): a huge one is refused by its size, not parsed on each listing."""


def write_file_atomically(path: str, data: bytes) -> None:
    """Write a local file so that readers see the old file or the whole new one, durable once visible;
    a failed write leaves neither a new file nor debris."""
    temporary = os.path.join(os.path.dirname(path) or ".", f".tmp-{uuid.uuid4().hex}")
    try:
        with open(temporary, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(temporary, path)
    except BaseException:
        if os.path.exists(temporary):
            os.remove(temporary)
        raise


def check_run_id(run_id) -> str:
    if not isinstance(run_id, str) or not RUN_ID.fullmatch(run_id):
        raise ValueError(f"bad run id {short(run_id)}: 1 to 100 letters, digits, '.', '_' or '-'")
    return run_id


def run_config_value(config: dict, name: str, default=None):
    """The value of the configuration's field ``name`` (a number or a string, not a mapping) in a stored
    ``run.json``, either form: flat (every field at the top level, runs stored before the configuration had
    groups) or nested (each field in its group's object, groups within groups); ``default`` when absent.
    Field names are unique across the groups, so the first one found is the field."""
    value = config.get(name, default)
    if name in config and not isinstance(value, dict):
        return value
    for group in config.values():
        if isinstance(group, dict):
            found = run_config_value(group, name, _ABSENT)
            if found is not _ABSENT:
                return found
    return default


_ABSENT = object()


class LeagueStore:
    """Runs, their snapshots in step order, and their training state, under one URI."""

    def __init__(self, uri: str, s3_endpoint: str = ""):
        self.uri = uri
        self.fs, self.root = open_filesystem(uri, s3_endpoint)
        self.is_local = isinstance(self.fs, pafs.LocalFileSystem)
        if self.is_local and os.path.exists(self.root) and not os.path.isdir(self.root):
            raise ValueError(f"the store {uri!r} is a file, not a folder")
        self.leases: dict[str, RunLease] = {}
        """The runs this store writes, by folder: each write into one first checks its lease."""

    # --- paths
    def run_path(self, run_id: str) -> str:
        return f"{self.root}/{check_run_id(run_id)}"

    def snapshot_path(self, run_id: str, step: int) -> str:
        return f"{self.run_path(run_id)}/snapshots/step-{int(step):012d}.arrow"

    def training_state_path(self, run_id: str) -> str:
        return f"{self.run_path(run_id)}/training-state.arrow"

    # --- raw files
    def write_bytes(self, path: str, data: bytes) -> None:
        """Write ``data`` to ``path`` atomically (readers see the old file or the whole new one).

        Into a run this store holds the lease of, only while it still holds it (``RunBusyError``).
        """
        for folder, lease in list(self.leases.items()):
            if path.startswith(folder + "/"):
                lease.check()
        self.put_bytes(path, data)

    def put_bytes(self, path: str, data: bytes) -> None:
        """``write_bytes`` without the lease check (for the lease's own file)."""
        parent = path.rsplit("/", 1)[0]
        self.fs.create_dir(parent, recursive=True)
        if self.is_local:
            write_file_atomically(path, data)
        else:
            # An S3 upload cut short is still completed when its stream is closed (an empty or partial
            # object): so it goes to a temporary key, then a server-side copy makes the object appear whole.
            temporary = f"{parent}/.tmp-{uuid.uuid4().hex}"
            try:
                with self.fs.open_output_stream(temporary) as stream:
                    stream.write(data)
                self.fs.move(temporary, path)
            except BaseException:
                try:
                    self.fs.delete_file(temporary)
                except OSError:
                    pass
                raise

    def read_bytes(self, path: str, limit: int = MAX_FILE_BYTES) -> bytes:
        """The file's bytes; ``CheckpointError`` when it is missing, is not a regular file (a link, a FIFO, a
        folder: a link may point anywhere on the machine, and opening a FIFO waits for a writer for ever),
        or is larger than ``limit`` bytes: its size is checked before it is opened (a sparse file of 2 GiB
        costs a stat, not a gigabyte read), and the read stops past the limit (a file that grew meanwhile)."""
        size = self.check_regular_file(path)
        if size > limit:
            raise CheckpointError(f"{path}: {size:,} bytes, larger than the {limit:,} bytes such a file may hold")
        try:
            with self.fs.open_input_stream(path) as stream:
                data = stream.read(limit + 1)
        except FileNotFoundError:
            raise CheckpointError(f"{path}: no such file in the store {self.uri!r}") from None
        if len(data) > limit:
            raise CheckpointError(f"{path}: larger than the {limit:,} bytes such a file may hold")
        return data

    def check_regular_file(self, path: str) -> int:
        """``path``'s size in bytes; ``CheckpointError`` unless it is a regular file of the store (not a link,
        a FIFO, a folder)."""
        if self.is_local:  # not followed through links: the file itself must be a regular one
            try:
                info = os.lstat(path)
            except FileNotFoundError:
                raise CheckpointError(f"{path}: no such file in the store {self.uri!r}") from None
            regular, size = stat.S_ISREG(info.st_mode), info.st_size
        else:
            info = self.fs.get_file_info(path)
            if info.type == pafs.FileType.NotFound:
                raise CheckpointError(f"{path}: no such file in the store {self.uri!r}")
            regular, size = info.type == pafs.FileType.File, info.size
        if not regular:
            raise CheckpointError(f"{path}: not a regular file (a link, a FIFO or a folder), not read")
        return int(size)

    def is_regular_file(self, path: str) -> bool:
        try:
            self.check_regular_file(path)
        except CheckpointError:
            return False
        return True

    def exists(self, path: str) -> bool:
        return self.fs.get_file_info(path).type != pafs.FileType.NotFound

    def remove_debris(self, run_id: str) -> list[str]:
        """Delete the temporary files a killed writer left in a run's folders (its partial writes and the lease's
        clock probes; call with the run's lease held)."""
        removed = []
        for folder in (self.run_path(run_id), f"{self.run_path(run_id)}/snapshots"):
            if self.exists(folder):
                for info in self.fs.get_file_info(pafs.FileSelector(folder)):
                    if info.base_name.startswith((".tmp-", ".clock-")) and info.type == pafs.FileType.File:
                        self.fs.delete_file(info.path)
                        removed.append(info.path)
        return removed

    # --- runs
    def runs(self, problems: list[str] | None = None) -> list[str]:
        """Run ids in the store, sorted.

        A folder holding a ``run.json`` under a name that is not a run id is skipped, and said in
        ``problems`` when given: one bad entry must not hide the others.
        """
        if not self.exists(self.root):
            return []
        found = []
        for info in self.fs.get_file_info(pafs.FileSelector(self.root)):
            if info.type != pafs.FileType.Directory or not self.exists(f"{info.path}/run.json"):
                continue
            if RUN_ID.fullmatch(info.base_name):
                found.append(info.base_name)
            elif problems is not None:
                problems.append(f"{info.path}: skipped, {short(info.base_name)} is not a run id")
        return sorted(found)

    def has_run(self, run_id: str) -> bool:
        return self.exists(f"{self.run_path(run_id)}/run.json")

    def write_run_config(self, run_id: str, config: dict) -> None:
        self.write_bytes(f"{self.run_path(run_id)}/run.json", json.dumps(config, indent=2, sort_keys=True).encode())

    def read_run_config(self, run_id: str) -> dict:
        path = f"{self.run_path(run_id)}/run.json"
        try:
            config = json.loads(self.read_bytes(path, limit=MAX_RUN_CONFIG_BYTES))
        except (ValueError, RecursionError):
            raise CheckpointError(f"{path}: not valid JSON") from None
        if not isinstance(config, dict):
            raise CheckpointError(f"{path}: not a JSON object")
        return config

    def open_run(
        self,
        run_id: str,
        config: dict,
        *,
        resume: bool,
        may_change: Callable[[dict], Collection[str]],
        stored_fields: Callable[[dict], dict] = dict,
    ) -> tuple[RunLease, bool]:
        """Check that the run may start (new) or continue (``resume``), then take its lease.

        A new run must not exist; a resumed one must exist, with the stored configuration equal to
        ``config`` (a flat {field: value}) but for the fields ``may_change(stored configuration)`` names
        (some fields may change only together with others), and a training state if it has snapshots.
        ``stored_fields`` reads a stored ``run.json`` into ``config``'s form (the keys it holds).
        Returns the lease and whether a training state is there to continue from.
        """
        saved_state = self.exists(self.training_state_path(run_id))
        if resume:
            if not self.has_run(run_id):
                raise FileNotFoundError(f"--resume: run {run_id!r} is not in the league {self.uri!r}")
            stored = stored_fields(self.read_run_config(run_id))
            allowed = may_change(stored)
            changed = [k for k in config if k not in allowed and k in stored and stored[k] != config[k]]
            if changed:
                detail = ", ".join(f"{k}: stored {stored.get(k)!r}, asked {config[k]!r}" for k in changed)
                raise ValueError(f"--resume: the run {run_id!r} was made with other settings ({detail})")
            if not saved_state and self.snapshots(run_id):
                raise CheckpointError(
                    f"--resume: run {run_id!r} has snapshots but no training state "
                    f"({self.training_state_path(run_id)} is missing): remove the folder "
                    f"{self.run_path(run_id)} to start it again, or choose another --run-id"
                )
        elif self.has_run(run_id):
            saved_nothing = (
                ""
                if saved_state or self.snapshots(run_id)
                else (" (it stopped before its first save: --resume starts it from the beginning)")
            )
            raise FileExistsError(
                f"run {run_id!r} already exists in the league {self.uri!r}{saved_nothing}: "
                "pass --resume to continue it, or choose another --run-id"
            )
        return self.lease_run(run_id), saved_state

    def lease_run(self, run_id: str, seconds: float = LEASE_SECONDS) -> RunLease:
        """Take the run's lease (``RunBusyError`` if another trainer holds it), and clear a killed writer's debris."""
        lease = RunLease(self, run_id, seconds).acquire()
        self.remove_debris(run_id)
        return lease

    # --- snapshots
    def save_snapshot(self, run_id: str, step: int, state: dict, metadata: dict) -> str:
        """Write a nested state (``flatten_state``) and its JSON metadata as the run's snapshot at ``step``."""
        path = self.snapshot_path(run_id, step)
        metadata = dict(metadata, run_id=run_id, step=int(step))
        self.write_bytes(path, encode_arrays(flatten_state(state), metadata, kind="snapshot"))
        return path

    def snapshots(self, run_id: str) -> list[SnapshotInfo]:
        """The run's snapshots in step order."""
        folder = f"{self.run_path(run_id)}/snapshots"
        if not self.exists(folder):
            return []
        found = []
        for info in self.fs.get_file_info(pafs.FileSelector(folder)):
            match = _SNAPSHOT_NAME.fullmatch(info.base_name)
            if match and info.type == pafs.FileType.File and self.is_regular_file(info.path):
                found.append(SnapshotInfo(run_id, int(match.group(1)), info.path))
        return sorted(found, key=lambda s: s.step)

    def _snapshot_step(self, run_id: str, step: int | None) -> int:
        if step is not None:
            return step
        available = self.snapshots(run_id)
        if not available:
            raise CheckpointError(f"run {run_id!r} has no snapshots in {self.uri!r}")
        return available[-1].step

    def load_snapshot(self, run_id: str, step: int | None = None) -> tuple[dict, dict]:
        """Nested state and metadata of the snapshot at ``step`` (default: the latest).

        Its metadata must name this run and step: a snapshot copied into another run's folder, or
        renamed, is refused rather than played under a name that is not its own.
        """
        step = self._snapshot_step(run_id, step)
        path = self.snapshot_path(run_id, step)
        arrays, metadata = decode_arrays(self.read_bytes(path), where=path, kind="snapshot")
        if metadata.get("run_id") != run_id or metadata.get("step") != step:
            raise CheckpointError(
                f"{path}: holds run {short(metadata.get('run_id'))} at step "
                f"{short(metadata.get('step'))}, not run {run_id!r} at step {step} "
                "(copied or renamed from elsewhere?)"
            )
        return unflatten_state(arrays, path), metadata

    # --- training state
    def save_training_state(self, run_id: str, state: dict, metadata: dict) -> str:
        """Write a nested state (``flatten_state``) and its JSON metadata as the run's training state."""
        path = self.training_state_path(run_id)
        self.write_bytes(
            path, encode_arrays(flatten_state(state), dict(metadata, run_id=run_id), kind="training_state")
        )
        return path

    def load_training_state(self, run_id: str) -> tuple[dict, dict]:
        """Nested state and metadata of the run's training state."""
        path = self.training_state_path(run_id)
        arrays, metadata = decode_arrays(self.read_bytes(path), where=path, kind="training_state")
        if metadata.get("run_id", run_id) != run_id:
            raise CheckpointError(
                f"{path}: holds the training state of run {short(metadata.get('run_id'))}, "
                f"not of {run_id!r} (copied from elsewhere?)"
            )
        return unflatten_state(arrays, path), metadata
