"""Game-steps per second of a tournament, locally and on Ray, against the batched env's bare rate.

A vs-history tournament of a run of random-network snapshots (made here, in a temporary league):
each match plays ``--games`` games at once (one forward pass per side for all of them). Prints
control steps of games per second of the tournament in this process and as Ray tasks (one per
match, spread over ``--cpus`` cores), each as a ratio to the bare rate of a ``SumoAntVectorEnv``
of the same number of games on the same workload (x the cores for Ray). Goal: >= 0.85.

    python bench/tournament_throughput.py [--games 30] [--max-steps 300] [--history 4] [--cpus 2]
"""

from __future__ import annotations

import argparse
import tempfile
import time

import numpy as np
import ray
import torch

from envs.vector import SumoAntVectorEnv
from league.store import LeagueStore
from league.tournament import plan_vs_history, play_tournament
from selfplay.learner import Learner
from selfplay.presets import preset


def bare_rate(num_games: int, steps: int, max_steps: int) -> float:
    """The batched env on the same workload: near-still ants (the snapshots' untrained networks act
    with means close to 0, so zero actions), games of the same length."""
    env = SumoAntVectorEnv(num_games, max_cycles=max_steps)
    env.reset(seed=0)
    actions = np.zeros((num_games, 2, 8))
    begin = time.perf_counter()
    for _ in range(steps):
        env.step(actions)
    return steps * num_games / (time.perf_counter() - begin)


def make_history(store: LeagueStore, snapshots: int) -> None:
    config = preset("pc").replace(run_id="bench")
    store.write_run_config("bench", config.to_dict())
    for i in range(snapshots):
        torch.manual_seed(i)
        learner = Learner(config)
        store.save_snapshot(
            "bench",
            (i + 1) * 1000,
            learner.weights(),
            dict(learner.model_metadata(), algo="pc", config=config.to_dict(), step=(i + 1) * 1000),
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--games", type=int, default=30)
    parser.add_argument("--max-steps", type=int, default=300)
    parser.add_argument("--history", type=int, default=4, help="earlier snapshots played against")
    parser.add_argument("--cpus", type=int, default=2, help="Ray cores for the matches")
    args = parser.parse_args()
    if min(args.games, args.max_steps, args.history, args.cpus) < 1:
        parser.error("every argument must be >= 1")
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as folder:
        store = LeagueStore(folder)
        make_history(store, args.history + 1)
        plan = plan_vs_history(store, "bench", games=args.games, max_steps=args.max_steps, seed=0)
        bare = bare_rate(args.games, args.max_steps, args.max_steps)
        begin = time.perf_counter()
        local = play_tournament(store, plan, progress=False)
        local_seconds = time.perf_counter() - begin
        ray.init(num_cpus=args.cpus, include_dashboard=False, log_to_driver=False)
        play_tournament(store, plan_vs_history(store, "bench", games=2, max_steps=5), use_ray=True, progress=False)
        begin = time.perf_counter()
        distributed = play_tournament(store, plan, use_ray=True, progress=False)
        ray_seconds = time.perf_counter() - begin
        ray.shutdown()
        bare = (bare + bare_rate(args.games, args.max_steps, args.max_steps)) / 2
    steps = sum(r.steps for r in local)
    assert steps == sum(r.steps for r in distributed)
    local_rate, ray_rate = steps / local_seconds, steps / ray_seconds
    print(
        f"vs-history tournament: {len(plan.pairings)} matches x {args.games} games, {args.max_steps}-step limit, "
        f"{steps:,} game-steps"
    )
    print(f"{'':36} {'steps/s':>9} {'ratio':>8}")
    print(f"{'batched env, bare (one core)':36} {bare:9.0f} {1.0:8.3f}   (same games, zero actions)")
    print(f"{'tournament, this process':36} {local_rate:9.0f} {local_rate / bare:8.3f}   (goal >= 0.85)")
    print(
        f"{f'tournament, Ray ({args.cpus} cores)':36} {ray_rate:9.0f} {ray_rate / (bare * args.cpus):8.3f}"
        f"   (per core; goal >= 0.85)"
    )


if __name__ == "__main__":
    main()
