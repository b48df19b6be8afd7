"""The named presets of a training run: the paper's column of table S1 per algorithm, and the settings on top.

``preset(algo, settings)`` is the paper's self-play settings for ``algo`` (``PAPER``) with the named
preset of ``SETTINGS`` over them, as overrides of ``selfplay.config.TrainConfig``; flags given on
the command line win over both. What each preset measured, and why its values: docs/learning.md.
"""

from __future__ import annotations

PAPER = {
    "pc": dict(num_policies=8, beta=0.1, omega=4.0, omega_12=0.25),
    "fixed_kl": dict(num_policies=1, beta=1.0, omega_12=0.0),
    "adaptive_kl": dict(num_policies=1, beta=1.0, omega_12=0.0, d_targ=0.01),
    "clip": dict(num_policies=1, clip_coef=0.2, omega_12=0.0),
}
"""The paper's self-play settings (table S1) of each algorithm, as overrides of ``TrainConfig``."""

SMALL_BUDGET = dict(horizon=512, lr=3e-4, normalise_rewards=True, shaping_fraction=0.5, init_log_std=-0.5)
"""For a budget of a few million steps: 245 updates of 8,192 steps instead of 16 of 131,072 in 2M steps,
a 3x step size, rewards scaled by the std of the return (the value loss shares pi_1's trunk and gradient
clip), alpha falling over half the run instead of 15 %, and an initial action std of 0.61 instead of 1."""

FAST = dict(
    SMALL_BUDGET,
    total_steps=10_000_000,
    horizon=128,
    lr=1e-4,
    init_log_std=-1.5,
    log_std_floor=-2.0,
    shaping_fraction=5.0,
    action_bound_coef=1.0,
    save_every=80,
    fall_z_offset=-0.5,
    shaping="dense",
    approach_coef=100.0,
    push_coef=100.0,
    alive_bonus=0.5,
    opponents="still=0.7,latest=0.1,history=0.1,random=0.1",
    features="egocentric",
)
"""``make train``'s recipe for a laptop's 10M steps: updates of 2,048 steps at the paper's step size, a low
initial action noise (std 0.22) with a floor (0.14), a flipped ant loses (fall offset -0.5), the dense
shaping (approach and push at 100 per metre, survival 0.5 per step), mostly still opponents with some
latest, history and random ones, egocentric inputs, the bound loss, and alpha falling slowly (0.8 at the
end). Why each, with the screens and the ablation that chose them: docs/learning.md."""


SELFPLAY = dict(
    FAST,
    opponents="latest=0.5,history=0.5",
    shaping_fraction=0.8,
    value_streams="split",
    zero_sum_shaping=True,
    save_every=40,
)
"""Self-play alone, the study's recipe: ``fast``'s network, noise, bound loss, reward scaling and dense
terms, but seat 1 is the current policy in half the games and one of the run's own snapshots (uniform
over all of them) in the other half, never a scripted opponent; alpha falls from 1 to 0 over the first
80 % of the budget, so the last fifth optimises winning alone; the value head predicts the main
reward's return and the shaping's apart; the dense terms are paid zero-sum (own minus the opponent's);
a snapshot every 40 updates (81,920 steps). The screens that chose it: docs/learning.md."""


SETTINGS = {"paper": {}, "small-budget": SMALL_BUDGET, "fast": FAST, "selfplay": SELFPLAY}
"""Named presets applied on top of the algorithm's paper preset; flags given on the command line win."""


def preset(algo: str, settings: str = "paper") -> dict:
    """The overrides of ``TrainConfig`` for ``algo``: its paper column, then the named ``settings``."""
    if algo not in PAPER:
        raise ValueError(f"--algo must be one of {', '.join(PAPER)}, got {algo!r}")
    if settings not in SETTINGS:
        raise ValueError(f"--settings must be one of {', '.join(SETTINGS)}, got {settings!r}")
    return dict(algo=algo, **PAPER[algo], **SETTINGS[settings])
