"""The named presets of a training run: the paper's column of table S1 per algorithm, and the settings on top.

``preset(algo, settings)`` is a ``TrainConfig``: the paper's self-play settings for ``algo`` (``PAPER``)
with the named settings of ``SETTINGS`` applied to them (each a function of the paper's configuration,
changing its groups with ``dataclasses.replace``); flags given on the command line win over both. What
each preset measured, and why its values: docs/learning.md.
"""

from __future__ import annotations

import copy
import dataclasses
from typing import Callable

from selfplay.config.groups import AlgoConfig
from selfplay.config.mixtures import parse_opponents
from selfplay.config.tree import TrainConfig


def _paper(algo: str, **algorithm) -> TrainConfig:
    return TrainConfig(algo=AlgoConfig(algo=algo, **algorithm))


PAPER = {
    "pc": _paper("pc", num_policies=8, beta=0.1, omega=4.0, omega_12=0.25),
    "fixed_kl": _paper("fixed_kl", num_policies=1, beta=1.0, omega_12=0.0),
    "adaptive_kl": _paper("adaptive_kl", num_policies=1, beta=1.0, omega_12=0.0, d_targ=0.01),
    "clip": _paper("clip", num_policies=1, clip_coef=0.2, omega_12=0.0),
}
"""The paper's self-play settings (table S1) of each algorithm: its ``algo`` group; every other group at
``TrainConfig``'s defaults, the paper's."""


def small_budget(paper: TrainConfig) -> TrainConfig:
    """For a budget of a few million steps: 245 updates of 8,192 steps instead of 16 of 131,072 in 2M steps,
    a 3x step size, rewards scaled by the std of the return (the value loss shares pi_1's trunk and gradient
    clip), alpha falling over half the run instead of 15 %, and an initial action std of 0.61 instead of 1.
    Only ``recipe`` changes."""
    recipe = dataclasses.replace(
        paper.recipe,
        lr=3e-4,  # optimisation
        normalise_rewards=True,
        init_log_std=-0.5,  # network
        horizon=512,  # the training games
        shaping_fraction=0.5,  # shaping
    )
    return dataclasses.replace(paper, recipe=recipe)


def fast(paper: TrainConfig) -> TrainConfig:
    """``make train``'s recipe for a laptop's 10M steps, over ``small_budget``: updates of 2,048 steps at the
    paper's step size, a low initial action noise (std 0.22) with a floor (0.14), a flipped ant loses (fall
    offset -0.5), the dense shaping (approach and push at 100 per metre, survival 0.5 per step), mostly
    still opponents with some latest, history and random ones, egocentric inputs, the bound loss, and alpha
    falling slowly (0.8 at the end); ``run``: the 10M steps, a snapshot every 80 updates. Why each, with the
    screens and the ablation that chose them: docs/learning.md."""
    base = small_budget(paper)
    recipe = dataclasses.replace(
        base.recipe,
        # optimisation
        lr=1e-4,
        action_bound_coef=1.0,
        # network and inputs
        init_log_std=-1.5,
        log_std_floor=-2.0,
        features="egocentric",
        # the training games
        horizon=128,
        fall_z_offset=-0.5,
        # shaping
        shaping="dense",
        shaping_fraction=5.0,
        dense=dataclasses.replace(base.recipe.dense, approach_coef=100.0, push_coef=100.0, alive_bonus=0.5),
        # opponents
        opponents=parse_opponents("still=0.7,latest=0.1,history=0.1,random=0.1"),
    )
    run = dataclasses.replace(base.run, total_steps=10_000_000, save_every=80)
    return dataclasses.replace(base, recipe=recipe, run=run)


def selfplay(paper: TrainConfig) -> TrainConfig:
    """Self-play alone, the study's recipe, over ``fast``: ``fast``'s network, noise, bound loss, reward
    scaling and dense terms, but seat 1 is the current policy in half the games and one of the run's own
    snapshots (uniform over all of them) in the other half, never a scripted opponent; alpha falls from 1
    to 0 over the first 80 % of the budget, so the last fifth optimises winning alone; the value head
    predicts the main reward's return and the shaping's apart; the dense terms are paid zero-sum (own
    minus the opponent's); ``run``: a snapshot every 40 updates (81,920 steps). The screens that chose it:
    docs/learning.md."""
    base = fast(paper)
    recipe = dataclasses.replace(
        base.recipe,
        value_streams="split",  # network
        shaping_fraction=0.8,  # shaping
        dense=dataclasses.replace(base.recipe.dense, zero_sum_shaping=True),
        opponents=parse_opponents("latest=0.5,history=0.5"),  # opponents
    )
    return dataclasses.replace(base, recipe=recipe, run=dataclasses.replace(base.run, save_every=40))


SETTINGS: dict[str, Callable[[TrainConfig], TrainConfig]] = {
    "paper": lambda paper: paper,
    "small-budget": small_budget,
    "fast": fast,
    "selfplay": selfplay,
}
"""Named presets applied on top of the algorithm's paper preset; flags given on the command line win."""


def preset(algo: str, settings: str = "paper") -> TrainConfig:
    """The configuration for ``algo``: its paper column, then the named ``settings`` (a copy of its own)."""
    if algo not in PAPER:
        raise ValueError(f"--algo must be one of {', '.join(PAPER)}, got {algo!r}")
    if settings not in SETTINGS:
        raise ValueError(f"--settings must be one of {', '.join(SETTINGS)}, got {settings!r}")
    return copy.deepcopy(SETTINGS[settings](PAPER[algo]))


def settings_changes(settings: str) -> dict:
    """The fields, by name, that the named ``settings`` change over an algorithm's paper column (the same for
    every algorithm: no settings change the ``algo`` group)."""
    paper = preset("pc").flat()
    return {name: value for name, value in preset("pc", settings).flat().items() if paper[name] != value}
