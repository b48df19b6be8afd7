"""The dense reward a trainer mixes in with weight alpha: RoboSumo's terms, or a denser variant.

The game's rules (who wins, the main reward) never change; shaping only changes what the learner
is paid while alpha > 0. ``robosumo`` is the environment's own shaping (``envs.game``): control
cost on the sampled action, -10 exp(-opponent's distance from the centre), and 0.1 per metre moved
towards the opponent; at its published weights standing still pays best (docs/learning.md).

``dense`` is computed here, from the observations before and after a control step (both seats),
the actions and the outcome. Its terms, each with its weight in ``TrainConfig``:

| term | per control step |
| --- | --- |
| approach | approach_coef * (own torso displacement in x, y) . (unit vector to the opponent before the step) |
| push | push_coef * (growth of the opponent's max(abs(x), abs(y)): it is moved towards the edge) |
| alive | alive_bonus while the agent has not lost; on a win, also alive_bonus * (steps left to the limit) |
| ctrl | -ctrl_coef * sum of clamp(action, -1, 1)^2 over the motors |
| centre | -centre_coef * own max(abs(x), abs(y)) |

The alive bonus pays survival the way the survival bonus of Bansal et al. (2018) does, and the
remaining steps of a won game keep winning early from costing the bonus it would have earned.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from envs.game import OPPONENT_XY, OWN_XY, Outcome

DENSE_TERMS = ("approach", "push", "alive", "ctrl", "centre")


@dataclasses.dataclass(frozen=True)
class DenseWeights:
    """The weights of the dense terms (``TrainConfig``'s approach_coef ... centre_coef)."""

    approach: float = 20.0
    push: float = 20.0
    alive: float = 1.0
    ctrl: float = 0.1
    centre: float = 0.0

    @classmethod
    def from_config(cls, config) -> "DenseWeights":
        return cls(approach=config.approach_coef, push=config.push_coef, alive=config.alive_bonus,
                   ctrl=config.ctrl_coef, centre=config.centre_coef)


def dense_terms(weights: DenseWeights, obs_before: np.ndarray, obs_after: np.ndarray, actions: np.ndarray,
                outcome: np.ndarray, steps: np.ndarray, max_cycles: int) -> dict[str, np.ndarray]:
    """Each dense term, (M, 2), of one control step of M games.

    ``obs_before``/``obs_after`` (M, 2, 120): raw observations of both seats before the step and
    after it (for a game that ended: its last observation, not the next game's first);
    ``actions`` (M, 2, 8) as sampled; ``outcome`` (M, 2) ``Outcome`` codes; ``steps`` (M,) control
    steps played in each game, this one included.
    """
    own_before, own_after = obs_before[..., OWN_XY], obs_after[..., OWN_XY]
    to_opponent = obs_before[..., OPPONENT_XY] - own_before
    direction = to_opponent / np.maximum(np.linalg.norm(to_opponent, axis=-1, keepdims=True), 1e-12)
    approach = weights.approach * ((own_after - own_before) * direction).sum(axis=-1)
    opp_edge_before = np.abs(obs_before[..., OPPONENT_XY]).max(axis=-1)
    opp_edge_after = np.abs(obs_after[..., OPPONENT_XY]).max(axis=-1)
    push = weights.push * (opp_edge_after - opp_edge_before)
    won = outcome == Outcome.WIN
    lost = outcome == Outcome.LOSS
    remaining = np.maximum(max_cycles - np.asarray(steps), 0)[:, None]
    alive = weights.alive * np.where(lost, 0.0, 1.0 + np.where(won, remaining, 0.0))
    ctrl = -weights.ctrl * np.square(np.clip(actions, -1.0, 1.0)).sum(axis=-1)
    centre = -weights.centre * np.abs(own_after).max(axis=-1)
    return dict(zip(DENSE_TERMS, (approach, push, alive, ctrl, centre)))
