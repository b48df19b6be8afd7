"""The dense reward a trainer mixes in with weight alpha: RoboSumo's terms, or a denser variant.

The game's rules (who wins, the main reward) never change; shaping only changes what the learner
is paid while alpha > 0. ``robosumo`` is the environment's own shaping (``envs.game``): control
cost on the sampled action, -10 exp(-opponent's distance from the centre), and 0.1 per metre moved
towards the opponent; at its published weights standing still pays best (docs/learning.md).

``dense`` is computed here, from the observations before and after a control step (both seats),
the actions and the outcome. Its terms, each with its weight in ``TrainConfig.recipe.dense``:

| term | per control step |
| --- | --- |
| approach | approach_coef * (own torso displacement in x, y) . (unit vector to the opponent before the step) |
| push | push_coef * (growth of the opponent's max(abs(x), abs(y)): it is moved towards the edge) |
| alive | alive_bonus while the agent has not lost; on a win, also alive_bonus * (steps left to the limit) |
| ctrl | -ctrl_coef * sum of clamp(action, -1, 1)^2 over the motors |
| centre | -centre_coef * own max(abs(x), abs(y)) |
| loss | -loss_penalty on the step the agent loses (it fell or stepped out), else 0 |

With ``zero_sum`` (``--zero-sum-shaping``) the approach, push, alive and loss terms are paid as the
agent's own minus its opponent's: closing in is worth only what the opponent does not close, pushing
what it is not pushed, and survival nothing while both stand (a win pays the alive bonus of the steps
left, a loss costs it): a stand-off, in which both approach and survive, pays nothing but the control
cost. ``ctrl`` and ``centre`` stay the agent's own.

``approach_potential`` is apart from the dense terms and from alpha: a potential-based closing term
``k * (d - gamma * d')``, d and d' the torsos' distance before and after a control step, d' taken as 0
on the step a game ends, added to the main reward (so weighted as it is, by 1 - alpha). Its potential
is ``-k * d``: over a game the discounted sum telescopes to ``k * d_start``, the same whatever is
played, so it cannot change which policy is best for winning (Ng, Harada & Russell 1999; in general-sum
games it keeps the Nash equilibria, Devlin & Kudenko 2011); what it changes is that closing in pays at
once rather than only through the game's end. Both seats are paid it (the distance is shared): in
self-play it pays neither side more, against a still ant it pays walking up.

The alive bonus pays survival the way the survival bonus of Bansal et al. (2018) does, and the
remaining steps of a won game keep winning early from costing the bonus it would have earned.
A loss only ends the bonus (worth at most alive_bonus / (1 - gamma) ahead): ``loss_penalty`` makes
falling or stepping out cost more than that, while alpha keeps the main reward's -2000 small.
"""

from __future__ import annotations

import dataclasses

from envs.game import OPPONENT_XY, OWN_XY, Outcome, array_namespace


def _from(config_field: str, default):
    """A field of ``DenseWeights`` read from the field ``config_field`` of ``TrainConfig``'s ``recipe.dense``."""
    return dataclasses.field(default=default, metadata={"config": config_field})


@dataclasses.dataclass(frozen=True)
class DenseWeights:
    """The weights of the dense terms, one field per term in ``DENSE_TERMS``' order, each read from the
    field of ``TrainConfig.recipe.dense`` (``selfplay.config.DenseConfig``) its metadata names (``from_config``):
    a new term is a field here, its computation in ``dense_terms``, and its ``DenseConfig`` field."""

    approach: float = _from("approach_coef", 20.0)
    push: float = _from("push_coef", 20.0)
    alive: float = _from("alive_bonus", 1.0)
    ctrl: float = _from("ctrl_coef", 0.1)
    centre: float = _from("centre_coef", 0.0)
    loss: float = _from("loss_penalty", 0.0)
    zero_sum: bool = _from("zero_sum_shaping", False)
    """Pay ``ZERO_SUM_TERMS`` as own minus the opponent's."""

    @classmethod
    def from_config(cls, dense) -> "DenseWeights":
        """The weights of ``dense``, a configuration's ``recipe.dense``."""
        return cls(**{f.name: getattr(dense, f.metadata["config"]) for f in dataclasses.fields(cls)})

    @classmethod
    def weight_fields(cls) -> tuple[str, ...]:
        """The ``DenseConfig`` fields of the terms' weights (each must be finite)."""
        return tuple(f.metadata["config"] for f in dataclasses.fields(cls) if f.name in DENSE_TERMS)


DENSE_TERMS = tuple(f.name for f in dataclasses.fields(DenseWeights) if f.name != "zero_sum")
"""The dense terms by name, in the order ``dense_terms`` computes them."""
ZERO_SUM_TERMS = ("approach", "push", "alive", "loss")
"""The terms that ``zero_sum`` pays as the agent's own minus its opponent's."""


def dense_terms(weights: DenseWeights, obs_before, obs_after, actions, outcome, steps, max_cycles: int) -> dict:
    """Each dense term, (M, 2), of one control step of M games.

    ``obs_before``/``obs_after`` (M, 2, 120): raw observations of both seats before the step and
    after it (for a game that ended: its last observation, not the next game's first);
    ``actions`` (M, 2, 8) as sampled; ``outcome`` (M, 2) ``Outcome`` codes; ``steps`` (M,) control
    steps played in each game, this one included. NumPy arrays, or torch tensors on one device
    (the rollout on a GPU): the terms come back in the same kind.
    """
    xp = array_namespace(obs_before)
    own_before, own_after = obs_before[..., OWN_XY], obs_after[..., OWN_XY]
    to_opponent = obs_before[..., OPPONENT_XY] - own_before
    direction = to_opponent / xp.clip(xp.linalg.vector_norm(to_opponent, axis=-1, keepdims=True), 1e-12, None)
    approach = weights.approach * xp.sum((own_after - own_before) * direction, axis=-1)
    opp_edge_before = xp.max(xp.abs(obs_before[..., OPPONENT_XY]), axis=-1)
    opp_edge_after = xp.max(xp.abs(obs_after[..., OPPONENT_XY]), axis=-1)
    push = weights.push * (opp_edge_after - opp_edge_before)
    won = outcome == int(Outcome.WIN)
    lost = outcome == int(Outcome.LOSS)
    remaining = xp.clip(max_cycles - steps, 0, None)[:, None]
    alive = weights.alive * xp.where(lost, 0.0, 1.0 + xp.where(won, xp.astype(remaining, approach.dtype), 0.0))
    ctrl = -weights.ctrl * xp.sum(xp.square(xp.clip(actions, -1.0, 1.0)), axis=-1)
    centre = -weights.centre * xp.max(xp.abs(own_after), axis=-1)
    loss = -weights.loss * xp.astype(lost, approach.dtype)
    terms = dict(zip(DENSE_TERMS, (approach, push, alive, ctrl, centre, loss)))
    if weights.zero_sum:
        for name in ZERO_SUM_TERMS:
            terms[name] = terms[name] - xp.flip(terms[name], axis=1)
    return terms


def approach_potential_term(coef: float, gamma: float, obs_before, obs_after, terminated):
    """(M, 2) the potential-based closing term of one control step: ``coef * (d - gamma * d')``, d and d' the
    torsos' distance in ``obs_before`` and ``obs_after`` (M, 2, 120), d' = 0 for the games of ``terminated``
    (M,) (a game's end has potential 0). NumPy or torch, as the observations."""
    xp = array_namespace(obs_before)

    def distance(obs):
        to_opponent = obs[:, 0, OPPONENT_XY] - obs[:, 0, OWN_XY]
        return xp.linalg.vector_norm(to_opponent, axis=-1)

    after = xp.where(terminated, 0.0, distance(obs_after))
    term = coef * (distance(obs_before) - gamma * after)
    return xp.stack([term, term], axis=1)
