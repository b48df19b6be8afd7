"""The checkpoint store: the Arrow file format, its refusals, local and S3 filesystems."""

import contextlib
import errno
import os
import resource
import subprocess
import sys

import numpy as np
import pyarrow as pa
import pytest

from league.store import CheckpointError, LeagueStore, decode_arrays, encode_arrays
from servers import free_port, wait_for_http

ARRAYS = {
    "weights": np.arange(12, dtype=np.float32).reshape(3, 4),
    "stats": np.linspace(0, 1, 5),
    "count": np.array(7, dtype=np.int64),
    "rng": np.arange(10, dtype=np.uint8),
    "flags": np.array([True, False]),
}


def test_arrays_round_trip_with_dtypes_and_shapes():
    data = encode_arrays(ARRAYS, {"algo": "pc", "step": 3}, kind="snapshot")
    arrays, metadata = decode_arrays(data, kind="snapshot")
    assert metadata == {"algo": "pc", "step": 3}
    assert list(arrays) == list(ARRAYS)
    for name, value in ARRAYS.items():
        assert arrays[name].dtype == value.dtype and arrays[name].shape == value.shape
        assert np.array_equal(arrays[name], value)


def test_file_is_readable_with_pyarrow_alone(tmp_path):
    store = LeagueStore(str(tmp_path))
    path = store.save_snapshot("run", 5, ARRAYS, {"algo": "clip"})
    table = pa.ipc.open_file(path).read_all()
    assert table.column_names == ["name", "dtype", "shape", "data"]
    meta = table.schema.metadata
    assert meta[b"kind"] == b"snapshot" and b"sha256" in meta and b"layout" in meta
    row = table.column("name").to_pylist().index("weights")
    raw = table.column("data")[row].as_py()
    dtype = table.column("dtype")[row].as_py()
    shape = table.column("shape")[row].as_py()
    assert np.array_equal(np.frombuffer(raw, dtype=dtype).reshape(shape), ARRAYS["weights"])


def test_object_arrays_are_refused():
    with pytest.raises(TypeError, match="object"):
        encode_arrays({"bad": np.array([object()])}, {}, kind="snapshot")


def test_truncated_file_is_refused(tmp_path):
    store = LeagueStore(str(tmp_path))
    path = store.save_snapshot("run", 1, ARRAYS, {})
    data = open(path, "rb").read()
    for cut in (10, len(data) // 2, len(data) - 3):
        open(path, "wb").write(data[:cut])
        with pytest.raises(CheckpointError, match="not a readable Arrow file"):
            store.load_snapshot("run", 1)


def test_altered_file_is_refused(tmp_path):
    store = LeagueStore(str(tmp_path))
    path = store.save_snapshot("run", 1, ARRAYS, {})
    data = bytearray(open(path, "rb").read())
    offset = bytes(data).find(ARRAYS["weights"].tobytes())
    assert offset > 0
    data[offset + 5] ^= 0xFF  # flip bits inside the weights
    open(path, "wb").write(bytes(data))
    with pytest.raises(CheckpointError, match="checksum"):
        store.load_snapshot("run", 1)


def test_other_kinds_and_formats_are_refused(tmp_path):
    data = encode_arrays(ARRAYS, {}, kind="training_state")
    with pytest.raises(CheckpointError, match="expected a 'snapshot'"):
        decode_arrays(data, kind="snapshot")
    foreign = pa.BufferOutputStream()
    table = pa.table({"x": [1, 2]})
    with pa.ipc.new_file(foreign, table.schema) as writer:
        writer.write_table(table)
    with pytest.raises(CheckpointError, match="not a sumo-pc"):
        decode_arrays(foreign.getvalue().to_pybytes())


def test_runs_and_snapshots_in_step_order(tmp_path):
    store = LeagueStore(str(tmp_path))
    assert store.runs() == []
    for step in (300, 20, 1000):
        store.save_snapshot("b-run", step, ARRAYS, {})
    store.write_run_config("b-run", {"algo": "pc"})
    store.write_run_config("a-run", {"algo": "clip"})
    assert store.runs() == ["a-run", "b-run"]
    assert [s.step for s in store.snapshots("b-run")] == [20, 300, 1000]
    assert store.snapshots("a-run") == []
    _, metadata = store.load_snapshot("b-run")
    assert metadata["step"] == 1000 and metadata["run_id"] == "b-run"
    with pytest.raises(CheckpointError, match="no snapshots"):
        store.load_snapshot("a-run")
    with pytest.raises(CheckpointError, match="no such file"):
        store.load_snapshot("b-run", 25)
    with pytest.raises(ValueError, match="bad run id"):
        store.snapshots("../escape")


def test_file_uri_round_trip(tmp_path):
    store = LeagueStore(f"file://{tmp_path}")
    store.save_snapshot("run", 1, ARRAYS, {"v": 1})
    assert (tmp_path / "run" / "snapshots" / "step-000000000001.arrow").is_file()
    assert store.load_snapshot("run", 1)[1]["v"] == 1


@contextlib.contextmanager
def files_limited_to(size: int):
    """The OS refuses to grow any file of this process past ``size`` bytes (EFBIG), as a full disk would."""
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    resource.setrlimit(resource.RLIMIT_FSIZE, (size, hard))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))


@pytest.mark.parametrize("failure", ["the disk fills midway", "fsync fails after the last byte"])
def test_a_failed_write_keeps_the_old_file_and_leaves_no_debris(tmp_path, monkeypatch, failure):
    store = LeagueStore(str(tmp_path))
    weights = {"weights": np.random.default_rng(0).standard_normal(50_000).astype(np.float32)}  # a 200 kB file
    path = store.save_snapshot("run", 1, weights, {"v": 1})
    with open(path, "rb") as handle:
        old = handle.read()
    if failure == "the disk fills midway":
        with files_limited_to(len(old) // 2), pytest.raises(OSError) as raised:
            store.save_snapshot("run", 1, {"weights": -weights["weights"]}, {"v": 2})
        assert raised.value.errno == errno.EFBIG  # refused with half the new file written
    else:
        def disk_full(fd):
            raise OSError(errno.ENOSPC, "No space left on device")

        monkeypatch.setattr(os, "fsync", disk_full)
        with pytest.raises(OSError, match="No space"):
            store.save_snapshot("run", 1, {"weights": -weights["weights"]}, {"v": 2})
        monkeypatch.undo()
    with open(path, "rb") as handle:
        assert handle.read() == old
    assert os.listdir(os.path.dirname(path)) == [os.path.basename(path)]


@pytest.fixture(scope="module")
def s3_server():
    """moto's S3-compatible server on 127.0.0.1, started and stopped by this test."""
    port = free_port()
    moto = os.path.join(os.path.dirname(sys.executable), "moto_server")
    process = subprocess.Popen([moto, "-H", "127.0.0.1", "-p", str(port)],
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        wait_for_http(f"http://127.0.0.1:{port}/", process, 30, "moto_server")
        env = {"AWS_ACCESS_KEY_ID": "testing", "AWS_SECRET_ACCESS_KEY": "testing", "AWS_DEFAULT_REGION": "us-east-1"}
        old = {k: os.environ.get(k) for k in env}
        os.environ.update(env)
        yield f"127.0.0.1:{port}"
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    finally:
        process.terminate()
        process.wait(timeout=10)


@pytest.mark.multiprocess
def test_s3_store_against_a_real_server(s3_server):
    store = LeagueStore("s3://league-bucket/experiments", s3_endpoint=s3_server)
    store.write_run_config("pc-seed0", {"algo": "pc"})
    for step in (200, 100):
        store.save_snapshot("pc-seed0", step, ARRAYS, {"algo": "pc"})
    store.save_training_state("pc-seed0", {"x": np.ones(3)}, {"step": 200})
    again = LeagueStore("s3://league-bucket/experiments", s3_endpoint=f"http://{s3_server}")
    assert again.runs() == ["pc-seed0"]
    assert [s.step for s in again.snapshots("pc-seed0")] == [100, 200]
    arrays, metadata = again.load_snapshot("pc-seed0")
    assert metadata["step"] == 200 and np.array_equal(arrays["weights"], ARRAYS["weights"])
    state, meta = again.load_training_state("pc-seed0")
    assert meta["step"] == 200 and np.array_equal(state["x"], np.ones(3))
    # an altered object is refused there too
    path = again.snapshot_path("pc-seed0", 100)
    data = bytearray(again.read_bytes(path))
    data[bytes(data).find(ARRAYS["stats"].tobytes()) + 3] ^= 0x01
    again.write_bytes(path, bytes(data))
    with pytest.raises(CheckpointError):
        again.load_snapshot("pc-seed0", 100)
