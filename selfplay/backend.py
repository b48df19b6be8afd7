"""The seam between the training loop and where its work runs: the sampler and learner interfaces.

``selfplay.trainer.Trainer`` drives a ``Backend``: a ``Sampler`` that collects batches with the
current weights and a ``TrainingLearner`` that updates on them. Two implement it: the local one
here (a ``RolloutWorker`` holding every game and a ``Learner``, plain objects in this process),
and the Ray one of ``selfplay.distributed`` (actors around the same classes). Each backend's
sampler hands over its batches in the form its own learner takes (locally a ``Batch``, on Ray the
fragments' object references), so the loop never looks inside them.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Protocol

import torch

from selfplay.batch import Batch
from selfplay.config import TrainConfig
from selfplay.learner import Learner, UpdateMetrics
from selfplay.rollout import EpisodeStats, RolloutWorker

WorkerState = tuple[dict, dict]
"""One rollout worker's state: nested arrays and JSON metadata (``RolloutWorker.state_dict``)."""


class Sampler(Protocol):
    """Collects the batch of each update with the weights it is given."""

    notes: list[str]
    """What happened since the trainer last read (and emptied) them: worker restarts, games started anew."""

    def submit(self, weights: dict, start_step: int) -> Any:
        """Start collecting the batch that begins at env step ``start_step`` of the run; the pending collection."""

    def gather(self, pending: Any) -> tuple[Any, EpisodeStats]:
        """Wait for a pending collection: the batch (as this backend's learner takes it) and its games."""

    def add_opponent(self, weights: dict) -> None:
        """A snapshot's weights join the pool of history opponents (before the next collection)."""

    def state_dict(self) -> list[WorkerState]:
        """Every worker's state, in worker order."""

    def load_state_dict(self, states: list[WorkerState]) -> None:
        """Continue the workers from ``state_dict`` output (another number of workers, or games saved on another
        kind of device: new games, and a note)."""

    def close(self) -> None:
        """Stop the workers."""


class TrainingLearner(Protocol):
    """Updates the policy on the sampler's batches, and saves and restores itself."""

    def weights(self) -> dict:
        """The policy's nested arrays (``agent.policy.Policy.state_dict``)."""

    def model_metadata(self) -> dict:
        """What describes the policy's networks (``Policy.describe``)."""

    def update(self, batch: Any) -> UpdateMetrics:
        """One update on a gathered batch; its metrics."""

    def state_dict(self) -> tuple[dict, dict]:
        """Nested arrays and JSON metadata that continue it exactly (``Learner.state_dict``)."""

    def load_state_dict(self, state: dict, metadata: dict) -> None:
        """Continue from ``state_dict`` output."""

    def close(self) -> None:
        """Release what it holds (a process, a GPU)."""


@dataclasses.dataclass
class Backend:
    """Where a run's work happens: its sampler and its learner."""

    sampler: Sampler
    learner: TrainingLearner

    def close(self) -> None:
        self.sampler.close()
        self.learner.close()


class LocalSampler:
    """Collects batches in this process with one worker that holds every game of the run: a
    ``RolloutWorker`` (C games) or a ``selfplay.device_rollout.DeviceRolloutWorker`` (games on a device)."""

    def __init__(self, worker):
        self.worker = worker
        self.notes: list[str] = []

    def submit(self, weights: dict, start_step: int) -> tuple[Batch, EpisodeStats]:
        """Collect at once (one process has nothing to overlap); ``gather`` hands the result over."""
        return self.worker.collect(weights, start_step)

    def gather(self, pending: tuple[Batch, EpisodeStats]) -> tuple[Batch, EpisodeStats]:
        return pending

    def add_opponent(self, weights: dict) -> None:
        self.worker.add_opponent(weights)

    def state_dict(self) -> list[WorkerState]:
        return [self.worker.state_dict()]

    def load_state_dict(self, states: list[WorkerState]) -> None:
        if len(states) != 1:
            self.notes.append(
                f"the saved state holds {len(states)} workers' games and a local run has one "
                "worker: it starts new games"
            )
            return
        note = self.worker.load_state_dict(*states[0])
        if note:
            self.notes.append(note)

    def close(self) -> None:
        pass


def local_backend(config: TrainConfig) -> Backend:
    """Everything in this process: a ``Learner`` on ``config.cluster.device`` (networks from ``config.run.seed``) and
    a ``LocalSampler`` of every game: C games, or with ``--backend warp`` games on the device."""
    if config.cluster.overlap:
        raise ValueError("--overlap needs Ray: one process cannot collect while it updates (drop --local)")
    if config.cluster.league_service:
        raise ValueError("--league-service needs Ray: the service is a Ray actor (drop --local)")
    if config.cluster.device == "cuda" and not torch.cuda.is_available():
        raise ValueError(
            "--device cuda needs a CUDA GPU and a CUDA build of torch; this process sees none (docs/gpu.md)"
        )
    torch.manual_seed(config.run.seed)  # network initialisation: the learner's first, as the Ray learner's
    learner = Learner(config, device=config.cluster.device)
    if config.cluster.backend == "warp":
        from selfplay.device_rollout import DeviceRolloutWorker

        return Backend(LocalSampler(DeviceRolloutWorker(config, config.cluster.device)), learner)
    return Backend(
        LocalSampler(RolloutWorker(config, worker_index=0, first_game=0, num_games=config.recipe.num_envs)), learner
    )
