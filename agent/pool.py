"""A pool of stored snapshots played at once: each game against its own snapshot, one forward for all.

A self-play run's history opponents are its own earlier snapshots, one drawn per game. Played one
snapshot at a time, a control step costs a forward per distinct snapshot among the games (about
six per step with 16 games, half of them against the history); the pool instead keeps the visible
policy of every snapshot stacked, layer by layer, and plays all the history games of a step with
one batched matrix product per layer, each game's row multiplied by its own snapshot's weights.

Only what acts is kept: the visible policy's trunk and mean head, its log-std (floored as it
acts), and the observation normaliser's mean and standard deviation. A PC snapshot's hidden
policies and the value head play no part in an opponent's action.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from agent.networks import ACTIVATION, NO_LOG_STD_FLOOR
from agent.policy import NetworkSpec, Policy, visible_state

SHAPE_KEYS = ("features", "obs_size", "action_size", "hidden")
"""What every snapshot of a pool must share (``Policy.describe``'s entries that shape its acting layers); its
depth, log-std floor and value head may differ: only the visible policy acts, its log-std floored as its own."""


class SnapshotPool:
    """The visible policies of stored snapshots, oldest first, stacked to act for many games at once.

    ``add`` appends a snapshot (a ``Policy``); ``sample(inputs, snapshot, generator)`` gives the
    stochastic actions of the games whose opponent is snapshot ``snapshot[i]``: the same distribution
    as ``Policy.sample`` of that snapshot (tested against it), with one noise draw for all the games.
    Every snapshot must have the pool's shape (features, input, width, actions): a run's own do.
    """

    def __init__(self, device: str | torch.device = "cpu"):
        self.device = torch.device(device)
        self.describe: dict | None = None
        """The shape every snapshot of the pool has (``SHAPE_KEYS``)."""
        self.layers: list[tuple[torch.Tensor, torch.Tensor, bool]] = []
        """(weight (P, out, in), bias (P, out), activated after it) of the trunk's layers, then of the mean
        head's, as ``agent.networks.StackedMLP`` has them."""
        self.log_std = torch.zeros(0)
        """(P, A): each snapshot's log-std, floored as it acts."""
        self.obs_mean = torch.zeros(0)
        self.obs_std = torch.zeros(0)
        self.obs_clip = torch.zeros(0)
        """(P, input), (P, input), (P, 1): each snapshot's normalisation of its inputs."""

    def __len__(self) -> int:
        return int(self.log_std.shape[0]) if self.describe is not None else 0

    def add_state(self, spec: NetworkSpec, state: dict) -> None:
        """Append a snapshot of a run made by ``spec`` from its acting state (``agent.policy.acting_state``: its
        log-std already raised to the floor it was saved with, which is how it plays; no floor is applied here,
        so a run that changed its floor plays each past self as it was)."""
        opponent = Policy.build(dataclasses.replace(spec, num_policies=1, log_std_floor=NO_LOG_STD_FLOOR))
        opponent.load_state_dict(visible_state(state))
        self.add(opponent)

    def add(self, policy: Policy) -> None:
        """Append ``policy``'s visible policy to the pool (a copy of its weights)."""
        shape = {k: policy.describe()[k] for k in SHAPE_KEYS}
        if self.describe is not None and shape != self.describe:
            differing = {k: (self.describe[k], shape[k]) for k in shape if shape[k] != self.describe[k]}
            raise ValueError(f"a snapshot of another shape cannot join the pool: (pool's, its) {differing}")
        cascade, normaliser = policy.cascade, policy.normaliser
        with torch.no_grad():
            layers = [
                (w[0], b[0], activated) for mlp in (cascade.trunk, cascade.mean_head) for w, b, activated in mlp.layers
            ]
            log_std = cascade._log_std()[0]
        # the normaliser's tensors as RunningNormaliser.normalise makes them (float64 statistics, cast once)
        mean = torch.as_tensor(normaliser.mean, dtype=torch.float32)
        std = torch.as_tensor(np.sqrt(normaliser.var + normaliser.eps), dtype=torch.float32)
        clip = torch.tensor([normaliser.clip], dtype=torch.float32)
        if self.describe is None:
            self.describe = shape
            self.layers = [(self._one(w), self._one(b), activated) for w, b, activated in layers]
            self.log_std, self.obs_mean, self.obs_std = self._one(log_std), self._one(mean), self._one(std)
            self.obs_clip = self._one(clip)
            return
        self.layers = [(self._grow(w0, w), self._grow(b0, b), a) for (w0, b0, a), (w, b, _) in zip(self.layers, layers)]
        self.log_std = self._grow(self.log_std, log_std)
        self.obs_mean, self.obs_std = self._grow(self.obs_mean, mean), self._grow(self.obs_std, std)
        self.obs_clip = self._grow(self.obs_clip, clip)

    def _one(self, tensor: torch.Tensor) -> torch.Tensor:
        return tensor.detach().to(self.device, torch.float32).unsqueeze(0).clone()

    def _grow(self, stacked: torch.Tensor, tensor: torch.Tensor) -> torch.Tensor:
        return torch.cat([stacked, self._one(tensor)])

    @torch.no_grad()
    def sample(self, inputs, snapshot, generator: torch.Generator, check: bool = True, mean_for=None) -> torch.Tensor:
        """Stochastic actions (n, A) for policy inputs (n, input), game i played by snapshot ``snapshot[i]``.

        ``inputs`` and ``snapshot`` are NumPy arrays or tensors on the pool's device; the noise is drawn
        from ``generator`` there. ``check=False`` skips the check of the indices (a read of them back to
        the host: the device rollout draws its own, in range). ``mean_for`` (n,) booleans, when given: the
        games whose snapshot plays its mean action instead (``history-mean``); the noise is drawn for every
        game all the same."""
        index = torch.as_tensor(snapshot, dtype=torch.long, device=self.device)
        if check and len(index) and (int(index.min()) < 0 or int(index.max()) >= len(self)):
            raise IndexError(f"snapshot indices must be in [0, {len(self)}), got {index.tolist()}")
        x = torch.as_tensor(inputs, dtype=torch.float32, device=self.device)
        clip = self.obs_clip[index]
        x = torch.clamp((x - self.obs_mean[index]) / self.obs_std[index], -clip, clip).unsqueeze(1)
        for weight, bias, activated in self.layers:
            x = torch.baddbmm(bias[index].unsqueeze(1), x, weight[index].transpose(1, 2))
            x = ACTIVATION(x) if activated else x
        mean = x.squeeze(1)
        noise = torch.randn(mean.shape, generator=generator, device=mean.device)
        sampled = mean + torch.exp(self.log_std[index]) * noise
        if mean_for is None:
            return sampled
        return torch.where(torch.as_tensor(mean_for, device=self.device)[:, None], mean, sampled)
