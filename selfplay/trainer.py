"""Single-process self-play training: collect, update, log, snapshot, resume.

``Trainer`` ties the pieces together in one process: a ``SumoAntVectorEnv`` of ``num_envs`` games,
a ``RolloutCollector`` that plays both seats with the current policy, a ``Learner`` that updates
it, and a ``LeagueStore`` that receives a snapshot every ``save_every`` updates and at the end,
with the full training state beside it so that ``resume`` continues the run exactly.
"""

from __future__ import annotations

import dataclasses
import datetime
import os
import time

import numpy as np
import torch

from envs.game import ACTION_SIZE, OBS_SIZE
from envs.vector import SumoAntVectorEnv
from league.store import CheckpointError, LeagueStore
from selfplay.config import TrainConfig
from selfplay.learner import Learner
from selfplay.policy import load_model, model_arrays, model_metadata
from selfplay.rollout import RolloutCollector

# Fields that may differ when a run is resumed; every other field must match the stored run.
RESUMABLE_CHANGES = ("total_steps", "resume", "quiet", "logdir", "torch_threads", "league", "s3_endpoint")


@dataclasses.dataclass
class UpdateReport:
    """What one update did, for the progress line and TensorBoard."""

    update: int
    steps: int
    collect_seconds: float
    update_seconds: float
    games: dict
    learner: dict


class Trainer:
    """Self-play training of one run, in this process."""

    def __init__(self, config: TrainConfig, store: LeagueStore | None = None):
        self.config = config.validate()
        self.store = store if store is not None else LeagueStore(config.league, config.s3_endpoint)
        if config.torch_threads:
            torch.set_num_threads(config.torch_threads)
        if config.resume:
            if not self.store.has_run(config.run_id):
                raise FileNotFoundError(f"--resume: run {config.run_id!r} is not in the league {config.league!r}")
            self._check_resumable(self.store.read_run_config(config.run_id))
        elif self.store.has_run(config.run_id):
            raise FileExistsError(
                f"run {config.run_id!r} already exists in the league {config.league!r}: "
                "pass --resume to continue it, or choose another --run-id"
            )
        torch.manual_seed(config.seed)  # network initialisation
        self.env = SumoAntVectorEnv(config.num_envs, max_cycles=config.max_cycles, draw_reward=config.draw_reward)
        self.learner = Learner(config, OBS_SIZE, ACTION_SIZE)
        self.generator = torch.Generator().manual_seed(config.seed)
        """Random stream of actions and minibatch order."""
        self.collector = RolloutCollector(self.env, horizon=config.horizon, learn_from=config.learn_from,
                                          total_steps=config.total_steps, shaping_fraction=config.shaping_fraction)
        self.steps = 0
        self.updates = 0
        if config.resume:
            self._load_training_state()
        else:
            self.collector.reset(seed=config.seed)
            self.store.write_run_config(config.run_id, config.to_dict())

    def _check_resumable(self, stored: dict) -> None:
        mine = self.config.to_dict()
        changed = [k for k in mine if k not in RESUMABLE_CHANGES and stored.get(k) != mine[k]]
        if changed:
            detail = ", ".join(f"{k}: stored {stored.get(k)!r}, asked {mine[k]!r}" for k in changed)
            raise ValueError(f"--resume: the run {self.config.run_id!r} was made with other settings ({detail})")

    # --- the loop --------------------------------------------------------------------------
    def train_one_update(self) -> UpdateReport:
        begin = time.perf_counter()
        batch, stats = self.collector.collect(self.learner, self.steps, self.generator)
        collected = time.perf_counter()
        metrics = self.learner.update(batch, self.generator)
        done = time.perf_counter()
        self.steps += self.config.batch_steps
        self.updates += 1
        return UpdateReport(self.updates, self.steps, collected - begin, done - collected, stats.summary(), metrics)

    def run(self, stop_after: int | None = None, on_update=None) -> None:
        """Train until ``total_steps`` (or ``stop_after`` more updates), saving as configured.

        ``on_update(report, snapshot_path)`` is called after each update (path None when none was saved).
        """
        c = self.config
        target = c.num_updates if stop_after is None else min(c.num_updates, self.updates + stop_after)
        while self.updates < target:
            report = self.train_one_update()
            path = None
            if self.updates % c.save_every == 0 or self.updates == c.num_updates:
                path = self.save()
            elif self.updates == target:
                self.save_training_state()  # stopped early: keep what --resume needs
            if on_update is not None:
                on_update(report, path)

    # --- saving ----------------------------------------------------------------------------
    def snapshot_metadata(self) -> dict:
        return dict(model_metadata(self.learner.cascade), algo=self.config.algo, config=self.config.to_dict(),
                    step=self.steps, updates=self.updates,
                    saved_at=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"))

    def save(self) -> str:
        """A snapshot at the current step, and the training state beside it."""
        path = self.store.save_snapshot(self.config.run_id, self.steps,
                                        model_arrays(self.learner.cascade, self.learner.normaliser),
                                        self.snapshot_metadata())
        self.save_training_state()
        return path

    def save_training_state(self) -> str:
        arrays = model_arrays(self.learner.cascade, self.learner.normaliser)
        optimiser_arrays, groups = self.learner.optimiser_state()
        arrays.update(optimiser_arrays)
        arrays["rng/torch"] = self.generator.get_state().numpy()
        collector = self.collector.get_state()
        env = collector["env"]
        arrays["env/physics"] = env["games"]["physics"]
        arrays["env/steps"] = env["games"]["steps"]
        arrays["env/xy"] = env["games"]["xy"]
        arrays["env/obs"] = env["obs"]
        arrays["collector/main_return"] = collector["main_return"]
        arrays["collector/shaping_return"] = collector["shaping_return"]
        metadata = dict(self.snapshot_metadata(), beta=self.learner.beta, optimiser_groups=groups,
                        env_rngs=env["rngs"])
        return self.store.save_training_state(self.config.run_id, arrays, metadata)

    def _load_training_state(self) -> None:
        arrays, metadata = self.store.load_training_state(self.config.run_id)
        cascade, normaliser = load_model(arrays, metadata)
        if cascade.num_policies != self.learner.cascade.num_policies:
            raise CheckpointError("training state holds another cascade than the configuration asks for")
        self.learner.cascade.load_state_dict(cascade.state_dict())
        self.learner.normaliser.load_state_dict(normaliser.state_dict())
        self.learner.load_optimiser_state(arrays, metadata["optimiser_groups"])
        self.learner.beta = float(metadata["beta"])
        self.generator.set_state(torch.from_numpy(arrays["rng/torch"]))
        self.collector.set_state({
            "env": {"games": {"physics": arrays["env/physics"], "steps": arrays["env/steps"], "xy": arrays["env/xy"]},
                    "rngs": metadata["env_rngs"], "obs": arrays["env/obs"]},
            "main_return": arrays["collector/main_return"],
            "shaping_return": arrays["collector/shaping_return"],
        })
        self.steps = int(metadata["step"])
        self.updates = int(metadata["updates"])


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
        scalars[f"games/{name}"] = float(value)
    for name in ("loss", "policy_loss", "kl_penalty", "value_loss", "entropy", "clip_fraction", "explained_variance"):
        scalars[f"losses/{name}"] = float(report.learner[name])
    if "kl_after_update" in report.learner:
        scalars["charts/kl_after_update"] = float(report.learner["kl_after_update"])
    for kind in ("kl_self", "kl_to_deeper", "kl_to_shallower"):
        for level, value in enumerate(np.atleast_1d(report.learner[kind]), start=1):
            scalars[f"{kind}/pi_{level}"] = float(value)
    return scalars
