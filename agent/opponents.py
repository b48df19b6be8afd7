"""The opponent kinds: who may sit in seat 1 of a training game, and the scripted players, each defined once.

==========  ===============================================================================
kind        what plays seat 1
==========  ===============================================================================
latest      the policy being trained (both seats: the paper's self-play)
history     one of the run's own stored snapshots, drawn when the game starts
            (``agent.pool.SnapshotPool`` plays all such games of a step at once)
still       zero actions: the ant stands where it landed, so it has to be pushed out
random      uniform actions in [-1, 1]
==========  ===============================================================================

Both rollouts, on C and on the device, play every kind. The scripted kinds (``SCRIPTED``) need no network: each has a NumPy form (the C rollout, from the
opponent draw's NumPy generator), a torch form (the device rollout, from a torch generator on its
device) and, as a ``league.match.Player``, ``act(obs, generator)``, which matches and tournaments use
as reference players. A new scripted kind is a class here and an entry in ``SCRIPTED``; its name
is appended to ``KINDS`` (whose order gives the codes stored in training states).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:  # numpy, torch and MuJoCo are imported where they act: the config's --help imports none
    import numpy as np
    import torch


class Still:
    """Zero actions: the ant stands where it landed."""

    name = "still"

    def numpy_actions(self, shape: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
        import numpy as np

        return np.zeros(shape)

    def torch_actions(self, shape: tuple[int, int], generator: torch.Generator, device="cpu") -> torch.Tensor:
        import torch

        return torch.zeros(shape, device=device)

    def act(self, obs: np.ndarray, generator: torch.Generator, time_left=None) -> np.ndarray:
        from envs.game import ACTION_SIZE

        return self.numpy_actions((obs.shape[0], ACTION_SIZE), None)


class Random:
    """Uniform random actions in [-1, 1]."""

    name = "random"

    def numpy_actions(self, shape: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
        return rng.uniform(-1.0, 1.0, shape)

    def torch_actions(self, shape: tuple[int, int], generator: torch.Generator, device="cpu") -> torch.Tensor:
        import torch

        return 2.0 * torch.rand(shape, generator=generator, device=device) - 1.0

    def act(self, obs: np.ndarray, generator: torch.Generator, time_left=None) -> np.ndarray:
        """From the match's generator, so a seeded match repeats."""
        from envs.game import ACTION_SIZE

        return self.torch_actions((obs.shape[0], ACTION_SIZE), generator).numpy()


SCRIPTED = {"still": Still(), "random": Random()}
"""The kinds that play without a network, by name."""
KINDS = ("latest", "history", "still", "random", "history-mean")
"""Every kind, in the order of their codes (an index into this tuple is what a training state stores)."""
HISTORY_KINDS = ("history", "history-mean")
"""The kinds one of the run's own snapshots plays: sampling its actions as it trained (``history``), or playing
its mean action (``history-mean``), as matches play it: a past self without its exploration noise, which may
stand frozen as a still ant does."""
