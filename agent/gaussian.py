"""Diagonal Gaussians, the distribution of every policy's actions: log-density, entropy, KL.

Written once for the learner's loss, the rollout's behaviour log-probabilities and the cascade's
KL terms (``selfplay.pc``).
"""

from __future__ import annotations

import math

import torch

LOG_2PI = math.log(2.0 * math.pi)


def gaussian_log_prob(mean, log_std, action) -> torch.Tensor:
    """log N(action; mean, exp(log_std)^2), summed over the action axis."""
    z = (action - mean) * torch.exp(-log_std)
    return (-0.5 * z**2 - log_std - 0.5 * LOG_2PI).sum(dim=-1)


def gaussian_entropy(log_std) -> torch.Tensor:
    return (log_std + 0.5 * (LOG_2PI + 1.0)).sum(dim=-1)


def gaussian_kl(mean_p, log_std_p, mean_q, log_std_q) -> torch.Tensor:
    """KL(p || q) of diagonal Gaussians, summed over the last (action) axis.

    Per dimension, with d = log_std_p - log_std_q: (e^(2d) - 1 - 2d) / 2 + (mean_p - mean_q)^2 / (2 var_q),
    written with expm1 so that nearly equal distributions give a KL near 0 rather than rounding noise.
    """
    d = log_std_p - log_std_q
    per_dim = 0.5 * torch.expm1(2.0 * d) - d + 0.5 * (mean_p - mean_q) ** 2 * torch.exp(-2.0 * log_std_q)
    return per_dim.sum(dim=-1)
