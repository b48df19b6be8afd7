"""The learner: GAE, the loss of each algorithm written as named terms, and the update.

``Learner`` holds the ``Policy`` it learns (the cascade, one policy for the PPO baselines, and the
observation normaliser), the cascade's optimiser (one Adam per policy, run as one over the stacked
levels: ``selfplay.optim``) and the optional return normaliser. It takes a
``Batch`` of experience and updates; it knows nothing of environments, processes or files, so the
local trainer and a Ray actor use it unchanged.

The loss minimised on each minibatch (docs/policy-consolidation.md)::

    loss = policy_loss + kl_penalty + vf_coef * value_loss - ent_coef * entropy + action_bound_coef * bound_loss

bound_loss is the mean over samples of sum_i max(|mu_1,i| - 1, 0)^2: the visible policy's mean
action beyond the motors' range (MuJoCo clamps the action to [-1, 1]), 0 by default.

| algo | policy_loss | kl_penalty |
| --- | --- | --- |
| pc | -E[ratio * A] | L^PPO + L^CASC over the whole cascade (``selfplay.pc``) |
| fixed_kl | -E[ratio * A] | beta * KL, self term of a one-policy cascade |
| adaptive_kl | -E[ratio * A] | the same, beta doubled or halved after each update by d_targ |
| clip | -E[min(ratio * A, clip(ratio, 1 - eps, 1 + eps) * A)] | none |

A is the GAE advantage, normalised per minibatch; ratio = pi_1(a|s) / pi_1,old(a|s).
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import torch

from agent.gaussian import gaussian_entropy, gaussian_kl, gaussian_log_prob
from agent.networks import Cascade, ReturnNormaliser, RunningNormaliser
from agent.policy import Policy
from envs.game import array_namespace
from envs.scene import MOTOR_RANGE
from selfplay.batch import Batch
from selfplay.config import TrainConfig
from selfplay.optim import CascadeAdam
from selfplay.pc import CascadeKL, cascade_kl_terms, penalty_from_terms

COMPILED_VARIANTS = 256
"""How many configurations of the learner's loss one process keeps compiled (torch's default: 8)."""


def compute_gae(rewards, values, dones, last_values, *, gamma: float, lam: float):
    """Generalised advantage estimates and returns, (T, S) arrays, in float64.

    ``dones[t]`` marks that the game ended with transition t: no bootstrapping across it (every
    end of a sumo game is a termination). ``last_values`` (S,) bootstraps the unfinished games.
    NumPy arrays, or torch tensors (a batch collected on a GPU stays there).
    """
    xp = array_namespace(rewards)
    as64 = (lambda a: np.asarray(a, dtype=np.float64)) if xp is np else (lambda a: a.to(torch.float64))  # noqa: E731
    rewards, values = as64(rewards), as64(values)
    not_done = 1.0 - as64(dones)
    advantages = xp.zeros_like(rewards)
    next_value = as64(last_values)
    running = xp.zeros_like(next_value)
    for t in range(rewards.shape[0] - 1, -1, -1):
        delta = rewards[t] + gamma * next_value * not_done[t] - values[t]
        running = delta + gamma * lam * not_done[t] * running
        advantages[t] = running
        next_value = values[t]
    return advantages, advantages + values


def tagged(tag: str | None = None, default=dataclasses.MISSING):
    """A field of ``UpdateMetrics`` and its TensorBoard tag (None: not written; a ``/`` at the end: one
    scalar per cascade level, ``.../pi_k``)."""
    return dataclasses.field(default=default, metadata={"tag": tag})


@dataclasses.dataclass
class UpdateMetrics:
    """What one update measured: means over its minibatch steps, unless said otherwise."""

    loss: float = tagged("losses/loss")
    policy_loss: float = tagged("losses/policy_loss")
    kl_penalty: float = tagged("losses/kl_penalty")
    value_loss: float = tagged("losses/value_loss")
    entropy: float = tagged("losses/entropy")
    """The visible policy's entropy."""
    bound_loss: float = tagged("losses/bound_loss")
    """The visible policy's mean action beyond [-1, 1], squared, summed over the motors (also when its coefficient is 0)."""
    clip_fraction: float = tagged("losses/clip_fraction")
    """Share of samples whose probability ratio left [1 - clip_coef, 1 + clip_coef]."""
    kl_self: np.ndarray = tagged("kl_self/")
    """(N,) each level's KL to its old self."""
    kl_to_deeper: np.ndarray = tagged("kl_to_deeper/")
    kl_to_shallower: np.ndarray = tagged("kl_to_shallower/")
    beta: float = tagged("charts/beta")
    """The KL coefficient the update used."""
    samples: int = tagged()
    explained_variance: float = tagged("losses/explained_variance")
    """Of the returns by the values at collection (before the update)."""
    update_seconds: float = tagged()
    reward_scale: float | None = tagged("charts/reward_scale", None)
    """With ``normalise_rewards``: what the rewards were divided by (split value streams: the main rewards)."""
    kl_after_update: float | None = tagged("charts/kl_after_update", None)
    """adaptive_kl: the visible policy's KL to its old self over the whole batch after the update."""
    learning_rate: float | None = tagged("charts/learning_rate", None)
    """The visible policy's Adam step size for the next update (``lr_schedule``)."""

    LOSSES = ("loss", "policy_loss", "kl_penalty", "value_loss")
    """The terms that must be finite for an update to count."""

    def scalars(self) -> dict[str, float]:
        """The figures by TensorBoard tag (those that were measured)."""
        scalars = {}
        for field in dataclasses.fields(self):
            tag, value = field.metadata["tag"], getattr(self, field.name)
            if tag is None or value is None:
                continue
            if tag.endswith("/"):
                scalars.update({f"{tag}pi_{level}": float(v) for level, v in enumerate(np.atleast_1d(value), start=1)})
            else:
                scalars[tag] = float(value)
        return scalars


class Learner:
    """Updates a cascade (or a single PPO policy) from batches of experience."""

    def __init__(self, config: TrainConfig, device: str = "cpu", *, policy: Policy | None = None):
        """``policy``: what to learn, by default ``Policy.build(config.network_spec())`` (networks initialised from
        torch's global generator: seed it first). Minibatches are drawn from ``config.run.seed``."""
        self.config = config
        self.device = torch.device(device)
        self.policy = policy if policy is not None else Policy.build(config.network_spec(), self.device)
        """What is learnt: the cascade and the observation normaliser."""
        self.policy.cascade.to(self.device)  # a policy given on another device is learnt on this one
        self.reward_normaliser = (
            ReturnNormaliser(config.recipe.num_envs * config.recipe.seats_learnt, config.recipe.gamma)
            if config.recipe.normalise_rewards
            else None
        )
        """Scales the rewards of each batch (``--normalise-rewards``; split value streams: the main rewards);
        None: rewards as collected."""
        self.shaping_normaliser = (
            ReturnNormaliser(config.recipe.num_envs * config.recipe.seats_learnt, config.recipe.gamma)
            if config.recipe.normalise_rewards and config.recipe.value_streams == "split"
            else None
        )
        """With split value streams: scales the shaping rewards on their own."""
        self.optimiser = CascadeAdam(
            self.cascade,
            self.learning_rate(0),
            [config.algo.omega ** (-k) for k in range(self.cascade.num_policies)],
            eps=config.recipe.adam_eps,
            max_grad_norm=config.recipe.max_grad_norm,
            fused=self.device.type in ("cpu", "cuda"),
        )
        """Adam over the stacked cascade: policy k at step size ``learning_rate(k - 1)``, clipped on its own."""
        self.beta = float(config.algo.beta)
        """The KL coefficient in force (adaptive_kl changes it after each update)."""
        self.lr_scale = 1.0
        """Every policy's step size over ``learning_rate(k)`` (``lr_schedule`` adaptive changes it after each update)."""
        self.generator = torch.Generator().manual_seed(config.run.seed)
        """Random stream of the minibatch order."""
        if config.cluster.compile:
            # torch compiles one graph per configuration and shape of this one function, and past its default of
            # 8 runs the rest eagerly (other float roundings, unannounced): a process that builds learners of
            # many configurations (the tests, a local bench of every algorithm) keeps them all compiled.
            torch._dynamo.config.recompile_limit = max(torch._dynamo.config.recompile_limit, COMPILED_VARIANTS)
        mode = None if config.cluster.compile_mode == "default" else config.cluster.compile_mode
        self.minibatch_loss = (
            torch.compile(self.loss_terms, dynamic=False, mode=mode) if config.cluster.compile else self.loss_terms
        )
        """``loss_terms``, compiled with ``config.cluster.compile`` (on the first minibatch of each shape)."""

    @property
    def cascade(self) -> Cascade:
        return self.policy.cascade

    @property
    def normaliser(self) -> RunningNormaliser:
        return self.policy.normaliser

    def learning_rate(self, index: int) -> float:
        """Adam step size of policy k = index + 1: omega^(1-k) * lr."""
        return self.config.recipe.lr * self.config.algo.omega ** (-index)

    SUMMED = ("loss", "policy_loss", "kl_penalty", "value_loss", "entropy", "bound_loss", "clip_fraction")
    """The loss terms an update reports as means over its minibatch steps (``UpdateMetrics``)."""

    # --- the loss -------------------------------------------------------------------------
    def kl_terms(self, mean, log_std, old_mean, old_log_std) -> CascadeKL:
        return cascade_kl_terms(
            mean, log_std, old_mean, old_log_std, reverse=self.config.algo.kl_direction == "reverse"
        )

    def loss_terms(self, obs, actions, old_log_probs, advantages, returns, old_mean, old_log_std, beta=None) -> dict:
        """The named terms of the loss on one minibatch of normalised observations; ``beta`` the KL coefficient
        (default: the one in force; the update passes it as a tensor, so that a compiled loss is not
        recompiled when adaptive_kl changes it)."""
        c = self.config
        beta = self.beta if beta is None else beta
        mean, log_std, value = self.cascade(obs)
        log_probs = gaussian_log_prob(mean[0], log_std[0], actions)
        ratio = torch.exp(log_probs - old_log_probs)
        advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
        if c.algo.algo == "clip":
            clipped = torch.clamp(ratio, 1.0 - c.algo.clip_coef, 1.0 + c.algo.clip_coef)
            policy_loss = -torch.min(ratio * advantages, clipped * advantages).mean()
        else:
            policy_loss = -(ratio * advantages).mean()
        terms = self.kl_terms(mean, log_std, old_mean, old_log_std)
        if c.algo.algo == "clip":
            kl_penalty = torch.zeros((), dtype=mean.dtype)
        else:
            kl_penalty = penalty_from_terms(terms, beta=beta, omega=c.algo.omega, omega_12=c.algo.omega_12)
        squared_error = (value - returns) ** 2
        value_loss = (squared_error.sum(-1) if squared_error.dim() > 1 else squared_error).mean()  # split: both
        entropy = gaussian_entropy(log_std[0]).mean()
        bound_loss = torch.square(torch.clamp(mean[0].abs() - MOTOR_RANGE, min=0.0)).sum(dim=-1).mean()
        loss = (
            policy_loss
            + kl_penalty
            + c.recipe.vf_coef * value_loss
            - c.recipe.ent_coef * entropy
            + c.recipe.action_bound_coef * bound_loss
        )
        with torch.no_grad():
            clip_fraction = ((ratio - 1.0).abs() > c.algo.clip_coef).float().mean()
        named = dict(
            loss=loss,
            policy_loss=policy_loss,
            kl_penalty=kl_penalty,
            value_loss=value_loss,
            entropy=entropy,
            bound_loss=bound_loss,
            clip_fraction=clip_fraction,
        )
        # the figures the update averages, stacked here (in the compiled graph: no extra operations per step)
        summed = torch.stack([named[name].to(torch.float32) for name in self.SUMMED])
        kl_stacked = torch.stack([terms.self_kl, terms.to_deeper, terms.to_shallower]).to(torch.float32)
        return dict(named, kl=terms, summed=summed, kl_stacked=kl_stacked)

    # --- the update -----------------------------------------------------------------------
    def update(self, batch: Batch) -> UpdateMetrics:
        """Epochs of minibatch steps on ``batch``; then adaptive beta and the normaliser. Returns metrics."""
        c = self.config
        begin = time.perf_counter()
        generator = self.generator
        if c.recipe.value_streams == "split":
            advantages, returns = self.split_advantages(batch)
        else:
            rewards = batch.rewards
            if self.reward_normaliser is not None:
                rewards = self.reward_normaliser(batch.rewards, batch.dones)
            advantages, returns = compute_gae(
                rewards, batch.values, batch.dones, batch.last_values, gamma=c.recipe.gamma, lam=c.recipe.gae_lambda
            )
        n = batch.num_samples
        obs_size = batch.obs.shape[-1]
        tensor = lambda a: torch.as_tensor(a, dtype=torch.float32).to(self.device)  # noqa: E731
        obs = self.normaliser.normalise(tensor(batch.obs.reshape(n, obs_size)))
        actions = tensor(batch.actions.reshape(n, -1))
        old_log_probs = tensor(batch.log_probs.reshape(n))
        adv = tensor(advantages.reshape(n))
        ret = tensor(returns.reshape((n, -1) if c.recipe.value_streams == "split" else (n,)))
        old_mean = tensor(batch.old_mean.reshape(batch.old_mean.shape[0], n, -1))
        old_log_std = tensor(batch.old_log_std)
        size = n // c.recipe.minibatches
        beta = torch.tensor(self.beta, dtype=torch.float32, device=self.device)
        sums = torch.zeros(len(self.SUMMED), dtype=torch.float32, device=self.device)
        kl_sums = torch.zeros((3, self.cascade.num_policies), dtype=torch.float32, device=self.device)
        steps = 0
        for _ in range(c.recipe.epochs):
            order = torch.randperm(n, generator=generator).to(self.device)
            # The epoch's samples in its order, once: each minibatch is then a slice (no gather per minibatch).
            epoch = [t[order] for t in (obs, actions, old_log_probs, adv, ret)]
            epoch_old_mean = old_mean[:, order]
            for start in range(0, size * c.recipe.minibatches, size):
                part = slice(start, start + size)
                terms = self.minibatch_loss(*(t[part] for t in epoch), epoch_old_mean[:, part], old_log_std, beta)
                self.optimiser.step(terms["loss"])
                steps += 1
                sums += terms["summed"].detach()  # no device sync per minibatch
                kl_sums += terms["kl_stacked"].detach()
        kl_means = (kl_sums / steps).cpu().numpy()
        means = (sums / steps).cpu().numpy()
        metrics = UpdateMetrics(
            **{name: float(mean) for name, mean in zip(self.SUMMED, means)},
            kl_self=kl_means[0],
            kl_to_deeper=kl_means[1],
            kl_to_shallower=kl_means[2],
            beta=self.beta,
            samples=n,
            explained_variance=0.0,
            update_seconds=0.0,
        )
        if self.reward_normaliser is not None:
            metrics.reward_scale = self.reward_normaliser.scale
        if c.algo.algo == "adaptive_kl":
            metrics.kl_after_update = self.adapt_beta(obs, old_mean[:1], old_log_std[:1])
        if c.recipe.lr_schedule == "adaptive":
            self.adapt_learning_rate(float(kl_means[0][0]))
        metrics.learning_rate = self.learning_rate(0) * self.lr_scale
        metrics.explained_variance = explained_variance(batch.values.reshape(-1), returns.reshape(-1))
        self.normaliser.update(batch.obs.reshape(n, obs_size))
        metrics.update_seconds = time.perf_counter() - begin
        return metrics

    def split_advantages(self, batch: Batch):
        """With split value streams: GAE of the main rewards and of the shaping rewards, each on its own value
        (and with ``normalise_rewards`` its own scale); the advantage of the reward paid is their mix by each
        step's alpha in reward units, ``alpha * A_shaping + (1 - alpha) * A_main``. Returns the advantages
        (T, S) and the value targets (T, S, 2), in the streams' own units."""
        c = self.config
        if batch.alpha is None:
            raise ValueError("a batch for split value streams needs its alphas (Batch.alpha)")
        main, shaping = batch.main_rewards, batch.shaping_rewards
        main_scale = shaping_scale = 1.0
        if self.reward_normaliser is not None:
            main, main_scale = self.reward_normaliser(main, batch.dones), self.reward_normaliser.scale
            shaping, shaping_scale = self.shaping_normaliser(shaping, batch.dones), self.shaping_normaliser.scale
        xp = array_namespace(batch.values)
        (main_advantages, main_returns), (shaping_advantages, shaping_returns) = (
            compute_gae(
                rewards,
                batch.values[..., i],
                batch.dones,
                batch.last_values[..., i],
                gamma=c.recipe.gamma,
                lam=c.recipe.gae_lambda,
            )
            for i, rewards in enumerate((main, shaping))
        )
        weight = batch.alpha[:, None]
        weight = weight.to(torch.float64) if isinstance(weight, torch.Tensor) else np.asarray(weight, dtype=np.float64)
        advantages = weight * shaping_scale * shaping_advantages + (1.0 - weight) * main_scale * main_advantages
        return advantages, xp.stack([main_returns, shaping_returns], axis=-1)

    def adapt_beta(self, obs, old_mean, old_log_std) -> float:
        """PPO's adaptive rule on the KL measured after the update over the whole batch."""
        with torch.no_grad():
            mean, log_std, _ = self.cascade.visible(obs)
            log_std = torch.broadcast_to(log_std, mean.shape)
            old_ls = torch.broadcast_to(old_log_std[0], mean.shape)
            if self.config.algo.kl_direction == "reverse":
                kl = gaussian_kl(mean, log_std, old_mean[0], old_ls).mean()
            else:
                kl = gaussian_kl(old_mean[0], old_ls, mean, log_std).mean()
        kl = float(kl)
        d = self.config.algo.d_targ
        if kl > 1.5 * d:
            self.beta *= 2.0
        elif kl < d / 1.5:
            self.beta /= 2.0
        return kl

    LR_SCALE_RANGE = (1e-3, 1e2)
    """How far ``lr_scale`` may go: the rule's bounds on the step size, relative to ``lr``."""

    def adapt_learning_rate(self, kl: float) -> None:
        """rl_games' adaptive rule: step sizes / 1.5 when the update's KL exceeded 2 x kl_target, x 1.5 below half."""
        target = self.config.recipe.kl_target
        if kl > 2.0 * target:
            self.lr_scale /= 1.5
        elif kl < 0.5 * target:
            self.lr_scale *= 1.5
        low, high = self.LR_SCALE_RANGE
        self.lr_scale = min(max(self.lr_scale, low), high)
        self.optimiser.lr = self.learning_rate(0) * self.lr_scale

    def weights(self) -> dict:
        """The policy's state (``Policy.state_dict``), for the rollout workers and snapshots."""
        return self.policy.state_dict()

    def model_metadata(self) -> dict:
        return self.policy.describe()

    def close(self) -> None:
        """Nothing to release: it lives in this process."""

    # --- saving -----------------------------------------------------------------------------
    def state_dict(self) -> tuple[dict, dict]:
        """Nested arrays and JSON metadata that let ``load_state_dict`` continue this learner exactly.

        The arrays: the policy's, Adam's state by policy and parameter (``optim``, in the per-level format
        of ``CascadeAdam.state_arrays``), the minibatch generator and the reward normaliser (``learner``).
        """
        state = self.policy.state_dict()
        state["optim"] = self.optimiser.state_arrays()
        state["learner"] = {"generator": self.generator.get_state().numpy()}
        if self.reward_normaliser is not None:
            state["learner"]["reward_normaliser"] = self.reward_normaliser.state_dict()
        if self.shaping_normaliser is not None:
            state["learner"]["shaping_normaliser"] = self.shaping_normaliser.state_dict()
        return state, {"beta": self.beta, "lr_scale": self.lr_scale}

    def load_state_dict(self, state: dict, metadata: dict) -> None:
        """Restore ``state_dict`` output, or a state written by earlier code (one Adam per level, its groups in
        the metadata: their settings are the configuration's, so only their states are read)."""
        self.policy.load_state_dict(state)
        self.optimiser.load_state_arrays(state.get("optim", {}))
        self.beta = float(metadata["beta"])
        self.lr_scale = float(metadata.get("lr_scale", 1.0))  # states saved before the schedule existed: 1
        self.optimiser.lr = self.learning_rate(0) * self.lr_scale
        self.generator.set_state(torch.from_numpy(np.array(state["learner"]["generator"])))
        if self.reward_normaliser is not None:
            self.reward_normaliser.load_state_dict(state["learner"]["reward_normaliser"])
        if self.shaping_normaliser is not None:
            self.shaping_normaliser.load_state_dict(state["learner"]["shaping_normaliser"])


def explained_variance(predicted, target) -> float:
    """1 - Var[target - predicted] / Var[target] (NumPy arrays or torch tensors); NaN for a constant target."""
    if isinstance(target, torch.Tensor):
        target, predicted = target.to(torch.float64), predicted.to(torch.float64)
        variance = float(target.var(correction=0))
        return float("nan") if variance == 0 else 1.0 - float((target - predicted).var(correction=0)) / variance
    variance = np.var(target)
    return float("nan") if variance == 0 else float(1.0 - np.var(target - predicted) / variance)
