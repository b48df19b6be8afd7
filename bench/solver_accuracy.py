"""What lower solver iteration limits and another integrator would cost in accuracy, measured on the C backend.

    python bench/solver_accuracy.py [--games 64] [--steps 300] [--out results.json]

MuJoCo's constraint solver stops when it converges or at ``opt.iterations`` (line searches at
``opt.ls_iterations``); on a GPU the slowest of thousands of worlds sets every world's count, so an
explicit, lower limit is a candidate for the MuJoCo Warp path. For each setting below, the same
games (the same starts) play the same uniform random actions, each until its first game ends
(``active``: no reset), against the scene as it is (RK4, limits 100 / 50). Printed per setting:
the share of games whose outcome and length equal the reference's (game by game: random-action games
are chaotic, so any change of the arithmetic, however small, ends some games otherwise), the median
and largest distance of the torsos from the reference's after 25 and 100 control steps (of the games
still playing in both), seat 0's outcome shares and the mean length with the largest gap from the
reference's shares in standard errors (what a change of the physics would show over many games),
and the largest number of solver iterations any step used. Measured figures, no assertion.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import mujoco
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from envs import scene  # noqa: E402
from envs.game import Outcome, SumoAntGames  # noqa: E402

SETTINGS = {
    "reference (RK4, 100 / 50)": {},
    "iterations 20 / 10": dict(iterations=20, ls_iterations=10),
    "iterations 10 / 5": dict(iterations=10, ls_iterations=5),
    "iterations 4 / 2": dict(iterations=4, ls_iterations=2),
    "iterations 2 / 1": dict(iterations=2, ls_iterations=1),
    "integrator implicitfast": dict(integrator=mujoco.mjtIntegrator.mjINT_IMPLICITFAST),
    "integrator Euler": dict(integrator=mujoco.mjtIntegrator.mjINT_EULER),
}
CHECKPOINTS = (25, 100)
OUTCOMES = (Outcome.WIN, Outcome.LOSS, Outcome.DRAW, Outcome.UNSTABLE, Outcome.NONE)
"""Seat 0's first game: NONE if it had not ended within ``--steps``."""


def play(options: dict, games: int, steps: int, seed: int):
    """Seat 0's outcome and the length of each game's first game, the torsos' (x, y) at every step (NaN once
    it ended) and the most solver iterations of any MuJoCo step."""
    model = scene.compile_scene()
    for name, value in options.items():
        setattr(model.opt, name, value)
    core = SumoAntGames(games, model=model)
    for g in range(games):
        core.reset_game(g, np.random.default_rng([seed, g]))
    rng = np.random.default_rng([seed, games])
    outcome = np.zeros(games, dtype=np.int8)
    length = np.zeros(games, dtype=np.int64)
    xy = np.full((steps, games, 2, 2), np.nan)
    most_iterations = 0
    for t in range(steps):
        active = outcome == Outcome.NONE
        if not active.any():
            break
        result = core.step(rng.uniform(-1.0, 1.0, size=(games, 2, 8)), active=active)
        most_iterations = max(
            most_iterations, max(int(core.datas[g].solver_niter.max()) for g in np.flatnonzero(active))
        )
        xy[t, active] = core._xy[active]
        ended = active & result.terminated
        outcome[ended] = result.outcome[ended, 0]
        length[ended] = result.episode_length[ended]
    return outcome, length, xy, most_iterations


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--games", type=int, default=64)
    parser.add_argument("--steps", type=int, default=300, help="control steps at most per game")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="", help="also write the figures to this JSON file")
    args = parser.parse_args()
    if args.games < 1 or args.steps < max(CHECKPOINTS):
        parser.error(f"--games must be >= 1 and --steps >= {max(CHECKPOINTS)}")
    reference = None
    rows = {}
    print(f"{args.games} games, at most {args.steps} control steps each, uniform random actions, seed {args.seed}")
    header = " ".join(f"{'dist@' + str(c) + ' med/max':>17}" for c in CHECKPOINTS)
    shares = " ".join(o.name.lower()[:4] for o in OUTCOMES)
    print(f"{'setting':28} {'same end':>9} {header}  iterations  {shares}  gap (SE)")
    for name, options in SETTINGS.items():
        outcome, length, xy, iterations = play(options, args.games, args.steps, args.seed)
        if reference is None:
            reference = (outcome, length, xy)
        same = float(np.mean((outcome == reference[0]) & (length == reference[1])))
        distances = {}
        for c in CHECKPOINTS:
            gap = np.linalg.norm(xy[c - 1] - reference[2][c - 1], axis=-1).max(axis=-1)  # the farther of the two ants
            gap = gap[np.isfinite(gap)]
            distances[c] = (float(np.median(gap)), float(gap.max())) if len(gap) else (float("nan"), float("nan"))
        shares = {o.name.lower(): float(np.mean(outcome == o)) for o in OUTCOMES}
        reference_shares = {o.name.lower(): float(np.mean(reference[0] == o)) for o in OUTCOMES}
        gap = max(
            abs(shares[k] - reference_shares[k])
            / max(
                np.sqrt((shares[k] * (1 - shares[k]) + reference_shares[k] * (1 - reference_shares[k])) / args.games),
                1e-12,
            )
            for k in shares
        )
        rows[name] = {
            "same_end": same,
            "distance": distances,
            "shares": shares,
            "mean_length": float(length[outcome != Outcome.NONE].mean()) if (outcome != Outcome.NONE).any() else None,
            "largest_share_gap_standard_errors": float(gap),
            "most_solver_iterations": iterations,
        }
        cells = " ".join(f"{distances[c][0]:8.2e}/{distances[c][1]:8.2e}" for c in CHECKPOINTS)
        share_text = " ".join(f"{shares[k]:.2f}" for k in shares)
        print(f"{name:28} {same:9.3f} {cells}  {iterations:10d}  {share_text}  {gap:5.1f}", flush=True)
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"games": args.games, "steps": args.steps, "seed": args.seed, "settings": rows}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
