"""The rollout loop: sumo games with both seats played by the current visible policy.

``RolloutCollector`` steps a ``SumoAntVectorEnv`` for ``horizon`` control steps with stochastic
actions of pi_1 in both seats, keeps the experience of the seats learnt from (seat 0, or both),
mixes the reward as the paper does (alpha * shaping + (1 - alpha) * main, alpha from
``shaping_alpha``), and returns a ``Batch`` that also holds every cascade level's distribution at
collection (what the cascade's KL terms compare against). It tracks seat 0's finished games for
the progress line: wins, draws, losses, lengths, returns.

``RolloutWorker`` is a share of a run's games with its own copy of the policy and its own random
stream: the local trainer runs one holding every game, the Ray trainer one per actor. The batch
of an update is the concatenation of the workers' fragments (``concatenate``).
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import torch

from envs.game import ACTION_SIZE, OBS_SIZE, Outcome
from envs.vector import SumoAntVectorEnv
from selfplay.config import TrainConfig
from selfplay.learner import Batch, gaussian_log_prob
from selfplay.networks import Cascade, RunningNormaliser
from selfplay.policy import load_model_into


def shaping_alpha(step: int, total_steps: int, fraction: float) -> float:
    """Weight of the shaping reward at env step ``step``: 1 falling linearly to 0 at fraction * total."""
    if fraction <= 0:
        return 0.0
    return max(0.0, 1.0 - step / (fraction * total_steps))


def game_seed(run_seed: int, game: int) -> int:
    """Seed of game ``game`` (its index in the whole run) of a run seeded with ``run_seed``."""
    return int(np.random.SeedSequence([run_seed, 0, game]).generate_state(1)[0])


def worker_seed(run_seed: int, worker: int) -> int:
    """Seed of the action noise of worker ``worker``."""
    return int(np.random.SeedSequence([run_seed, 1, worker]).generate_state(1)[0])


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
    alpha: float = 0.0
    """Shaping weight at the last step of the collection."""
    unstable: int = 0
    """Games MuJoCo reset as unstable (counted in ``games``, not as a win, draw or loss)."""
    seconds: float = 0.0
    """Wall time of the collection inside the worker (the slowest worker's, once merged)."""

    def merge(self, other: "EpisodeStats") -> "EpisodeStats":
        summed = {f.name: getattr(self, f.name) + getattr(other, f.name) for f in dataclasses.fields(self)}
        summed["alpha"] = other.alpha
        summed["seconds"] = max(self.seconds, other.seconds)
        return EpisodeStats(**summed)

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
            "alpha": self.alpha,
        }


def concatenate(fragments: list[Batch]) -> Batch:
    """One batch from workers' fragments of the same horizon, streams side by side."""
    if len(fragments) == 1:
        return fragments[0]
    fields = {}
    for field in dataclasses.fields(Batch):
        values = [getattr(f, field.name) for f in fragments]
        if field.name == "old_mean":
            fields[field.name] = np.concatenate(values, axis=2)
        elif field.name == "old_log_std":
            fields[field.name] = values[0]
        elif field.name == "last_values":
            fields[field.name] = np.concatenate(values, axis=0)
        else:
            fields[field.name] = np.concatenate(values, axis=1)
    return Batch(**fields)


class ActingModel:
    """The policy as the rollout side holds it: a cascade and the normaliser, on the CPU."""

    def __init__(self, cascade: Cascade, normaliser: RunningNormaliser):
        self.cascade = cascade
        self.normaliser = normaliser

    @torch.no_grad()
    def act(self, obs: np.ndarray, generator: torch.Generator):
        """Stochastic actions of pi_1 for (B, obs) raw observations: actions, log-probs, values."""
        x = self.normaliser.normalise(torch.as_tensor(obs, dtype=torch.float32))
        mean, log_std, value = self.cascade.visible(x)
        action = mean + torch.exp(log_std) * torch.randn(mean.shape, generator=generator)
        return action, gaussian_log_prob(mean, log_std, action), value

    @torch.no_grad()
    def values(self, obs: np.ndarray) -> np.ndarray:
        x = self.normaliser.normalise(torch.as_tensor(obs, dtype=torch.float32))
        return self.cascade.visible(x)[2].numpy()

    @torch.no_grad()
    def all_distributions(self, obs: np.ndarray):
        """Every cascade level's mean (N, B, A) and log-std (N, 1, A) on raw observations (B, obs)."""
        x = self.normaliser.normalise(torch.as_tensor(obs, dtype=torch.float32))
        mean, log_std, _ = self.cascade(x)
        return mean.numpy(), log_std.numpy()


class RolloutCollector:
    """Plays self-play games and gathers the batch of one update."""

    def __init__(self, env: SumoAntVectorEnv, *, horizon: int, learn_from: str, total_steps: int,
                 shaping_fraction: float, run_games: int | None = None):
        self.env = env
        self.horizon = horizon
        self.seats = [0, 1] if learn_from == "both" else [0]
        self.total_steps = total_steps
        self.shaping_fraction = shaping_fraction
        self.run_games = run_games or env.num_games
        """Games of the whole run (all workers): a control step advances the run by this many steps."""
        self.obs: np.ndarray | None = None
        self.main_return = np.zeros(env.num_games)
        self.shaping_return = np.zeros(env.num_games)

    def reset(self, seed) -> None:
        self.obs = self.env.reset(seed=seed)
        self.main_return[:] = 0.0
        self.shaping_return[:] = 0.0

    def collect(self, model: ActingModel, start_step: int, generator: torch.Generator) -> tuple[Batch, EpisodeStats]:
        """``horizon`` control steps of every game, from env step ``start_step`` of the run."""
        if self.obs is None:
            raise RuntimeError("call reset(seed) before collect()")
        begin = time.perf_counter()
        env, seats, T = self.env, self.seats, self.horizon
        M, S = env.num_games, len(self.seats)
        obs_size, action_size = self.obs.shape[-1], env.single_action_space.shape[0]
        obs_buf = np.zeros((T, M, S, obs_size), dtype=np.float32)
        act_buf = np.zeros((T, M, S, action_size), dtype=np.float32)
        logp_buf = np.zeros((T, M, S), dtype=np.float32)
        value_buf = np.zeros((T, M, S), dtype=np.float32)
        main_buf = np.zeros((T, M, S))
        shaping_buf = np.zeros((T, M, S))
        done_buf = np.zeros((T, M, S), dtype=bool)
        alpha = np.zeros(T)
        stats = EpisodeStats()
        for t in range(T):
            alpha[t] = shaping_alpha(start_step + t * self.run_games, self.total_steps, self.shaping_fraction)
            action, logp, value = model.act(self.obs.reshape(M * 2, obs_size), generator)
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
                stats.wins += int(outcome == Outcome.WIN)
                stats.draws += int(outcome == Outcome.DRAW)
                stats.losses += int(outcome == Outcome.LOSS)
                stats.unstable += int(outcome == Outcome.UNSTABLE)
                stats.total_length += int(step.episode_length[m])
                stats.total_main_return += float(self.main_return[m])
                stats.total_shaping_return += float(self.shaping_return[m])
                self.main_return[m] = 0.0
                self.shaping_return[m] = 0.0
            self.obs = step.obs
        stats.alpha = float(alpha[-1])
        last_value = model.values(self.obs.reshape(M * 2, obs_size))
        old_mean, old_log_std = model.all_distributions(obs_buf.reshape(T * M * S, obs_size))
        rewards = alpha[:, None, None] * shaping_buf + (1.0 - alpha[:, None, None]) * main_buf
        flat = lambda a: a.reshape((T, M * S) + a.shape[3:])  # noqa: E731  (T, games x seats, ...)
        batch = Batch(
            obs=flat(obs_buf), actions=flat(act_buf), log_probs=flat(logp_buf), values=flat(value_buf),
            rewards=flat(rewards), main_rewards=flat(main_buf), shaping_rewards=flat(shaping_buf),
            dones=flat(done_buf), last_values=last_value.reshape(M, 2)[:, seats].reshape(M * S),
            old_mean=old_mean.reshape(old_mean.shape[0], T, M * S, action_size), old_log_std=old_log_std,
        )
        stats.seconds = time.perf_counter() - begin
        return batch, stats

    def get_state(self) -> dict:
        return {"env": self.env.get_state(), "main_return": self.main_return.copy(),
                "shaping_return": self.shaping_return.copy()}

    def set_state(self, state: dict) -> None:
        self.env.set_state(state["env"])
        self.obs = None if state["env"]["obs"] is None else np.array(state["env"]["obs"])
        self.main_return[:] = state["main_return"]
        self.shaping_return[:] = state["shaping_return"]


class RolloutWorker:
    """Games ``first_game .. first_game + num_games - 1`` of a run and a copy of its policy.

    ``collect(weights, start_step)`` loads the weights (arrays of ``selfplay.policy.model_arrays``)
    and returns this worker's fragment of the batch and its finished games.
    """

    def __init__(self, config: TrainConfig, worker_index: int, first_game: int, num_games: int):
        self.config = config
        self.worker_index = worker_index
        self.env = SumoAntVectorEnv(num_games, max_cycles=config.max_cycles, draw_reward=config.draw_reward)
        self.collector = RolloutCollector(self.env, horizon=config.horizon, learn_from=config.learn_from,
                                          total_steps=config.total_steps, shaping_fraction=config.shaping_fraction,
                                          run_games=config.num_envs)
        self.collector.reset(seed=[game_seed(config.seed, first_game + m) for m in range(num_games)])
        self.model = ActingModel(Cascade(config.num_policies, OBS_SIZE, ACTION_SIZE, config.hidden),
                                 RunningNormaliser(OBS_SIZE, clip=config.obs_clip))
        self.generator = torch.Generator().manual_seed(worker_seed(config.seed, worker_index))

    def set_weights(self, weights: dict[str, np.ndarray]) -> None:
        load_model_into(self.model.cascade, self.model.normaliser, weights)

    def collect(self, weights: dict[str, np.ndarray] | None, start_step: int) -> tuple[Batch, EpisodeStats]:
        if weights is not None:
            self.set_weights(weights)
        return self.collector.collect(self.model, start_step, self.generator)

    def get_state(self) -> tuple[dict[str, np.ndarray], dict]:
        """Arrays and JSON metadata that let ``set_state`` continue this worker exactly."""
        state = self.collector.get_state()
        env = state["env"]
        arrays = {"physics": env["games"]["physics"], "steps": env["games"]["steps"], "xy": env["games"]["xy"],
                  "obs": env["obs"], "main_return": state["main_return"], "shaping_return": state["shaping_return"],
                  "generator": self.generator.get_state().numpy()}
        return arrays, {"rngs": env["rngs"]}

    def set_state(self, arrays: dict[str, np.ndarray], metadata: dict) -> None:
        self.collector.set_state({
            "env": {"games": {"physics": arrays["physics"], "steps": arrays["steps"], "xy": arrays["xy"]},
                    "rngs": metadata["rngs"], "obs": arrays["obs"]},
            "main_return": arrays["main_return"], "shaping_return": arrays["shaping_return"],
        })
        self.generator.set_state(torch.from_numpy(np.array(arrays["generator"])))
