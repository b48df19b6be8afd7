"""Environment steps per second through Ray, against one worker alone and the bare batched env.

Prints, from one run on this machine (all on the same cores):
- the batched environment's bare rate (``SumoAntVectorEnv`` of one worker's share of the games,
  random actions, in this process);
- one ``RolloutWorker`` alone, in this process (the policy acting, both seats);
- ``--num-workers`` Ray workers collecting together (``RaySampler``), and their speed-up over one;
- the whole training loop through Ray (sampling plus updates), synchronous, with Ray's share of an
  iteration: the time that is neither physics nor learning, i.e. the driver's wall time minus
  what the workers and the learner measured inside themselves (transfers, scheduling);
- the same loop with ``--overlap``: an iteration's time against the sampling time alone;
- with more than one worker, the ``--overlap`` loop again with one worker playing all the games:
  which of the two trains faster when the learner's update is as long as a collection (``--settings
  fast`` on 2 cores, where a second worker takes the learner's core).

Goals: 2 workers >= 1.8 x one worker; Ray's share < 5 %; with --overlap an iteration <= 1.1 x
the sampling time alone.

    python bench/distributed_throughput.py [--settings paper] [--num-envs 16] [--num-workers 2] [--horizon 512] [--updates 4]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time

import numpy as np
import ray
import torch

from envs.vector import SumoAntVectorEnv
from selfplay.config import TrainConfig
from selfplay.distributed import RayLearner, RaySampler, ray_backend
from selfplay.learner import Learner
from selfplay.presets import SETTINGS, preset
from selfplay.rollout import RolloutWorker
from selfplay.trainer import Trainer


def bare_rate(num_games: int, steps: int) -> float:
    env = SumoAntVectorEnv(num_games)
    env.reset(seed=0)
    actions = np.random.default_rng(0).normal(size=(64, num_games, 2, 8))
    begin = time.perf_counter()
    for t in range(steps):
        env.step(actions[t % 64])
    return steps * num_games / (time.perf_counter() - begin)


def one_worker_rate(config: TrainConfig, num_games: int) -> float:
    torch.set_num_threads(1)
    worker = RolloutWorker(config, 0, 0, num_games)
    weights = Learner(config).weights()
    worker.collect(weights, 0)  # warm-up
    begin = time.perf_counter()
    worker.collect(weights, 0)
    return config.recipe.horizon * num_games / (time.perf_counter() - begin)


def ray_workers_rate(config: TrainConfig, rounds: int) -> float:
    sampler, learner = RaySampler(config), RayLearner(config)
    try:
        sampler.gather(sampler.submit(learner.weights(), 0))  # warm-up: actors started, weights shipped
        times = []
        for _ in range(rounds):
            begin = time.perf_counter()
            sampler.gather(sampler.submit(learner.weights(), 0))
            times.append(time.perf_counter() - begin)
    finally:
        sampler.close()
        learner.close()
    return config.recipe.batch_steps / statistics.median(times)


def overlap_steps_per_second(config: TrainConfig) -> tuple[float, float]:
    """The ``--overlap`` loop's env steps per second (median iteration after the first) and that iteration's seconds."""
    ends = [t for _, t in training_loop(config.replace(overlap=True))]
    iteration = statistics.median(np.diff(ends))
    return config.recipe.batch_steps / iteration, iteration


def training_loop(config: TrainConfig) -> list:
    with tempfile.TemporaryDirectory() as league:
        trainer = Trainer(config.replace(league=league), backend=ray_backend)
        reports = []
        try:
            trainer.run(on_update=lambda report, path: reports.append((report, time.perf_counter())))
        finally:
            trainer.close()
    return reports


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algo", default="pc", help="algorithm of the training loop")
    parser.add_argument(
        "--settings",
        default="paper",
        choices=list(SETTINGS),
        help="named preset on top of the algorithm's (fast: a short horizon, the update as long as a collection)",
    )
    parser.add_argument("--num-envs", type=int, default=16)
    parser.add_argument("--num-workers", type=int, default=2)
    parser.add_argument(
        "--horizon",
        type=int,
        default=None,
        help="control steps per game per update (default: the settings' own, else 512)",
    )
    parser.add_argument("--updates", type=int, default=4, help="updates of each training loop (the first is warm-up)")
    args = parser.parse_args()
    if args.updates < 2:
        parser.error(f"--updates must be >= 2 (the first is a warm-up), got {args.updates}")
    chosen = preset(args.algo, args.settings)
    horizon = args.horizon or (chosen.recipe.horizon if args.settings != "paper" else 512)
    config = chosen.replace(
        num_envs=args.num_envs,
        num_workers=args.num_workers,
        horizon=horizon,
        total_steps=args.updates * args.num_envs * horizon,
        save_every=10**9,
        quiet=True,
    ).validate()
    share = args.num_envs // args.num_workers
    ray.init(num_cpus=args.num_workers, include_dashboard=False, log_to_driver=False)
    bare = bare_rate(share, horizon)
    single = one_worker_rate(config, share)
    together = ray_workers_rate(config, rounds=2)
    sync = training_loop(config)
    overlap_rate, overlap_iteration = overlap_steps_per_second(config)
    if args.num_workers > 1:
        one_worker_overlap, _ = overlap_steps_per_second(config.replace(num_workers=1))
    bare_after = bare_rate(share, horizon)
    bare = (bare + bare_after) / 2
    ray.shutdown()

    steady = [r for r, _ in sync[1:]]
    wall = sum(r.collect_seconds + r.update_seconds for r in steady)
    inside = sum(r.worker_seconds + r.learner.update_seconds for r in steady)
    sync_rate = config.recipe.batch_steps * len(steady) / wall
    sampling_alone = config.recipe.batch_steps / together
    print(
        f"{args.num_envs} games, {args.num_workers} workers ({share} games each), horizon {horizon}, "
        f"{args.algo} ({config.algo.num_policies} policies), settings {args.settings}, {config.recipe.batch_steps:,} steps per update"
    )
    print(f"{'':44} {'steps/s':>9} {'/ bare':>8} {'/ bare x workers':>17}")
    rows = [
        ("batched env, bare (one core)", bare),
        ("one worker alone (policy acting)", single),
        (f"{args.num_workers} workers through Ray", together),
        ("training loop through Ray (sync)", sync_rate),
        ("training loop through Ray (--overlap)", overlap_rate),
    ]
    if args.num_workers > 1:
        rows.append((f"the same, 1 worker playing all {args.num_envs} games", one_worker_overlap))
    for name, rate in rows:
        print(f"{name:44} {rate:9.0f} {rate / bare:8.3f} {rate / (bare * args.num_workers):17.3f}")
    print(f"{args.num_workers} workers / one worker:            {together / single:6.2f}   (goal >= 1.8)")
    print(
        f"Ray's share of a sync iteration:          {(wall - inside) / wall:6.1%}   (goal < 5 %)"
        f"   [wall {wall / len(steady):.2f} s, inside workers + learner {inside / len(steady):.2f} s]"
    )
    print(
        f"--overlap iteration / sampling alone:     {overlap_iteration / sampling_alone:6.2f}   (goal <= 1.1)"
        f"   [{overlap_iteration:.2f} s vs {sampling_alone:.2f} s]"
    )
    if args.num_workers > 1:
        print(
            f"--overlap, 1 worker / {args.num_workers} workers:        {one_worker_overlap / overlap_rate:6.2f}"
            f"   (above 1: one worker beside the learner trains faster)"
        )


if __name__ == "__main__":
    main()
