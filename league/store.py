"""The checkpoint store: snapshots and training state of runs, on any ``pyarrow.fs`` filesystem.

A store is addressed by URI: a plain path or ``file://...`` (the local disk), or
``s3://bucket/prefix`` (with ``s3_endpoint`` for an S3-compatible server such as MinIO or moto;
credentials from the usual AWS environment variables). Layout::

    <root>/<run_id>/run.json                            the run's configuration
    <root>/<run_id>/snapshots/step-000000131072.arrow   one per saved stage of training
    <root>/<run_id>/training-state.arrow                everything --resume needs

Every ``.arrow`` file is a self-describing Arrow IPC file, readable with pyarrow alone: one row
per array (columns ``name``, ``dtype``, ``shape``, ``data`` with the raw little-endian bytes),
the schema metadata holding the file's kind, its JSON metadata and a SHA-256 checksum over all
of it. Nothing is ever pickled, so loading a file cannot run code. Files are written atomically:
on a local disk to a temporary name then renamed; on S3 an object appears only once its upload
is complete. A truncated or altered file is refused with ``CheckpointError``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import re
import uuid
from urllib.parse import urlparse

import numpy as np
import pyarrow as pa
import pyarrow.fs as pafs

FORMAT = "sumo-pc-arrays/1"
_SNAPSHOT_NAME = re.compile(r"step-(\d{12})\.arrow")


def add_store_arguments(parser, default: str = "runs") -> None:
    """The command-line flags that address a store: ``--league URI`` and ``--s3-endpoint``."""
    parser.add_argument("--league", default=default,
                        help=f"the store: a folder, file:// or s3:// URI (default: {default})")
    parser.add_argument("--s3-endpoint", default="", help="S3 endpoint (host:port or URL) of an S3-compatible server")


class CheckpointError(Exception):
    """A stored file that is missing, truncated, altered or not one of ours."""


# --- the file format -------------------------------------------------------------------------
def _checksum(kind: str, metadata_json: str, names, dtypes, shapes, blobs) -> str:
    digest = hashlib.sha256()
    for part in (FORMAT, kind, metadata_json):
        digest.update(part.encode())
        digest.update(b"\0")
    for name, dtype, shape, blob in zip(names, dtypes, shapes, blobs):
        digest.update(f"{name}\0{dtype}\0{list(shape)}\0".encode())
        digest.update(blob)
    return digest.hexdigest()


def encode_arrays(arrays: dict[str, np.ndarray], metadata: dict, kind: str) -> bytes:
    """The bytes of an Arrow IPC file holding ``arrays`` and JSON ``metadata``."""
    names, dtypes, shapes, blobs = [], [], [], []
    for name, value in arrays.items():
        array = np.asarray(value, order="C")
        if array.dtype == object:
            raise TypeError(f"array {name!r} has dtype object; only numeric arrays are stored")
        array = array.astype(array.dtype.newbyteorder("<"), copy=False)
        names.append(name)
        dtypes.append(array.dtype.str)
        shapes.append(list(array.shape))
        blobs.append(array.tobytes())
    metadata_json = json.dumps(metadata, sort_keys=True)
    schema = pa.schema(
        [("name", pa.string()), ("dtype", pa.string()), ("shape", pa.list_(pa.int64())), ("data", pa.large_binary())],
        metadata={
            "format": FORMAT,
            "kind": kind,
            "metadata": metadata_json,
            "sha256": _checksum(kind, metadata_json, names, dtypes, shapes, blobs),
            "layout": "one row per array: raw little-endian bytes of `data`, numpy dtype string `dtype`, `shape`",
        },
    )
    table = pa.table([names, dtypes, shapes, blobs], schema=schema)
    sink = pa.BufferOutputStream()
    with pa.ipc.new_file(sink, schema) as writer:
        writer.write_table(table)
    return sink.getvalue().to_pybytes()


def decode_arrays(data: bytes, *, where: str = "file", kind: str | None = None) -> tuple[dict[str, np.ndarray], dict]:
    """Arrays and metadata back from ``encode_arrays``' bytes; ``CheckpointError`` if anything is off."""
    try:
        reader = pa.ipc.open_file(pa.BufferReader(data))
        table = reader.read_all()
    except (pa.ArrowInvalid, pa.ArrowIOError, OSError) as error:
        raise CheckpointError(f"{where}: not a readable Arrow file (truncated or corrupted?): {error}") from None
    meta = {k.decode(): v.decode() for k, v in (table.schema.metadata or {}).items()}
    if meta.get("format") != FORMAT:
        raise CheckpointError(f"{where}: not a {FORMAT} file (format {meta.get('format')!r})")
    if kind is not None and meta.get("kind") != kind:
        raise CheckpointError(f"{where}: holds a {meta.get('kind')!r}, expected a {kind!r}")
    try:
        names = table.column("name").to_pylist()
        dtypes = table.column("dtype").to_pylist()
        shapes = table.column("shape").to_pylist()
        blobs = table.column("data").to_pylist()
    except KeyError as error:
        raise CheckpointError(f"{where}: missing column {error}") from None
    if _checksum(meta["kind"], meta["metadata"], names, dtypes, shapes, blobs) != meta.get("sha256"):
        raise CheckpointError(f"{where}: checksum mismatch: the file was altered or damaged")
    arrays = {}
    for name, dtype, shape, blob in zip(names, dtypes, shapes, blobs):
        array = np.frombuffer(blob, dtype=np.dtype(dtype)).reshape(shape).copy()
        arrays[name] = array
    return arrays, json.loads(meta["metadata"])


# --- the store ---------------------------------------------------------------------------------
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
            fs = pafs.S3FileSystem(endpoint_override=ep.netloc, scheme=ep.scheme,
                                   region=os.environ.get("AWS_DEFAULT_REGION", "us-east-1"),
                                   allow_bucket_creation=True)
            return fs, (parsed.netloc + parsed.path).rstrip("/")
        fs, path = pafs.FileSystem.from_uri(uri)
        return fs, path.rstrip("/")
    try:
        fs, path = pafs.FileSystem.from_uri(uri)
    except (pa.ArrowInvalid, ValueError) as error:
        raise ValueError(f"unsupported store URI {uri!r}: {error}") from None
    return fs, path.rstrip("/")


class LeagueStore:
    """Runs, their snapshots in step order, and their training state, under one URI."""

    def __init__(self, uri: str, s3_endpoint: str = ""):
        self.uri = uri
        self.fs, self.root = open_filesystem(uri, s3_endpoint)
        self.is_local = isinstance(self.fs, pafs.LocalFileSystem)

    # --- paths
    def run_path(self, run_id: str) -> str:
        if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9._-]*", run_id):
            raise ValueError(f"bad run id {run_id!r}: letters, digits, '.', '_' or '-'")
        return f"{self.root}/{run_id}"

    def snapshot_path(self, run_id: str, step: int) -> str:
        return f"{self.run_path(run_id)}/snapshots/step-{int(step):012d}.arrow"

    def training_state_path(self, run_id: str) -> str:
        return f"{self.run_path(run_id)}/training-state.arrow"

    # --- raw files
    def write_bytes(self, path: str, data: bytes) -> None:
        """Write ``data`` to ``path`` atomically: readers see the old file or the whole new one."""
        parent = path.rsplit("/", 1)[0]
        self.fs.create_dir(parent, recursive=True)
        if self.is_local:
            temporary = f"{parent}/.tmp-{uuid.uuid4().hex}"
            try:
                with open(temporary, "wb") as handle:
                    handle.write(data)
                    handle.flush()
                    os.fsync(handle.fileno())  # durable before it becomes visible
                os.replace(temporary, path)
            except BaseException:
                if os.path.exists(temporary):
                    os.remove(temporary)  # a failed write leaves neither a new file nor debris
                raise
        else:
            with self.fs.open_output_stream(path) as stream:
                stream.write(data)

    def read_bytes(self, path: str) -> bytes:
        try:
            with self.fs.open_input_stream(path) as stream:
                return stream.read()
        except FileNotFoundError:
            raise CheckpointError(f"{path}: no such file in the store {self.uri!r}") from None

    def exists(self, path: str) -> bool:
        return self.fs.get_file_info(path).type != pafs.FileType.NotFound

    # --- runs
    def runs(self) -> list[str]:
        """Run ids in the store, sorted."""
        if not self.exists(self.root):
            return []
        infos = self.fs.get_file_info(pafs.FileSelector(self.root))
        return sorted(i.base_name for i in infos if i.type == pafs.FileType.Directory
                      and self.exists(f"{i.path}/run.json"))

    def has_run(self, run_id: str) -> bool:
        return self.exists(f"{self.run_path(run_id)}/run.json")

    def write_run_config(self, run_id: str, config: dict) -> None:
        self.write_bytes(f"{self.run_path(run_id)}/run.json", json.dumps(config, indent=2, sort_keys=True).encode())

    def read_run_config(self, run_id: str) -> dict:
        return json.loads(self.read_bytes(f"{self.run_path(run_id)}/run.json"))

    # --- snapshots
    def save_snapshot(self, run_id: str, step: int, arrays: dict[str, np.ndarray], metadata: dict) -> str:
        path = self.snapshot_path(run_id, step)
        metadata = dict(metadata, run_id=run_id, step=int(step))
        self.write_bytes(path, encode_arrays(arrays, metadata, kind="snapshot"))
        return path

    def snapshots(self, run_id: str) -> list[SnapshotInfo]:
        """The run's snapshots in step order."""
        folder = f"{self.run_path(run_id)}/snapshots"
        if not self.exists(folder):
            return []
        found = []
        for info in self.fs.get_file_info(pafs.FileSelector(folder)):
            match = _SNAPSHOT_NAME.fullmatch(info.base_name)
            if match and info.type == pafs.FileType.File:
                found.append(SnapshotInfo(run_id, int(match.group(1)), info.path))
        return sorted(found, key=lambda s: s.step)

    def load_snapshot(self, run_id: str, step: int | None = None) -> tuple[dict[str, np.ndarray], dict]:
        """Arrays and metadata of the snapshot at ``step`` (default: the latest)."""
        if step is None:
            available = self.snapshots(run_id)
            if not available:
                raise CheckpointError(f"run {run_id!r} has no snapshots in {self.uri!r}")
            step = available[-1].step
        path = self.snapshot_path(run_id, step)
        return decode_arrays(self.read_bytes(path), where=path, kind="snapshot")

    def load_policy(self, run_id: str, step: int | None = None):
        """A snapshot as a ``selfplay.policy.SnapshotPolicy`` that acts."""
        from selfplay.policy import SnapshotPolicy

        arrays, metadata = self.load_snapshot(run_id, step)
        return SnapshotPolicy.from_arrays(arrays, metadata)

    # --- training state
    def save_training_state(self, run_id: str, arrays: dict[str, np.ndarray], metadata: dict) -> str:
        path = self.training_state_path(run_id)
        self.write_bytes(path, encode_arrays(arrays, metadata, kind="training_state"))
        return path

    def load_training_state(self, run_id: str) -> tuple[dict[str, np.ndarray], dict]:
        path = self.training_state_path(run_id)
        return decode_arrays(self.read_bytes(path), where=path, kind="training_state")
