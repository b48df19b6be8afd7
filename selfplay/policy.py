"""A stored stage of training as a policy that acts, and the conversion of a learner to and from arrays.

A snapshot holds the whole cascade (every policy, hidden ones included, so that any of them can
be played: the paper's section 4.3.1), the value head, the observation normaliser, the algorithm's
name and configuration, and the step count.
"""

from __future__ import annotations

import numpy as np
import torch

from selfplay.features import policy_input
from selfplay.networks import Cascade, RunningNormaliser


def model_arrays(cascade: Cascade, normaliser: RunningNormaliser) -> dict[str, np.ndarray]:
    """The cascade's parameters and the normaliser's statistics as named arrays."""
    arrays = {f"cascade/{name}": t.detach().cpu().numpy().copy() for name, t in cascade.state_dict().items()}
    arrays.update({f"normaliser/{name}": value for name, value in normaliser.state_dict().items()})
    return arrays


def model_metadata(cascade: Cascade, features: str = "raw") -> dict:
    """What rebuilds the model: the cascade's shape, and the features its input is made of
    (``obs_size`` is the size of that input)."""
    return {"num_policies": cascade.num_policies, "obs_size": cascade.obs_size,
            "action_size": cascade.action_size, "hidden": cascade.hidden, "features": features}


def load_model_into(cascade: Cascade, normaliser: RunningNormaliser, arrays: dict[str, np.ndarray]) -> None:
    """Copy ``model_arrays`` output into an existing cascade and normaliser of the same shape."""
    params = {name[len("cascade/"):]: torch.from_numpy(np.array(v)) for name, v in arrays.items()
              if name.startswith("cascade/")}
    cascade.load_state_dict(params, strict=True)
    normaliser.load_state_dict({name[len("normaliser/"):]: v for name, v in arrays.items()
                                if name.startswith("normaliser/")})


def load_model(arrays: dict[str, np.ndarray], metadata: dict) -> tuple[Cascade, RunningNormaliser]:
    """A cascade and normaliser rebuilt from ``model_arrays`` output and ``model_metadata``."""
    cascade = Cascade(metadata["num_policies"], metadata["obs_size"], metadata["action_size"], metadata["hidden"])
    normaliser = RunningNormaliser(metadata["obs_size"])
    load_model_into(cascade, normaliser, arrays)
    return cascade, normaliser


class SnapshotPolicy:
    """Acts with one policy of a stored cascade (the visible one by default)."""

    def __init__(self, cascade: Cascade, normaliser: RunningNormaliser, metadata: dict):
        self.cascade = cascade.eval()
        self.normaliser = normaliser
        self.metadata = metadata

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray], metadata: dict) -> "SnapshotPolicy":
        cascade, normaliser = load_model(arrays, metadata)
        return cls(cascade, normaliser, metadata)

    @property
    def step(self) -> int:
        return int(self.metadata["step"])

    @property
    def algo(self) -> str:
        return self.metadata["algo"]

    @property
    def features(self) -> str:
        return self.metadata.get("features", "raw")  # snapshots written before features existed: raw

    @torch.no_grad()
    def act(self, obs, *, deterministic: bool = True, policy_index: int = 0,
            generator: torch.Generator | None = None) -> np.ndarray:
        """Actions for raw observations (..., 120): the mean, or a sample when not deterministic.

        The policy's input is made from them as it was in training (its ``features``)."""
        if not 0 <= policy_index < self.cascade.num_policies:
            raise ValueError(f"policy_index must be in [0, {self.cascade.num_policies}), got {policy_index}")
        obs = policy_input(obs, self.features)
        x = self.normaliser.normalise(torch.from_numpy(obs.reshape(-1, obs.shape[-1])))
        mean, log_std, _ = self.cascade.policies[policy_index](x)
        if not deterministic:
            mean = mean + torch.exp(log_std) * torch.randn(mean.shape, generator=generator)
        return mean.numpy().reshape(obs.shape[:-1] + (mean.shape[-1],))
