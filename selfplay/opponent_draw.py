"""Who plays seat 1 of each training game: the kind drawn from the run's mixture when the game starts,
and for a history opponent which of the run's snapshots.

``OpponentDraw`` keeps each game's kind (an index into ``agent.opponents.KINDS``) and snapshot, draws
them from its own generator (a run with only ``latest`` opponents draws nothing), follows a mixture
that moves over the run (``--opponents-late``), and, with pfsp weighting, seat 0's running score
against each snapshot, which sends more games to the snapshots not yet beaten.
"""

from __future__ import annotations

import numpy as np

from agent.opponents import HISTORY_KINDS
from envs.game import Outcome
from selfplay.config import OPPONENT_KINDS, opponent_mixture, plays_latest_only

PFSP_POWER = 2.0
"""pfsp weighs a snapshot by (1 - score)^PFSP_POWER: the "hard" weighting of prioritised fictitious
self-play (Vinyals et al. 2019, AlphaStar), which sends the games to the opponents not yet beaten."""
PFSP_FLOOR = 0.02
"""Added to every snapshot's pfsp weight: one beaten every time is still met now and then (a thirteenth as
often as an even one), so that a skill forgotten shows in its running score."""
HISTORY_SCORE_RATE = 0.05
"""Step of the running score against a snapshot per game finished against it: about its last 20 games count."""
HISTORY_SCORE_PRIOR = 0.5
"""The running score against a snapshot not met yet: an even game."""
GAME_SCORE = {Outcome.WIN: 1.0, Outcome.DRAW: 0.5, Outcome.LOSS: 0.0}
"""Seat 0's score of a finished game (an unstable one counts for nothing)."""


class OpponentDraw:
    """Who plays seat 1 of each game: a kind of ``OPPONENT_KINDS`` per game, drawn when the game starts.

    ``history`` picks one of ``pool_size`` stored snapshots: uniformly, or (``history_weighting``
    pfsp) by seat 0's running score against each (``record``); while the pool is empty it
    falls back to ``latest``. Draws come from this object's own generator, so a run with only
    ``latest`` opponents consumes no randomness here and plays as it always did. With ``late``, the
    kind is drawn from the mixture in force at the run's step (``selfplay.config.opponent_mixture``).
    """

    def __init__(
        self,
        mixture: dict[str, float],
        num_games: int,
        seed,
        *,
        late: dict[str, float] | None = None,
        late_steps: int = 0,
        history_weighting: str = "uniform",
    ):
        if history_weighting not in ("uniform", "pfsp"):
            raise ValueError(f"history_weighting must be uniform or pfsp, got {history_weighting!r}")
        self.early, self.late, self.late_steps = dict(mixture), dict(late or {}), late_steps
        self.history_weighting = history_weighting
        self.history_score = np.zeros(0)
        """Seat 0's running score against each snapshot of the pool, oldest first (``record``)."""
        kinds = list(opponent_mixture(self.early, self.late, late_steps, 0))
        self.kinds = np.array([OPPONENT_KINDS.index(k) for k in kinds])
        self._early_probabilities = np.array(list(self.early.values()))
        self.latest_only = plays_latest_only(self.early, self.late, late_steps)
        self.rng = np.random.default_rng(seed)
        self.kind = np.zeros(num_games, dtype=np.int64)
        """Index into OPPONENT_KINDS of each game's opponent."""
        self.index = np.full(num_games, -1, dtype=np.int64)
        """For history opponents: the snapshot's place in the pool; else -1."""

    def probabilities(self, step: int) -> np.ndarray:
        """Each of ``kinds``' probability at env step ``step`` of the run (one array throughout without ``late``)."""
        if not self.late:
            return self._early_probabilities
        return np.array(list(opponent_mixture(self.early, self.late, self.late_steps, step).values()))

    def history_probabilities(self, pool_size: int) -> np.ndarray:
        """The probability of each of the pool's ``pool_size`` snapshots when a history opponent is drawn."""
        if self.history_weighting == "uniform":
            return np.full(pool_size, 1.0 / pool_size)
        weights = (1.0 - self.scores(pool_size)) ** PFSP_POWER + PFSP_FLOOR
        return weights / weights.sum()

    def record(self, snapshot: int, score: float) -> None:
        """A game against the pool's snapshot ``snapshot`` ended with seat 0's ``score`` (1, 0.5 or 0)."""
        scores = self.scores(snapshot + 1)
        scores[snapshot] += HISTORY_SCORE_RATE * (score - scores[snapshot])

    def scores(self, pool_size: int) -> np.ndarray:
        """The running scores of the pool's first ``pool_size`` snapshots (those new to it at the prior)."""
        if len(self.history_score) < pool_size:
            grown = np.full(pool_size - len(self.history_score), HISTORY_SCORE_PRIOR)
            self.history_score = np.concatenate([self.history_score, grown])
        return self.history_score[:pool_size]

    def draw(self, games, pool_size: int, step: int = 0) -> None:
        """New opponents for ``games``, drawn from the mixture at env step ``step`` of the run."""
        if self.latest_only:
            return
        probabilities = self.probabilities(step)
        for m in np.atleast_1d(games):
            kind = int(self.kinds[self.rng.choice(len(self.kinds), p=probabilities)])
            index = -1
            if OPPONENT_KINDS[kind] in HISTORY_KINDS:
                if pool_size and self.history_weighting == "uniform":
                    index = int(self.rng.integers(pool_size))
                elif pool_size:
                    index = int(self.rng.choice(pool_size, p=self.history_probabilities(pool_size)))
                else:
                    kind = OPPONENT_KINDS.index("latest")
            self.kind[m], self.index[m] = kind, index

    def get_state(self) -> tuple[dict[str, np.ndarray], dict]:
        return (
            {
                "opponent_kind": self.kind.copy(),
                "opponent_index": self.index.copy(),
                "opponent_history_score": self.history_score.copy(),
            },
            self.rng.bit_generator.state,
        )

    def set_state(self, arrays: dict[str, np.ndarray], rng_state: dict) -> None:
        self.kind[:] = arrays["opponent_kind"]
        self.index[:] = arrays["opponent_index"]
        # states saved before the running scores existed hold none: every snapshot starts at the prior
        self.history_score = np.array(arrays.get("opponent_history_score", np.zeros(0)), dtype=np.float64)
        self.rng.bit_generator.state = rng_state
