"""Time of one learner update on a paper-sized batch, and the trainer's sampling rate.

Prints, from one run in this process:
- the time of one full update (131,072 samples, 6 epochs x 32 minibatches) for ``pc`` (8 policies)
  and ``clip`` (1 policy), and their ratio; the old distributions of every cascade level, which
  the collector computes at the end of a batch, are timed with the update; each learner's first
  update (which compiles its loss, ``--compile``) is not timed; ``pc``'s update again with the loss
  in eager PyTorch (``--no-compile``), and the ratio;
- the trainer's sampling rate (``RolloutCollector`` with 16 games, both seats acted by the policy,
  one torch thread as in a rollout worker) next to the batched environment's bare rate
  (``SumoAntVectorEnv(16)`` under random actions); the physics' speed depends on the actions (ants
  standing still, as ``fast``'s still opponents do, step slower than ants under random actions), so
  it also prints the share of the trainer's time spent inside the env's ``step`` on its own
  actions: what the collector itself costs, whatever the games;
- the update's share of the time needed to collect its batch at that sampling rate.

Goals: the update takes <= 15 % of the time to collect its batch (fast; paper: <= 5 %); sampling >= 0.92 of bare.

While sampling, history opponents play snapshots of a pool of ``--history-pool`` of them (40: a run
after 40 saves), as a run's do once it has saved some.

``--settings fast`` times the ``fast`` preset instead (its batch of 2,048 samples unless ``--samples``
says otherwise, its inputs and opponents): 192 minibatches of 64 samples, where the update's cost is
mostly per-step overhead.

    python bench/learner_update.py [--settings paper|fast] [--samples 131072] [--sampling-steps 512]
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np
import torch

from envs.game import ACTION_SIZE
from envs.vector import SumoAntVectorEnv
from selfplay.batch import Batch
from selfplay.learner import Learner
from selfplay.presets import SETTINGS, preset
from selfplay.rollout import CollectorSettings, RolloutCollector


def synthetic_batch(learner: Learner, samples: int, streams: int, rng: np.random.Generator) -> tuple[Batch, float]:
    """A batch shaped like a real one (T x 16 streams); returns it and the seconds spent on old distributions."""
    steps = samples // streams
    inputs = learner.normaliser.mean.shape[0]  # the policy's input: the observation, or it with features
    obs = rng.normal(size=(steps, streams, inputs)).astype(np.float32)
    begin = time.perf_counter()
    old_mean, old_log_std = learner.policy.distributions(obs.reshape(-1, inputs))
    seconds = time.perf_counter() - begin
    streams_shape = (streams,) if learner.policy.cascade.value_outputs == 1 else (streams, 2)  # split: main, shaping
    batch = Batch(
        obs=obs,
        actions=rng.normal(size=(steps, streams, ACTION_SIZE)).astype(np.float32),
        log_probs=rng.normal(-11, 1, size=(steps, streams)).astype(np.float32),
        values=rng.normal(size=(steps, *streams_shape)).astype(np.float32),
        rewards=rng.normal(size=(steps, streams)),
        main_rewards=np.zeros((steps, streams)),
        shaping_rewards=np.zeros((steps, streams)),
        dones=rng.random((steps, streams)) < 0.005,
        last_values=np.zeros(streams_shape),
        old_mean=old_mean.reshape(old_mean.shape[0], steps, streams, ACTION_SIZE),
        old_log_std=old_log_std,
        alpha=np.full(steps, 0.5),
    )
    return batch, seconds


def time_update(algo: str, samples: int, settings: str, compiled: bool = True) -> float:
    """Seconds of one update of ``samples`` synthetic samples (its second: the first compiles the loss);
    ``compiled=False``: the loss in eager PyTorch (``--no-compile``)."""
    config = preset(algo, settings).replace(compile=compiled)
    torch.manual_seed(0)
    learner = Learner(config)
    batch, old_seconds = synthetic_batch(learner, samples, 16, np.random.default_rng(0))
    learner.update(batch)  # the first update compiles (once per learner process): not what is timed
    begin = time.perf_counter()
    learner.update(batch)
    return old_seconds + time.perf_counter() - begin


def bare_batched_rate(steps: int) -> float:
    env = SumoAntVectorEnv(16, max_cycles=500)
    env.reset(seed=0)
    actions = np.random.default_rng(0).normal(size=(64, 16, 2, ACTION_SIZE))
    begin = time.perf_counter()
    for t in range(steps):
        env.step(actions[t % 64])
    return steps * 16 / (time.perf_counter() - begin)


def trainer_sampling_rate(steps: int, settings_name: str, pool: int = 0) -> tuple[float, float]:
    """One rollout worker's rate, as a worker runs (one torch thread: a worker has one core), and the share
    of its time inside the batched env's ``step`` (physics and rules: the rest is the collector's own)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _sampling_rate(steps, settings_name, pool)
    finally:
        torch.set_num_threads(threads)


def _sampling_rate(steps: int, settings_name: str, pool: int) -> tuple[float, float]:
    config = preset("pc", settings_name)
    learner = Learner(config)
    settings = dataclasses.replace(
        CollectorSettings.from_config(config), horizon=steps, learn_from="seat0", run_games=16
    )
    env = SumoAntVectorEnv(16, max_cycles=500)
    inside = [0.0]
    step = env.step

    def timed_step(actions):
        begin = time.perf_counter()
        result = step(actions)
        inside[0] += time.perf_counter() - begin
        return result

    env.step = timed_step
    collector = RolloutCollector(env, settings)
    generator = torch.Generator().manual_seed(1)
    for _ in range(pool):  # snapshots unlike each other and the learner's: history games as a run plays them
        snapshot = learner.policy.copy()
        with torch.no_grad():
            for parameter in snapshot.cascade.parameters():
                parameter.add_(0.05 * torch.randn(parameter.shape, generator=generator))
        collector.pool.add(snapshot)
    collector.reset(seed=0)
    begin = time.perf_counter()
    collector.collect(learner.policy, 0, torch.Generator().manual_seed(0))
    seconds = time.perf_counter() - begin
    return steps * 16 / seconds, inside[0] / seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument(
        "--settings",
        choices=sorted(SETTINGS),
        default="paper",
        help="the preset timed (on top of each algorithm's paper column)",
    )
    parser.add_argument(
        "--samples",
        type=int,
        default=None,
        help="samples per update, a multiple of 512 (default: the preset's batch; paper: 131,072)",
    )
    parser.add_argument("--sampling-steps", type=int, default=512, help="control steps of 16 games to time sampling")
    parser.add_argument(
        "--history-pool",
        type=int,
        default=40,
        help="snapshots in the history pool while sampling (a run's pool after 40 saves; 0: none, history "
        "games fall back to the current policy)",
    )
    args = parser.parse_args()
    if args.samples is None:
        args.samples = 16 * 8192 if args.settings == "paper" else preset("pc", args.settings).recipe.batch_steps
    if args.samples < 512 or args.samples % 512:
        parser.error(f"--samples must be a positive multiple of 512, got {args.samples}")
    if args.sampling_steps < 8:
        parser.error(f"--sampling-steps must be >= 8, got {args.sampling_steps}")
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    bare = bare_batched_rate(args.sampling_steps)
    if args.history_pool < 0:
        parser.error(f"--history-pool must be >= 0, got {args.history_pool}")
    sampling, env_share = trainer_sampling_rate(args.sampling_steps, args.settings, args.history_pool)
    bare_after = bare_batched_rate(args.sampling_steps)
    bare = (bare + bare_after) / 2  # measured before and after, against drift of the machine's load
    pc = time_update("pc", args.samples, args.settings)
    pc_eager = time_update("pc", args.samples, args.settings, compiled=False)
    pc_again = time_update("pc", args.samples, args.settings)
    pc = (pc + pc_again) / 2  # around the eager one, against drift
    clip = time_update("clip", args.samples, args.settings)
    collect_seconds = args.samples / sampling
    minibatches = preset("pc", args.settings).recipe.minibatches
    print(
        f"settings {args.settings}: update of {args.samples:,} samples ({minibatches} minibatches per epoch), "
        f"{torch.get_num_threads()} torch threads:"
    )
    print(f"  pc (8 policies)   {pc:8.2f} s")
    print(f"  pc, eager loss    {pc_eager:8.2f} s   compiled / eager {pc / pc_eager:.2f}")
    print(f"  clip (1 policy)   {clip:8.2f} s")
    print(f"  pc / clip         {pc / clip:8.2f}")
    print(f"sampling, 16 games, a history pool of {args.history_pool} snapshots:")
    print(f"  batched env, random actions  {bare:8.0f} steps/s")
    print(f"  trainer (policy acts)        {sampling:8.0f} steps/s   ratio {sampling / bare:.3f}")
    print(f"  the env's share of the trainer's time (its own step, the same actions)   {env_share:.3f}")
    print(f"collecting {args.samples:,} samples at the trainer's rate: {collect_seconds:.1f} s")
    print(f"  pc update / collection       {pc / collect_seconds:8.3f}")
    print(f"  clip update / collection     {clip / collect_seconds:8.3f}")


if __name__ == "__main__":
    main()
