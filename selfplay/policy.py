"""A stored stage of training as a policy that acts, and the conversion of a learner to and from arrays.

A snapshot holds the whole cascade (every policy, hidden ones included, so that any of them can
be played: the paper's section 4.3.1), the value head, the observation normaliser, the algorithm's
name and configuration, and the step count.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from selfplay.features import FEATURE_SIZES, policy_input
from selfplay.config import MAX_HIDDEN, MAX_POLICIES
from selfplay.networks import NO_LOG_STD_FLOOR, Cascade, RunningNormaliser


def model_arrays(cascade: Cascade, normaliser: RunningNormaliser) -> dict[str, np.ndarray]:
    """The cascade's parameters and the normaliser's statistics as named arrays."""
    arrays = {f"cascade/{name}": t.detach().cpu().numpy().copy() for name, t in cascade.state_dict().items()}
    arrays.update({f"normaliser/{name}": value for name, value in normaliser.state_dict().items()})
    return arrays


def model_metadata(cascade: Cascade, features: str = "raw") -> dict:
    """What rebuilds the model: the cascade's shape, its log-std floor, and the features its input is
    made of (``obs_size`` is the size of that input)."""
    return {"num_policies": cascade.num_policies, "obs_size": cascade.obs_size,
            "action_size": cascade.action_size, "hidden": cascade.hidden, "features": features,
            "log_std_floor": cascade.log_std_floor}


def load_model_into(cascade: Cascade, normaliser: RunningNormaliser, arrays: dict[str, np.ndarray]) -> None:
    """Copy ``model_arrays`` output into an existing cascade and normaliser of the same shape."""
    params = {name[len("cascade/"):]: torch.from_numpy(np.array(v)) for name, v in arrays.items()
              if name.startswith("cascade/")}
    cascade.load_state_dict(params, strict=True)
    normaliser.load_state_dict({name[len("normaliser/"):]: v for name, v in arrays.items()
                                if name.startswith("normaliser/")})


MODEL_LIMITS = {"num_policies": MAX_POLICIES, "obs_size": 10_000, "action_size": 1_000, "hidden": MAX_HIDDEN}
"""The largest value of each ``model_metadata`` entry a stored model may declare."""


def check_model(arrays: dict[str, np.ndarray], metadata: dict) -> None:
    """Refuse (``ValueError`` naming it) metadata beyond ``MODEL_LIMITS`` or arrays that do not fit it.

    The network is built from the metadata, so a crafted file could declare a huge one; this
    compares the declared shapes with the arrays present, without allocating (torch's meta device).
    """
    for name, limit in MODEL_LIMITS.items():
        value = metadata.get(name)
        if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= limit:
            raise ValueError(f"{name} must be an integer in [1, {limit}], got {str(value)[:40]!r}")
    features = metadata.get("features", "raw")
    if features not in FEATURE_SIZES or metadata["obs_size"] != FEATURE_SIZES[features]:
        raise ValueError(f"features {str(features)[:40]!r} with an input of {metadata['obs_size']} numbers: "
                         f"known features and their sizes are {FEATURE_SIZES}")
    floor = metadata.get("log_std_floor", NO_LOG_STD_FLOOR)
    if isinstance(floor, bool) or not isinstance(floor, (int, float)) or not math.isfinite(floor):
        raise ValueError(f"log_std_floor must be a finite number, got {str(floor)[:40]!r}")
    shapes = {f"cascade/{name}": tuple(t.shape) for name, t in _empty_cascade(metadata).state_dict().items()}
    shapes.update({f"normaliser/{name}": (metadata["obs_size"],) for name in ("mean", "var")})
    shapes.update({f"normaliser/{name}": () for name in ("count", "clip", "eps")})
    for name, shape in shapes.items():
        if name not in arrays:
            raise ValueError(f"array {name} is missing")
        if arrays[name].shape != shape or arrays[name].dtype.kind not in "fiu":
            raise ValueError(f"array {name} has shape {arrays[name].shape} and dtype {arrays[name].dtype}; "
                             f"the metadata declares shape {shape} of numbers")
        if not np.isfinite(arrays[name]).all():
            raise ValueError(f"array {name} holds non-finite numbers")
    unknown = sorted(n for n in arrays if n.startswith(("cascade/", "normaliser/")) and n not in shapes)
    if unknown:
        raise ValueError(f"arrays the declared model does not have: {', '.join(unknown[:5])}")


def _empty_cascade(metadata: dict) -> Cascade:
    """The declared cascade on torch's meta device: shapes only, nothing allocated or initialised."""
    with torch.device("meta"):
        return Cascade(metadata["num_policies"], metadata["obs_size"], metadata["action_size"], metadata["hidden"],
                       log_std_floor=metadata.get("log_std_floor", NO_LOG_STD_FLOOR))


def load_model(arrays: dict[str, np.ndarray], metadata: dict) -> tuple[Cascade, RunningNormaliser]:
    """A cascade and normaliser rebuilt from ``model_arrays`` output and ``model_metadata`` (checked first).

    The cascade is allocated empty and filled from the arrays: no time is spent initialising
    weights that are overwritten, and it takes no more memory than the arrays already do.
    """
    check_model(arrays, metadata)
    cascade = _empty_cascade(metadata).to_empty(device="cpu")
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
