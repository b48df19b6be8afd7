"""Policy consolidation: the KL terms of the cascade and their penalty (paper, section 3.2).

The cascade is N Gaussian policies pi_1 .. pi_N; pi_1 acts, pi_2 .. pi_N are hidden and remember
it at timescales growing by omega. Tensors hold policy k at index k - 1 on axis 0. With "old" the
parameters recorded when the batch was collected, the penalty minimised is L^PPO + L^CASC
(``docs/policy-consolidation.md``):

    E[ sum_{k=1..N} beta * omega^(k-1) * KL(pi_k || pi_k,old) ]
  + E[ omega_12 * KL(pi_1 || pi_2,old) + sum_{k=2..N} ( omega * KL(pi_k || pi_{k-1},old)
                                                        + KL(pi_k || pi_{k+1},old) ) ]

with pi_{N+1},old := pi_N, so the last term of the last policy is zero. ``reverse=False`` turns the
self terms into PPO's original direction KL(pi_k,old || pi_k) (appendix B); the cross terms of the
cascade keep the paper's direction and are not scaled by beta. N = 1 is fixed-KL PPO.
"""

from __future__ import annotations

import dataclasses

import torch

from agent.gaussian import gaussian_kl


@dataclasses.dataclass
class CascadeKL:
    """Batch means of each KL term of the cascade, one entry per policy (index k - 1)."""

    self_kl: torch.Tensor
    """(N,) KL(pi_k || pi_k,old), or KL(pi_k,old || pi_k) when not reversed."""
    to_deeper: torch.Tensor
    """(N,) KL(pi_k || pi_{k+1},old); 0 for the last policy."""
    to_shallower: torch.Tensor
    """(N,) KL(pi_k || pi_{k-1},old); 0 for the visible policy."""


def cascade_kl_terms(mean, log_std, old_mean, old_log_std, *, reverse: bool = True) -> CascadeKL:
    """Every KL term of the cascade, averaged over the batch. ``mean``: (N, B, A)."""
    log_std = torch.broadcast_to(log_std, mean.shape)
    old_log_std = torch.broadcast_to(old_log_std, old_mean.shape)
    if reverse:
        self_kl = gaussian_kl(mean, log_std, old_mean, old_log_std)
    else:
        self_kl = gaussian_kl(old_mean, old_log_std, mean, log_std)
    zero = self_kl.new_zeros((1,) + self_kl.shape[1:])
    # pi_k against the old parameters of its deeper neighbour pi_{k+1} (none for the last one).
    to_deeper = torch.cat([gaussian_kl(mean[:-1], log_std[:-1], old_mean[1:], old_log_std[1:]), zero])
    # pi_k against the old parameters of its shallower neighbour pi_{k-1} (none for pi_1).
    to_shallower = torch.cat([zero, gaussian_kl(mean[1:], log_std[1:], old_mean[:-1], old_log_std[:-1])])
    return CascadeKL(self_kl.mean(dim=1), to_deeper.mean(dim=1), to_shallower.mean(dim=1))


def cascade_coefficients(num_policies: int, *, beta: float, omega: float, omega_12: float, like: torch.Tensor):
    """Coefficients (self, to_deeper, to_shallower), each (N,), of the penalty's terms."""
    k = torch.arange(num_policies, dtype=like.dtype, device=like.device)
    self_coef = beta * omega**k
    to_deeper = torch.ones_like(k)
    to_deeper[0] = omega_12
    to_shallower = torch.full_like(k, omega)
    to_shallower[0] = 0.0
    return self_coef, to_deeper, to_shallower


def penalty_from_terms(terms: CascadeKL, *, beta: float, omega: float, omega_12: float) -> torch.Tensor:
    """L^PPO + L^CASC as a positive scalar, from the per-policy terms."""
    self_coef, deeper_coef, shallower_coef = cascade_coefficients(
        terms.self_kl.shape[0], beta=beta, omega=omega, omega_12=omega_12, like=terms.self_kl
    )
    return (self_coef * terms.self_kl + deeper_coef * terms.to_deeper + shallower_coef * terms.to_shallower).sum()


def cascade_kl_penalty(
    mean, log_std, old_mean, old_log_std, *, beta: float, omega: float, omega_12: float, reverse: bool = True
) -> torch.Tensor:
    """Batch mean of L^PPO + L^CASC (the positive penalty minimised); see the module docstring.

    ``mean``, ``old_mean``: (N, B, A), policy k of the cascade at index k - 1 (index 0 the visible
    one); ``log_std``, ``old_log_std``: broadcastable to (N, B, A).
    """
    terms = cascade_kl_terms(mean, log_std, old_mean, old_log_std, reverse=reverse)
    return penalty_from_terms(terms, beta=beta, omega=omega, omega_12=omega_12)
