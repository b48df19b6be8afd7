"""The rollout loop: M sumo games, both seats played by the current visible policy.

``RolloutCollector`` steps a ``SumoAntVectorEnv`` for ``horizon`` control steps with stochastic
actions of pi_1 in both seats, keeps the experience of the seats learnt from (seat 0, or both),
mixes the reward as the paper does (alpha * shaping + (1 - alpha) * main, alpha from
``shaping_alpha``), and returns a ``Batch`` that also holds every cascade level's distribution at
collection (what the cascade's KL terms compare against). It tracks seat 0's finished games for
the progress line: wins, draws, losses, lengths, returns.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from envs.game import Outcome
from envs.vector import SumoAntVectorEnv
from selfplay.learner import Batch, Learner, gaussian_log_prob


def shaping_alpha(step: int, total_steps: int, fraction: float) -> float:
    """Weight of the shaping reward at env step ``step``: 1 falling linearly to 0 at fraction * total."""
    if fraction <= 0:
        return 0.0
    return max(0.0, 1.0 - step / (fraction * total_steps))


@dataclasses.dataclass
class EpisodeStats:
    """Seat 0's games that ended during one collection."""

    games: int = 0
    wins: int = 0
    draws: int = 0
    losses: int = 0
    total_length: int = 0
    total_main_return: float = 0.0
    total_shaping_return: float = 0.0
    alpha_start: float = 0.0
    """Shaping weight at the first and last step of the collection."""
    alpha_end: float = 0.0

    def summary(self) -> dict[str, float]:
        n = max(self.games, 1)
        return {
            "games": self.games,
            "win_rate": self.wins / n,
            "draw_rate": self.draws / n,
            "loss_rate": self.losses / n,
            "episode_length": self.total_length / n,
            "main_return": self.total_main_return / n,
            "shaping_return": self.total_shaping_return / n,
            "alpha": self.alpha_end,
        }


class RolloutCollector:
    """Plays self-play games and gathers the batch of one update."""

    def __init__(self, env: SumoAntVectorEnv, *, horizon: int, learn_from: str, total_steps: int,
                 shaping_fraction: float):
        self.env = env
        self.horizon = horizon
        self.seats = [0, 1] if learn_from == "both" else [0]
        self.total_steps = total_steps
        self.shaping_fraction = shaping_fraction
        self.obs: np.ndarray | None = None
        self.main_return = np.zeros(env.num_games)
        self.shaping_return = np.zeros(env.num_games)

    def reset(self, seed: int) -> None:
        self.obs = self.env.reset(seed=seed)
        self.main_return[:] = 0.0
        self.shaping_return[:] = 0.0

    @torch.no_grad()
    def act(self, learner: Learner, obs: np.ndarray, generator: torch.Generator):
        """Stochastic actions of pi_1 for (B, obs) raw observations: actions, log-probs, values."""
        x = learner.normaliser.normalise(torch.as_tensor(obs, dtype=torch.float32))
        mean, log_std, value = learner.cascade.visible(x)
        noise = torch.randn(mean.shape, generator=generator)
        action = mean + torch.exp(log_std) * noise
        return action, gaussian_log_prob(mean, log_std, action), value

    def collect(self, learner: Learner, start_step: int, generator: torch.Generator) -> tuple[Batch, EpisodeStats]:
        """``horizon`` control steps of every game, from env step ``start_step`` of the run."""
        if self.obs is None:
            raise RuntimeError("call reset(seed) before collect()")
        env, seats, T = self.env, self.seats, self.horizon
        M, S = env.num_games, len(self.seats)
        obs_size = self.obs.shape[-1]
        action_size = env.single_action_space.shape[0]
        obs_buf = np.zeros((T, M, S, obs_size), dtype=np.float32)
        act_buf = np.zeros((T, M, S, action_size), dtype=np.float32)
        logp_buf = np.zeros((T, M, S), dtype=np.float32)
        value_buf = np.zeros((T, M, S), dtype=np.float32)
        main_buf = np.zeros((T, M, S))
        shaping_buf = np.zeros((T, M, S))
        alpha = np.zeros(T)
        done_buf = np.zeros((T, M, S), dtype=bool)
        stats = EpisodeStats()
        for t in range(T):
            alpha[t] = shaping_alpha(start_step + t * M, self.total_steps, self.shaping_fraction)
            action, logp, value = self.act(learner, self.obs.reshape(M * 2, obs_size), generator)
            action = action.numpy().reshape(M, 2, action_size)
            step = env.step(action)
            obs_buf[t] = self.obs[:, seats]
            act_buf[t] = action[:, seats]
            logp_buf[t] = logp.numpy().reshape(M, 2)[:, seats]
            value_buf[t] = value.numpy().reshape(M, 2)[:, seats]
            main_buf[t] = step.main_reward[:, seats]
            shaping_buf[t] = step.shaping_reward[:, seats]
            done_buf[t] = step.terminated[:, None]
            self.main_return += step.main_reward[:, 0]
            self.shaping_return += step.shaping_reward[:, 0]
            for m in np.flatnonzero(step.terminated):
                outcome = step.outcome[m, 0]
                stats.games += 1
                stats.wins += outcome == Outcome.WIN
                stats.draws += outcome == Outcome.DRAW
                stats.losses += outcome == Outcome.LOSS
                stats.total_length += int(step.episode_length[m])
                stats.total_main_return += self.main_return[m]
                stats.total_shaping_return += self.shaping_return[m]
                self.main_return[m] = 0.0
                self.shaping_return[m] = 0.0
            self.obs = step.obs
        last_value = self.values(learner, self.obs.reshape(M * 2, obs_size))
        old_mean, old_log_std = learner.all_distributions(obs_buf.reshape(T * M * S, obs_size))
        rewards = alpha[:, None, None] * shaping_buf + (1.0 - alpha[:, None, None]) * main_buf
        flat = lambda a: a.reshape((T, M * S) + a.shape[3:])  # noqa: E731  (T, games x seats, ...)
        batch = Batch(
            obs=flat(obs_buf), actions=flat(act_buf), log_probs=flat(logp_buf), values=flat(value_buf),
            rewards=flat(rewards), main_rewards=flat(main_buf), shaping_rewards=flat(shaping_buf),
            dones=flat(done_buf), last_values=last_value.reshape(M, 2)[:, seats].reshape(M * S),
            old_mean=old_mean.reshape(old_mean.shape[0], T, M * S, action_size), old_log_std=old_log_std,
        )
        stats.alpha_start, stats.alpha_end = float(alpha[0]), float(alpha[-1])
        return batch, stats

    @torch.no_grad()
    def values(self, learner: Learner, obs: np.ndarray) -> np.ndarray:
        """Value estimates of raw observations (B, obs)."""
        x = learner.normaliser.normalise(torch.as_tensor(obs, dtype=torch.float32))
        return learner.cascade.visible(x)[2].numpy()

    # --- saving -----------------------------------------------------------------------------
    def get_state(self) -> dict:
        return {"env": self.env.get_state(), "main_return": self.main_return.copy(),
                "shaping_return": self.shaping_return.copy()}

    def set_state(self, state: dict) -> None:
        self.env.set_state(state["env"])
        self.obs = self.env.get_state()["obs"]
        self.main_return[:] = state["main_return"]
        self.shaping_return[:] = state["shaping_return"]
