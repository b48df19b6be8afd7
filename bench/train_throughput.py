"""``make train``'s own command against the machine's bare physics, both measured in one run.

Prints, from one run on this machine:
- the bare physics rate of all its cores: one process per core, each stepping 16 games with zero
  actions, measured before and after the training runs (the mean of the two, against drift);
- for each layout (rollout workers; the learner always overlapped, ``--overlap``): the command
  ``make train`` runs (``selfplay/train.py --settings fast --num-workers N --overlap``, without
  ``--final-eval``) for ``--total-steps`` steps, timed from the command's start to its end (Ray's
  start and shutdown included): steps per second and the ratio to the bare rate;
- the peak PSS of each run's processes (the command, the Ray processes it starts, its actors),
  read from ``/proc/<pid>/smaps_rollup`` every half second;
- with ``--other DIR``: another checkout's command too (its ``selfplay/train.py``, its code first on
  ``PYTHONPATH``), with ``--other-workers`` workers: a before and after in one run.

Goals on 2 cores: the ratio >= 0.8; peak PSS <= 1,000 MB.

    python bench/train_throughput.py [--total-steps 204800] [--layouts 1,2] [--seconds 20]
                                     [--other DIR --other-workers 1]
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def bare_process_rate(seconds: float, queue) -> None:
    """Control steps per second of 16 games under zero actions, stepped for about ``seconds``."""
    from envs.vector import SumoAntVectorEnv

    env = SumoAntVectorEnv(16)
    env.reset(seed=0)
    actions = np.zeros((16, 2, 8))
    steps, begin = 0, time.perf_counter()
    while time.perf_counter() - begin < seconds:
        env.step(actions)
        steps += 16
    queue.put(steps / (time.perf_counter() - begin))


def bare_rate(processes: int, seconds: float) -> float:
    """The summed rate of ``processes`` processes stepping games side by side."""
    context = multiprocessing.get_context("spawn")
    queue = context.Queue()
    workers = [context.Process(target=bare_process_rate, args=(seconds, queue)) for _ in range(processes)]
    for w in workers:
        w.start()
    rates = [queue.get() for _ in workers]
    for w in workers:
        w.join()
    return sum(rates)


def descendants(root: int) -> list[int]:
    """``root`` and every process below it."""
    children: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as f:
                    parent = int(f.read().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            children.setdefault(parent, []).append(int(entry))
    found, todo = [], [root]
    while todo:
        pid = todo.pop()
        found.append(pid)
        todo += children.get(pid, [])
    return found


def pss_mb(pids: list[int]) -> float:
    total = 0
    for pid in pids:
        try:
            with open(f"/proc/{pid}/smaps_rollup") as f:
                for line in f:
                    if line.startswith("Pss:"):
                        total += int(line.split()[1])
                        break
        except OSError:
            continue  # ended meanwhile
    return total / 1024


def timed_training(workers: int, total_steps: int, league: str, root: str = ROOT) -> tuple[float, float]:
    """Wall seconds and peak PSS (MB) of make train's command with ``workers`` rollout workers, from the
    checkout at ``root``."""
    command = [
        sys.executable,
        os.path.join(root, "selfplay", "train.py"),
        "--settings",
        "fast",
        "--num-workers",
        str(workers),
        "--overlap",
        "--total-steps",
        str(total_steps),
        "--league",
        league,
        "--run-id",
        f"bench-{workers}-{abs(hash(root)) % 10_000}",
        "--quiet",
    ]
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}  # Ray of its own, as make train
    env["PYTHONPATH"] = os.pathsep.join([root] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
    begin = time.perf_counter()
    process = subprocess.Popen(command, cwd=root, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    peak = 0.0
    while process.poll() is None:
        peak = max(peak, pss_mb(descendants(process.pid)))
        time.sleep(0.5)
    seconds = time.perf_counter() - begin
    if process.returncode != 0:
        raise SystemExit(
            f"training with {workers} workers failed ({process.returncode}):\n{process.stderr.read().decode()[-2000:]}"
        )
    return seconds, peak


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--total-steps", type=int, default=204_800, help="steps of each training run")
    parser.add_argument(
        "--layouts",
        default="",
        help="rollout workers of each run, e.g. 1,2 (default: make train's choice, one per core)",
    )
    parser.add_argument("--seconds", type=float, default=20.0, help="length of each bare-physics measurement")
    parser.add_argument("--other", default="", help="another checkout whose command is timed too (before/after)")
    parser.add_argument("--other-workers", type=int, default=1, help="the other checkout's rollout workers")
    args = parser.parse_args()
    if args.other and not os.path.isfile(os.path.join(args.other, "selfplay", "train.py")):
        parser.error(f"--other {args.other!r} is not a checkout of this project (no selfplay/train.py)")
    cores = os.cpu_count() or 1
    try:
        layouts = [int(x) for x in args.layouts.split(",")] if args.layouts else [min(max(cores, 1), 15)]
    except ValueError:
        parser.error(f"--layouts must be integers separated by commas, got {args.layouts!r}")
    if args.total_steps < 2048 or any(n < 1 for n in layouts):
        parser.error(f"--total-steps must be >= 2048 and every layout >= 1 worker, got {args.total_steps}, {layouts}")
    before = bare_rate(cores, args.seconds)
    print(f"bare physics, {cores} processes x 16 games, zero actions: {before:,.0f} steps/s (before)", flush=True)
    results = []
    runs = [(ROOT, "this checkout", workers) for workers in layouts]
    if args.other:
        runs.append((os.path.abspath(args.other), args.other, args.other_workers))
    with tempfile.TemporaryDirectory(prefix="train-throughput-") as league:
        for root, name, workers in runs:
            seconds, peak = timed_training(workers, args.total_steps, league, root)
            results.append((name, workers, seconds, peak))
            print(
                f"  {name}: {workers} workers + overlapped learner: {args.total_steps / seconds:,.0f} steps/s "
                f"({seconds:.0f} s), peak PSS {peak:,.0f} MB",
                flush=True,
            )
    after = bare_rate(cores, args.seconds)
    bare = (before + after) / 2
    print(f"bare physics (after): {after:,.0f} steps/s; mean {bare:,.0f}")
    print(f"make train's command ({args.total_steps:,} steps, Ray's start included) / bare physics of {cores} cores:")
    for name, workers, seconds, peak in results:
        print(
            f"  {name}, --num-workers {workers} --overlap   ratio {args.total_steps / seconds / bare:.3f}   "
            f"peak PSS {peak:,.0f} MB"
        )


if __name__ == "__main__":
    main()
