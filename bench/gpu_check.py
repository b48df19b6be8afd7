"""One command for a GPU machine: what the MuJoCo Warp path does there, written as JSON after each section.

    python bench/gpu_check.py --out DIR                 # one GPU: 1,024 / 4,096 / 16,384 games (about 8 min)
    python bench/gpu_check.py --out DIR --device cpu    # the same on Warp's CPU device, at small sizes

It installs nothing (the `gpu` extra and a CUDA torch must be there: docs/gpu.md) and writes
``DIR/gpu_check.json`` after every section, so a run cut short keeps what it measured:

1. ``versions``: Python, torch, warp, mujoco, mujoco-warp, the device's name;
2. ``sizes``: for each number of games, the env's build (scene, device arrays, kernel compilation and
   graph capture) in seconds, the graphs captured (asserted: a missing one means launching kernel by
   kernel), device memory per game, physics and env control steps/s, the solver's iterations per
   world over the timed steps (max and mean of the last step) and the worlds that overflowed;
3. ``determinism``: physics and env control steps/s at 4,096 games with MuJoCo Warp's deterministic mode
   on (this project's default) and off, and their ratio: what a repeatable run costs;
4. ``parity``: seat 0's outcomes of games played to their end under uniform random actions on the C
   backend and on Warp, each share with its standard error, and the largest gap in standard errors;
5. ``training``: whole PC training (collection and update on the device) at the paper's batch, steps/s;
6. ``learner``: PC's update of the paper's batch on the device, its loss eager, compiled (default mode) and
   compiled with ``--compile-mode reduce-overhead`` (CUDA graphs), seconds each (the second update of
   each: the first compiles): which mode ``make train`` should take on a GPU;
7. ``host_syncs``: on CUDA, the synchronisations torch reports (``torch.cuda.set_sync_debug_mode``)
   over the env's control steps, per step.

The goal on one H100-class GPU (docs/gpu.md): physics >= 250,000 control steps/s, whole training >=
150,000 steps/s, parity within 2 standard errors.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
import warnings

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from gpu_throughput import (  # noqa: E402
    SEAT0_OUTCOMES,
    _c_outcomes,
    _standard_error,
    training_config,
    warp_outcomes,
    warp_rates,
    warp_training,
)
from learner_update import synthetic_batch  # noqa: E402

GPU_SIZES = (1024, 4096, 16384)
CPU_SIZES = (8, 32)


def write(out: str, report: dict) -> None:
    os.makedirs(out, exist_ok=True)
    path = os.path.join(out, "gpu_check.json")
    with open(path + ".tmp", "w") as f:
        json.dump(report, f, indent=1)
    os.replace(path + ".tmp", path)


def synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def size_section(games: int, device: torch.device, steps: int) -> dict:
    """Build, graphs, memory, rates, solver iterations and overflows of ``games`` worlds."""
    from envs.warp_vector import WarpSumoAntVectorEnv

    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
        before = torch.cuda.memory_allocated(device)
    begin = time.perf_counter()
    env = WarpSumoAntVectorEnv(games, device)
    synchronize(device)
    build = time.perf_counter() - begin
    graphs = sorted(env._graphs)
    assert graphs == ["forward", "physics", "reset"], f"graphs captured: {graphs} (the rest would run kernel by kernel)"
    memory = None
    if device.type == "cuda":
        memory = (torch.cuda.max_memory_allocated(device) - before) / games
    rates = warp_rates(env, steps)
    niter = env._d.solver_niter.numpy()
    overflow = env._d.overflow.numpy()
    return {
        "games": games,
        "build_seconds": build,
        "graphs": graphs,
        "device_bytes_per_game": memory,
        "physics_steps_per_s": rates["physics"],
        "env_steps_per_s": rates["env"],
        "env_checked_steps_per_s": rates["env_checked"],
        "solver_iterations_max": int(niter.max()),
        "solver_iterations_mean": float(niter.mean()),
        "worlds_overflowed": int((overflow != 0).sum()),
    }


def parity_section(games: int, device: torch.device, max_cycles: int) -> dict:
    from envs.warp_vector import WarpSumoAntVectorEnv

    c_outcome, c_length = _c_outcomes((games, max_cycles, 2))
    env = WarpSumoAntVectorEnv(games, device, max_cycles=max_cycles)
    w_outcome, w_length = warp_outcomes(env, max_cycles)
    shares, gaps = {}, []
    for code in SEAT0_OUTCOMES:
        pc, pw = float(np.mean(c_outcome == code)), float(np.mean(w_outcome == code))
        spread = math.hypot(_standard_error(pc, games), _standard_error(pw, games))
        shares[code.label] = {"c": pc, "warp": pw, "standard_error": spread}
        if spread > 0:
            gaps.append(abs(pc - pw) / spread)
    return {
        "games": games,
        "max_cycles": max_cycles,
        "shares": shares,
        "length_mean": {"c": float(c_length.mean()), "warp": float(w_length.mean())},
        "largest_gap_standard_errors": max(gaps, default=0.0),
    }


def host_sync_section(games: int, device: torch.device, steps: int) -> dict | None:
    """The synchronisations torch reports per control step of the env (CUDA only)."""
    if device.type != "cuda":
        return None
    from envs.warp_vector import WarpSumoAntVectorEnv

    env = WarpSumoAntVectorEnv(games, device, check_actions=False)
    env.reset(seed=0)
    actions = torch.zeros((games, 2, 8), device=device)
    env.step(actions)
    torch.cuda.set_sync_debug_mode("warn")
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            for _ in range(steps):
                env.step(actions)
    finally:
        torch.cuda.set_sync_debug_mode(0)
    return {"steps": steps, "syncs": len(caught), "syncs_per_step": len(caught) / steps}


def determinism_section(games: int, device: torch.device, steps: int) -> dict:
    """Physics and env control steps/s of ``games`` worlds with MuJoCo Warp's deterministic mode on (the default:
    fixed contact order and atomic sums, so a seeded run repeats) and off."""
    from envs.warp_vector import WarpSumoAntVectorEnv

    rates = {}
    for deterministic in (True, False):
        env = WarpSumoAntVectorEnv(games, device, deterministic=deterministic)
        measured = warp_rates(env, steps)
        rates["on" if deterministic else "off"] = {"physics": measured["physics"], "env": measured["env"]}
    return {"games": games, "steps_per_s": rates, "off_over_on": rates["off"]["physics"] / rates["on"]["physics"]}


def learner_section(batch: int, device: torch.device) -> dict:
    """Seconds of PC's update of ``batch`` synthetic samples on ``device`` for each way of running its loss."""
    from selfplay.learner import Learner

    seconds = {}
    for name, options in (
        ("eager", dict(compile=False)),
        ("compiled", dict(compile=True, compile_mode="default")),
        ("reduce_overhead", dict(compile=True, compile_mode="reduce-overhead")),
    ):
        config = training_config(8, batch, device=str(device.type), backend="warp").replace(**options)
        torch.manual_seed(0)
        learner = Learner(config, device=device)
        fragment, _ = synthetic_batch(learner, batch, 16, np.random.default_rng(0))
        learner.update(fragment)  # the first compiles (and records the CUDA graphs)
        synchronize(device)
        begin = time.perf_counter()
        learner.update(fragment)
        synchronize(device)
        seconds[name] = time.perf_counter() - begin
    return {"batch": batch, "update_seconds": seconds}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", required=True, help="folder of gpu_check.json")
    parser.add_argument("--device", default="cuda", help="cuda, cuda:N or cpu (Warp's CPU device, small sizes)")
    parser.add_argument("--steps", type=int, default=None, help="timed control steps per rate (GPU 200, CPU 5)")
    args = parser.parse_args()
    device = torch.device(args.device)
    cuda = device.type == "cuda"
    if cuda and not torch.cuda.is_available():
        parser.error(f"--device {args.device}: this torch has no CUDA (docs/gpu.md: install a CUDA torch)")
    sizes = GPU_SIZES if cuda else CPU_SIZES
    steps = args.steps or (200 if cuda else 5)
    if steps < 1:
        parser.error(f"--steps must be >= 1, got {steps}")

    import mujoco
    import mujoco_warp
    import warp

    begin = time.perf_counter()
    report = {
        "versions": {
            "python": platform.python_version(),
            "torch": torch.__version__,
            "warp": warp.__version__,
            "mujoco": mujoco.__version__,
            "mujoco_warp": getattr(mujoco_warp, "__version__", "unknown"),
            "device": torch.cuda.get_device_name(device) if cuda else "Warp's CPU device",
        }
    }
    write(args.out, report)
    report["sizes"] = []
    for games in sizes:
        report["sizes"].append(size_section(games, device, steps))
        write(args.out, report)
        print(json.dumps(report["sizes"][-1]), flush=True)
    report["determinism"] = determinism_section(4096 if cuda else 8, device, steps)
    write(args.out, report)
    print("determinism:", json.dumps(report["determinism"]), flush=True)
    report["parity"] = parity_section(1024 if cuda else 16, device, 500 if cuda else 40)
    write(args.out, report)
    print("parity:", json.dumps(report["parity"]), flush=True)
    batch = 131072 if cuda else 256
    games = 4096 if cuda else 8
    total, collect, update = warp_training(games, batch, device, updates=3 if cuda else 1)
    report["training"] = {
        "games": games,
        "batch": batch,
        "steps_per_s": total,
        "collection_steps_per_s": collect,
        "update_seconds": update,
    }
    write(args.out, report)
    print("training:", json.dumps(report["training"]), flush=True)
    report["learner"] = learner_section(batch, device)
    write(args.out, report)
    print("learner:", json.dumps(report["learner"]), flush=True)
    report["host_syncs"] = host_sync_section(4096 if cuda else 8, device, 20)
    report["seconds"] = time.perf_counter() - begin
    write(args.out, report)
    print(f"done in {report['seconds']:.0f} s: {os.path.join(args.out, 'gpu_check.json')}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
