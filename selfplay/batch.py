"""The experience of one update, as the rollout workers collect it and the learner takes it.

Its arrays are NumPy arrays (the C rollout) or torch tensors on one device (the rollout on MuJoCo
Warp, ``selfplay.device_rollout``); the learner takes either.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch


@dataclasses.dataclass
class Batch:
    """Experience of one update: T control steps of S learnt-from streams (games x seats)."""

    obs: np.ndarray
    """(T, S, obs) policy inputs (float32)."""
    actions: np.ndarray
    """(T, S, A) actions as sampled (before MuJoCo's clamping)."""
    log_probs: np.ndarray
    """(T, S) log pi_1,old(a|s) of the behaviour policy."""
    values: np.ndarray
    """(T, S) value estimates at collection."""
    rewards: np.ndarray
    """(T, S) alpha * shaping + (1 - alpha) * main."""
    main_rewards: np.ndarray
    shaping_rewards: np.ndarray
    dones: np.ndarray
    """(T, S) bool: the game ended with this transition."""
    last_values: np.ndarray
    """(S,) value of the state after the last transition."""
    old_mean: np.ndarray
    """(N, T, S, A) every cascade level's mean at collection."""
    old_log_std: np.ndarray
    """(N, 1, A) every cascade level's log-std at collection."""

    @property
    def num_samples(self) -> int:
        return self.obs.shape[0] * self.obs.shape[1]


def concatenate(fragments: list[Batch]) -> Batch:
    """One batch from workers' fragments of the same horizon, streams side by side (NumPy or torch, as given)."""
    if len(fragments) == 1:
        return fragments[0]
    fields = {}
    for field in dataclasses.fields(Batch):
        values = [getattr(f, field.name) for f in fragments]
        join = torch.cat if isinstance(values[0], torch.Tensor) else np.concatenate
        if field.name == "old_mean":
            fields[field.name] = join(values, 2)
        elif field.name == "old_log_std":
            fields[field.name] = values[0]
        elif field.name == "last_values":
            fields[field.name] = join(values, 0)
        else:
            fields[field.name] = join(values, 1)
    return Batch(**fields)
