"""How many of a run's decided self-play games the ants touched in: what ``--win-needs-contact`` would change.

``--win-needs-contact`` pays a training game's win only if the two ants touched during it (Bansal et al. 2018).
That changes the learner's reward only for the games that were decided without contact. This plays, for each
pair of a run's snapshots (``--pairs STEP:OPPONENT_STEP,...``), ``--games`` games of ``--max-steps`` steps with
sampled actions (as training games are played), seats alternated, the run's own fall rule, and prints how many
were decided (won or lost) and in how many of those the ants had touched by the end.

    python bench/contact_wins.py --league league/study2 --run pc-seed1 \\
        --pairs 1310720:655360,3031040:1966080,7864320:7372800,10000384:5079040
"""

from __future__ import annotations

import argparse

from league.match import PlayerSpec, load_player, one_torch_thread, play_match
from league.store import LeagueStore, run_config_value


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--league", default="league/study2")
    parser.add_argument("--run", default="pc-seed1")
    parser.add_argument("--pairs", default="1310720:655360,3031040:1966080,7864320:7372800,10000384:5079040")
    parser.add_argument("--games", type=int, default=40)
    parser.add_argument("--max-steps", type=int, default=500)
    args = parser.parse_args()
    pairs = [tuple(int(x) for x in pair.split(":")) for pair in args.pairs.split(",")]
    store = LeagueStore(args.league)
    fall_z_offset = float(run_config_value(store.read_run_config(args.run), "fall_z_offset", 0.0))
    print(
        f"{args.run}: {args.games} games of {args.max_steps} steps each, sampled actions, fall offset {fall_z_offset}"
    )
    print("| snapshot | opponent | decided | with contact |")
    print("| --- | --- | --- | --- |")
    with one_torch_thread():
        for step, opponent_step in pairs:
            player = load_player(store, PlayerSpec(args.run, step), stochastic=True)
            opponent = load_player(store, PlayerSpec(args.run, opponent_step), stochastic=True)
            result = play_match(
                player,
                opponent,
                games=args.games,
                max_steps=args.max_steps,
                fall_z_offset=fall_z_offset,
                track_contact=True,
            )
            decided = result.wins + result.losses
            print(f"| {step:,} | {opponent_step:,} | {decided} | {decided - result.decided_without_contact} |")


if __name__ == "__main__":
    main()
