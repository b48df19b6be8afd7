"""Control steps per second of the sumo-ant scene: bare physics, PettingZoo form, batched form.

Everything runs in this one process, pinned to one core, in interleaved rounds, timed by the CPU time
of this process (``time.process_time``: other processes sharing the core do not count); the figure of
each form is its median over the rounds, and each is printed as a ratio of the bare physics
rate measured in the same run. Bare physics is what any form must do per control step: five
``mj_step`` and one ``mj_rnePostConstraint`` on the compiled scene. Games last at most
``--max-cycles`` steps under uniform random actions; the bare loop restarts from a reset
state as often, so all forms simulate the same kind of motion.

    python bench/env_throughput.py [--steps 3000] [--rounds 3] [--core 0]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import mujoco
import numpy as np

from envs import scene, sumo_ant_v0
from envs.vector import SumoAntVectorEnv


def bare_physics(steps: int, actions: np.ndarray, max_cycles: int) -> float:
    env = sumo_ant_v0.parallel_env()
    env.reset(seed=0)
    model, data = env.model, env.data
    sig = mujoco.mjtState.mjSTATE_INTEGRATION
    start_state = np.zeros(mujoco.mj_stateSize(model, sig))
    mujoco.mj_getState(model, data, start_state, sig)
    begin = time.process_time()
    for t in range(steps):
        if t % max_cycles == 0:
            mujoco.mj_setState(model, data, start_state, sig)
        data.ctrl[:] = actions[t % len(actions)].reshape(-1)
        mujoco.mj_step(model, data, nstep=scene.FRAME_SKIP)
        mujoco.mj_rnePostConstraint(model, data)
    return steps / (time.process_time() - begin)


def pettingzoo_form(steps: int, actions: np.ndarray, max_cycles: int) -> float:
    env = sumo_ant_v0.parallel_env(max_cycles=max_cycles)
    env.reset(seed=0)
    begin = time.process_time()
    for t in range(steps):
        if not env.agents:
            env.reset()
        a = actions[t % len(actions)]
        env.step({"ant_0": a[0], "ant_1": a[1]})
    return steps / (time.process_time() - begin)


def batched_form(steps: int, actions: np.ndarray, max_cycles: int, num_games: int) -> float:
    env = SumoAntVectorEnv(num_games, max_cycles=max_cycles)
    env.reset(seed=0)
    batches = max(1, steps // num_games)
    stacked = [actions[(np.arange(num_games) + b * num_games) % len(actions)] for b in range(64)]
    begin = time.process_time()
    for b in range(batches):
        env.step(stacked[b % 64])
    return batches * num_games / (time.process_time() - begin)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=3000, help="control steps per form and round")
    parser.add_argument("--rounds", type=int, default=3, help="interleaved rounds; the median is reported")
    parser.add_argument("--max-cycles", type=int, default=100, help="game length limit")
    parser.add_argument("--core", type=int, default=0, help="CPU core to pin to (-1: no pinning)")
    args = parser.parse_args()
    for name in ("steps", "rounds", "max_cycles"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.core >= 0:
        os.sched_setaffinity(0, {args.core})
    actions = np.random.default_rng(0).uniform(-1, 1, size=(4096, 2, 8))
    forms = {
        "bare physics (5 mj_step + mj_rnePostConstraint)": lambda: bare_physics(args.steps, actions, args.max_cycles),
        "PettingZoo parallel_env": lambda: pettingzoo_form(args.steps, actions, args.max_cycles),
        "batched, M = 8": lambda: batched_form(args.steps, actions, args.max_cycles, 8),
        "batched, M = 16": lambda: batched_form(args.steps, actions, args.max_cycles, 16),
    }
    for run in forms.values():  # warm-up: compile, caches
        run()
    rates = {name: [] for name in forms}
    for _ in range(args.rounds):
        for name, run in forms.items():
            rates[name].append(run())
    medians = {name: statistics.median(r) for name, r in rates.items()}
    bare = medians[next(iter(forms))]
    pinned = f"core {args.core}" if args.core >= 0 else "unpinned"
    print(f"sumo-ant control steps per second ({pinned}, {args.steps} steps x {args.rounds} rounds, median)")
    print(f"{'form':<50} {'steps/s':>10} {'ratio to bare':>14}")
    for name, rate in medians.items():
        print(f"{name:<50} {rate:>10.0f} {rate / bare:>14.3f}")


if __name__ == "__main__":
    main()
