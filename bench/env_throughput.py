"""Control steps per second of the sumo-ant scene: bare physics, PettingZoo form, batched form.

Everything runs in this one process, pinned to one core, in interleaved rounds, timed by the CPU time
of this process (``time.process_time``: other processes sharing the core do not count). Each round
times the bare physics, then every form; a form's figure is the median over the rounds of its ratio to
the bare rate of its own round (neighbours in time: the machine's speed drifts within a minute), with
the lowest and highest of those ratios beside it. Bare physics is what any form must do per control step: five
``mj_step`` and one ``mj_rnePostConstraint`` on the compiled scene. Games last at most
``--max-cycles`` steps under uniform random actions; the bare loop restarts from a reset
state as often, so all forms simulate the same kind of motion.

With ``--outside-physics`` it times instead what each form costs beside the physics: MuJoCo's step is
replaced by nothing (the games stand still), and it prints CPU microseconds per control step of one game,
the lowest over the rounds (what the rules, observations, checks and the API cost with hot caches).

    python bench/env_throughput.py [--steps 1500] [--rounds 9] [--core 0] [--outside-physics]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from unittest import mock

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


def env_forms(args, actions: np.ndarray) -> dict:
    """The environment's forms by name, each a call returning its control steps per second (of one game)."""
    return {
        "PettingZoo parallel_env": lambda: pettingzoo_form(args.steps, actions, args.max_cycles),
        "batched, M = 8": lambda: batched_form(args.steps, actions, args.max_cycles, 8),
        "batched, M = 16": lambda: batched_form(args.steps, actions, args.max_cycles, 16),
    }


def outside_physics(args, actions: np.ndarray) -> None:
    """Microseconds of CPU per control step of one game spent outside ``mj_step``, lowest over the rounds."""
    forms = env_forms(args, actions)
    with mock.patch.object(mujoco, "mj_step", lambda *_, **__: None):
        for run in forms.values():  # warm-up
            run()
        best = {name: min(1e6 / run() for _ in range(args.rounds)) for name, run in forms.items()}
    print(f"CPU per control step outside the physics (mj_step replaced by nothing; lowest of {args.rounds} rounds)")
    for name, micros in best.items():
        print(f"{name + ' (per game)':<50} {micros:>8.1f} us")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=1500, help="control steps per form and round")
    parser.add_argument("--rounds", type=int, default=9, help="interleaved rounds; the median ratio is reported")
    parser.add_argument("--max-cycles", type=int, default=100, help="game length limit")
    parser.add_argument("--core", type=int, default=0, help="CPU core to pin to (-1: no pinning)")
    parser.add_argument(
        "--outside-physics", action="store_true", help="time each form with MuJoCo's step replaced by nothing"
    )
    args = parser.parse_args()
    for name in ("steps", "rounds", "max_cycles"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.core >= 0:
        os.sched_setaffinity(0, {args.core})
    actions = np.random.default_rng(0).uniform(-1, 1, size=(4096, 2, 8))
    if args.outside_physics:
        outside_physics(args, actions)
        return
    forms = {
        "bare physics (5 mj_step + mj_rnePostConstraint)": lambda: bare_physics(args.steps, actions, args.max_cycles),
        **env_forms(args, actions),
    }
    for run in forms.values():  # warm-up: compile, caches
        run()
    # Each round times every form right after the bare physics and keeps its ratio to that round's bare rate:
    # this machine's speed drifts within a minute, and a ratio of neighbours in time is what stays put.
    rates = {name: [] for name in forms}
    for _ in range(args.rounds):
        for name, run in forms.items():
            rates[name].append(run())
    bare_name = next(iter(forms))
    ratios = {name: [r / b for r, b in zip(rates[name], rates[bare_name])] for name in forms}
    pinned = f"core {args.core}" if args.core >= 0 else "unpinned"
    print(f"sumo-ant control steps per second ({pinned}, {args.steps} steps x {args.rounds} rounds)")
    print(f"{'form':<50} {'steps/s':>10} {'ratio to bare':>14}   {'ratios of the rounds (min-max)':>30}")
    for name in forms:
        low, high = min(ratios[name]), max(ratios[name])
        print(
            f"{name:<50} {statistics.median(rates[name]):>10.0f} {statistics.median(ratios[name]):>14.3f}"
            f"   {low:>14.3f} - {high:.3f}"
        )


if __name__ == "__main__":
    main()
