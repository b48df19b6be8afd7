"""Self-play training: collect, update, log, snapshot, resume.

``Trainer`` runs the loop of one run: the sampler collects a batch with the current weights, the
learner updates, and the ``LeagueStore`` receives a snapshot every ``save_every`` updates and at
the end, with the full training state beside it so that ``resume`` continues the run exactly.

The sampler and the learner come from a ``selfplay.backend.Backend``: plain objects in this process
(``local_backend``, the default), or their Ray counterparts (``selfplay.distributed.ray_backend``)
with the same interfaces; the caller chooses, the loop is the same code. Whether a run may start
or continue is the store's to say (``LeagueStore.open_run``).
"""

from __future__ import annotations

import dataclasses
import datetime
import os
import time
from typing import Callable

import numpy as np
import torch

from agent.opponents import HISTORY_KINDS
from agent.policy import acting_state, snapshot_log_std_floor
from league.arrays import CheckpointError
from league.store import LeagueStore
from selfplay.backend import Backend, local_backend
from selfplay.config import TrainConfig, resumable_fields, resume_schedule_changes, stored_fields
from selfplay.learner import UpdateMetrics


@dataclasses.dataclass
class UpdateReport:
    """What one update did, for the progress line and TensorBoard."""

    update: int
    steps: int
    collect_seconds: float
    update_seconds: float
    games: dict
    learner: UpdateMetrics
    worker_seconds: float = 0.0
    """Time the slowest worker spent collecting, measured inside it (the rest of collect_seconds is transport)."""
    notes: list[str] = dataclasses.field(default_factory=list)
    """Events worth a line in the log (a worker restarted, a fragment collected again)."""

    @property
    def sampling_seconds(self) -> float:
        """How long the batch took to collect: the slowest worker's own time when it was measured, since with
        ``overlap`` ``collect_seconds`` is only what the learner waited for a batch collected during its update."""
        return self.worker_seconds or self.collect_seconds


class TrainingDiverged(RuntimeError):
    """An update gave a non-finite loss: training stops, and nothing of that update is saved."""


class Trainer:
    """Self-play training of one run."""

    def __init__(
        self,
        config: TrainConfig,
        store: LeagueStore | None = None,
        *,
        backend: Callable[[TrainConfig], Backend] = local_backend,
    ):
        """``backend(config)`` builds the sampler and learner (``local_backend``, or
        ``selfplay.distributed.ray_backend``) once the store has said the run may start and its lease is held."""
        self.config = config.validate()
        self.store = store if store is not None else LeagueStore(config.run.league, config.run.s3_endpoint)
        if config.cluster.torch_threads:
            torch.set_num_threads(config.cluster.torch_threads)
        self.resume_warning = ""
        """For the caller to print before training: a resumed run's alpha schedule moved (``resume_schedule_changes``)."""

        def may_change(stored: dict) -> tuple[str, ...]:
            """The fields a resumed run may change: the resumable ones, and those that keep alpha's schedule."""
            schedule_fields, self.resume_warning = resume_schedule_changes(stored, config)
            return resumable_fields() + schedule_fields

        self.lease, saved_state = self.store.open_run(
            config.run.run_id,
            config.flat(),
            resume=config.run.resume,
            may_change=may_change,
            stored_fields=stored_fields,
        )
        """This trainer's right to write the run (``RunBusyError`` here if another trainer holds it)."""
        try:
            self.backend = backend(config)
        except BaseException:
            self.lease.release()
            raise
        self.learner, self.sampler = self.backend.learner, self.backend.sampler
        self.steps = 0
        self.updates = 0
        self._pending = None
        """With ``overlap``: the collection under way for the next update."""
        self.uses_history = bool(config.recipe.drawn_opponents() & set(HISTORY_KINDS))
        """Whether each snapshot joins the pool of history opponents of the rollout workers."""
        if config.run.resume and saved_state:
            try:
                self._load_training_state()
            except (CheckpointError, KeyError, TypeError, ValueError, RuntimeError) as error:
                self.close()
                path = self.store.training_state_path(config.run.run_id)
                raise CheckpointError(
                    error
                    if isinstance(error, CheckpointError)
                    else f"{path}: not a training state this run can continue from: {error!r}"
                ) from None
        else:  # a new run, or one resumed that had saved nothing yet: it starts from the beginning
            self.store.write_run_config(config.run.run_id, config.to_dict())

    # --- the loop --------------------------------------------------------------------------
    def train_one_update(self) -> UpdateReport:
        """Collect a batch (or take the one collected during the last update) and update on it.

        With ``overlap``, the next batch is started with the current weights before the update, so
        it is one update behind the learner; the update's ratio uses the logged behaviour
        distribution, so it stays a valid PPO update.
        """
        begin = time.perf_counter()
        pending = (
            self._pending if self._pending is not None else self.sampler.submit(self.learner.weights(), self.steps)
        )
        self._pending = None
        batch, stats = self.sampler.gather(pending)
        collected = time.perf_counter()
        if self.config.cluster.overlap and self.updates + 1 < self.config.num_updates:
            self._pending = self.sampler.submit(self.learner.weights(), self.steps + self.config.recipe.batch_steps)
        metrics = self.learner.update(batch)
        self._check_finite(metrics)
        done = time.perf_counter()
        self.steps += self.config.recipe.batch_steps
        self.updates += 1
        notes, self.sampler.notes = list(self.sampler.notes), []
        if stats.unstable:
            notes.append(f"{stats.unstable} games ended as MuJoCo found them unstable (no result; see the log)")
        return UpdateReport(
            self.updates,
            self.steps,
            collected - begin,
            done - collected,
            stats.summary(),
            metrics,
            stats.seconds,
            notes,
        )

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
            if self.updates % c.run.save_every == 0 or self.updates == c.num_updates:
                path = self.save()
            elif stopping:
                self.save_training_state()  # stopped early: keep what --resume needs
            if on_update is not None:
                on_update(report, path)
            if stopping:
                break

    def _check_finite(self, metrics: UpdateMetrics) -> None:
        """Stop (``TrainingDiverged``) on a non-finite loss, before anything of this update is saved."""
        bad = {name: getattr(metrics, name) for name in UpdateMetrics.LOSSES if not np.isfinite(getattr(metrics, name))}
        if bad:
            snapshots = self.store.snapshots(self.config.run.run_id)
            raise TrainingDiverged(
                f"update {self.updates + 1} of run {self.config.run.run_id!r} gave a non-finite loss "
                f"({', '.join(f'{k} {v}' for k, v in bad.items())}): training stopped and nothing of it was saved; "
                f"the last good snapshot is {snapshots[-1].path if snapshots else 'none (none was saved yet)'}"
            )

    # --- saving ----------------------------------------------------------------------------
    def snapshot_metadata(self) -> dict:
        return dict(
            self.learner.model_metadata(),
            algo=self.config.algo.algo,
            config=self.config.to_dict(),
            step=self.steps,
            updates=self.updates,
            saved_at=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        )

    def save(self) -> str:
        """A snapshot at the current step, and the training state beside it."""
        weights = self.learner.weights()
        path = self.store.save_snapshot(self.config.run.run_id, self.steps, weights, self.snapshot_metadata())
        self.save_training_state()
        if self.uses_history:  # only its visible policy plays (an eighth of a PC snapshot to send to the workers)
            self.sampler.add_opponent(acting_state(weights, self.learner.model_metadata()["log_std_floor"]))
        return path

    def save_training_state(self) -> str:
        """The learner's state, the workers' under ``worker/<index>``, and the snapshot's metadata."""
        state, learner_meta = self.learner.state_dict()
        # With a collection under way the games are ahead of the learner: they are not saved, and a
        # resumed run starts new games (everything else continues exactly).
        worker_states = [] if self._pending is not None else self.sampler.state_dict()
        if worker_states:
            state["worker"] = {str(w): arrays for w, (arrays, _) in enumerate(worker_states)}
        metadata = dict(self.snapshot_metadata(), learner=learner_meta, workers=[meta for _, meta in worker_states])
        return self.store.save_training_state(self.config.run.run_id, state, metadata)

    def _load_training_state(self) -> None:
        state, metadata = self.store.load_training_state(self.config.run.run_id)
        if metadata["num_policies"] != self.config.algo.num_policies:
            raise CheckpointError("training state holds another cascade than the configuration asks for")
        self.learner.load_state_dict(state, metadata["learner"])
        workers = state.get("worker", {})
        states = [(workers.get(str(w), {}), worker_meta) for w, worker_meta in enumerate(metadata["workers"])]
        if states:
            self.sampler.load_state_dict(states)
        self.steps = int(metadata["step"])
        self.updates = int(metadata["updates"])
        if self.uses_history:  # the pool as it was: every snapshot saved up to this step, in order (kept whole or
            # reduced to its visible policy, as league.study --keep keeps a run in progress: the same opponent)
            # with the floor each was saved with, which a resumed run may since have changed
            for info in self.store.snapshots(self.config.run.run_id):
                if info.step <= self.steps:
                    state, metadata = self.store.load_snapshot(self.config.run.run_id, info.step)
                    self.sampler.add_opponent(acting_state(state, snapshot_log_std_floor(metadata)))

    def close(self) -> None:
        """Stop the workers (a collection still under way is dropped) and give the run's lease back."""
        self._pending = None
        self.backend.close()
        self.lease.release()


def default_logdir(config: TrainConfig, store: LeagueStore) -> str:
    if config.run.logdir:
        return config.run.logdir
    if store.is_local:
        return os.path.join(store.root, config.run.run_id, "tensorboard")
    return os.path.join("runs", config.run.run_id, "tensorboard")


def report_scalars(report: UpdateReport, batch_steps: int) -> dict[str, float]:
    """Every figure of an update, by TensorBoard tag."""
    seconds = report.collect_seconds + report.update_seconds
    scalars = {
        "charts/steps_per_second": batch_steps / seconds,
        "charts/sampling_steps_per_second": batch_steps / report.sampling_seconds,
        "time/collect_seconds": report.collect_seconds,
        "time/update_seconds": report.update_seconds,
    }
    for name, value in report.games.items():
        if name.startswith("vs_"):
            scalars[f"opponents/{name[3:]}"] = float(value)
        elif name.startswith("shaping_") and name != "shaping_return":
            scalars[f"shaping/{name[len('shaping_') :]}"] = float(value)
        else:
            scalars[f"games/{name}"] = float(value)
    scalars.update(report.learner.scalars())
    return scalars
