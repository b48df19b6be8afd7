"""The collect loop, written once for the C rollout (NumPy, on the host) and the device rollout (torch).

``Collector.collect`` is the rollout loop of one update, as CleanRL writes it: for each of
``horizon`` control steps, the policy's inputs, a stochastic action of pi_1 for both seats, seat 1's
actions replaced where its opponent is not the current policy, the env's step, the shaping (and the
closing term paid with the main reward), the buffers' write, the episode returns, and for the games
that ended: their count, their returns set back to zero and their next opponents drawn. A change to
the collection step is made here, once.

Its array library is its ``xp`` (``numpy`` on the host, ``torch`` on the device), and what the two
do differently is in small named pieces of the subclasses (``selfplay.rollout.RolloutCollector``,
``selfplay.device_rollout.DeviceRolloutCollector``):

- ``new_buffers`` and ``alpha_array``: host arrays (rewards in float64) or tensors on the device;
- ``new_tally``: the finished games counted in Python numbers on the host (with pfsp's per-game
  score against a snapshot), or in device tensors read once at the end of the collection, so the
  device never waits for the host while it steps;
- ``opponent_actions`` and ``draw_opponents``: on the host, by the indices of the games concerned
  (``selfplay.opponent_draw.OpponentDraw``); on the device, by masks over every game.
"""

from __future__ import annotations

import time
from types import ModuleType
from typing import TYPE_CHECKING, Protocol

import numpy as np
import torch

from agent.features import TIMED_FEATURES, input_size, policy_input, time_left
from agent.policy import Policy
from envs.game import ACTION_SIZE
from selfplay.batch import Batch, StepBuffers

if TYPE_CHECKING:
    from selfplay.rollout import EpisodeStats


class Tally(Protocol):
    """Seat 0's games that end during one collection, and the shaping terms' sums, as a library keeps them."""

    def add_terms(self, terms: dict, seats: slice) -> None:
        """One step's shaping terms by name, (M, 2) each: their sum over the learnt-from ``seats``."""

    def count_games(self, ended, step, main_return, shaping_return, kind) -> None:
        """The games of the mask ``ended`` (M,) end at ``step``, with seat 0's returns ``main_return`` and
        ``shaping_return`` (M,), against opponents of the kinds ``kind`` (M,: indices into ``OPPONENT_KINDS``)."""

    def stats(self, alpha: float, samples: int) -> EpisodeStats:
        """The collection's ``EpisodeStats``: ``alpha`` the shaping weight of its last step, ``samples`` its
        learnt-from steps."""


class Collector:
    """Plays self-play games and gathers the batch of one update: the loop that both rollouts share.

    Seat 0 is played by the current policy; seat 1 by the current policy too (the paper), or by the
    opponent each game drew. A subclass sets ``env`` (games whose step takes and gives ``xp`` arrays),
    ``settings`` (``selfplay.rollout.CollectorSettings``), ``xp``, ``obs``, the running returns of seat 0
    (``main_return``, ``shaping_return``: (M,) float64) and ``kind`` (each game's opponent), and
    implements the pieces below.
    """

    xp: ModuleType
    """The array library of the games, the buffers and the returns: ``numpy`` or ``torch``."""

    def new_buffers(self, horizon: int, games: int, in_size: int, values: int) -> StepBuffers:
        """The collection's empty buffers, of this collector's library and device."""
        raise NotImplementedError

    def alpha_array(self, alpha: np.ndarray):
        """The shaping weight of each step (T,) as the batch holds it."""
        raise NotImplementedError

    def new_tally(self) -> Tally:
        """An empty count of the collection's finished games."""
        raise NotImplementedError

    def opponent_actions(self, action, inputs, generator: torch.Generator):
        """The actions (M, 2, A) with seat 1's replaced in the games whose opponent is not the current policy;
        ``inputs`` (M, 2, input) the step's policy inputs, ``generator`` the action noise's."""
        raise NotImplementedError

    def draw_opponents(self, games, run_step: int = 0) -> None:
        """New opponents for the games of the mask ``games`` (M,), from the mixture at env step ``run_step``."""
        raise NotImplementedError

    def games_time_left(self):
        """(M, 1): the fraction of each game's step limit still to play (its steps so far in ``env.steps``), for
        the timed features; one number a game, shared by its two seats."""
        return time_left(self.env.steps, self.env.config.max_cycles)[:, None]

    @torch.no_grad()
    def collect(self, policy: Policy, start_step: int, generator: torch.Generator) -> tuple[Batch, EpisodeStats]:
        """``horizon`` control steps of every game, from env step ``start_step`` of the run: the update's
        ``Batch`` and seat 0's games that ended (``selfplay.rollout.EpisodeStats``)."""
        if self.obs is None:
            raise RuntimeError("call reset(seed) before collect()")
        begin = time.perf_counter()
        env, settings, xp = self.env, self.settings, self.xp
        seats, T, features = settings.seats, settings.horizon, settings.features
        M, in_size = env.num_games, input_size(features)
        buffers = self.new_buffers(T, M, in_size, policy.cascade.value_outputs)
        tally = self.new_tally()
        alpha = np.zeros(T)
        samples = 0
        timed = features in TIMED_FEATURES
        for t in range(T):
            run_step = start_step + t * settings.run_games
            alpha[t] = settings.alpha(run_step)
            env.start_radius = settings.start_radius(alpha[t])  # for the games that end at this step
            # both seats act with pi_1; seat 1's actions are then its opponent's
            inputs = policy_input(self.obs, features, self.games_time_left() if timed else None)
            action, logp, value = policy.sample(inputs.reshape(M * 2, in_size), generator)
            action = self.opponent_actions(xp.asarray(action).reshape(M, 2, ACTION_SIZE), inputs, generator)
            step = env.step(action)
            terms, shaping = settings.step_shaping(self.obs, step, action, env.config.max_cycles)
            main, potential = settings.step_main(self.obs, step)  # the game's main reward (+ the closing term)
            if potential is not None:
                terms = {**terms, "potential": potential}
            buffers.write(t, inputs, action, xp.asarray(logp), xp.asarray(value), main, shaping, step.terminated)
            tally.add_terms(terms, seats)
            samples += M * settings.seats_learnt
            # seat 0's returns; the games that ended are counted, start again from 0 and draw their next opponent
            self.main_return += step.main_reward[:, 0]
            self.shaping_return += shaping[:, 0]
            ended = step.terminated
            tally.count_games(ended, step, self.main_return, self.shaping_return, self.kind)
            self.main_return = xp.where(ended, 0.0, self.main_return)
            self.shaping_return = xp.where(ended, 0.0, self.shaping_return)
            self.draw_opponents(ended, run_step)
            self.obs = step.obs
        last_inputs = policy_input(self.obs, features, self.games_time_left() if timed else None)
        batch = buffers.batch(policy, last_inputs, self.alpha_array(alpha))
        stats = tally.stats(float(alpha[-1]), samples)
        stats.seconds = time.perf_counter() - begin
        return batch, stats
