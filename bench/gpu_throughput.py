"""Control steps per second of sumo-ant on MuJoCo Warp, as ratios to the C backend on all cores.

One run measures, for each number of games on the Warp device:

- physics alone: ctrl, five ``mj_step`` and one ``mj_rnePostConstraint`` for every world
  (``WarpSumoAntVectorEnv.physics_step``);
- the env with rules: ``WarpSumoAntVectorEnv.step`` (observations, rewards, ends of games and
  resets on the device), without and with the check of the action values;

each next to the C backend doing the same on every core of this machine at once (one process a
core, ``--c-games`` games each, the rates summed), measured in the same run. Then it plays
``--outcome-games`` games to their end under uniform random actions on both backends and prints
the distribution of outcomes and lengths side by side, with the standard error of each share.

    python bench/gpu_throughput.py                                  # one GPU: 1k, 4k and 16k games
    python bench/gpu_throughput.py --device cpu --small --games 8 32 --steps 10 --train-batch 256 \\
        --outcome-games 16 --max-cycles 40                          # Warp's CPU device (about 5 min)

- whole training: the PC preset's collect + update with the games, the policy, the batch and the
  learner on the device (``selfplay.device_rollout.DeviceRolloutWorker`` and ``Learner``), on
  batches of ``--train-batch`` steps (the paper's 131,072: a horizon of batch / games), next to
  the C backend's: every core collecting its share of the batch at once, then the same update on
  the CPU with a thread per core.
"""

from __future__ import annotations

import argparse
import math
import multiprocessing
import os
import time

import mujoco
import numpy as np
import torch

from envs import scene
from envs.game import Outcome
from envs.vector import SumoAntVectorEnv

SEAT0_OUTCOMES = (Outcome.WIN, Outcome.LOSS, Outcome.DRAW, Outcome.UNSTABLE)


# --- the C backend, one process a core -----------------------------------------------------
def _c_rate(job: tuple[str, int, int, int]) -> float:
    """Control steps per second of one process: ``kind`` 'physics' or 'env', on ``games`` games."""
    kind, games, steps, seed = job
    os.sched_setaffinity(0, {seed % os.cpu_count()})
    env = SumoAntVectorEnv(games, max_cycles=500)
    env.reset(seed=seed)
    actions = np.random.default_rng(seed).uniform(-1.0, 1.0, size=(16, games, 2, 8))
    model, datas = env.model, env.games.datas
    begin = time.perf_counter()
    for t in range(steps):
        if kind == "physics":
            for data, action in zip(datas, actions[t % 16]):
                data.ctrl[:] = action.reshape(-1)
                mujoco.mj_step(model, data, nstep=scene.FRAME_SKIP)
                mujoco.mj_rnePostConstraint(model, data)
        else:
            env.step(actions[t % 16])
    return games * steps / (time.perf_counter() - begin)


def training_config(games: int, batch: int, device: str = "cpu", backend: str = "mujoco", threads: int = 1):
    """The paper's PC preset on ``games`` games with a horizon of batch / games."""
    from selfplay.presets import preset

    horizon = max(1, batch // games)
    return (
        preset("pc")
        .replace(
            num_envs=games,
            horizon=horizon,
            total_steps=games * horizon * 1000,
            backend=backend,
            device=device,
            torch_threads=threads,
            quiet=True,
        )
        .validate()
    )


def _c_collect_rate(job: tuple[int, int, int]) -> float:
    """Env steps per second of one process collecting ``steps`` control steps of ``games`` games with PC's policy."""
    from selfplay.rollout import RolloutWorker

    games, steps, core = job
    os.sched_setaffinity(0, {core % os.cpu_count()})
    torch.set_num_threads(1)
    worker = RolloutWorker(training_config(games, games * steps), 0, core * games, games)
    weights = worker.policy.state_dict()
    worker.collect(weights, 0)  # warm-up
    begin = time.perf_counter()
    worker.collect(weights, 0)
    return games * steps / (time.perf_counter() - begin)


def _c_update_seconds(job: tuple[int, int]) -> float:
    """Seconds of one PC update on the CPU (``threads`` threads) of a batch of ``batch`` steps."""
    from learner_update import synthetic_batch  # bench/ is on the path of a bench run

    from selfplay.learner import Learner

    batch, threads = job
    torch.set_num_threads(threads)
    config = training_config(16, batch, threads=threads)
    learner = Learner(config)
    fake, _ = synthetic_batch(
        learner, config.recipe.num_envs * config.recipe.horizon, config.recipe.num_envs, np.random.default_rng(0)
    )
    begin = time.perf_counter()
    learner.update(fake)
    return time.perf_counter() - begin


def c_training_rate(pool, batch: int, c_games: int, cores: int) -> tuple[float, float, float]:
    """(env steps/s of whole training, of the collection, seconds of an update) on all cores."""
    steps = max(1, batch // (c_games * cores))
    collect = sum(pool.map(_c_collect_rate, [(c_games, steps, core) for core in range(cores)], chunksize=1))
    update = pool.apply(_c_update_seconds, ((batch, cores),))
    return batch / (batch / collect + update), collect, update


def c_all_cores(pool, kind: str, games: int, steps: int, cores: int) -> float:
    return sum(pool.map(_c_rate, [(kind, games, steps, core) for core in range(cores)], chunksize=1))


def _c_outcomes(job: tuple[int, int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Seat 0's outcome and the length of the first game of each of ``games`` games."""
    games, max_cycles, seed = job
    env = SumoAntVectorEnv(games, max_cycles=max_cycles)
    env.reset(seed=seed)
    rng = np.random.default_rng(seed + 1)
    outcome = np.zeros(games, dtype=np.int8)
    length = np.zeros(games, dtype=np.int64)
    while (outcome == Outcome.NONE).any():
        result = env.step(rng.uniform(-1.0, 1.0, size=(games, 2, 8)))
        first = result.terminated & (outcome == Outcome.NONE)
        outcome[first] = result.outcome[first, 0]
        length[first] = result.episode_length[first]
    return outcome, length


# --- the Warp backend ----------------------------------------------------------------------
def _synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def warp_rates(env, steps: int) -> dict[str, float]:
    device, m = env.device, env.num_games
    generator = torch.Generator(device=device).manual_seed(0)
    actions = [2.0 * torch.rand((m, 2, 8), generator=generator, device=device) - 1.0 for _ in range(16)]
    rates = {}
    for name, run in (("physics", env.physics_step), ("env", env.step), ("env_checked", env.step)):
        env.check_actions = name == "env_checked"
        env.reset(seed=0)
        for t in range(2):  # warm-up: first launches, graph uploads
            run(actions[t])
        _synchronize(device)
        begin = time.perf_counter()
        for t in range(steps):
            run(actions[t % 16])
        _synchronize(device)
        rates[name] = m * steps / (time.perf_counter() - begin)
    return rates


def warp_training(games: int, batch: int, device: torch.device, updates: int) -> tuple[float, float, float]:
    """(env steps/s of whole training, of the collection, seconds of an update) with everything on ``device``."""
    from selfplay.device_rollout import DeviceRolloutWorker
    from selfplay.learner import Learner

    config = training_config(games, batch, device=str(device.type), backend="warp")
    torch.set_num_threads(
        config.cluster.torch_threads
    )  # as the trainer does: on a busy CPU more threads spin, not work
    torch.manual_seed(0)
    learner = Learner(config, device=device)
    worker = DeviceRolloutWorker(config, device)
    collect = update = 0.0
    for u in range(updates + 1):  # the first: warm-up (graph uploads, torch's kernels)
        _synchronize(device)
        begin = time.perf_counter()
        fragment, _ = worker.collect(learner.weights(), u * config.recipe.batch_steps)
        _synchronize(device)
        collected = time.perf_counter()
        learner.update(fragment)
        _synchronize(device)
        if u:
            collect += collected - begin
            update += time.perf_counter() - collected
    steps = updates * config.recipe.batch_steps
    return steps / (collect + update), steps / collect, update / updates


def warp_outcomes(env, max_cycles: int) -> tuple[np.ndarray, np.ndarray]:
    """Seat 0's outcome and length of the first game of every world; nothing read from the device until the end."""
    device, m = env.device, env.num_games
    generator = torch.Generator(device=device).manual_seed(1)
    env.reset(seed=2)
    outcome = torch.zeros(m, dtype=torch.int8, device=device)
    length = torch.zeros(m, dtype=torch.int64, device=device)
    for _ in range(max_cycles):  # every first game has ended by the step limit
        result = env.step(2.0 * torch.rand((m, 2, 8), generator=generator, device=device) - 1.0)
        first = result.terminated & (outcome == int(Outcome.NONE))
        outcome = torch.where(first, result.outcome[:, 0], outcome)
        length = torch.where(first, result.episode_length, length)
    return outcome.cpu().numpy(), length.cpu().numpy()


# --- report ----------------------------------------------------------------------------------
def _standard_error(p: float, n: int) -> float:
    return math.sqrt(p * (1.0 - p) / n)


def outcome_table(rows: dict[str, tuple[np.ndarray, np.ndarray]]) -> list[str]:
    """Each backend's shares of seat 0's outcomes (+- their standard error) and game lengths."""
    names = [o.label for o in SEAT0_OUTCOMES]
    lines = [
        f"{'backend':<8} {'games':>6} "
        + " ".join(f"{'seat0 ' + n:>16}" for n in names)
        + f" {'length mean':>16} {'p10':>5} {'p50':>5} {'p90':>5}"
    ]
    shares = {}
    for backend, (outcome, length) in rows.items():
        cells = []
        for code in SEAT0_OUTCOMES:
            shares[backend, code] = p = float(np.mean(outcome == code))
            cells.append(f"{p:>8.3f} +-{_standard_error(p, len(outcome)):.3f}")
        p10, p50, p90 = np.percentile(length, [10, 50, 90])
        lines.append(
            f"{backend:<8} {len(outcome):>6} "
            + " ".join(f"{c:>16}" for c in cells)
            + f" {length.mean():>8.1f} +-{length.std() / math.sqrt(len(length)):<5.1f}"
            + f" {p10:>5.0f} {p50:>5.0f} {p90:>5.0f}"
        )
    a, b = rows
    gaps = []
    for code in SEAT0_OUTCOMES:
        pa, pb = shares[a, code], shares[b, code]
        spread = math.hypot(_standard_error(pa, len(rows[a][0])), _standard_error(pb, len(rows[b][0])))
        if spread > 0:
            gaps.append(abs(pa - pb) / spread)
    lines.append(
        f"largest gap between the {a} and {b} shares: {max(gaps, default=0.0):.2f} standard errors "
        "(within noise: below about 2)"
    )
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cuda", help="the Warp device: cuda, cuda:N or cpu")
    parser.add_argument("--games", type=int, nargs="+", default=[1024, 4096, 16384], help="numbers of games")
    parser.add_argument("--small", action="store_true", help="allow fewer than 1024 games (Warp's CPU device)")
    parser.add_argument("--steps", type=int, default=200, help="timed control steps per measurement")
    parser.add_argument("--c-games", type=int, default=16, help="games per C process")
    parser.add_argument("--c-steps", type=int, default=300, help="timed control steps per C process")
    parser.add_argument("--cores", type=int, default=os.cpu_count(), help="C processes, one a core")
    parser.add_argument("--train-batch", type=int, default=131072, help="env steps per update of whole training")
    parser.add_argument("--train-updates", type=int, default=3, help="timed updates of whole training")
    parser.add_argument("--outcome-games", type=int, default=2048, help="games played to their end on each backend")
    parser.add_argument("--max-cycles", type=int, default=500, help="step limit of those games")
    parser.add_argument("--no-graphs", action="store_true", help="launch Warp's kernels one by one (no graphs)")
    parser.add_argument(
        "--nondeterministic",
        action="store_true",
        help="MuJoCo Warp's free contact order and atomic sums (faster on a GPU, runs may differ)",
    )
    args = parser.parse_args()
    for name in ("steps", "c_games", "c_steps", "cores", "outcome_games", "max_cycles", "train_batch", "train_updates"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.cores > os.cpu_count():
        parser.error(f"--cores must be at most this machine's {os.cpu_count()}, got {args.cores}")
    small = [g for g in args.games if g < 1024]
    if any(g < 1 for g in args.games):
        parser.error(f"--games must be positive, got {args.games}")
    if small and not args.small:
        parser.error(f"--games {small} below 1024: pass --small (meant for Warp's CPU device)")

    import warp

    from envs.warp_vector import WarpSumoAntVectorEnv  # needs the gpu extra; after the argument checks

    device = torch.device(args.device)
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else "Warp's CPU device"
    print(
        f"MuJoCo Warp on {args.device} ({name}); torch {torch.__version__}, warp {warp.__version__}, "
        f"mujoco {mujoco.__version__}; graphs {not args.no_graphs}, deterministic {not args.nondeterministic}; "
        f"C backend: {args.cores} processes x {args.c_games} games"
    )
    with multiprocessing.get_context("spawn").Pool(args.cores) as pool:  # spawn: no Warp or CUDA state inherited
        c_physics = c_all_cores(pool, "physics", args.c_games, args.c_steps, args.cores)
        c_env = c_all_cores(pool, "env", args.c_games, args.c_steps, args.cores)
        print(
            f"C backend, all {args.cores} cores: physics {c_physics:,.0f} steps/s, env with rules {c_env:,.0f} steps/s"
        )
        print(
            f"{'games':>6} {'physics/s':>12} {'/ C':>7} {'env/s':>12} {'/ C':>7} {'env+check/s':>12} {'/ C':>7}"
            f" {'env / physics':>14}"
        )
        print("(the first env compiles MuJoCo Warp's kernels: about a minute on a fresh machine, cached after)")
        for games in args.games:
            env = WarpSumoAntVectorEnv(
                games, device, graphs=not args.no_graphs, deterministic=not args.nondeterministic
            )
            rates = warp_rates(env, args.steps)
            print(
                f"{games:>6} {rates['physics']:>12,.0f} {rates['physics'] / c_physics:>7.2f}"
                f" {rates['env']:>12,.0f} {rates['env'] / c_env:>7.2f} {rates['env_checked']:>12,.0f}"
                f" {rates['env_checked'] / c_env:>7.2f} {rates['env'] / rates['physics']:>14.3f}"
            )
            del env
        c_train, c_collect, c_update = c_training_rate(pool, args.train_batch, args.c_games, args.cores)
        print(
            f"whole training, PC on batches of {args.train_batch:,} steps; C backend on all {args.cores} cores: "
            f"{c_train:,.0f} steps/s (collection {c_collect:,.0f} steps/s, update {c_update:.2f} s)"
        )
        print(
            f"{'games':>6} {'horizon':>7} {'training/s':>12} {'/ C':>7} {'collect/s':>12} {'/ C':>7}"
            f" {'update s':>9} {'/ C':>7}"
        )
        for games in args.games:
            rate, collect, update = warp_training(games, args.train_batch, device, args.train_updates)
            print(
                f"{games:>6} {max(1, args.train_batch // games):>7} {rate:>12,.0f} {rate / c_train:>7.2f}"
                f" {collect:>12,.0f} {collect / c_collect:>7.2f} {update:>9.2f} {update / c_update:>7.2f}"
            )

        per_core = -(-args.outcome_games // args.cores)
        parts = pool.map(
            _c_outcomes,
            [
                (min(per_core, args.outcome_games - i * per_core), args.max_cycles, 100 + i)
                for i in range(args.cores)
                if i * per_core < args.outcome_games
            ],
        )
    c_rows = (np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts]))
    env = WarpSumoAntVectorEnv(
        args.outcome_games,
        device,
        max_cycles=args.max_cycles,
        graphs=not args.no_graphs,
        deterministic=not args.nondeterministic,
        check_actions=False,
    )
    warp_rows = warp_outcomes(env, args.max_cycles)
    print(
        f"first game of each of {args.outcome_games} games under uniform random actions, step limit {args.max_cycles}:"
    )
    for line in outcome_table({"C": c_rows, "Warp": warp_rows}):
        print(line)


if __name__ == "__main__":
    main()
