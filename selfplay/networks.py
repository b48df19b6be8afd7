"""The networks: Gaussian MLP policies, the cascade of them, and running observation normalisation.

Each policy is an MLP with two hidden layers of 64 ReLUs giving the mean of a diagonal Gaussian,
and a state-independent log standard deviation per action. The value head shares the visible
policy's trunk (the paper's network), or has a trunk of its own (``value_net="separate"``). The
cascade evaluates all its policies at once (one matrix product per layer over the stacked weights),
but every policy keeps its own parameters so that it can have its own optimiser and gradient clip.
"""

from __future__ import annotations

import copy
import math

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
            self._tensors[key] = (torch.as_tensor(self.mean, dtype=obs.dtype, device=obs.device),
                                  torch.as_tensor(np.sqrt(self.var + self.eps), dtype=obs.dtype, device=obs.device))
        mean, std = self._tensors[key]
        return torch.clamp((obs - mean) / std, -self.clip, self.clip)

    def state_dict(self) -> dict[str, np.ndarray]:
        return {"mean": self.mean.copy(), "var": self.var.copy(), "count": np.array(self.count),
                "clip": np.array(self.clip), "eps": np.array(self.eps)}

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
            raise ValueError(f"rewards of {tuple(rewards.shape[1:])} streams do not fit {self.returns.shape[0]} streams")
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
            raise ValueError(f"return normaliser of {np.shape(state['returns'])} streams does not fit {self.returns.shape}")
        self.stats.load_state_dict(state["stats"])
        self.returns = np.array(state["returns"], dtype=np.float64)


VALUE_NETS = ("shared", "separate")
"""Where the visible policy's value head sits: on the policy's trunk (the paper), or on its own one."""
NO_LOG_STD_FLOOR = -20.0
"""The floor when none is asked for: a std of 2e-9, below anything training reaches."""


def _init_linear(layer: nn.Linear, gain: float) -> nn.Linear:
    nn.init.orthogonal_(layer.weight, gain)
    nn.init.zeros_(layer.bias)
    return layer


class GaussianPolicy(nn.Module):
    """One policy of the cascade: obs -> 64 -> 64 -> Gaussian mean, and a free log-std per action.

    Only the visible policy carries the value head: on the same trunk (``value_net="shared"``), or on a
    trunk of its own of the same shape (``"separate"``), so that fitting the value moves neither the
    policy's features nor, clipped on its own, the policy's gradient budget.
    """

    def __init__(self, obs_size: int, action_size: int, hidden: int = 64, with_value: bool = False,
                 init_log_std: float = 0.0, log_std_floor: float = NO_LOG_STD_FLOOR, value_net: str = "shared"):
        if value_net not in VALUE_NETS:
            raise ValueError(f"value_net must be one of {', '.join(VALUE_NETS)}, got {value_net!r}")
        super().__init__()
        self.log_std_floor = float(log_std_floor)
        """The log-std acted and learnt with is max(log_std, floor): exploration that cannot vanish."""
        self.layer1 = _init_linear(nn.Linear(obs_size, hidden), math.sqrt(2))
        self.layer2 = _init_linear(nn.Linear(hidden, hidden), math.sqrt(2))
        self.mean_head = _init_linear(nn.Linear(hidden, action_size), 0.01)
        self.log_std = nn.Parameter(torch.full((action_size,), float(init_log_std)))
        self.value_head = _init_linear(nn.Linear(hidden, 1), 1.0) if with_value else None
        self.value_trunk = nn.Sequential(
            _init_linear(nn.Linear(obs_size, hidden), math.sqrt(2)), nn.ReLU(),
            _init_linear(nn.Linear(hidden, hidden), math.sqrt(2)), nn.ReLU(),
        ) if with_value and value_net == "separate" else None

    def trunk(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.relu(self.layer2(torch.relu(self.layer1(obs))))

    def forward(self, obs: torch.Tensor):
        """Mean (B, A), log-std (A,) and, for the visible policy, value (B,)."""
        features = self.trunk(obs)
        value = self.value(obs, features) if self.value_head is not None else None
        return self.mean_head(features), torch.clamp(self.log_std, min=self.log_std_floor), value

    def value(self, obs: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
        """The value (B,) of ``obs``, given the policy's trunk ``features`` of them (used when shared)."""
        return self.value_head(self.value_trunk(obs) if self.value_trunk is not None else features).squeeze(-1)

    def policy_parameters(self):
        """The parameters that define the action distribution (not the value head or trunk)."""
        return [p for name, p in self.named_parameters() if not name.startswith(("value_head", "value_trunk"))]

    def clip_groups(self) -> list[list[nn.Parameter]]:
        """The parameter groups whose gradients are clipped each on its own: all of them together, or with a
        separate value trunk, the value's apart from the policy's."""
        if self.value_trunk is None:
            return [list(self.parameters())]
        value = [p for name, p in self.named_parameters() if name.startswith(("value_head", "value_trunk"))]
        return [self.policy_parameters(), value]


class Cascade(nn.Module):
    """N policies: ``policies[0]`` is the visible pi_1 (it acts, it has the value head), the rest hidden.

    Hidden policies start as exact copies of the visible one.
    """

    def __init__(self, num_policies: int, obs_size: int, action_size: int, hidden: int = 64,
                 init_log_std: float = 0.0, log_std_floor: float = NO_LOG_STD_FLOOR, value_net: str = "shared"):
        super().__init__()
        if num_policies < 1:
            raise ValueError(f"a cascade needs at least one policy, got {num_policies}")
        visible = GaussianPolicy(obs_size, action_size, hidden, with_value=True, init_log_std=init_log_std,
                                 log_std_floor=log_std_floor, value_net=value_net)
        hidden_policies = []
        for _ in range(num_policies - 1):
            policy = GaussianPolicy(obs_size, action_size, hidden, with_value=False, log_std_floor=log_std_floor)
            for mine, theirs in zip(policy.policy_parameters(), visible.policy_parameters()):
                mine.data.copy_(theirs.data)
            hidden_policies.append(policy)
        self.policies = nn.ModuleList([visible] + hidden_policies)
        self.obs_size, self.action_size, self.hidden = obs_size, action_size, hidden
        self.log_std_floor = float(log_std_floor)
        self.value_net = value_net

    @property
    def num_policies(self) -> int:
        return len(self.policies)

    @property
    def visible(self) -> GaussianPolicy:
        return self.policies[0]

    def forward(self, obs: torch.Tensor):
        """All policies on the same states: mean (N, B, A), log-std (N, 1, A), value (B,)."""
        p = self.policies
        if len(p) == 1:
            mean, log_std, value = p[0](obs)
            return mean.unsqueeze(0), log_std.view(1, 1, -1), value
        w1 = torch.cat([q.layer1.weight for q in p])  # (N * H, obs)
        b1 = torch.cat([q.layer1.bias for q in p])
        h1 = torch.relu(torch.addmm(b1, obs, w1.t()))  # (B, N * H)
        h1 = h1.view(obs.shape[0], len(p), self.hidden).transpose(0, 1)  # (N, B, H)
        w2 = torch.stack([q.layer2.weight for q in p]).transpose(1, 2)  # (N, H, H)
        b2 = torch.stack([q.layer2.bias for q in p]).unsqueeze(1)
        h2 = torch.relu(torch.baddbmm(b2, h1, w2))
        wm = torch.stack([q.mean_head.weight for q in p]).transpose(1, 2)  # (N, H, A)
        bm = torch.stack([q.mean_head.bias for q in p]).unsqueeze(1)
        mean = torch.baddbmm(bm, h2, wm)
        log_std = torch.clamp(torch.stack([q.log_std for q in p]), min=self.log_std_floor).unsqueeze(1)
        return mean, log_std, p[0].value(obs, h2[0])

    def copy(self) -> "Cascade":
        return copy.deepcopy(self)
