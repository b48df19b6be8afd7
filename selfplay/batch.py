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
    """(T, S) value estimates at collection; with split value streams (T, S, 2): main, shaping."""
    rewards: np.ndarray
    """(T, S) alpha * shaping + (1 - alpha) * main."""
    main_rewards: np.ndarray
    shaping_rewards: np.ndarray
    dones: np.ndarray
    """(T, S) bool: the game ended with this transition."""
    last_values: np.ndarray
    """(S,) value of the state after the last transition (split: (S, 2))."""
    old_mean: np.ndarray
    """(N, T, S, A) every cascade level's mean at collection."""
    old_log_std: np.ndarray
    """(N, 1, A) every cascade level's log-std at collection."""
    alpha: np.ndarray | None = None
    """(T,) the shaping weight of each step (None: not recorded; needed with split value streams)."""

    @property
    def num_samples(self) -> int:
        return self.obs.shape[0] * self.obs.shape[1]

    def to(self, device) -> "Batch":
        """This batch with its tensors on ``device`` (NumPy arrays stay as they are). Between Ray actors a
        device rollout's batch travels as CPU tensors, which Ray's serialiser sends as plain buffers, and
        the learner puts it on its own device: one copy each way, said where it happens."""
        return Batch(
            **{
                f.name: value.to(device) if isinstance(value, torch.Tensor) else value
                for f in dataclasses.fields(self)
                for value in (getattr(self, f.name),)
            }
        )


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
        elif field.name in ("old_log_std", "alpha"):
            fields[field.name] = values[0]
        elif field.name == "last_values":
            fields[field.name] = join(values, 0)
        else:
            fields[field.name] = join(values, 1)
    return Batch(**fields)


class StepBuffers:
    """A collection's buffers (T, M, S, ...), filled one control step at a time, then made its ``Batch``.

    One class for both rollouts: NumPy arrays on the host (``on_host``, the C rollout: rewards in
    float64) or tensors on a device (``on_device``, the rollout on MuJoCo Warp: nothing leaves the
    device). ``write`` takes a step as the env and the policy give it, for all M games and both seats,
    and keeps the learnt-from ``seats``.
    """

    def __init__(self, zeros, horizon: int, games: int, seats: slice, input_size: int, action_size: int, values: int):
        S = len(range(2)[seats])
        self.games, self.seats = games, seats
        shape = (horizon, games, S)
        self.obs = zeros(shape + (input_size,), "float32")
        self.actions = zeros(shape + (action_size,), "float32")
        self.log_probs = zeros(shape, "float32")
        self.values = zeros(shape + (values,), "float32")
        self.main_rewards = zeros(shape, "reward")
        self.shaping_rewards = zeros(shape, "reward")
        self.dones = zeros(shape, "bool")

    @classmethod
    def on_host(cls, *sizes) -> "StepBuffers":
        dtypes = {"float32": np.float32, "reward": np.float64, "bool": bool}
        return cls(lambda shape, kind: np.zeros(shape, dtype=dtypes[kind]), *sizes)

    @classmethod
    def on_device(cls, device, *sizes) -> "StepBuffers":
        dtypes = {"float32": torch.float32, "reward": torch.float32, "bool": torch.bool}
        return cls(lambda shape, kind: torch.zeros(shape, dtype=dtypes[kind], device=device), *sizes)

    def write(self, t: int, inputs, actions, log_probs, values, main_rewards, shaping_rewards, terminated) -> None:
        """Control step ``t``: inputs (M, 2, input), actions (M, 2, A), log-probs (M * 2,), values (M * 2, V),
        main and shaping rewards (M, 2), and which games ended (M,)."""
        seats, M = self.seats, self.games
        self.obs[t] = inputs[:, seats]
        self.actions[t] = actions[:, seats]
        self.log_probs[t] = log_probs.reshape(M, 2)[:, seats]
        self.values[t] = values.reshape(M, 2, -1)[:, seats]
        self.main_rewards[t] = main_rewards[:, seats]
        self.shaping_rewards[t] = shaping_rewards[:, seats]
        self.dones[t] = terminated[:, None]

    def batch(self, policy, last_inputs, alpha) -> Batch:
        """The collection's ``Batch`` (``assemble_batch``), with ``last_inputs`` (M, 2, input) after its last step."""
        return assemble_batch(
            policy,
            last_inputs,
            self.seats,
            obs=self.obs,
            actions=self.actions,
            log_probs=self.log_probs,
            values=self.values,
            main_rewards=self.main_rewards,
            shaping_rewards=self.shaping_rewards,
            dones=self.dones,
            alpha=alpha,
        )


def assemble_batch(
    policy, last_inputs, seats: slice, *, obs, actions, log_probs, values, main_rewards, shaping_rewards, dones, alpha
) -> Batch:
    """The ``Batch`` of a collection from its buffers (T, M, S, ...) of M games and the learnt-from ``seats``
    (NumPy arrays or torch tensors, as collected; ``alpha`` (T,) of the same kind).

    ``values`` (T, M, S, V): V outputs of the value head (1, or 2 with split value streams: main, shaping);
    ``last_inputs`` (M, 2, input): the policy inputs after the last step, for the bootstrap values;
    every cascade level's distribution is evaluated on the batch's inputs here, once, for the KL terms.
    """
    T, M, S = obs.shape[:3]
    in_size = obs.shape[-1]
    streams = values.shape[3]
    last_values = policy.values(last_inputs.reshape(M * 2, in_size)).reshape(M, 2, streams)[:, seats]
    last_values = last_values.reshape((M * S, streams) if streams > 1 else (M * S,))
    old_mean, old_log_std = policy.distributions(obs.reshape(T * M * S, in_size))
    weight = alpha[:, None, None]
    rewards = weight * shaping_rewards + (1.0 - weight) * main_rewards
    flat = lambda a: a.reshape((T, M * S) + tuple(a.shape[3:]))  # noqa: E731  (T, games x seats, ...)
    values = values if streams > 1 else values[..., 0]
    return Batch(
        obs=flat(obs),
        actions=flat(actions),
        log_probs=flat(log_probs),
        values=flat(values),
        rewards=flat(rewards),
        main_rewards=flat(main_rewards),
        shaping_rewards=flat(shaping_rewards),
        dones=flat(dones),
        last_values=last_values,
        old_mean=old_mean.reshape((old_mean.shape[0], T, M * S) + tuple(old_mean.shape[2:])),
        old_log_std=old_log_std,
        alpha=alpha,
    )
