"""The checked file format of the store, and the names of a nested state's arrays.

Every ``.arrow`` file the store writes is a self-describing Arrow IPC file, readable with pyarrow
alone: one row per array (columns ``name``, ``dtype``, ``shape``, ``data`` with the raw
little-endian bytes), the schema metadata holding the file's kind, its JSON metadata and a SHA-256
checksum of that content, and the footer's metadata a SHA-256 of every byte of the file. Nothing
is ever pickled, so loading a file cannot run code. Reading checks everything before using it
(``decode_arrays``): a truncated, altered, foreign or crafted file is refused with
``CheckpointError`` naming it, and one flipped byte anywhere is caught by the whole-file digest.

Components of the trainer save themselves as nested states (dicts of dicts of arrays); a file
holds flat, named arrays. ``flatten_state`` and ``unflatten_state`` map one to the other by joining
the keys with ``PATH_SEPARATOR``, so the names, hence the files, stay those of earlier versions.

This module is the format alone: bytes in, bytes out, no filesystem. ``league.store`` puts these
bytes in a store (local or S3), so the format can be read, tested and changed apart from where the
files lie.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import math
import re
import struct
import uuid

import numpy as np
import pyarrow as pa

FORMAT = "sumo-pc-arrays/2"


class CheckpointError(Exception):
    """A stored file that is missing, truncated, altered or not one of ours."""


def short(text, limit: int = 60) -> str:
    """``repr(text)``, cut to about ``limit`` characters (a hostile name must not flood a message)."""
    shown = repr(text)
    return shown if len(shown) <= limit else shown[:limit] + f"... ({len(str(text))} characters)"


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
            raise ValueError(
                f"state key {key!r} (under {prefix or 'the top'!r}) must be a non-empty string "
                f"without {PATH_SEPARATOR!r}"
            )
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
_COLUMNS = pa.schema(
    [("name", pa.string()), ("dtype", pa.string()), ("shape", pa.list_(pa.int64())), ("data", pa.large_binary())]
)
_DTYPES = frozenset(
    np.dtype(t).newbyteorder("<").str
    for t in (
        np.bool_,
        np.int8,
        np.int16,
        np.int32,
        np.int64,
        np.uint8,
        np.uint16,
        np.uint32,
        np.uint64,
        np.float16,
        np.float32,
        np.float64,
        np.complex64,
        np.complex128,
    )
)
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
    digest.update(memoryview(data)[at + 64 :])
    return digest.hexdigest()


def seal_ipc_file(table: pa.Table, options: pa.ipc.IpcWriteOptions | None = None) -> bytes:
    """The bytes of an Arrow IPC file of ``table``, its footer holding the digest of all its bytes.

    The footer is written with a random placeholder where the digest goes; the digest is taken
    with those 64 bytes read as zeros, then written over the placeholder (same length, so no
    offset moves). A reader finds it in the footer's metadata and checks it the same way.
    """
    placeholder = uuid.uuid4().hex + uuid.uuid4().hex
    sink = pa.BufferOutputStream()
    with pa.ipc.new_file(
        sink, table.schema, options=options, metadata={FILE_DIGEST_KEY: placeholder.encode()}
    ) as writer:
        writer.write_table(table)
    data = bytearray(sink.getvalue().to_pybytes())
    at = data.rfind(placeholder.encode())
    if at < 0 or data.find(placeholder.encode()) != at:
        raise RuntimeError("the digest placeholder is not once in the Arrow file")  # pyarrow changed its layout
    data[at : at + 64] = _file_digest(bytes(data), at).encode()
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
    schema = _COLUMNS.with_metadata(
        {
            "format": FORMAT,
            "kind": kind,
            "metadata": metadata_json,
            "sha256": _checksum(kind, metadata_json, names, dtypes, shapes, blobs),
            "layout": "one row per array: raw little-endian bytes of `data`, numpy dtype string `dtype`, `shape`; "
            "the footer's file_sha256: SHA-256 of the whole file with those 64 bytes read as '0'",
        }
    )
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
        footer = _FlatBuffer(data[len(data) - 10 - footer_size : len(data) - 10])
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
            message = _FlatBuffer(data[offset + prefix : offset + prefix + size])
            top = message.root()
            kind_at = message.field(top, 1)
            header = message.table(top, 2)
            if kind_at is None or message.scalar("B", kind_at) != 3 or header is None:  # 3: MessageHeader.RecordBatch
                raise CheckpointError(f"{where}: a record batch block holds another kind of message")
            if message.field(header, 3) is not None:
                raise CheckpointError(
                    f"{where}: its record batch is compressed, which this format never writes "
                    "(a compressed file can inflate far beyond its size)"
                )
            rows_at = message.field(header, 0)
            if rows_at is not None and not 0 <= message.scalar("q", rows_at) <= MAX_ARRAYS:
                raise CheckpointError(f"{where}: declares {message.scalar('q', rows_at)} arrays (at most {MAX_ARRAYS})")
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
        if (
            len(shape) > 32
            or any(d is None or d < 0 for d in shape)
            or math.prod(shape) * np.dtype(dtype).itemsize != len(blob)
        ):
            raise CheckpointError(
                f"{where}: array {name!r} of shape {shape} and dtype {dtype} does not fit its {len(blob)} bytes"
            )
    if len(set(names)) != len(names):
        raise CheckpointError(f"{where}: an array name appears twice")
    if (
        not isinstance(meta.get("kind"), str)
        or not isinstance(meta.get("metadata"), str)
        or not hmac.compare_digest(
            _checksum(meta["kind"], meta["metadata"], names, dtypes, shapes, blobs, fmt=meta["format"]).encode(),
            meta.get("sha256", "").encode(),
        )
    ):
        raise CheckpointError(f"{where}: checksum mismatch: the file was altered or damaged")
    try:
        metadata = json.loads(meta["metadata"])
    except (ValueError, RecursionError):
        raise CheckpointError(f"{where}: its metadata is not valid JSON") from None
    if not isinstance(metadata, dict):
        raise CheckpointError(f"{where}: its metadata is not a JSON object")
    arrays = {
        name: np.frombuffer(blob, dtype=np.dtype(dtype)).reshape(shape).copy()
        for name, dtype, shape, blob in zip(names, dtypes, shapes, blobs)
    }
    return arrays, metadata
