"""The checkpoint store: snapshots and training state of runs, on any ``pyarrow.fs`` filesystem.

A store is addressed by URI: a plain path or ``file://...`` (the local disk), or
``s3://bucket/prefix`` (with ``s3_endpoint`` for an S3-compatible server such as MinIO or moto;
credentials from the usual AWS environment variables). Layout::

    <root>/<run_id>/run.json                            the run's configuration
    <root>/<run_id>/snapshots/step-000000131072.arrow   one per saved stage of training
    <root>/<run_id>/training-state.arrow                everything --resume needs
    <root>/<run_id>/owner.json                          the lease of the trainer writing the run

Every ``.arrow`` file is a self-describing Arrow IPC file, readable with pyarrow alone: one row
per array (columns ``name``, ``dtype``, ``shape``, ``data`` with the raw little-endian bytes),
the schema metadata holding the file's kind, its JSON metadata and a SHA-256 checksum of that
content, and the footer's metadata a SHA-256 of every byte of the file. Nothing is ever pickled,
so loading a file cannot run code. Reading checks everything before using it (``decode_arrays``):
a truncated, altered, foreign or crafted file is refused with ``CheckpointError`` naming it, and
one flipped byte anywhere is caught by the whole-file digest. Files are written atomically: on a
local disk to a temporary name then renamed; on S3 to a temporary key then copied server-side
(an upload cut short would otherwise still complete, partial). One trainer at a time writes a run
(``RunLease``), and removes the temporary files a killed writer left in it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import hmac
import json
import math
import os
import re
import socket
import stat
import struct
import threading
import time
import uuid
from collections.abc import Callable, Collection
from urllib.parse import urlparse

import numpy as np
import pyarrow as pa
import pyarrow.fs as pafs

FORMAT = "sumo-pc-arrays/2"
_SNAPSHOT_NAME = re.compile(r"step-(\d{12})\.arrow")


def add_store_arguments(parser, default: str = "runs") -> None:
    """The command-line flags that address a store: ``--league URI`` and ``--s3-endpoint``."""
    parser.add_argument("--league", default=default,
                        help=f"the store: a folder, file:// or s3:// URI (default: {default})")
    parser.add_argument("--s3-endpoint", default="", help="S3 endpoint (host:port or URL) of an S3-compatible server")


class CheckpointError(Exception):
    """A stored file that is missing, truncated, altered or not one of ours."""


# --- nested state and the names of its arrays ----------------------------------------------------
PATH_SEPARATOR = "/"
"""Joins the keys of a nested state into the name of one stored array: ``optim/0/3/exp_avg``."""


def flatten_state(state: dict, prefix: str = "") -> dict[str, np.ndarray]:
    """A nested state (dicts of dicts of arrays, string keys) as one array per path, e.g. ``{"a/b": x}``.

    The stored files name their arrays this way, so that a file stays readable with pyarrow alone;
    components of the trainer only ever see the nested form.
    """
    flat = {}
    for key, value in state.items():
        if not isinstance(key, str) or not key or PATH_SEPARATOR in key:
            raise ValueError(f"state key {key!r} (under {prefix or 'the top'!r}) must be a non-empty string "
                             f"without {PATH_SEPARATOR!r}")
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            flat.update(flatten_state(value, name + PATH_SEPARATOR))
        else:
            flat[name] = value
    return flat


def unflatten_state(arrays: dict[str, np.ndarray], where: str = "file") -> dict:
    """The nested state back from ``flatten_state``'s names; ``CheckpointError`` when two names collide."""
    state: dict = {}
    for name, value in arrays.items():
        *folders, leaf = name.split(PATH_SEPARATOR)
        node = state
        for folder in folders:
            node = node.setdefault(folder, {})
            if not isinstance(node, dict):
                raise CheckpointError(f"{where}: array {short(name)} lies under another array's name")
        if leaf in node or not leaf:
            raise CheckpointError(f"{where}: array name {short(name)} is empty or collides with another")
        node[leaf] = value
    return state


# --- the file format -------------------------------------------------------------------------
FORMATS_READ = ("sumo-pc-arrays/1", FORMAT)
"""Formats this code reads: /1 files (before the whole-file digest) are checked by their content checksum alone."""
FILE_DIGEST_KEY = b"file_sha256"
"""Key, in the file footer's metadata, of the SHA-256 of every byte of the file (the digest itself read as zeros)."""
MAX_FILE_BYTES = 2**30
"""The largest file the store writes or reads (a paper-sized snapshot is ~0.4 MB, its training state
a few MB; the largest networks ``selfplay.config`` allows make training states of ~0.9 GB)."""
MAX_ARRAYS = 10_000
"""The most arrays one file may hold."""
_COLUMNS = pa.schema([("name", pa.string()), ("dtype", pa.string()), ("shape", pa.list_(pa.int64())),
                      ("data", pa.large_binary())])
_DTYPES = frozenset(np.dtype(t).newbyteorder("<").str for t in (
    np.bool_, np.int8, np.int16, np.int32, np.int64, np.uint8, np.uint16, np.uint32, np.uint64,
    np.float16, np.float32, np.float64, np.complex64, np.complex128))
"""The numpy dtypes a file may declare (little-endian numbers only: nothing else can be built from raw bytes)."""


def _checksum(kind: str, metadata_json: str, names, dtypes, shapes, blobs, fmt: str = FORMAT) -> str:
    """SHA-256 of the content: format, kind, metadata and every array (what a pyarrow-only reader can check)."""
    digest = hashlib.sha256()
    for part in (fmt, kind, metadata_json):
        digest.update(part.encode())
        digest.update(b"\0")
    for name, dtype, shape, blob in zip(names, dtypes, shapes, blobs):
        digest.update(f"{name}\0{dtype}\0{list(shape)}\0".encode())
        digest.update(blob)
    return digest.hexdigest()


def _file_digest(data: bytes, at: int) -> str:
    """SHA-256 of ``data`` with the 64 bytes at ``at`` (where the digest is kept) read as ASCII zeros."""
    digest = hashlib.sha256()
    digest.update(memoryview(data)[:at])
    digest.update(b"0" * 64)
    digest.update(memoryview(data)[at + 64:])
    return digest.hexdigest()


def seal_ipc_file(table: pa.Table, options: pa.ipc.IpcWriteOptions | None = None) -> bytes:
    """The bytes of an Arrow IPC file of ``table``, its footer holding the digest of all its bytes.

    The footer is written with a random placeholder where the digest goes; the digest is taken
    with those 64 bytes read as zeros, then written over the placeholder (same length, so no
    offset moves). A reader finds it in the footer's metadata and checks it the same way.
    """
    placeholder = uuid.uuid4().hex + uuid.uuid4().hex
    sink = pa.BufferOutputStream()
    with pa.ipc.new_file(sink, table.schema, options=options,
                         metadata={FILE_DIGEST_KEY: placeholder.encode()}) as writer:
        writer.write_table(table)
    data = bytearray(sink.getvalue().to_pybytes())
    at = data.rfind(placeholder.encode())
    if at < 0 or data.find(placeholder.encode()) != at:
        raise RuntimeError("the digest placeholder is not once in the Arrow file")  # pyarrow changed its layout
    data[at:at + 64] = _file_digest(bytes(data), at).encode()
    return bytes(data)


def encode_arrays(arrays: dict[str, np.ndarray], metadata: dict, kind: str) -> bytes:
    """The bytes of an Arrow IPC file holding ``arrays`` and JSON ``metadata``."""
    if len(arrays) > MAX_ARRAYS:
        raise ValueError(f"{len(arrays)} arrays: a file holds at most {MAX_ARRAYS}")
    names, dtypes, shapes, blobs = [], [], [], []
    for name, value in arrays.items():
        array = np.asarray(value, order="C")
        if array.dtype == object:
            raise TypeError(f"array {name!r} has dtype object; only numeric arrays are stored")
        array = array.astype(array.dtype.newbyteorder("<"), copy=False)
        if array.dtype.str not in _DTYPES:
            raise TypeError(f"array {name!r} has dtype {array.dtype}; only numbers and booleans are stored")
        names.append(name)
        dtypes.append(array.dtype.str)
        shapes.append(list(array.shape))
        blobs.append(array.tobytes())
    metadata_json = json.dumps(metadata, sort_keys=True)
    schema = _COLUMNS.with_metadata({
        "format": FORMAT,
        "kind": kind,
        "metadata": metadata_json,
        "sha256": _checksum(kind, metadata_json, names, dtypes, shapes, blobs),
        "layout": "one row per array: raw little-endian bytes of `data`, numpy dtype string `dtype`, `shape`; "
                  "the footer's file_sha256: SHA-256 of the whole file with those 64 bytes read as '0'",
    })
    size = sum(len(blob) for blob in blobs)
    if size > MAX_FILE_BYTES:
        raise ValueError(f"{size} bytes of arrays: more than the {MAX_FILE_BYTES} a file may hold")
    return seal_ipc_file(pa.table([names, dtypes, shapes, blobs], schema=schema))


class _FlatBuffer:
    """Just enough of a FlatBuffers reader to look at an Arrow file's footer and record batch headers.

    pyarrow decompresses a compressed record batch as it reads it (a small file can inflate to
    gigabytes), and has no option to refuse compression; these headers say whether a batch is
    compressed and how large it is before pyarrow touches it. Every read is bounds-checked.
    """

    def __init__(self, data: bytes):
        self.data = data

    def scalar(self, kind: str, at: int):
        if at < 0:
            raise ValueError(f"offset {at} out of bounds")
        return struct.unpack_from("<" + kind, self.data, at)[0]

    def root(self) -> int:
        return self.scalar("I", 0)

    def field(self, table: int, index: int) -> int | None:
        """Where field ``index`` of the table at ``table`` is stored (None: absent, i.e. its default)."""
        vtable = table - self.scalar("i", table)
        slot = 4 + 2 * index
        if slot + 2 > self.scalar("H", vtable):
            return None
        offset = self.scalar("H", vtable + slot)
        return table + offset if offset else None

    def table(self, table: int, index: int) -> int | None:
        at = self.field(table, index)
        return None if at is None else at + self.scalar("I", at)

    def vector(self, table: int, index: int) -> tuple[int, int]:
        """(position of the first element, length) of a vector field; (0, 0) when absent."""
        at = self.field(table, index)
        if at is None:
            return 0, 0
        start = at + self.scalar("I", at)
        return start + 4, self.scalar("I", start)


def _check_record_batches(data: bytes, where: str) -> None:
    """Refuse dictionaries, compression, more than one record batch, and sizes beyond the file or the limits.

    Arrow's file layout: the footer (a FlatBuffers ``Footer``) ends 10 bytes before the end (then its
    int32 length and the magic ``ARROW1``); its ``recordBatches`` are ``Block`` structs (offset:
    int64, metaDataLength: int32, bodyLength: int64, 24 bytes); each block starts with an
    encapsulated ``Message`` whose header, for a record batch, is a ``RecordBatch`` table (length:
    int64, nodes, buffers: (offset, length) int64 pairs, compression).
    """
    try:
        footer_size = struct.unpack_from("<i", data, len(data) - 10)[0]
        footer = _FlatBuffer(data[len(data) - 10 - footer_size:len(data) - 10])
        root = footer.root()
        if footer.vector(root, 2)[1]:
            raise CheckpointError(f"{where}: holds dictionary batches, which this format never writes")
        blocks, count = footer.vector(root, 3)
        if count > 1:
            raise CheckpointError(f"{where}: holds {count} record batches, this format writes one")
        for b in range(count):
            offset = footer.scalar("q", blocks + 24 * b)
            body_size = footer.scalar("q", blocks + 24 * b + 16)
            if not 0 <= offset < len(data) or not 0 <= body_size <= len(data):
                raise CheckpointError(f"{where}: a record batch lies outside the file")
            prefix = 8 if struct.unpack_from("<I", data, offset)[0] == 0xFFFFFFFF else 4
            size = struct.unpack_from("<i", data, offset + prefix - 4)[0]
            if not 0 <= size <= len(data):
                raise CheckpointError(f"{where}: a record batch header lies outside the file")
            message = _FlatBuffer(data[offset + prefix:offset + prefix + size])
            top = message.root()
            kind_at = message.field(top, 1)
            header = message.table(top, 2)
            if kind_at is None or message.scalar("B", kind_at) != 3 or header is None:  # 3: MessageHeader.RecordBatch
                raise CheckpointError(f"{where}: a record batch block holds another kind of message")
            if message.field(header, 3) is not None:
                raise CheckpointError(f"{where}: its record batch is compressed, which this format never writes "
                                      "(a compressed file can inflate far beyond its size)")
            rows_at = message.field(header, 0)
            if rows_at is not None and not 0 <= message.scalar("q", rows_at) <= MAX_ARRAYS:
                raise CheckpointError(f"{where}: declares {message.scalar('q', rows_at)} arrays "
                                      f"(at most {MAX_ARRAYS})")
            buffers, buffer_count = message.vector(header, 2)
            for i in range(buffer_count):
                start, length = message.scalar("q", buffers + 16 * i), message.scalar("q", buffers + 16 * i + 8)
                if start < 0 or length < 0 or start + length > body_size:
                    raise CheckpointError(f"{where}: a buffer of its record batch lies outside the batch")
    except (struct.error, ValueError, OverflowError) as error:
        raise CheckpointError(f"{where}: damaged Arrow footer or record batch header: {error}") from None


def _text(raw: dict | None, where: str) -> dict[str, str]:
    try:
        return {k.decode(): v.decode() for k, v in (raw or {}).items()}
    except UnicodeDecodeError:
        raise CheckpointError(f"{where}: its metadata is not UTF-8 text (damaged?)") from None


def decode_arrays(data: bytes, *, where: str = "file", kind: str | None = None) -> tuple[dict[str, np.ndarray], dict]:
    """Arrays and metadata back from ``encode_arrays``' bytes; ``CheckpointError`` naming ``where`` if anything is off.

    Nothing is trusted before it is checked, in this order: the footer parses; the format is ours;
    the digest of the whole file matches (so one flipped byte anywhere is refused here); the
    columns are ours; no record batch is compressed or larger than the file; pyarrow's full
    validation passes; every dtype, shape and size agrees with its bytes; the content checksum
    matches; the metadata is a JSON object.
    """
    if len(data) > MAX_FILE_BYTES:
        raise CheckpointError(f"{where}: {len(data)} bytes, more than the {MAX_FILE_BYTES} a file may hold")
    try:
        reader = pa.ipc.open_file(pa.BufferReader(data))
        schema, footer = reader.schema, reader.metadata
    except Exception as error:  # noqa: BLE001 - pyarrow raises many kinds of errors on damaged bytes
        raise CheckpointError(f"{where}: not a readable Arrow file (truncated or corrupted?): {error}") from None
    meta = _text(schema.metadata, where)
    if meta.get("format") not in FORMATS_READ:
        raise CheckpointError(f"{where}: not a {FORMAT} file (format {meta.get('format')!r})")
    if meta["format"] == FORMAT:
        stored = (footer or {}).get(FILE_DIGEST_KEY, b"")
        at = data.rfind(stored) if re.fullmatch(rb"[0-9a-f]{64}", stored) else -1
        if at < 0 or not hmac.compare_digest(_file_digest(data, at).encode(), stored):
            raise CheckpointError(f"{where}: checksum mismatch: the file was altered or damaged")
    if kind is not None and meta.get("kind") != kind:
        raise CheckpointError(f"{where}: holds a {meta.get('kind')!r}, expected a {kind!r}")
    if not schema.remove_metadata().equals(_COLUMNS):
        raise CheckpointError(f"{where}: unexpected columns {schema.names} (expected {_COLUMNS.names})")
    _check_record_batches(data, where)
    try:
        table = reader.read_all()
        table.validate(full=True)
        names, dtypes, shapes, blobs = (table.column(c).to_pylist() for c in _COLUMNS.names)
    except Exception as error:  # noqa: BLE001 - as above
        raise CheckpointError(f"{where}: damaged Arrow data: {error}") from None
    for name, dtype, shape, blob in zip(names, dtypes, shapes, blobs):
        if not isinstance(name, str) or dtype not in _DTYPES or shape is None or blob is None:
            raise CheckpointError(f"{where}: array {name!r} has a missing field or the dtype {dtype!r}")
        if len(shape) > 32 or any(d is None or d < 0 for d in shape) or \
                math.prod(shape) * np.dtype(dtype).itemsize != len(blob):
            raise CheckpointError(f"{where}: array {name!r} of shape {shape} and dtype {dtype} "
                                  f"does not fit its {len(blob)} bytes")
    if len(set(names)) != len(names):
        raise CheckpointError(f"{where}: an array name appears twice")
    if not isinstance(meta.get("kind"), str) or not isinstance(meta.get("metadata"), str) or not hmac.compare_digest(
            _checksum(meta["kind"], meta["metadata"], names, dtypes, shapes, blobs,
                      fmt=meta["format"]).encode(), meta.get("sha256", "").encode()):
        raise CheckpointError(f"{where}: checksum mismatch: the file was altered or damaged")
    try:
        metadata = json.loads(meta["metadata"])
    except (ValueError, RecursionError):
        raise CheckpointError(f"{where}: its metadata is not valid JSON") from None
    if not isinstance(metadata, dict):
        raise CheckpointError(f"{where}: its metadata is not a JSON object")
    arrays = {name: np.frombuffer(blob, dtype=np.dtype(dtype)).reshape(shape).copy()
              for name, dtype, shape, blob in zip(names, dtypes, shapes, blobs)}
    return arrays, metadata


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


RUN_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,99}")
"""A run id: 1 to 100 letters, digits, '.', '_' or '-', not starting with a punctuation mark."""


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


def short(text, limit: int = 60) -> str:
    """``repr(text)``, cut to about ``limit`` characters (a hostile name must not flood a message)."""
    shown = repr(text)
    return shown if len(shown) <= limit else shown[:limit] + f"... ({len(str(text))} characters)"


def check_run_id(run_id) -> str:
    if not isinstance(run_id, str) or not RUN_ID.fullmatch(run_id):
        raise ValueError(f"bad run id {short(run_id)}: 1 to 100 letters, digits, '.', '_' or '-'")
    return run_id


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

    def read_bytes(self, path: str) -> bytes:
        """The file's bytes; ``CheckpointError`` when it is missing, is not a regular file (a link, a FIFO, a
        folder: a link may point anywhere on the machine, and opening a FIFO waits for a writer for ever),
        or is larger than ``MAX_FILE_BYTES``."""
        self.check_regular_file(path)
        try:
            with self.fs.open_input_stream(path) as stream:
                data = stream.read(MAX_FILE_BYTES + 1)
        except FileNotFoundError:
            raise CheckpointError(f"{path}: no such file in the store {self.uri!r}") from None
        if len(data) > MAX_FILE_BYTES:
            raise CheckpointError(f"{path}: larger than the {MAX_FILE_BYTES} bytes a stored file may hold")
        return data

    def check_regular_file(self, path: str) -> None:
        """``CheckpointError`` unless ``path`` is a regular file of the store (not a link, a FIFO, a folder)."""
        if self.is_local:  # not followed through links: the file itself must be a regular one
            try:
                mode = os.lstat(path).st_mode
            except FileNotFoundError:
                raise CheckpointError(f"{path}: no such file in the store {self.uri!r}") from None
            regular = stat.S_ISREG(mode)
        else:
            kind = self.fs.get_file_info(path).type
            if kind == pafs.FileType.NotFound:
                raise CheckpointError(f"{path}: no such file in the store {self.uri!r}")
            regular = kind == pafs.FileType.File
        if not regular:
            raise CheckpointError(f"{path}: not a regular file (a link, a FIFO or a folder), not read")

    def is_regular_file(self, path: str) -> bool:
        try:
            self.check_regular_file(path)
        except CheckpointError:
            return False
        return True

    def exists(self, path: str) -> bool:
        return self.fs.get_file_info(path).type != pafs.FileType.NotFound

    def remove_debris(self, run_id: str) -> list[str]:
        """Delete the temporary files a killed writer left in a run's folders (call with the run's lease held)."""
        removed = []
        for folder in (self.run_path(run_id), f"{self.run_path(run_id)}/snapshots"):
            if self.exists(folder):
                for info in self.fs.get_file_info(pafs.FileSelector(folder)):
                    if info.base_name.startswith(".tmp-") and info.type == pafs.FileType.File:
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
            config = json.loads(self.read_bytes(path))
        except (ValueError, RecursionError):
            raise CheckpointError(f"{path}: not valid JSON") from None
        if not isinstance(config, dict):
            raise CheckpointError(f"{path}: not a JSON object")
        return config

    def open_run(self, run_id: str, config: dict, *, resume: bool,
                 may_change: Callable[[dict], Collection[str]]) -> tuple[RunLease, bool]:
        """Check that the run may start (new) or continue (``resume``), then take its lease.

        A new run must not exist; a resumed one must exist, with the stored configuration equal to
        ``config`` but for the fields ``may_change(stored configuration)`` names (some fields may
        change only together with others), and a training state if it has snapshots.
        Returns the lease and whether a training state is there to continue from.
        """
        saved_state = self.exists(self.training_state_path(run_id))
        if resume:
            if not self.has_run(run_id):
                raise FileNotFoundError(f"--resume: run {run_id!r} is not in the league {self.uri!r}")
            stored = self.read_run_config(run_id)
            allowed = may_change(stored)
            changed = [k for k in config if k not in allowed and k in stored and stored[k] != config[k]]
            if changed:
                detail = ", ".join(f"{k}: stored {stored.get(k)!r}, asked {config[k]!r}" for k in changed)
                raise ValueError(f"--resume: the run {run_id!r} was made with other settings ({detail})")
            if not saved_state and self.snapshots(run_id):
                raise CheckpointError(f"--resume: run {run_id!r} has snapshots but no training state "
                                      f"({self.training_state_path(run_id)} is missing): remove the folder "
                                      f"{self.run_path(run_id)} to start it again, or choose another --run-id")
        elif self.has_run(run_id):
            saved_nothing = "" if saved_state or self.snapshots(run_id) else (
                " (it stopped before its first save: --resume starts it from the beginning)")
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
            raise CheckpointError(f"{path}: holds run {short(metadata.get('run_id'))} at step "
                                  f"{short(metadata.get('step'))}, not run {run_id!r} at step {step} "
                                  "(copied or renamed from elsewhere?)")
        return unflatten_state(arrays, path), metadata

    # --- training state
    def save_training_state(self, run_id: str, state: dict, metadata: dict) -> str:
        """Write a nested state (``flatten_state``) and its JSON metadata as the run's training state."""
        path = self.training_state_path(run_id)
        self.write_bytes(path, encode_arrays(flatten_state(state), dict(metadata, run_id=run_id),
                                             kind="training_state"))
        return path

    def load_training_state(self, run_id: str) -> tuple[dict, dict]:
        """Nested state and metadata of the run's training state."""
        path = self.training_state_path(run_id)
        arrays, metadata = decode_arrays(self.read_bytes(path), where=path, kind="training_state")
        if metadata.get("run_id", run_id) != run_id:
            raise CheckpointError(f"{path}: holds the training state of run {short(metadata.get('run_id'))}, "
                                  f"not of {run_id!r} (copied from elsewhere?)")
        return unflatten_state(arrays, path), metadata
