"""Players and matches: one player against another for a number of games, with the paper's test rules.

A match plays ``games`` games at once (one ``envs.game.SumoAntGames`` batch, one forward pass for
all games of a side), the player in seat 0 of the even games and seat 1 of the odd ones, each game
ending at a win, a loss or the draw at ``max_steps`` (the paper's tests: 5000). The player scores
1 for a win, 0.5 for a draw, 0 for a loss. How the player's games ended is counted too: of its
losses, those by falling and those by stepping out of the ring; of its draws, those in which it
stood frozen (its torso moved less than ``FROZEN_DISTANCE`` over the game's last tenth), the mark
of a mean policy that has reached a fixed point. Game g starts from ``match_game_seed(seed, g)``, so every
match of a tournament starts from the same positions, and a match is reproducible wherever it
runs (in this process or as a Ray task).

A player is a snapshot (``PlayerSpec(run, step, policy_index)``, played as an
``agent.policy.Policy``) or a reference opponent:
``random`` (uniform actions in [-1, 1], seeded) or ``still`` (zero actions: it never walks off the
mat by itself, so it has to be pushed).
"""

from __future__ import annotations

import contextlib
import dataclasses
import typing

import numpy as np
import torch

from agent.features import time_left
from agent.opponents import SCRIPTED
from agent.policy import Policy
from envs.game import ACTION_SIZE, OPPONENT_XY, OWN_XY, GameConfig, Outcome, SumoAntGames
from envs.scene import OUT_OF_BOUNDS
from league.arrays import CheckpointError
from league.store import LeagueStore

REFERENCE_PLAYERS = tuple(SCRIPTED)
"""The players that are no snapshot (``agent.opponents``): a match or tournament names them as a run."""
FROZEN_DISTANCE = 0.05
"""A drawn game counts as frozen when the player's torso moved less than this (x, y) over its last tenth."""


class MatchCancelled(Exception):
    """``should_stop()`` said to stop: the match was abandoned, with no result."""


@dataclasses.dataclass(frozen=True)
class MatchRules:
    """How the games of a match are played; the defaults are the paper's tests."""

    games: int = 30
    """Games per match."""
    max_steps: int = 5000
    """Control steps after which a game is a draw."""
    seed: int = 0
    """Seed of the games' starting positions and of the players' noise."""
    stochastic: bool = False
    """Snapshots sample their actions instead of playing the mean."""


@dataclasses.dataclass(frozen=True)
class PlayerSpec:
    """Who plays: a run's snapshot at ``step`` (policy ``policy_index`` of its cascade), or a reference."""

    run: str
    step: int = -1
    policy_index: int = 0

    @property
    def is_reference(self) -> bool:
        return self.run in REFERENCE_PLAYERS

    @property
    def label(self) -> str:
        if self.is_reference:
            return self.run
        hidden = f"/pi{self.policy_index + 1}" if self.policy_index else ""
        return f"{self.run}@{self.step}{hidden}"


class Player(typing.Protocol):
    """What plays a seat of a match: actions (B, 8) for observations (B, 120) of B games, drawing any randomness
    from the match's ``generator`` (so a seeded match repeats), told the fraction of the game's step limit
    still to play (``time_left``, for policies that see it). A snapshot's ``agent.policy.Policy`` is one
    (``playing`` chooses its policy and whether it samples), and so are the references below."""

    def act(self, obs: np.ndarray, generator: torch.Generator, time_left=None) -> np.ndarray: ...


def load_policy(store: LeagueStore, run_id: str, step: int | None = None) -> Policy:
    """A run's snapshot (default: the latest) as a ``Policy``; ``CheckpointError`` if it cannot be built."""
    state, metadata = store.load_snapshot(run_id, step)
    try:
        return Policy.from_state(state, metadata)
    except (ValueError, KeyError, TypeError, RuntimeError) as error:
        raise CheckpointError(
            f"{store.snapshot_path(run_id, metadata['step'])}: not a policy this code can build: {error}"
        ) from None


def load_player(store: LeagueStore | None, spec: PlayerSpec, stochastic: bool = False) -> Player:
    """The player ``spec`` names: a reference, or a snapshot of the store playing as it asks."""
    if spec.run in SCRIPTED:
        return SCRIPTED[spec.run]
    if store is None:
        raise ValueError(f"player {spec.label} is a snapshot: a store is needed to load it")
    return load_policy(store, spec.run, spec.step).playing(spec.policy_index, stochastic)


def match_game_seed(seed: int, game: int) -> np.random.SeedSequence:
    """Where game ``game`` of a match seeded with ``seed`` starts (the same in every match of a tournament)."""
    return np.random.SeedSequence([seed, game])


@dataclasses.dataclass
class MatchResult:
    """A match from the player's side."""

    player: PlayerSpec
    opponent: PlayerSpec
    games: int
    wins: int
    draws: int
    losses: int
    steps: int
    """Control steps played over all games."""
    seed: int
    max_steps: int
    closest_approach: float = float("nan")
    """Mean over the games of the smallest distance between the two torsos (x, y) in the game:
    about 2.3 (the start) when nobody walks to the other, 0.5 when the torso spheres touch."""
    unstable: int = 0
    """Games MuJoCo found unstable and reset: no result, not in the score."""
    falls: int = 0
    """Of the losses, games the player lost by falling (its torso too low) inside the ring."""
    outs: int = 0
    """Of the losses, games the player lost by stepping (or being pushed) out of the ring."""
    opponent_falls: int = 0
    """Of the wins, games the opponent lost by falling inside the ring (the player toppled it, or it fell)."""
    opponent_outs: int = 0
    """Of the wins, games the opponent lost by stepping (or being pushed) out of the ring."""
    frozen_draws: int = 0
    """Of the draws, games in which the player's torso moved less than ``FROZEN_DISTANCE`` over the last
    tenth of the step limit (it stood still to the end: a fixed point of the mean policy, or a still player)."""
    decided_without_contact: int = -1
    """Of the wins and losses, games in which the two ants never touched (one fell or walked out by itself): the
    games ``--win-needs-contact`` would pay as draws in training. Counted with ``play_match(track_contact=True)``
    only, -1 otherwise; not kept in the results tables."""

    @property
    def score(self) -> float:
        """Over the games with a result: (wins + draws / 2) / (wins + draws + losses); NaN if none had one."""
        decided = self.wins + self.draws + self.losses
        return (self.wins + 0.5 * self.draws) / decided if decided else float("nan")

    def summary(self) -> dict:
        """The result as JSON: the two players' labels, the games' counts and the score."""
        counts = ("wins", "draws", "losses", "unstable", "score", "falls", "outs", "frozen_draws")
        return {
            "player": self.player.label,
            "opponent": self.opponent.label,
            **{name: getattr(self, name) for name in counts},
            "opponent_falls": self.opponent_falls,
            "opponent_outs": self.opponent_outs,
        }


@contextlib.contextmanager
def one_torch_thread():
    """Torch on one intra-op thread for the block, as before after it. A match's forward passes are of small
    networks on at most one row per game: more threads only wait on each other, and beside another busy
    process (a training run) they slow the match severalfold (docs/league.md). Matches run side by side
    come from Ray's tasks, one core each."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


@one_torch_thread()
def play_match(
    player: Player,
    opponent: Player,
    *,
    games: int = MatchRules.games,
    max_steps: int = MatchRules.max_steps,
    seed: int = MatchRules.seed,
    player_spec: PlayerSpec | None = None,
    opponent_spec: PlayerSpec | None = None,
    on_game_end=None,
    should_stop=None,
    fall_z_offset: float = 0.0,
    track_contact: bool = False,
) -> MatchResult:
    """``games`` games of ``player`` against ``opponent``, seats alternated; see the module docstring.

    ``should_stop()``, when given, is asked before every control step; True raises ``MatchCancelled``.
    ``fall_z_offset``: the fall rule (``envs.game.GameConfig``), which should be the one the
    players trained with. ``track_contact``: count the decided games in which the ants never touched
    (``MatchResult.decided_without_contact``; a contact check a control step until the first touch).
    """
    if games < 1:
        raise ValueError(f"--games must be >= 1, got {games}")
    if max_steps < 1:
        raise ValueError(f"--max-steps must be >= 1, got {max_steps}")
    # The contact rule changes only the games' rewards, which a match does not read: here it only tracks contact.
    config = GameConfig(max_cycles=max_steps, fall_z_offset=fall_z_offset, win_needs_contact=track_contact)
    core = SumoAntGames(games, config)
    obs = np.stack([core.reset_game(g, np.random.default_rng(match_game_seed(seed, g))) for g in range(games)])
    player_seat = np.arange(games) % 2
    active = np.ones(games, dtype=bool)
    generator = torch.Generator().manual_seed(seed)
    actions = np.zeros((games, 2, ACTION_SIZE))
    closest = torso_distance(obs)
    last_tenth = max_steps - max(1, max_steps // 10)  # the game step from which a draw's stillness is measured
    xy_at_last_tenth = obs[np.arange(games), player_seat][:, OWN_XY].copy()
    wins = draws = losses = unstable = falls = outs = opponent_falls = opponent_outs = frozen_draws = steps = 0
    decided_without_contact = 0 if track_contact else -1
    game_step = 0
    while active.any():
        if should_stop is not None and should_stop():
            raise MatchCancelled(f"match cancelled after {steps} game steps")
        idx = np.flatnonzero(active)
        seat = player_seat[idx]
        left = time_left(game_step, max_steps)  # every game of a match is at the same step
        actions[idx, seat] = player.act(obs[idx, seat], generator, time_left=left)
        actions[idx, 1 - seat] = opponent.act(obs[idx, 1 - seat], generator, time_left=left)
        result = core.step(actions, active)
        obs[idx] = result.obs[idx]
        closest[idx] = np.minimum(closest[idx], torso_distance(obs[idx]))
        steps += len(idx)
        game_step += 1
        if game_step == last_tenth:
            xy_at_last_tenth[idx] = obs[idx, seat][:, OWN_XY]
        for g in idx[result.terminated[idx]]:
            outcome = result.outcome[g, player_seat[g]]
            own_xy = obs[g, player_seat[g], OWN_XY]
            wins += int(outcome == Outcome.WIN)
            draws += int(outcome == Outcome.DRAW)
            losses += int(outcome == Outcome.LOSS)
            unstable += int(outcome == Outcome.UNSTABLE)
            if outcome == Outcome.LOSS:
                out = bool(np.max(np.abs(own_xy)) >= OUT_OF_BOUNDS)
                outs += int(out)
                falls += int(not out)
            if outcome == Outcome.WIN:
                out = bool(np.max(np.abs(obs[g, 1 - player_seat[g], OWN_XY])) >= OUT_OF_BOUNDS)
                opponent_outs += int(out)
                opponent_falls += int(not out)
            if outcome == Outcome.DRAW and game_step >= max_steps:  # a draw at the step limit
                frozen_draws += int(np.linalg.norm(own_xy - xy_at_last_tenth[g]) < FROZEN_DISTANCE)
            if track_contact and outcome in (Outcome.WIN, Outcome.LOSS):
                decided_without_contact += int(not result.touched[g])
            active[g] = False
            if on_game_end is not None:
                on_game_end()
    return MatchResult(
        player_spec or PlayerSpec("?"),
        opponent_spec or PlayerSpec("?"),
        games,
        wins,
        draws,
        losses,
        steps,
        seed,
        max_steps,
        float(closest.mean()),
        unstable,
        falls,
        outs,
        opponent_falls,
        opponent_outs,
        frozen_draws,
        decided_without_contact,
    )


def torso_distance(obs: np.ndarray) -> np.ndarray:
    """(M,) distance in x, y between the torsos, from seat 0's observation (own and opponent's x, y)."""
    return np.linalg.norm(obs[:, 0, OWN_XY] - obs[:, 0, OPPONENT_XY], axis=-1)
