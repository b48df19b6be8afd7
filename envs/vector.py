"""Many sumo-ant games stepped at once, for rollout workers.

``SumoAntVectorEnv(M)`` holds M games on one compiled scene. It takes the actions of both seats
of every game as one array (M, 2, 8) and returns arrays: observations (M, 2, 120), rewards
split into main and shaping parts, terminations and outcomes. A game that ends is reset at once
(in the same step, as Gymnasium's ``SAME_STEP`` autoreset): ``obs`` holds the first observation
of the new game and ``final_obs`` the last one of the game that ended, whose outcome and length
are reported in that step. Rules and physics are those of ``envs.sumo_ant_v0`` (both run
``envs.game.SumoAntGames``), and game ``m`` seeded with ``seed + m`` plays exactly as
``sumo_ant_v0.parallel_env().reset(seed=seed + m)`` does, resets included.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from envs.game import GameConfig, Outcome, StepResult, SumoAntGames
from envs.sumo_ant_v0 import action_space, observation_space


@dataclasses.dataclass
class VectorStep(StepResult):
    """A ``StepResult`` of M games, plus the last observation of the games that just ended."""

    final_obs: np.ndarray = None
    """(M, 2, 120): for games with ``terminated``, the observation at their end; else ``obs``."""


class SumoAntVectorEnv:
    """M sumo-ant games with automatic reset; keyword arguments as ``sumo_ant_v0.parallel_env``."""

    def __init__(self, num_games: int, **game_kwargs):
        config = GameConfig(**game_kwargs)
        self.games = SumoAntGames(num_games, config)
        self.num_games = self.games.num_games
        self.config = config
        self.single_observation_space = observation_space()
        self.single_action_space = action_space()
        self.rngs = [np.random.default_rng() for _ in range(self.num_games)]
        """One random generator per game, used by its resets."""
        self._obs: np.ndarray | None = None

    @property
    def model(self):
        return self.games.model

    @property
    def steps(self) -> np.ndarray:
        """(M,) control steps each game has played since its reset (``SumoAntGames.steps``)."""
        return self.games.steps

    @property
    def start_radius(self) -> float:
        """Start radius of the games reset from now on (``SumoAntGames.start_radius``), as the device games have it."""
        return self.games.start_radius

    @start_radius.setter
    def start_radius(self, value: float) -> None:
        self.games.start_radius = value

    def reset(self, seed: int | Sequence[int] | None = None) -> np.ndarray:
        """Start every game afresh; game m is seeded with ``seed + m`` (or ``seed[m]``)."""
        if seed is not None:
            seeds = [seed + m for m in range(self.num_games)] if np.isscalar(seed) else list(seed)
            if len(seeds) != self.num_games:
                raise ValueError(f"need {self.num_games} seeds, got {len(seeds)}")
            self.rngs = [np.random.default_rng(s) for s in seeds]
        self._obs = np.stack([self.games.reset_game(m, rng) for m, rng in enumerate(self.rngs)])
        return self._obs.copy()

    def step(self, actions) -> VectorStep:
        """One control step of every game; finished games are reset in the same step."""
        if self._obs is None:
            raise RuntimeError("call reset() before step()")
        result = self.games.step(actions)
        final_obs = result.obs
        obs = result.obs.copy()
        for m in np.flatnonzero(result.terminated):
            obs[m] = self.games.reset_game(m, self.rngs[m])
        self._obs = obs
        fields = {f.name: getattr(result, f.name) for f in dataclasses.fields(StepResult)}
        fields["obs"] = obs
        return VectorStep(**fields, final_obs=final_obs)

    def get_state(self) -> dict:
        """The games' physics, step counts, random generators and current observations."""
        return {
            "games": self.games.get_state(),
            "rngs": [rng.bit_generator.state for rng in self.rngs],
            "obs": None if self._obs is None else self._obs.copy(),
        }

    def set_state(self, state: dict) -> None:
        """Continue exactly from what ``get_state`` returned."""
        if len(state["rngs"]) != self.num_games:
            raise ValueError(f"state holds {len(state['rngs'])} games, this env has {self.num_games}")
        self.games.set_state(state["games"])
        for rng, rng_state in zip(self.rngs, state["rngs"]):
            rng.bit_generator.state = rng_state
        self._obs = None if state["obs"] is None else np.array(state["obs"])

    def close(self) -> None:
        pass


__all__ = ["SumoAntVectorEnv", "VectorStep", "Outcome"]
