"""How a final's score against ``still`` depends on the noise of its actions: the mean, then sampled at set stds.

Each run's final snapshot plays ``still`` (``--games`` games of ``--max-steps`` steps, the run's own fall rule,
the matches' seed, as ``python -m league.tournament --run RUN --opponent still`` plays it) with its mean action,
then sampling its actions with every action's log-std set to each of ``--log-stds`` in turn (whatever the
snapshot's own log-std and floor). Prints a row per log-std, a column per run: score, won / drawn (frozen) / lost.
It tells whether the exploration noise, rather than the mean policy, is what walks up and pushes: a final that
scores more the more it is shaken stands on its own.

    python bench/action_noise.py --league league/study2 --runs pc-seed3,pc-seed2 --log-stds=-4,-3,-2,-1.5,-1
"""

from __future__ import annotations

import argparse

import torch

from agent.networks import NO_LOG_STD_FLOOR
from league.match import PlayerSpec, load_player, load_policy, play_match
from league.store import LeagueStore, run_config_value


def shaken(policy, log_std: float):
    """``policy`` (a copy) sampling its actions with every log-std ``log_std``."""
    player = policy.copy()
    with torch.no_grad():
        player.cascade.log_std_floor = NO_LOG_STD_FLOOR
        player.cascade.log_std.fill_(log_std)
    return player.playing(stochastic=True)


def cell(result) -> str:
    return f"{result.score:.2f} {result.wins}/{result.draws} ({result.frozen_draws})/{result.losses}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--league", default="league/study2")
    parser.add_argument("--runs", default="pc-seed3,pc-seed2", help="comma-separated runs (their final snapshots)")
    parser.add_argument("--log-stds", default="-4,-3,-2,-1.5,-1", help="comma-separated log-stds to sample with")
    parser.add_argument("--games", type=int, default=30)
    parser.add_argument("--max-steps", type=int, default=500)
    args = parser.parse_args()
    store = LeagueStore(args.league)
    runs = [run for run in args.runs.split(",") if run]
    try:
        log_stds = [float(x) for x in args.log_stds.split(",") if x]
    except ValueError:
        parser.error(f"--log-stds must be numbers, got {args.log_stds!r}")
    missing = [run for run in runs if not store.has_run(run)]
    if missing or not runs:
        parser.error(f"--runs {args.runs!r}: not in {args.league} ({', '.join(missing) or 'none given'})")
    still = load_player(None, PlayerSpec("still"))
    finals = {run: load_policy(store, run) for run in runs}
    falls = {run: run_config_value(store.read_run_config(run), "fall_z_offset") for run in runs}

    def play(run: str, player) -> str:
        result = play_match(player, still, games=args.games, max_steps=args.max_steps, fall_z_offset=falls[run])
        return cell(result)

    print(f"{args.games} games of {args.max_steps} steps against still; cells: score won/drawn (frozen)/lost")
    print("| actions | " + " | ".join(f"{run}@{finals[run].step}" for run in runs) + " |")
    print("| --- | " + " | ".join("---" for _ in runs) + " |")
    print("| the mean | " + " | ".join(play(run, finals[run]) for run in runs) + " |", flush=True)
    for log_std in log_stds:
        row = " | ".join(play(run, shaken(finals[run], log_std)) for run in runs)
        print(f"| sampled, log-std {log_std:g} (std {torch.tensor(log_std).exp():.3f}) | {row} |", flush=True)


if __name__ == "__main__":
    main()
