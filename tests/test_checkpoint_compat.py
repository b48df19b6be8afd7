"""Files written by earlier code: they load, and a run saved by it continues exactly as that code would.

``tests/data/main-f805fa7`` was written by ``tests/data/make_checkpoint.py`` run on commit f805fa7
(before the nested state dicts and the one ``Policy``): a tiny PC run stopped after 2 of its 3
updates, and the SHA-256 of every array of the snapshot that code saved when it continued to the end,
on the CPU that wrote it and (``--continuation``) on others: bytes differ between CPUs, so the exact
check is against the digests of this CPU's kind where they were recorded. On a CPU with none, the
continuation is compared with the arrays recorded on another, within a tolerance wide enough for
other float roundings in the one update it replays (Adam turns a near-zero gradient's rounding into
a step of up to lr) and narrow enough to catch a resume that lost the observation normaliser or
loaded other networks; lost optimizer or random state shows only in the exact check.
"""

import json
import os
import shutil

import numpy as np
import pytest
from data.make_checkpoint import digests, flat

from league.arrays import CheckpointError, encode_arrays, flatten_state
from league.match import load_policy
from league.store import LeagueStore
from selfplay.config import TrainConfig
from selfplay.trainer import Trainer

OLD = os.path.join(os.path.dirname(os.path.abspath(__file__)), "data", "main-f805fa7")


@pytest.fixture
def old_league(tmp_path):
    shutil.copytree(os.path.join(OLD, "run"), tmp_path / "old-run")
    return tmp_path


def test_a_run_saved_by_earlier_code_continues_bit_for_bit(old_league):
    stored = json.load(open(old_league / "old-run" / "run.json"))
    config = TrainConfig.from_dict(dict(stored, league=str(old_league), resume=True)).validate()
    trainer = Trainer(config)
    assert trainer.steps == 128 and trainer.updates == 2 and len(trainer.sampler.worker.collector.pool) == 2
    trainer.run()
    trainer.close()
    expected = json.load(open(os.path.join(OLD, "expected.json")))
    arrays, metadata = LeagueStore(str(old_league)).load_snapshot("old-run")
    assert metadata["step"] == expected["step"] == 192
    recorded = [expected["sha256"], *expected.get("sha256_by_cpu", {}).values()]
    if digests(arrays) in recorded:
        return  # bit for bit, as the old code continued it on a CPU of this kind
    other = json.load(open(os.path.join(OLD, "expected-arrays.json")))["arrays"]
    got = flat(arrays)
    assert got.keys() == other.keys()
    for name, value in got.items():
        np.testing.assert_allclose(
            np.asarray(value, dtype=np.float64),
            np.asarray(other[name]),
            atol=5e-3,
            rtol=1e-3,
            err_msg=f"{name}: no recorded digests match this CPU's, and the arrays differ",
        )


def test_snapshots_written_by_earlier_code_load_and_act(old_league):
    store = LeagueStore(str(old_league))
    for info in store.snapshots("old-run"):
        policy = load_policy(store, "old-run", info.step)
        assert policy.step == info.step and policy.features == "egocentric" and policy.cascade.num_policies == 3
        actions = policy.act(np.zeros((4, 120), dtype=np.float32), policy_index=2)
        assert actions.shape == (4, 8) and np.all(np.isfinite(actions))


def test_array_names_that_cannot_nest_are_refused_naming_the_file(old_league):
    store = LeagueStore(str(old_league))
    arrays, metadata = store.load_snapshot("old-run", 64)
    flat = flatten_state(arrays)
    flat["cascade"] = np.zeros(1)  # both an array and the folder of the cascade's arrays
    path = store.snapshot_path("old-run", 64)
    store.write_bytes(path, encode_arrays(flat, metadata, kind="snapshot"))
    with pytest.raises(CheckpointError, match="step-000000000064.arrow: array .*collides"):
        store.load_snapshot("old-run", 64)
