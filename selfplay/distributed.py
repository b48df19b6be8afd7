"""Self-play on Ray: rollout workers and the learner as actors, thin wrappers of the plain classes.

- ``RaySampler`` starts ``num_workers`` ``RolloutWorker`` actors that share the run's ``num_envs``
  games (``split_games``). Each update, the learner's weights go to all of them as one object in
  the object store; each worker plays its games for ``horizon`` steps and returns its fragment.
  A worker that dies (killed process, lost node) is restarted by Ray (``max_restarts=-1``) and
  its fragment is collected again, with fresh games, so no sample is missing or duplicated; the
  log says so.
- ``RayLearner`` runs ``selfplay.learner.Learner`` in an actor (``LearnerActor``), on a GPU when
  ``learner_gpus`` > 0; it receives the fragments' object references and concatenates them itself.

``ray_backend`` builds both; ``selfplay.trainer.Trainer`` drives them through the interfaces of
``selfplay.backend`` exactly as it drives the local sampler and learner.
"""

from __future__ import annotations

import os
import time

import ray
import torch
from ray.exceptions import ActorUnavailableError, RayActorError

from selfplay.backend import Backend, WorkerState
from selfplay.batch import Batch, concatenate
from selfplay.config import TrainConfig
from selfplay.device_rollout import DeviceRolloutWorker
from selfplay.learner import Learner, UpdateMetrics
from selfplay.rollout import EpisodeStats, RolloutWorker, split_games


def set_torch_threads(config: TrainConfig, default: int) -> None:
    """Torch threads of an actor's process: ``torch_threads`` if set, else ``default``."""
    torch.set_num_threads(config.cluster.torch_threads or default)


class ActorProcess:
    """What only an actor's process can tell."""

    def process_id(self) -> int:
        return os.getpid()


class RolloutWorkerActor(RolloutWorker, ActorProcess):
    """``RolloutWorker`` as Ray runs it: the same class, in a process of its own."""

    def __init__(self, config: TrainConfig, worker_index: int, first_game: int, num_games: int):
        set_torch_threads(config, 1)  # one CPU per worker
        super().__init__(config, worker_index, first_game, num_games)


class DeviceRolloutWorkerActor(DeviceRolloutWorker, ActorProcess):
    """``DeviceRolloutWorker`` as Ray runs it (``--backend warp``): its games on the GPU Ray gave it, or
    on Warp's CPU device with ``--device cpu``."""

    def __init__(self, config: TrainConfig, worker_index: int, first_game: int, num_games: int):
        set_torch_threads(config, 1)
        super().__init__(config, config.cluster.device, worker_index, num_games)

    def collect(self, weights: dict | None, start_step: int) -> tuple[Batch, EpisodeStats]:
        """The fragment as CPU tensors: Ray sends those as buffers (a CUDA tensor would be pickled through
        the host all the same, by a slower path), and the learner actor puts them on its device."""
        batch, stats = super().collect(weights, start_step)
        return batch.to("cpu"), stats


class RaySampler:
    """Collects each batch with ``num_workers`` rollout actors."""

    MAX_ATTEMPTS = 5
    RESTART_SECONDS = 120.0
    """How long a dead worker may take to come back before the update fails."""

    def __init__(self, config: TrainConfig):
        self.config = config
        if config.cluster.backend == "warp":
            resources = {"num_gpus": config.cluster.rollout_gpus} if config.cluster.device == "cuda" else {}
            actor = ray.remote(num_cpus=1, max_restarts=-1, max_task_retries=0, **resources)(DeviceRolloutWorkerActor)
        else:
            actor = ray.remote(num_cpus=1, max_restarts=-1, max_task_retries=0)(RolloutWorkerActor)
        self.shares = split_games(config.recipe.num_envs, config.cluster.num_workers)
        self.workers = [actor.remote(config, w, first, count) for w, (first, count) in enumerate(self.shares)]
        self.generations = [0] * len(self.workers)
        self.opponent_refs: list = []
        """The history opponents' pool, one object per snapshot (sent again to a restarted worker)."""
        self.notes: list[str] = []
        """What happened since the trainer last read them (worker restarts)."""

    def submit(self, weights: dict, start_step: int) -> dict:
        """Start every worker's fragment with ``weights`` (sent once, as one object); returns the pending collection."""
        weights_ref = ray.put(weights)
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
                    self.notes.append(
                        f"rollout worker {w} died ({type(error).__name__}); Ray restarted it, "
                        f"its fragment is collected again with new games"
                    )
                    batch_ref, stats_ref = self.collect_again(w, pending)
            batch_refs.append(batch_ref)
        return batch_refs, stats

    def add_opponent(self, weights: dict) -> None:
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
                ray.get(worker.restart_games.remote(self.generations[w], self.shares[w][0], pending["start_step"]))
                break
            except ActorUnavailableError:  # still restarting
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.5)
        return worker.collect.options(num_returns=2).remote(pending["weights"], pending["start_step"])

    def state_dict(self) -> list[WorkerState]:
        return ray.get([w.state_dict.remote() for w in self.workers])

    def load_state_dict(self, states: list[WorkerState]) -> None:
        if len(states) != len(self.workers):
            self.notes.append(
                f"the saved state holds {len(states)} workers' games and this run has "
                f"{len(self.workers)} workers: the workers start new games"
            )
            return
        notes = ray.get([w.load_state_dict.remote(*state) for w, state in zip(self.workers, states)])
        self.notes += [note for note in notes if note]

    def process_ids(self) -> list[int]:
        return ray.get([w.process_id.remote() for w in self.workers])

    def close(self) -> None:
        for worker in self.workers:
            ray.kill(worker)


class LearnerActor(Learner):
    """``Learner`` as Ray runs it: the same class, in its own process, taking the fragments of a batch."""

    def __init__(self, config: TrainConfig):
        # The learner asks Ray for no CPU: in the synchronous loop it works while the workers wait, and
        # uses every core; with --overlap it leaves the workers theirs (on a shared machine).
        cores = os.cpu_count() or 1
        set_torch_threads(config, max(1, cores - config.cluster.num_workers) if config.cluster.overlap else cores)
        torch.manual_seed(config.run.seed)  # the same initial networks as a local run
        super().__init__(
            config,
            device="cuda" if config.cluster.learner_gpus > 0 and torch.cuda.is_available() else config.cluster.device,
        )

    def update(self, *fragments: Batch) -> UpdateMetrics:
        """The update on the fragments joined, on this learner's device (a device rollout's come as CPU tensors)."""
        return super().update(concatenate([fragment.to(self.device) for fragment in fragments]))


class RayLearner:
    """The driver's handle on the learner actor (``selfplay.backend.TrainingLearner``)."""

    def __init__(self, config: TrainConfig):
        options = {"num_gpus": config.cluster.learner_gpus} if config.cluster.learner_gpus > 0 else {"num_cpus": 0}
        self.actor = ray.remote(**options)(LearnerActor).remote(config)
        self._weights: dict | None = None
        """The current weights, fetched once per update."""

    def weights(self) -> dict:
        if self._weights is None:
            self._weights = ray.get(self.actor.weights.remote())
        return self._weights

    def update(self, batch_refs: list) -> UpdateMetrics:
        metrics = ray.get(self.actor.update.remote(*batch_refs))
        self._weights = None
        return metrics

    def model_metadata(self) -> dict:
        return ray.get(self.actor.model_metadata.remote())

    def state_dict(self) -> tuple[dict, dict]:
        return ray.get(self.actor.state_dict.remote())

    def load_state_dict(self, state: dict, metadata: dict) -> None:
        ray.get(self.actor.load_state_dict.remote(state, metadata))
        self._weights = None

    def close(self) -> None:
        ray.kill(self.actor)


def ray_backend(config: TrainConfig) -> Backend:
    """The learner and ``num_workers`` rollout workers as actors on the Ray cluster this process joined.

    With ``--device cuda`` the actors that use it must be given GPUs: ``--learner-gpus`` (and with
    ``--backend warp`` ``--rollout-gpus``), so Ray places them on a node that has them.
    """
    if config.cluster.device == "cuda" and not config.cluster.learner_gpus > 0:
        raise ValueError(
            "--device cuda on Ray needs --learner-gpus > 0 (a GPU for the learner actor), got "
            f"--learner-gpus {config.cluster.learner_gpus}"
        )
    if config.cluster.device == "cuda" and config.cluster.backend == "warp" and not config.cluster.rollout_gpus > 0:
        raise ValueError(
            "--backend warp --device cuda on Ray needs --rollout-gpus > 0 (a GPU share for each "
            f"rollout actor), got --rollout-gpus {config.cluster.rollout_gpus}"
        )
    learner = RayLearner(config)
    try:
        sampler = RaySampler(config)
    except BaseException:
        learner.close()
        raise
    return Backend(sampler, learner)
