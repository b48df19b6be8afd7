"""The checkpoint store: the Arrow file format, its refusals, local and S3 filesystems."""

import contextlib
import errno
import json
import os
import resource
import socket
import subprocess
import sys
import time

import numpy as np
import pyarrow as pa
import pyarrow.fs as pafs
import pytest
from servers import free_port, wait_for_http

from league.arrays import CheckpointError, decode_arrays, encode_arrays
from league.lease import RunBusyError
from league.match import load_policy
from league.store import LeagueStore

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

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
    process = subprocess.Popen(
        [moto, "-H", "127.0.0.1", "-p", str(port)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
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


# --- hostile files ------------------------------------------------------------------------------
FLIP_CHILD = """
import sys
from agent.policy import Policy
from league.arrays import CheckpointError, decode_arrays, unflatten_state
path, offsets = sys.argv[1], [int(o) for o in sys.argv[2].split(",")]
data = open(path, "rb").read()
for offset in offsets:
    flipped = bytearray(data)
    flipped[offset] ^= 0xFF
    try:
        arrays, metadata = decode_arrays(bytes(flipped), where=path, kind="snapshot")
        Policy.from_state(unflatten_state(arrays, path), metadata)
        outcome = "accepted"
    except CheckpointError:
        outcome = "refused"
    except BaseException as error:
        outcome = type(error).__name__
    print(offset, outcome, flush=True)
"""


def policy_snapshot(store, run="victim", step=100, **metadata):
    """A real (clip, one policy) snapshot saved in ``store``; returns its path."""
    import torch

    from selfplay.learner import Learner
    from selfplay.presets import preset

    config = preset("clip").replace(run_id=run)
    store.write_run_config(run, config.to_dict())
    torch.manual_seed(0)
    learner = Learner(config)
    return store.save_snapshot(
        run, step, learner.weights(), dict(learner.model_metadata(), algo="clip", config=config.to_dict(), **metadata)
    )


@pytest.mark.multiprocess
def test_every_flipped_byte_is_refused_and_nothing_crashes(tmp_path):
    """Each byte of the last 2 KB (the footer, the schema and its checksum: read before the checksum can decide)
    flipped, and a sample of 100 before them (the checksum over the whole file decides those), in
    subprocesses: all refused."""
    path = policy_snapshot(LeagueStore(str(tmp_path)))
    size = os.path.getsize(path)
    before = np.random.default_rng(0).choice(np.arange(0, size - 2048), 100, replace=False)
    offsets = sorted(set(range(size - 2048, size)) | set(before.tolist()))
    halves = [offsets[: len(offsets) // 2], offsets[len(offsets) // 2 :]]
    children = [
        subprocess.Popen(
            [sys.executable, "-c", FLIP_CHILD, path, ",".join(map(str, half))],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            cwd=ROOT,
        )
        for half in halves
    ]
    outcomes = {}
    for child in children:
        out, _ = child.communicate(timeout=300)
        assert child.returncode == 0, f"a reader crashed (exit {child.returncode}) after: {out[-300:]}"
        outcomes.update(line.split() for line in out.splitlines())
    assert len(outcomes) == len(offsets) == 2048 + 100
    not_refused = {int(o): r for o, r in outcomes.items() if r != "refused"}
    assert not_refused == {}


def test_a_compressed_file_is_refused_before_it_inflates():
    import pyarrow.ipc  # noqa: F401

    from league import arrays as format_

    zeros = np.zeros(20_000_000, np.uint8)
    names, dtypes, shapes, blobs = ["weights"], [zeros.dtype.str], [list(zeros.shape)], [zeros.tobytes()]
    schema = format_._COLUMNS.with_metadata(
        {
            "format": format_.FORMAT,
            "kind": "snapshot",
            "metadata": "{}",
            "sha256": format_._checksum("snapshot", "{}", names, dtypes, shapes, blobs),
        }
    )
    bomb = format_.seal_ipc_file(
        pa.table([names, dtypes, shapes, blobs], schema=schema), pa.ipc.IpcWriteOptions(compression="zstd")
    )
    assert len(bomb) < 100_000  # 20 MB of zeros in a few kB: a valid file in every other respect
    with pytest.raises(CheckpointError, match="compressed"):
        decode_arrays(bomb, where="bomb.arrow", kind="snapshot")


def test_a_declared_network_is_checked_against_its_arrays_before_it_is_built(tmp_path):
    import time

    store = LeagueStore(str(tmp_path))
    policy_snapshot(store, step=1, hidden=1000)  # the metadata claims 1000 units, the arrays hold 64
    begin = time.perf_counter()
    with pytest.raises(CheckpointError, match=r"step-000000000001\.arrow.*cascade/policies\.0\..*shape"):
        load_policy(store, "victim", 1)
    assert time.perf_counter() - begin < 5  # refused before anything of that size is allocated
    policy_snapshot(store, step=2, num_policies=10**6)
    with pytest.raises(CheckpointError, match=r"num_policies must be an integer in \[1, 64\], got '1000000'"):
        load_policy(store, "victim", 2)
    policy_snapshot(store, step=4, hidden=2000)
    with pytest.raises(CheckpointError, match=r"hidden must be an integer in \[1, 1024\]"):
        load_policy(store, "victim", 4)
    policy_snapshot(store, step=3, hidden="64")
    with pytest.raises(CheckpointError, match="hidden must be an integer"):
        load_policy(store, "victim", 3)


def test_a_snapshot_copied_into_another_run_is_refused(tmp_path):
    store = LeagueStore(str(tmp_path))
    source = policy_snapshot(store, run="strong", step=500)
    policy_snapshot(store, run="weak", step=100)
    copy = store.snapshot_path("weak", 500)
    store.write_bytes(copy, open(source, "rb").read())
    with pytest.raises(CheckpointError, match="holds run 'strong' at step 500, not run 'weak'"):
        load_policy(store, "weak", 500)
    renamed = store.snapshot_path("strong", 900)
    store.write_bytes(renamed, open(source, "rb").read())
    with pytest.raises(CheckpointError, match="at step 500, not run 'strong' at step 900"):
        store.load_snapshot("strong", 900)
    assert load_policy(store, "strong", 500).step == 500


def test_damaged_metadata_json_and_bad_dtypes_are_refused():
    data = encode_arrays({"x": np.ones(2)}, {"deep": 1}, kind="snapshot")
    with pytest.raises(TypeError, match="dtype"):
        encode_arrays({"x": np.array(["text"])}, {}, kind="snapshot")
    nested = json.loads("[" * 50 + "]" * 50)
    deep = encode_arrays({}, {"deep": nested}, kind="snapshot")
    assert decode_arrays(deep)[1]["deep"] == nested and decode_arrays(data)[1] == {"deep": 1}


def test_bad_entries_in_the_store_are_skipped_and_reported(tmp_path):
    store = LeagueStore(str(tmp_path))
    store.write_run_config("good", {"algo": "pc"})
    os.makedirs(tmp_path / "bad name!")
    (tmp_path / "bad name!" / "run.json").write_text("{}")
    problems = []
    assert store.runs(problems) == ["good"]
    assert len(problems) == 1 and "bad name!" in problems[0] and "not a run id" in problems[0]
    (tmp_path / "good" / "run.json").write_text("{not json")
    with pytest.raises(CheckpointError, match="run.json: not valid JSON"):
        store.read_run_config("good")
    with pytest.raises(ValueError, match=r"bad run id 'aaaa.*\(300 characters\)"):
        store.snapshots("a" * 300)
    with pytest.raises(ValueError, match="is a file, not a folder"):
        LeagueStore(str(tmp_path / "good" / "run.json"))


# --- one writer per run -----------------------------------------------------------------------
def test_a_run_has_one_writer_at_a_time(tmp_path):
    first = LeagueStore(str(tmp_path))
    lease = first.lease_run("run")
    second = LeagueStore(str(tmp_path))
    with pytest.raises(RunBusyError, match=r"run 'run' is being trained by another trainer \(process \d+"):
        second.lease_run("run")
    first.write_run_config("run", {"v": 1})
    # Another trainer takes the run over (the first one hung past its lease): the first one's next write is refused.
    owner = tmp_path / "run" / "owner.json"
    owner.write_text(json.dumps({"token": "theirs", "host": "elsewhere", "pid": 1, "renewed": time.time()}))
    with pytest.raises(RunBusyError, match="taken over by another trainer"):
        first.write_run_config("run", {"v": 2})
    assert json.loads((tmp_path / "run" / "run.json").read_text()) == {"v": 1}
    lease.release()  # no longer its lease: the owner file stays
    assert json.loads(owner.read_text())["token"] == "theirs"
    owner.unlink()
    second.lease_run("run").release()
    assert not owner.exists()


@pytest.mark.multiprocess
def test_the_lease_of_a_dead_process_lapses_at_once_and_debris_is_cleared(tmp_path):
    store = LeagueStore(str(tmp_path))
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    pid = int(dead.stdout)
    os.makedirs(tmp_path / "run" / "snapshots")
    (tmp_path / "run" / "owner.json").write_text(
        json.dumps({"token": "theirs", "host": socket.gethostname(), "pid": pid, "renewed": time.time()})
    )
    (tmp_path / "run" / "snapshots" / ".tmp-0123").write_bytes(b"half a file")
    lease = store.lease_run("run")
    assert not (tmp_path / "run" / "snapshots" / ".tmp-0123").exists()
    lease.release()


@pytest.mark.multiprocess
def test_the_run_lease_on_s3(s3_server):
    first = LeagueStore("s3://league-bucket/leases", s3_endpoint=s3_server)
    lease = first.lease_run("pc-seed0")
    second = LeagueStore("s3://league-bucket/leases", s3_endpoint=s3_server)
    with pytest.raises(RunBusyError, match="being trained by another trainer"):
        second.lease_run("pc-seed0")
    first.write_run_config("pc-seed0", {"algo": "pc"})
    lease.release()
    debris = f"{second.run_path('pc-seed0')}/snapshots/.tmp-0123"  # what a killed upload left
    second.put_bytes(debris, b"half")
    second.lease_run("pc-seed0").release()
    assert not second.exists(f"{second.run_path('pc-seed0')}/owner.json") and not second.exists(debris)
    listing = second.fs.get_file_info(pafs.FileSelector(second.run_path("pc-seed0"), recursive=True))
    assert [i.base_name for i in listing if i.type == pafs.FileType.File] == ["run.json"]  # no temporary left


def test_files_of_the_first_format_are_still_read():
    """Files written before the whole-file digest (format /1) are checked by their content checksum."""
    from league import arrays as format_

    names, dtypes, shapes, blobs = ["x"], ["<f8"], [[3]], [np.arange(3.0).tobytes()]
    old = "sumo-pc-arrays/1"
    schema = format_._COLUMNS.with_metadata(
        {
            "format": old,
            "kind": "snapshot",
            "metadata": '{"step": 5}',
            "sha256": format_._checksum("snapshot", '{"step": 5}', names, dtypes, shapes, blobs, fmt=old),
        }
    )
    sink = pa.BufferOutputStream()
    with pa.ipc.new_file(sink, schema) as writer:
        writer.write_table(pa.table([names, dtypes, shapes, blobs], schema=schema))
    arrays, metadata = decode_arrays(sink.getvalue().to_pybytes(), kind="snapshot")
    assert metadata == {"step": 5} and np.array_equal(arrays["x"], np.arange(3.0))


def test_a_file_larger_than_its_kind_may_be_is_refused_by_its_size_before_it_is_read(tmp_path):
    from league.results import load_all_results

    store = LeagueStore(str(tmp_path))
    path = policy_snapshot(store)
    with open(path, "r+b") as f:  # a sparse file of 2 GiB: reading it would take a gigabyte of memory
        f.truncate(2**31)
    reads = []

    class Counting:  # the store's file system, counting the files opened for reading
        def __init__(self, fs):
            self.fs = fs

        def open_input_stream(self, p):
            reads.append(p)
            return self.fs.open_input_stream(p)

        def __getattr__(self, name):
            return getattr(self.fs, name)

    store.fs = Counting(store.fs)
    with pytest.raises(CheckpointError, match="2,147,483,648 bytes, larger than"):
        store.load_snapshot("victim")
    assert reads == []  # refused by the size alone
    run_json = f"{store.run_path('victim')}/run.json"
    with open(run_json, "ab") as f:
        f.truncate(2**20 + 1)
    with pytest.raises(CheckpointError, match="run.json: 1,048,577 bytes"):
        store.read_run_config("victim")
    os.makedirs(f"{store.root}/tournaments")
    with open(f"{store.root}/tournaments/huge.parquet", "wb") as f:
        f.truncate(2**27)
    problems = []
    assert load_all_results(store, problems) is None and "larger than" in problems[0] and reads == []


def slowed(store: LeagueStore, seconds: float) -> LeagueStore:
    """``store`` whose writes of the owner file take ``seconds`` longer (a slow upload)."""
    put = store.put_bytes

    def slow_put(path, data):
        if path.endswith("owner.json"):
            time.sleep(seconds)
        put(path, data)

    store.put_bytes = slow_put
    return store


def test_of_two_slow_claims_at_once_exactly_one_holds_the_run(tmp_path):
    import threading

    for trial in range(20):
        stores = [slowed(LeagueStore(str(tmp_path)), 0.3) for _ in range(2)]
        outcomes, leases = [], []

        def claim(store):
            try:
                leases.append(store.lease_run(f"run{trial}"))
                outcomes.append("held")
            except RunBusyError:
                outcomes.append("refused")
            except Exception as error:  # noqa: BLE001 - anything else fails the trial, named
                outcomes.append(repr(error))

        threads = [threading.Thread(target=claim, args=(s,)) for s in stores]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert sorted(outcomes) == ["held", "refused"], f"trial {trial}: {outcomes}"
        leases[0].release()


def test_a_paused_holder_that_lost_its_lease_writes_nothing_when_it_resumes(tmp_path):
    from league.lease import RunLease

    for trial in range(20):
        run = f"run{trial}"
        first = LeagueStore(str(tmp_path))
        paused = RunLease(first, run, seconds=0.4)
        paused.acquire()
        paused._stop.set()  # paused: its renewals stop (the thread ends at its next beat)
        paused._thread.join()
        first.write_run_config(run, {"by": "first"})
        time.sleep(0.5)  # past its lease
        second = LeagueStore(str(tmp_path))
        taken = RunLease(second, run, seconds=60).acquire()
        second.write_run_config(run, {"by": "second"})
        with pytest.raises(RunBusyError, match="taken over"):  # resumed: its renewal finds the new owner
            paused.renew()
        with pytest.raises(RunBusyError, match="taken over"):
            first.write_run_config(run, {"by": "first, resumed"})
        owner = json.loads((tmp_path / run / "owner.json").read_text())
        assert owner["token"] == taken.token and json.loads((tmp_path / run / "run.json").read_text()) == {
            "by": "second"
        }
        taken.release()


def test_lease_ages_come_from_the_stores_clock_not_the_hosts(tmp_path, monkeypatch):
    from league import lease as lease_module

    store = LeagueStore(str(tmp_path))
    held = store.lease_run("run")
    real = time.time
    monkeypatch.setattr(lease_module.time, "time", lambda: real() + 61)  # a host whose clock is 61 s ahead
    with pytest.raises(RunBusyError, match="being trained by"):
        LeagueStore(str(tmp_path)).lease_run("run")  # the holder renewed it a moment ago, by the store's clock
    held.release()
    os.makedirs(tmp_path / "old")
    owner = tmp_path / "old" / "owner.json"
    owner.write_text(json.dumps({"token": "theirs", "host": "elsewhere", "pid": 1, "renewed": real() + 10**6}))
    os.utime(owner, (real() - 120, real() - 120))  # written two minutes ago by the store's clock
    monkeypatch.setattr(lease_module.time, "time", lambda: real() - 10**6)  # and a host clock far behind
    LeagueStore(str(tmp_path)).lease_run("old").release()  # lapsed: taken
    assert not list((tmp_path / "old").glob(".clock-*"))  # the clock's probes are removed
