"""Self-play on Ray: rollout workers and the learner as actors, thin wrappers of the plain classes.

- ``RaySampler`` starts ``num_workers`` ``RolloutWorker`` actors that share the run's ``num_envs``
  games (``split_games``). Each update, the learner's weights go to all of them as one object in
  the object store; each worker plays its games for ``horizon`` steps and returns its fragment.
  A worker that dies (killed process, lost node) is restarted by Ray (``max_restarts=-1``) and
  its fragment is collected again, with fresh games, so no sample is missing or duplicated; the
  log says so.
- ``RayLearner`` runs ``selfplay.learner.Learner`` in an actor, on a GPU when ``learner_gpus`` > 0;
  it receives the fragments' object references and concatenates them itself.

``selfplay.trainer.Trainer`` drives both exactly as it drives the local sampler and learner.
"""

from __future__ import annotations

import os
import time

import numpy as np
import ray
import torch
from ray.exceptions import ActorUnavailableError, RayActorError

from envs.game import ACTION_SIZE
from selfplay.config import TrainConfig
from selfplay.features import input_size
from selfplay.learner import Batch, Learner
from selfplay.rollout import EpisodeStats, RolloutWorker, concatenate, game_seed
from selfplay.trainer import split_games


def set_torch_threads(config: TrainConfig, default: int) -> None:
    """Torch threads of an actor's process: ``torch_threads`` if set, else ``default``."""
    torch.set_num_threads(config.torch_threads or default)


class RolloutWorkerActor(RolloutWorker):
    """``RolloutWorker`` as Ray runs it: the same class, plus what only a process can tell."""

    def __init__(self, config: TrainConfig, worker_index: int, first_game: int, num_games: int):
        set_torch_threads(config, 1)  # one CPU per worker
        super().__init__(config, worker_index, first_game, num_games)

    def process_id(self) -> int:
        return os.getpid()

    def restart_games(self, generation: int, first_game: int) -> None:
        """New games after a restart, seeded apart from the ones the dead process played."""
        seeds = [game_seed(self.config.seed * 1_000 + generation, first_game + m) for m in range(self.env.num_games)]
        self.collector.reset(seed=seeds)


class RaySampler:
    """Collects each batch with ``num_workers`` rollout actors."""

    MAX_ATTEMPTS = 5
    RESTART_SECONDS = 120.0
    """How long a dead worker may take to come back before the update fails."""

    def __init__(self, config: TrainConfig):
        self.config = config
        actor = ray.remote(num_cpus=1, max_restarts=-1, max_task_retries=0)(RolloutWorkerActor)
        self.shares = split_games(config.num_envs, config.num_workers)
        self.workers = [actor.remote(config, w, first, count) for w, (first, count) in enumerate(self.shares)]
        self.generations = [0] * len(self.workers)
        self.opponent_refs: list = []
        """The history opponents' pool, one object per snapshot (sent again to a restarted worker)."""
        self.notes: list[str] = []
        """What happened since the trainer last read them (worker restarts)."""

    def submit(self, learner: "RayLearner", start_step: int) -> dict:
        """Start every worker's fragment with the learner's current weights; returns the pending collection."""
        weights_ref = learner.weights_ref()
        refs = [w.collect.options(num_returns=2).remote(weights_ref, start_step) for w in self.workers]
        return {"weights": weights_ref, "start_step": start_step, "refs": refs}

    def gather(self, pending: dict) -> tuple[list, EpisodeStats]:
        """Wait for every fragment, collecting again those of workers that died. Returns (batch refs, stats)."""
        stats = EpisodeStats()
        batch_refs = []
        for w, (batch_ref, stats_ref) in enumerate(pending["refs"]):
            for attempt in range(1, self.MAX_ATTEMPTS + 1):
                try:
                    stats = stats.merge(ray.get(stats_ref))
                    break
                except RayActorError as error:
                    if attempt == self.MAX_ATTEMPTS:
                        raise RuntimeError(f"rollout worker {w} died {attempt} times in one update") from error
                    self.notes.append(f"rollout worker {w} died ({type(error).__name__}); Ray restarted it, "
                                      f"its fragment is collected again with new games")
                    batch_ref, stats_ref = self.collect_again(w, pending)
            batch_refs.append(batch_ref)
        return batch_refs, stats

    def add_opponent(self, weights: dict[str, np.ndarray]) -> None:
        """Every worker's pool of history opponents gains this snapshot (before its next collection)."""
        ref = ray.put(weights)
        self.opponent_refs.append(ref)
        ray.get([w.add_opponent.remote(ref) for w in self.workers])

    def collect_again(self, w: int, pending: dict) -> tuple:
        """Once Ray has brought worker ``w`` back, give it new games and submit its fragment again."""
        self.generations[w] += 1
        worker = self.workers[w]
        deadline = time.monotonic() + self.RESTART_SECONDS
        while True:
            try:
                ray.get(worker.set_opponent_pool.remote(*self.opponent_refs))  # the pool before the games' draws
                ray.get(worker.restart_games.remote(self.generations[w], self.shares[w][0]))
                break
            except ActorUnavailableError:  # still restarting
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.5)
        return worker.collect.options(num_returns=2).remote(pending["weights"], pending["start_step"])

    def get_state(self) -> list[tuple[dict, dict]]:
        return ray.get([w.get_state.remote() for w in self.workers])

    def set_state(self, states: list[tuple[dict, dict]]) -> None:
        if len(states) != len(self.workers):
            self.notes.append(f"the saved state holds {len(states)} workers' games and this run has "
                              f"{len(self.workers)} workers: the workers start new games")
            return
        ray.get([w.set_state.remote(*state) for w, state in zip(self.workers, states)])

    def process_ids(self) -> list[int]:
        return ray.get([w.process_id.remote() for w in self.workers])

    def close(self) -> None:
        for worker in self.workers:
            ray.kill(worker)


class LearnerActor:
    """A ``Learner`` in its own process; the driver calls its methods by name."""

    def __init__(self, config: TrainConfig):
        # The learner asks Ray for no CPU: in the synchronous loop it works while the workers wait, and
        # uses every core; with --overlap it leaves the workers theirs (on a shared machine).
        cores = os.cpu_count() or 1
        set_torch_threads(config, max(1, cores - config.num_workers) if config.overlap else cores)
        torch.manual_seed(config.seed)  # the same initial networks as a local run
        device = "cuda" if config.learner_gpus > 0 and torch.cuda.is_available() else "cpu"
        self.learner = Learner(config, input_size(config.features), ACTION_SIZE, device=device)

    def update(self, *fragments: Batch) -> dict:
        return self.learner.update(concatenate(list(fragments)))

    def call(self, method: str, *args):
        return getattr(self.learner, method)(*args)


class RayLearner:
    """The driver's handle on the learner actor, with the methods of ``Learner`` the trainer uses."""

    def __init__(self, config: TrainConfig):
        options = {"num_gpus": config.learner_gpus} if config.learner_gpus > 0 else {"num_cpus": 0}
        self.actor = ray.remote(**options)(LearnerActor).remote(config)
        self._weights_ref = None
        self.config = config

    def weights_ref(self):
        """The current weights as one object in the object store (fetched once per update)."""
        if self._weights_ref is None:
            self._weights_ref = self.actor.call.remote("weights")
        return self._weights_ref

    def weights(self) -> dict[str, np.ndarray]:
        return ray.get(self.weights_ref())

    def update(self, batch_refs: list) -> dict:
        metrics = ray.get(self.actor.update.remote(*batch_refs))
        self._weights_ref = None
        return metrics

    def model_metadata(self) -> dict:
        return ray.get(self.actor.call.remote("model_metadata"))

    def training_state(self):
        return ray.get(self.actor.call.remote("training_state"))

    def load_training_state(self, arrays, metadata) -> None:
        ray.get(self.actor.call.remote("load_training_state", arrays, metadata))
        self._weights_ref = None
