"""Self-play on a real local Ray: workers and learner as actors, ray job submit, faults survived.

The Ray head comes from ``conftest.py``: started on 127.0.0.1 for the session, stopped by its
own process id at the end.
"""

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import ray
import torch
from servers import run_ray_job

from league.arrays import flatten_state
from league.match import load_policy
from league.store import LeagueStore
from selfplay import distributed
from selfplay.batch import concatenate
from selfplay.config import TrainConfig
from selfplay.distributed import RayLearner, RaySampler, ray_backend
from selfplay.presets import preset
from selfplay.trainer import Trainer

pytestmark = pytest.mark.ray

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BIN = os.path.dirname(sys.executable)
SMALL = dict(num_envs=4, num_workers=2, horizon=128, minibatches=4, epochs=2, save_every=1, quiet=True)


def small_config(tmp_path, **overrides) -> TrainConfig:
    values = dict(**SMALL, total_steps=3 * 4 * 128, league=str(tmp_path / "league"), seed=5)
    values.update(overrides)
    return preset("pc").replace(**values).validate()


def train_on_ray(config):
    """Train ``config`` with Ray actors; the report of each update."""
    trainer = Trainer(config, backend=ray_backend)
    reports = []
    try:
        trainer.run(on_update=lambda report, path: reports.append(report))
    finally:
        trainer.close()
    return reports


def test_ray_run_trains_saves_and_samples_exactly_the_batch_asked(connected, tmp_path):
    config = small_config(tmp_path, learn_from="both")
    reports = train_on_ray(config)
    assert [r.learner.samples for r in reports] == [4 * 128 * 2] * 3
    store = LeagueStore(config.run.league)
    assert [s.step for s in store.snapshots(config.run.run_id)] == [512, 1024, 1536]
    policy = load_policy(store, config.run.run_id)
    assert policy.act(np.zeros(120)).shape == (8,)


def test_overlapped_collection_trains_on_whole_batches(connected, tmp_path):
    config = small_config(tmp_path, overlap=True, total_steps=4 * 512)
    reports = train_on_ray(config)
    assert [r.learner.samples for r in reports] == [512] * 4
    assert [s.step for s in LeagueStore(config.run.league).snapshots(config.run.run_id)] == [512, 1024, 1536, 2048]
    assert all(np.isfinite(r.learner.loss) for r in reports)


def test_one_ray_worker_reproduces_the_local_run(connected, tmp_path):
    threads = torch.get_num_threads()
    local = Trainer(small_config(tmp_path / "local", num_workers=1, torch_threads=1))
    local.run()
    torch.set_num_threads(threads)
    distributed = Trainer(small_config(tmp_path / "ray", num_workers=1, torch_threads=1), backend=ray_backend)
    try:
        distributed.run()
    finally:
        distributed.close()
    a = flatten_state(LeagueStore(str(tmp_path / "local" / "league")).load_snapshot("pc-seed5")[0])
    b = flatten_state(LeagueStore(str(tmp_path / "ray" / "league")).load_snapshot("pc-seed5")[0])
    assert a and a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


def test_an_overlapped_run_reproduces_itself(connected, tmp_path):
    """With --overlap the next batch is collected with the weights from before each update, whatever the
    timing: two seeded runs end with the same weights."""
    threads, finals = torch.get_num_threads(), []
    for name in ("first", "second"):
        config = small_config(tmp_path / name, overlap=True, num_workers=1, torch_threads=1, total_steps=4 * 512)
        train_on_ray(config)
        torch.set_num_threads(threads)
        finals.append(flatten_state(LeagueStore(config.run.league).load_snapshot(config.run.run_id)[0]))
    a, b = finals
    assert a and a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


@pytest.mark.warp
def test_warp_rollout_actors_train_and_one_reproduces_the_local_warp_run(connected, tmp_path):
    """--backend warp on Ray: rollout actors with their games on Warp's (CPU) device, fragments of tensors."""
    warp = dict(backend="warp", horizon=8, total_steps=3 * 4 * 8, max_cycles=12, torch_threads=1)
    reports = train_on_ray(small_config(tmp_path / "two", **warp))
    assert [r.learner.samples for r in reports] == [4 * 8] * 3
    assert sum(r.games["games"] for r in reports) > 0 and all(np.isfinite(r.learner.loss) for r in reports)
    threads = torch.get_num_threads()
    local = Trainer(small_config(tmp_path / "local", num_workers=1, **warp))
    try:
        local.run()
    finally:
        local.close()
    torch.set_num_threads(threads)
    train_on_ray(small_config(tmp_path / "one", num_workers=1, **warp))
    a = flatten_state(LeagueStore(str(tmp_path / "local" / "league")).load_snapshot("pc-seed5")[0])
    b = flatten_state(LeagueStore(str(tmp_path / "one" / "league")).load_snapshot("pc-seed5")[0])
    assert a and a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


def test_a_killed_worker_is_restarted_and_its_fragment_collected_again(connected, tmp_path, monkeypatch):
    playing = tmp_path / "worker-0-is-playing"

    class ReportingWorker(distributed.RolloutWorkerActor):
        """Worker 0 writes ``playing`` once it has played 20 control steps of its fragment (of 4000)."""

        def __init__(self, config, worker_index, first_game, num_games):
            super().__init__(config, worker_index, first_game, num_games)
            if worker_index == 0:
                step, played = self.env.step, [0]

                def reporting_step(actions):
                    played[0] += 1
                    if played[0] == 20:
                        playing.touch()
                    return step(actions)

                self.env.step = reporting_step

    monkeypatch.setattr(distributed, "RolloutWorkerActor", ReportingWorker)  # what RaySampler starts
    config = small_config(tmp_path, horizon=4000, total_steps=4 * 4000)
    torch.manual_seed(0)
    sampler, learner = RaySampler(config), RayLearner(config)
    try:
        pids = sampler.process_ids()
        pending = sampler.submit(learner.weights(), 0)
        deadline = time.monotonic() + 120
        while not playing.exists():  # the worker is now collecting, far from its fragment's end
            assert time.monotonic() < deadline, "worker 0 did not start collecting"
            time.sleep(0.01)
        os.kill(pids[0], signal.SIGKILL)
        batch_refs, stats = sampler.gather(pending)
        assert any("rollout worker 0 died" in note for note in sampler.notes)
        batch = concatenate(ray.get(batch_refs))
        assert batch.obs.shape == (4000, 4, 120) and batch.num_samples == 4 * 4000
        assert np.all(np.abs(batch.obs).sum(axis=-1) > 0)  # no hole where the lost fragment was
        assert sampler.process_ids()[0] != pids[0]
        metrics = learner.update(batch_refs)
        assert metrics.samples == 4 * 4000
    finally:
        sampler.close()
        learner.close()


def driver(head, tmp_path, *flags, **kwargs):
    env = dict(head["env"], RAY_ADDRESS=head["address"])
    command = [
        sys.executable,
        os.path.join(ROOT, "selfplay", "train.py"),
        "--num-envs",
        "4",
        "--num-workers",
        "2",
        "--horizon",
        "128",
        "--minibatches",
        "4",
        "--epochs",
        "1",
        "--save-every",
        "1",
        "--league",
        str(tmp_path / "league"),
        "--run-id",
        "ray-run",
        *flags,
    ]
    return subprocess.Popen(
        command, env=env, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, **kwargs
    )


def wait_for(path, process, timeout=180):
    deadline = time.monotonic() + timeout
    while not os.path.exists(path):
        if process.poll() is not None:
            raise AssertionError(f"the driver exited early:\n{process.stdout.read()}")
        if time.monotonic() > deadline:
            raise AssertionError(f"{path} did not appear")
        time.sleep(0.2)


def test_killed_driver_resumes_and_sigterm_saves_cleanly(head, tmp_path):
    state = tmp_path / "league" / "ray-run" / "training-state.arrow"
    first = driver(head, tmp_path, "--total-steps", str(40 * 512))
    wait_for(state, first)
    first.send_signal(signal.SIGKILL)
    first.wait(timeout=60)
    saved = LeagueStore(str(tmp_path / "league")).load_training_state("ray-run")[1]["step"]
    assert saved >= 512
    # Resumed, then stopped by SIGTERM: it saves and exits with 128 + SIGTERM (stopped, not finished).
    second = driver(head, tmp_path, "--total-steps", str(40 * 512), "--resume")
    deadline = time.monotonic() + 180
    store = LeagueStore(str(tmp_path / "league"))
    while store.load_training_state("ray-run")[1]["step"] <= saved:
        assert second.poll() is None and time.monotonic() < deadline
        time.sleep(0.2)
    second.send_signal(signal.SIGTERM)
    out, _ = second.communicate(timeout=180)
    assert second.returncode == 128 + signal.SIGTERM, out
    assert "resumed at step" in out and "training state saved" in out
    stopped = store.load_training_state("ray-run")[1]["step"]
    assert saved < stopped < 40 * 512
    # And a last resume runs to the end of a shorter budget already passed: nothing more to do.
    third = driver(head, tmp_path, "--total-steps", str(stopped + 512), "--resume")
    out, _ = third.communicate(timeout=300)
    assert third.returncode == 0, out
    steps = [s.step for s in store.snapshots("ray-run")]
    assert steps[-1] == stopped + 512 and steps == sorted(set(steps))


def test_ray_job_submit_end_to_end(head, tmp_path):
    league = tmp_path / "league"
    command = [
        os.path.join(BIN, "ray"),
        "job",
        "submit",
        "--address",
        head["dashboard"],
        "--working-dir",
        ROOT,
        "--",
        "python",
        "selfplay/train.py",
        "--num-envs",
        "4",
        "--num-workers",
        "2",
        "--horizon",
        "128",
        "--minibatches",
        "4",
        "--epochs",
        "1",
        "--total-steps",
        "1024",
        "--league",
        str(league),
        "--run-id",
        "job-run",
    ]
    done = run_ray_job(command, head["env"], timeout=600)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "succeeded" in (done.stdout + done.stderr).lower()
    assert [s.step for s in LeagueStore(str(league)).snapshots("job-run")] == [1024]
