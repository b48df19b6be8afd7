"""Self-play training: collect, update, log, snapshot, resume.

``Trainer`` runs the loop of one run: the sampler collects a batch with the current weights, the
learner updates, and the ``LeagueStore`` receives a snapshot every ``save_every`` updates and at
the end, with the full training state beside it so that ``resume`` continues the run exactly.

The sampler and the learner are either plain objects in this process (``LocalSampler`` around one
``RolloutWorker`` holding every game, and ``Learner``), or their Ray counterparts of
``selfplay.distributed`` with the same methods: the loop is the same code.
"""

from __future__ import annotations

import dataclasses
import datetime
import os
import time

import numpy as np
import torch

from envs.game import ACTION_SIZE
from league.store import CheckpointError, LeagueStore
from selfplay.config import TrainConfig, parse_opponents
from selfplay.features import input_size
from selfplay.learner import Batch, Learner
from selfplay.rollout import EpisodeStats, RolloutWorker

# Fields that may differ when a run is resumed; every other field must match the stored run.
RESUMABLE_CHANGES = ("total_steps", "resume", "quiet", "logdir", "torch_threads", "league", "s3_endpoint",
                     "num_workers", "overlap", "learner_gpus", "league_service")


@dataclasses.dataclass
class UpdateReport:
    """What one update did, for the progress line and TensorBoard."""

    update: int
    steps: int
    collect_seconds: float
    update_seconds: float
    games: dict
    learner: dict
    worker_seconds: float = 0.0
    """Time the slowest worker spent collecting, measured inside it (the rest of collect_seconds is transport)."""
    notes: list[str] = dataclasses.field(default_factory=list)
    """Events worth a line in the log (a worker restarted, a fragment collected again)."""


class TrainingDiverged(RuntimeError):
    """An update gave a non-finite loss: training stops, and nothing of that update is saved."""


class LocalSampler:
    """Collects batches in this process with one worker that holds every game of the run."""

    def __init__(self, config: TrainConfig):
        self.worker = RolloutWorker(config, worker_index=0, first_game=0, num_games=config.num_envs)
        self.notes: list[str] = []

    def submit(self, learner: Learner, start_step: int) -> tuple[Batch, EpisodeStats]:
        """Collect at once (one process has nothing to overlap); ``gather`` hands the result over."""
        return self.worker.collect(learner.weights(), start_step)

    def gather(self, pending: tuple[Batch, EpisodeStats]) -> tuple[Batch, EpisodeStats]:
        return pending

    def add_opponent(self, weights: dict[str, np.ndarray]) -> None:
        self.worker.add_opponent(weights)

    def get_state(self) -> list[tuple[dict, dict]]:
        return [self.worker.get_state()]

    def set_state(self, states: list[tuple[dict, dict]]) -> None:
        if len(states) != 1:
            self.notes.append(f"the saved state holds {len(states)} workers' games and a local run has one "
                              "worker: it starts new games")
            return
        self.worker.set_state(*states[0])

    def close(self) -> None:
        pass


def split_games(num_envs: int, num_workers: int) -> list[tuple[int, int]]:
    """(first game, number of games) of each worker, as even as possible."""
    base, extra = divmod(num_envs, num_workers)
    shares, first = [], 0
    for w in range(num_workers):
        count = base + (1 if w < extra else 0)
        shares.append((first, count))
        first += count
    return shares


class Trainer:
    """Self-play training of one run."""

    def __init__(self, config: TrainConfig, store: LeagueStore | None = None, *, backend: str = "local"):
        """``backend``: "local" (everything in this process) or "ray" (actors on the Ray cluster joined)."""
        if backend not in ("local", "ray"):
            raise ValueError(f"backend must be 'local' or 'ray', got {backend!r}")
        self.config = config.validate()
        self.store = store if store is not None else LeagueStore(config.league, config.s3_endpoint)
        if config.torch_threads:
            torch.set_num_threads(config.torch_threads)
        saved_state = self.store.exists(self.store.training_state_path(config.run_id))
        if config.resume:
            if not self.store.has_run(config.run_id):
                raise FileNotFoundError(f"--resume: run {config.run_id!r} is not in the league {config.league!r}")
            self._check_resumable(self.store.read_run_config(config.run_id))
            if not saved_state and self.store.snapshots(config.run_id):
                raise CheckpointError(f"--resume: run {config.run_id!r} has snapshots but no training state "
                                      f"({self.store.training_state_path(config.run_id)} is missing): remove the folder "
                                      f"{self.store.run_path(config.run_id)} to start it again, or choose another --run-id")
        elif self.store.has_run(config.run_id):
            saved_nothing = "" if saved_state or self.store.snapshots(config.run_id) else (
                " (it stopped before its first save: --resume starts it from the beginning)")
            raise FileExistsError(
                f"run {config.run_id!r} already exists in the league {config.league!r}{saved_nothing}: "
                "pass --resume to continue it, or choose another --run-id"
            )
        if config.overlap and backend == "local":
            raise ValueError("--overlap needs Ray: one process cannot collect while it updates (drop --local)")
        if config.league_service and backend == "local":
            raise ValueError("--league-service needs Ray: the service is a Ray actor (drop --local)")
        self.lease = self.store.lease_run(config.run_id)
        """This trainer's right to write the run (``RunBusyError`` here if another trainer holds it)."""
        if backend == "ray":
            from selfplay.distributed import RayLearner, RaySampler

            self.learner = RayLearner(config)
            self.sampler = RaySampler(config)
        else:
            torch.manual_seed(config.seed)  # network initialisation
            self.learner = Learner(config, input_size(config.features), ACTION_SIZE)
            self.sampler = LocalSampler(config)
        self.steps = 0
        self.updates = 0
        self._pending = None
        """With ``overlap``: the collection under way for the next update."""
        self.uses_history = "history" in parse_opponents(config.opponents)
        """Whether each snapshot joins the pool of history opponents of the rollout workers."""
        if config.resume and saved_state:
            try:
                self._load_training_state()
            except (CheckpointError, KeyError, TypeError, ValueError, RuntimeError) as error:
                self.lease.release()
                path = self.store.training_state_path(config.run_id)
                raise CheckpointError(error if isinstance(error, CheckpointError) else
                                      f"{path}: not a training state this run can continue from: {error!r}") from None
        else:  # a new run, or one resumed that had saved nothing yet: it starts from the beginning
            self.store.write_run_config(config.run_id, config.to_dict())

    def _check_resumable(self, stored: dict) -> None:
        mine = self.config.to_dict()
        changed = [k for k in mine if k not in RESUMABLE_CHANGES and k in stored and stored[k] != mine[k]]
        if changed:
            detail = ", ".join(f"{k}: stored {stored.get(k)!r}, asked {mine[k]!r}" for k in changed)
            raise ValueError(f"--resume: the run {self.config.run_id!r} was made with other settings ({detail})")

    # --- the loop --------------------------------------------------------------------------
    def train_one_update(self) -> UpdateReport:
        """Collect a batch (or take the one collected during the last update) and update on it.

        With ``overlap``, the next batch is started with the current weights before the update, so
        it is one update behind the learner; the update's ratio uses the logged behaviour
        distribution, so it stays a valid PPO update.
        """
        begin = time.perf_counter()
        pending = self._pending if self._pending is not None else self.sampler.submit(self.learner, self.steps)
        self._pending = None
        batch, stats = self.sampler.gather(pending)
        collected = time.perf_counter()
        if self.config.overlap and self.updates + 1 < self.config.num_updates:
            self._pending = self.sampler.submit(self.learner, self.steps + self.config.batch_steps)
        metrics = self.learner.update(batch)
        self._check_finite(metrics)
        done = time.perf_counter()
        self.steps += self.config.batch_steps
        self.updates += 1
        notes, self.sampler.notes = list(self.sampler.notes), []
        if stats.unstable:
            notes.append(f"{stats.unstable} games ended as MuJoCo found them unstable (no result; see the log)")
        return UpdateReport(self.updates, self.steps, collected - begin, done - collected, stats.summary(), metrics,
                            stats.seconds, notes)

    def run(self, stop_after: int | None = None, on_update=None, should_stop=None) -> None:
        """Train until ``total_steps`` (or ``stop_after`` more updates, or ``should_stop()``), saving as configured.

        ``on_update(report, snapshot_path)`` is called after each update (path None when none was
        saved). Stopping early always saves the training state, so ``resume`` continues from there.
        """
        c = self.config
        target = c.num_updates if stop_after is None else min(c.num_updates, self.updates + stop_after)
        while self.updates < target:
            report = self.train_one_update()
            stopping = self.updates == target or (should_stop is not None and should_stop())
            path = None
            if self.updates % c.save_every == 0 or self.updates == c.num_updates:
                path = self.save()
            elif stopping:
                self.save_training_state()  # stopped early: keep what --resume needs
            if on_update is not None:
                on_update(report, path)
            if stopping:
                break

    def _check_finite(self, metrics: dict) -> None:
        """Stop (``TrainingDiverged``) on a non-finite loss, before anything of this update is saved."""
        bad = {name: metrics[name] for name in ("loss", "policy_loss", "kl_penalty", "value_loss")
               if not np.isfinite(metrics[name])}
        if bad:
            snapshots = self.store.snapshots(self.config.run_id)
            raise TrainingDiverged(
                f"update {self.updates + 1} of run {self.config.run_id!r} gave a non-finite loss "
                f"({', '.join(f'{k} {v}' for k, v in bad.items())}): training stopped and nothing of it was saved; "
                f"the last good snapshot is {snapshots[-1].path if snapshots else 'none (none was saved yet)'}")

    # --- saving ----------------------------------------------------------------------------
    def snapshot_metadata(self) -> dict:
        return dict(self.learner.model_metadata(), algo=self.config.algo, config=self.config.to_dict(),
                    step=self.steps, updates=self.updates,
                    saved_at=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"))

    def save(self) -> str:
        """A snapshot at the current step, and the training state beside it."""
        weights = self.learner.weights()
        path = self.store.save_snapshot(self.config.run_id, self.steps, weights, self.snapshot_metadata())
        self.save_training_state()
        if self.uses_history:
            self.sampler.add_opponent(weights)
        return path

    def save_training_state(self) -> str:
        arrays, learner_meta = self.learner.training_state()
        workers = []
        # With a collection under way the games are ahead of the learner: they are not saved, and a
        # resumed run starts new games (everything else continues exactly).
        worker_states = [] if self._pending is not None else self.sampler.get_state()
        for w, (worker_arrays, worker_meta) in enumerate(worker_states):
            arrays.update({f"worker/{w}/{name}": value for name, value in worker_arrays.items()})
            workers.append(worker_meta)
        metadata = dict(self.snapshot_metadata(), learner=learner_meta, workers=workers)
        return self.store.save_training_state(self.config.run_id, arrays, metadata)

    def _load_training_state(self) -> None:
        arrays, metadata = self.store.load_training_state(self.config.run_id)
        if metadata["num_policies"] != self.config.num_policies:
            raise CheckpointError("training state holds another cascade than the configuration asks for")
        self.learner.load_training_state(arrays, metadata["learner"])
        states = []
        for w, worker_meta in enumerate(metadata["workers"]):
            prefix = f"worker/{w}/"
            states.append(({n[len(prefix):]: v for n, v in arrays.items() if n.startswith(prefix)}, worker_meta))
        if states:
            self.sampler.set_state(states)
        self.steps = int(metadata["step"])
        self.updates = int(metadata["updates"])
        if self.uses_history:  # the pool as it was: every snapshot saved up to this step, in order
            for info in self.store.snapshots(self.config.run_id):
                if info.step <= self.steps:
                    self.sampler.add_opponent(self.store.load_snapshot(self.config.run_id, info.step)[0])

    def close(self) -> None:
        """Stop the workers (a collection still under way is dropped) and give the run's lease back."""
        self._pending = None
        self.sampler.close()
        self.lease.release()


def default_logdir(config: TrainConfig, store: LeagueStore) -> str:
    if config.logdir:
        return config.logdir
    if store.is_local:
        return os.path.join(store.root, config.run_id, "tensorboard")
    return os.path.join("runs", config.run_id, "tensorboard")


def report_scalars(report: UpdateReport, batch_steps: int) -> dict[str, float]:
    """Every figure of an update, by TensorBoard tag."""
    seconds = report.collect_seconds + report.update_seconds
    scalars = {
        "charts/steps_per_second": batch_steps / seconds,
        "charts/sampling_steps_per_second": batch_steps / report.collect_seconds,
        "time/collect_seconds": report.collect_seconds,
        "time/update_seconds": report.update_seconds,
        "charts/beta": float(report.learner["beta"]),
    }
    for name, value in report.games.items():
        if name.startswith("vs_"):
            scalars[f"opponents/{name[3:]}"] = float(value)
        elif name.startswith("shaping_") and name != "shaping_return":
            scalars[f"shaping/{name[len('shaping_'):]}"] = float(value)
        else:
            scalars[f"games/{name}"] = float(value)
    for name in ("loss", "policy_loss", "kl_penalty", "value_loss", "entropy", "clip_fraction", "explained_variance"):
        scalars[f"losses/{name}"] = float(report.learner[name])
    for name in ("kl_after_update", "reward_scale"):
        if name in report.learner:
            scalars[f"charts/{name}"] = float(report.learner[name])
    for kind in ("kl_self", "kl_to_deeper", "kl_to_shallower"):
        for level, value in enumerate(np.atleast_1d(report.learner[kind]), start=1):
            scalars[f"{kind}/pi_{level}"] = float(value)
    return scalars
