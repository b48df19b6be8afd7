"""Write a small run the way the code of a given checkout saves it, for tests/test_checkpoint_compat.py.

    python tests/data/make_checkpoint.py OUT       # with the checkout to record on sys.path
    python tests/data/make_checkpoint.py OUT --continuation LABEL   # the same checkout, another CPU

Trains a tiny PC run (3 policies, egocentric inputs, dense shaping, history opponents, reward
scaling) for 2 of its 3 updates, saving after each, and copies the run's folder to OUT/run; then
continues it to the end in a scratch copy and writes OUT/expected.json: the SHA-256 of every array
of the final snapshot. A later checkout that loads OUT/run and continues it must reach the same
bytes on the same CPU.

Bytes differ between CPUs (other vector units give other float roundings, in torch's kernels and
so in the rollouts), so ``--continuation LABEL`` continues the stored OUT/run with the checkout on
this CPU and records its digests under LABEL (``sha256_by_cpu``), and its arrays in
OUT/expected-arrays.json: on a CPU with no recorded digests the test compares with those.
"""

import hashlib
import json
import os
import shutil
import sys
import tempfile

import numpy as np

from league.store import LeagueStore
from selfplay.config import TrainConfig
from selfplay.presets import preset
from selfplay.trainer import Trainer

CONFIG = dict(num_policies=3, hidden=8, num_envs=2, horizon=32, minibatches=2, epochs=1,
              total_steps=3 * 64, save_every=1, quiet=True, seed=11, run_id="old-run", features="egocentric",
              shaping="dense", opponents="latest=0.5,history=0.3,still=0.1,random=0.1", normalise_rewards=True,
              fall_z_offset=-0.5, max_cycles=20)


def flat(arrays: dict, prefix: str = "") -> dict:
    out = {}
    for key, value in arrays.items():
        if isinstance(value, dict):
            out.update(flat(value, f"{prefix}{key}/"))
        else:
            out[f"{prefix}{key}"] = value
    return out


def digests(arrays: dict) -> dict:
    return {name: hashlib.sha256(np.ascontiguousarray(value).tobytes()).hexdigest()
            for name, value in sorted(flat(arrays).items())}


def continue_stored(run: str) -> tuple[dict, dict]:
    """The final snapshot's arrays and metadata after continuing a copy of the stored ``run`` to its end."""
    with tempfile.TemporaryDirectory() as league:
        shutil.copytree(run, os.path.join(league, "old-run"))
        stored = json.load(open(os.path.join(run, "run.json")))
        trainer = Trainer(TrainConfig.from_dict(dict(stored, league=league, resume=True)).validate())
        trainer.run()
        trainer.close()
        return LeagueStore(league).load_snapshot("old-run")


def record_continuation(out: str, label: str) -> None:
    arrays, metadata = continue_stored(os.path.join(out, "run"))
    path = os.path.join(out, "expected.json")
    expected = json.load(open(path))
    assert metadata["step"] == expected["step"], (metadata["step"], expected["step"])
    expected.setdefault("sha256_by_cpu", {})[label] = digests(arrays)
    with open(path, "w") as handle:
        json.dump(expected, handle, indent=1, sort_keys=True)
    with open(os.path.join(out, "expected-arrays.json"), "w") as handle:
        json.dump({"cpu": label, "arrays": {k: np.asarray(v).tolist() for k, v in flat(arrays).items()}}, handle)


def main(out: str) -> None:
    with tempfile.TemporaryDirectory() as league:
        trainer = Trainer(preset("pc").replace(**CONFIG, league=league).validate())
        trainer.run(stop_after=2)
        trainer.close()
        shutil.copytree(os.path.join(league, "old-run"), os.path.join(out, "run"),
                        ignore=shutil.ignore_patterns("owner.json", ".tmp-*"))
        resumed = Trainer(preset("pc").replace(**CONFIG, league=league, resume=True).validate())
        resumed.run()
        resumed.close()
        arrays, metadata = LeagueStore(league).load_snapshot("old-run")
        with open(os.path.join(out, "expected.json"), "w") as handle:
            json.dump({"step": metadata["step"], "sha256": digests(arrays)}, handle, indent=1, sort_keys=True)


if __name__ == "__main__":
    if len(sys.argv) == 4 and sys.argv[2] == "--continuation":
        record_continuation(sys.argv[1], sys.argv[3])
    else:
        main(sys.argv[1])
