"""The networks: the cascade of Gaussian MLP policies, and running normalisation of inputs and returns.

Each policy is an MLP with two hidden layers of 64 ReLUs giving the mean of a diagonal Gaussian,
and a state-independent log standard deviation per action. The value head shares the visible
policy's trunk (the paper's network), or has a trunk of its own (``value_net="separate"``).

The cascade's N policies are stored stacked: one ``(N, out, in)`` weight and one ``(N, out)`` bias
per layer (``StackedMLP``), so that all levels are evaluated by one matrix product per layer and
updated by one optimiser step, with nothing gathered per call. Stored files keep one array per
level under the names a per-level network had (``Cascade.level_arrays``), so snapshots and
training states of every earlier run still load.
"""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np
import torch
from torch import nn


class RunningNormaliser:
    """Running mean and variance of observations; normalises to mean 0, variance 1, clipped.

    As in OpenAI baselines: statistics merged batch by batch (Chan et al.'s parallel update),
    ``(x - mean) / sqrt(var + eps)`` clipped to [-clip, clip].
    """

    def __init__(self, size: int, clip: float = 10.0, eps: float = 1e-8):
        self.mean = np.zeros(size)
        self.var = np.ones(size)
        self.count = 0.0
        self.clip = float(clip)
        self.eps = float(eps)
        self._tensors: dict = {}
        """(mean, std) as tensors per (dtype, device): the rollout loop normalises every step."""

    def update(self, batch) -> None:
        """Merge a batch (..., size) into the statistics: a NumPy array, or a torch tensor (reduced on
        its own device; only the statistics come to the host)."""
        if isinstance(batch, torch.Tensor):
            batch = batch.detach().to(torch.float64).reshape(-1, self.mean.shape[0])
            n = batch.shape[0]
            if n == 0:
                return
            batch_mean = batch.mean(dim=0).cpu().numpy()
            batch_var = batch.var(dim=0, correction=0).cpu().numpy()
        else:
            batch = np.asarray(batch, dtype=np.float64).reshape(-1, self.mean.shape[0])
            n = batch.shape[0]
            if n == 0:
                return
            batch_mean, batch_var = batch.mean(axis=0), batch.var(axis=0)
        total = self.count + n
        delta = batch_mean - self.mean
        m2 = self.var * self.count + batch_var * n + delta**2 * self.count * n / total
        self.mean = self.mean + delta * n / total
        self.var = m2 / total
        self.count = total
        self._tensors.clear()

    def normalise(self, obs: torch.Tensor) -> torch.Tensor:
        key = (obs.dtype, obs.device)
        if key not in self._tensors:
            self._tensors[key] = (
                torch.as_tensor(self.mean, dtype=obs.dtype, device=obs.device),
                torch.as_tensor(np.sqrt(self.var + self.eps), dtype=obs.dtype, device=obs.device),
            )
        mean, std = self._tensors[key]
        return torch.clamp((obs - mean) / std, -self.clip, self.clip)

    def state_dict(self) -> dict[str, np.ndarray]:
        return {
            "mean": self.mean.copy(),
            "var": self.var.copy(),
            "count": np.array(self.count),
            "clip": np.array(self.clip),
            "eps": np.array(self.eps),
        }

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        if np.shape(state["mean"]) != self.mean.shape:
            raise ValueError(f"normaliser of size {np.shape(state['mean'])} does not fit size {self.mean.shape}")
        self.mean = np.array(state["mean"], dtype=np.float64)
        self.var = np.array(state["var"], dtype=np.float64)
        self.count = float(state["count"])
        self.clip = float(state["clip"])
        self.eps = float(state["eps"])
        self._tensors.clear()


class ReturnNormaliser:
    """Divides rewards by the running standard deviation of the discounted return (no centring).

    The reward scaling of OpenAI baselines' ``VecNormalize``: each learnt-from stream keeps its
    running discounted return ``ret = gamma * ret + r`` (reset when its game ends); every ``ret``
    seen feeds one running variance; rewards are divided by ``sqrt(var + eps)`` and clipped to
    [-clip, clip]. With main rewards of +-2000 this keeps the value targets, hence the value
    loss that shares pi_1's trunk and gradient clip, near unit scale.
    """

    def __init__(self, streams: int, gamma: float, clip: float = 10.0, eps: float = 1e-8):
        self.returns = np.zeros(streams)
        self.stats = RunningNormaliser(1, clip=math.inf, eps=eps)
        self.gamma = float(gamma)
        self.clip = float(clip)

    def __call__(self, rewards, dones):
        """Update the statistics with a (T, S) batch, in time order; return its rewards scaled.

        NumPy arrays, or torch tensors (computed on their device, in float64)."""
        on_device = isinstance(rewards, torch.Tensor)
        if on_device:
            rewards = rewards.to(torch.float64)
            returns = torch.as_tensor(self.returns, device=rewards.device)
            xp = torch
        else:
            rewards = np.asarray(rewards, dtype=np.float64)
            returns, xp = self.returns, np
        if tuple(rewards.shape[1:]) != self.returns.shape:
            raise ValueError(
                f"rewards of {tuple(rewards.shape[1:])} streams do not fit {self.returns.shape[0]} streams"
            )
        seen = xp.empty_like(rewards)
        for t in range(rewards.shape[0]):
            returns = self.gamma * returns + rewards[t]
            seen[t] = returns
            returns = xp.where(dones[t], 0.0, returns)
        self.returns = returns.cpu().numpy() if on_device else returns
        self.stats.update(seen.reshape(-1, 1))
        return xp.clip(rewards / self.scale, -self.clip, self.clip)

    @property
    def scale(self) -> float:
        return float(np.sqrt(self.stats.var[0] + self.stats.eps))

    def state_dict(self) -> dict:
        return {"stats": self.stats.state_dict(), "returns": self.returns.copy()}

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        if np.shape(state["returns"]) != self.returns.shape:
            raise ValueError(
                f"return normaliser of {np.shape(state['returns'])} streams does not fit {self.returns.shape}"
            )
        self.stats.load_state_dict(state["stats"])
        self.returns = np.array(state["returns"], dtype=np.float64)


ACTIVATION = torch.relu
"""The nonlinearity after every hidden layer of every network (``StackedMLP``; ``agent.pool`` reads it too)."""
VALUE_NETS = ("shared", "separate")
"""Where the visible policy's value head sits: on the policy's trunk (the paper), or on its own one."""
VALUE_STREAMS = {"combined": 1, "split": 2}
"""What the value head predicts, and its outputs: the return of the reward paid (one value), or the main
reward's return and the shaping's apart (two; ``TrainConfig.value_streams``)."""
NO_LOG_STD_FLOOR = -20.0
"""The floor when none is asked for: a std of 2e-9, below anything training reaches."""


class StackedMLP(nn.Module):
    """``levels`` MLPs of one shape evaluated at once: layer i is a ``(levels, out, in)`` weight and a
    ``(levels, out)`` bias, ``ACTIVATION`` between layers (and after the last with ``relu_last``).

    Every level starts as the same orthogonally initialised network (gain ``gains[i]`` for layer i,
    zero biases): the cascade's hidden policies start as copies of the visible one.
    """

    def __init__(self, levels: int, sizes: list[int], gains: list[float], relu_last: bool = False):
        super().__init__()
        if len(gains) != len(sizes) - 1:
            raise ValueError(f"one gain per layer: {len(sizes) - 1} layers, got {len(gains)} gains")
        self.levels, self.relu_last = int(levels), bool(relu_last)
        weights, biases = [], []
        for fan_in, fan_out, gain in zip(sizes[:-1], sizes[1:], gains):
            weight = nn.init.orthogonal_(torch.empty(fan_out, fan_in), gain)
            weights.append(nn.Parameter(weight.expand(levels, fan_out, fan_in).clone()))
            biases.append(nn.Parameter(torch.zeros(levels, fan_out)))
        self.weights = nn.ParameterList(weights)
        self.biases = nn.ParameterList(biases)
        self._refresh_layers()

    def _refresh_layers(self) -> None:
        # (weight, bias, activated after it) per layer in a plain tuple: the rollout evaluates one level
        # per control step, and iterating the ParameterLists costs more than the layers' arithmetic
        last = len(self.weights) - 1
        self.layers = tuple(
            (weight, bias, i < last or self.relu_last)
            for i, (weight, bias) in enumerate(zip(self.weights, self.biases))
        )

    def _apply(self, fn, recurse=True):
        # a move to another device or dtype may put new Parameter objects in the lists
        super()._apply(fn, recurse)
        self._refresh_layers()
        return self

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Every level on the same inputs ``x`` (B, in), or each on its own (levels, B, in): (levels, B, out)."""
        if x.dim() == 2:
            x = x.expand(self.levels, *x.shape)  # a view: the inputs are not copied per level
        for weight, bias, activated in self.layers:
            x = torch.baddbmm(bias.unsqueeze(1), x, weight.transpose(1, 2))
            x = ACTIVATION(x) if activated else x
        return x

    def level(self, k: int, x: torch.Tensor) -> torch.Tensor:
        """Level ``k`` alone on inputs ``x`` (B, in): (B, out)."""
        for weight, bias, activated in self.layers:
            x = torch.nn.functional.linear(x, weight[k], bias[k])
            x = ACTIVATION(x) if activated else x
        return x


class Cascade(nn.Module):
    """N Gaussian policies stored stacked: level 0 is the visible pi_1 (it acts, it has the value head), the
    rest hidden, all starting as exact copies of the visible one.

    ``forward`` evaluates every level; ``visible`` and ``level`` one of them, reading the same weights.
    """

    def __init__(
        self,
        num_policies: int,
        obs_size: int,
        action_size: int,
        hidden: int = 64,
        init_log_std: float = 0.0,
        log_std_floor: float = NO_LOG_STD_FLOOR,
        value_net: str = "shared",
        value_streams: str = "combined",
    ):
        super().__init__()
        if num_policies < 1:
            raise ValueError(f"a cascade needs at least one policy, got {num_policies}")
        if value_net not in VALUE_NETS:
            raise ValueError(f"value_net must be one of {', '.join(VALUE_NETS)}, got {value_net!r}")
        if value_streams not in VALUE_STREAMS:
            raise ValueError(f"value_streams must be one of {', '.join(VALUE_STREAMS)}, got {value_streams!r}")
        root2 = math.sqrt(2)
        self.trunk = StackedMLP(num_policies, [obs_size, hidden, hidden], [root2, root2], relu_last=True)
        self.mean_head = StackedMLP(num_policies, [hidden, action_size], [0.01])
        self.log_std = nn.Parameter(torch.full((num_policies, action_size), float(init_log_std)))
        self.value_head = StackedMLP(1, [hidden, VALUE_STREAMS[value_streams]], [1.0])
        self.value_trunk = (
            StackedMLP(1, [obs_size, hidden, hidden], [root2, root2], relu_last=True)
            if value_net == "separate"
            else None
        )
        """The visible policy's own value trunk (``value_net="separate"``), so that fitting the value moves
        neither the policy's features nor, clipped on its own, the policy's gradient budget."""
        self.num_policies, self.obs_size, self.action_size, self.hidden = num_policies, obs_size, action_size, hidden
        self.log_std_floor = float(log_std_floor)
        """The log-std acted and learnt with is max(log_std, floor): exploration that cannot vanish."""
        self.value_net = value_net
        self.value_streams = value_streams

    def forward(self, obs: torch.Tensor):
        """All policies on the same states: mean (N, B, A), log-std (N, 1, A), value (B,) (split: (B, 2))."""
        features = self.trunk(obs)
        return self.mean_head(features), self._log_std().unsqueeze(1), self.value(obs, features[0])

    def visible(self, obs: torch.Tensor):
        """The visible policy alone: mean (B, A), log-std (A,), value (B,) (split: (B, 2))."""
        features = self.trunk.level(0, obs)
        return self.mean_head.level(0, features), self._log_std()[0], self.value(obs, features)

    def level(self, k: int, obs: torch.Tensor):
        """Policy ``k`` (0 the visible one) alone: mean (B, A), log-std (A,)."""
        return self.mean_head.level(k, self.trunk.level(k, obs)), self._log_std()[k]

    def value(self, obs: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
        """The value (B,) of ``obs``, given the visible policy's trunk ``features`` of them (used when shared);
        with split value streams (B, 2): the main reward's return, then the shaping's."""
        if self.value_trunk is not None:
            features = self.value_trunk.level(0, obs)
        value = self.value_head.level(0, features)
        return value.squeeze(-1) if self.value_streams == "combined" else value

    @property
    def value_outputs(self) -> int:
        """Outputs of the value head: 1, or 2 with split value streams."""
        return VALUE_STREAMS[self.value_streams]

    def _log_std(self) -> torch.Tensor:
        return torch.clamp(self.log_std, min=self.log_std_floor)

    def policy_parameters(self) -> list[nn.Parameter]:
        """The stacked parameters that define the action distributions, each (N, ...): level k at index k."""
        return [self.log_std, *self.trunk.parameters(), *self.mean_head.parameters()]

    def value_parameters(self) -> list[nn.Parameter]:
        """The value head's parameters (and the separate trunk's): the visible policy's alone, (1, ...)."""
        return [*self.value_head.parameters(), *(self.value_trunk.parameters() if self.value_trunk is not None else ())]

    def level_arrays(self) -> Iterator[tuple[str, nn.Parameter, int]]:
        """(stored name, stacked parameter, level) of every level's parameters, in the stored format: level k's
        arrays under ``policies.{k}.`` and the names a per-level network had, in its parameter order (which
        numbered the Adam states of earlier training states). The array is ``parameter[level]``."""
        layers = (("layer1", self.trunk, 0), ("layer2", self.trunk, 1), ("mean_head", self.mean_head, 0))
        for k in range(self.num_policies):
            yield f"policies.{k}.log_std", self.log_std, k
            for name, mlp, i in layers:
                yield f"policies.{k}.{name}.weight", mlp.weights[i], k
                yield f"policies.{k}.{name}.bias", mlp.biases[i], k
            if k == 0:
                yield "policies.0.value_head.weight", self.value_head.weights[0], 0
                yield "policies.0.value_head.bias", self.value_head.biases[0], 0
                if self.value_trunk is not None:
                    for stored, i in (("0", 0), ("2", 1)):
                        yield f"policies.0.value_trunk.{stored}.weight", self.value_trunk.weights[i], 0
                        yield f"policies.0.value_trunk.{stored}.bias", self.value_trunk.biases[i], 0

    def array_shapes(self) -> dict[str, tuple[int, ...]]:
        """The stored format's array names and shapes (computed on torch's meta device too)."""
        return {name: tuple(parameter.shape[1:]) for name, parameter, _ in self.level_arrays()}

    def arrays(self) -> dict[str, np.ndarray]:
        """Every level's parameters as arrays in the stored format (copies)."""
        return {name: parameter[k].detach().cpu().numpy().copy() for name, parameter, k in self.level_arrays()}

    @torch.no_grad()
    def load_arrays(self, arrays: dict) -> None:
        """Copy arrays in the stored format (``arrays`` output) into the stacked parameters; every name must fit."""
        expected = self.array_shapes()
        if set(arrays) != set(expected):
            missing, unknown = sorted(set(expected) - set(arrays)), sorted(set(arrays) - set(expected))
            raise ValueError(f"the cascade's arrays do not fit: missing {missing[:5]}, unknown {unknown[:5]}")
        for name, parameter, k in self.level_arrays():
            value = torch.as_tensor(np.asarray(arrays[name]))
            if tuple(value.shape) != expected[name]:
                raise ValueError(f"array {name} has shape {tuple(value.shape)}, the cascade's is {expected[name]}")
            parameter[k].copy_(value)
