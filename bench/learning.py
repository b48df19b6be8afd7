"""Evidence that it learns: train each algorithm, then play its snapshots against reference opponents.

    python bench/learning.py --algos pc,fixed_kl,adaptive_kl,clip --total-steps 2000000 --out bench-results

For each algorithm (the paper's self-play preset, on Ray with ``--num-workers`` workers, or
``--local``): train for ``--total-steps`` with ``--seed``; play every snapshot against ``random``
and ``still`` (``--games`` games, ``--max-steps`` 500), the final one in each ``--eval-actions``
mode, noting how close it came to ``still`` (the mean closest approach of the torsos, 2.3 at the
start); run the vs-history tournament of the final snapshot. Writes into ``--out``: ``report.md``
(the table of figures, budget and wall time), PNG plots (learning curves of the main return and
of win/draw rates against steps; score against random and still over the snapshots; the
vs-history curve), the curves as JSON, and the league holding runs and results. It ends by
printing one line per algorithm: ``ALGO vs_random=X.XX vs_still=Y.YY`` (the first eval mode).

A run already complete in the league is not trained again (delete it, or pass another --seed).
``--settings small-budget`` applies ``SMALL_BUDGET`` on top of every preset (what learnt best in
2M steps here); ``--set KEY=VALUE`` overrides any training field (e.g. ``--set horizon=2048``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from league.store import LeagueStore  # noqa: E402
from league.tournament import plan_vs_history, plan_vs_reference, play_tournament, run_tournament  # noqa: E402
from selfplay.config import ALGORITHMS, TrainConfig, preset  # noqa: E402
from selfplay.trainer import Trainer  # noqa: E402


SMALL_BUDGET = dict(horizon=512, lr=3e-4, normalise_rewards=True, shaping_fraction=0.5, init_log_std=-0.5)
"""Overrides of the paper's presets for a budget of a few million steps (measured in the README):
245 updates of 8,192 steps instead of 16 of 131,072, a 3x step size, rewards scaled by the std of
the return (the value loss shares pi_1's trunk and gradient clip), alpha falling over half the run
instead of 15 %, and an initial action std of 0.61 instead of 1. The environment's rules are the paper's."""

SETTINGS = {"paper": {}, "small-budget": SMALL_BUDGET}


def parse_overrides(pairs: list[str]) -> dict:
    fields = {f.name: f for f in dataclasses.fields(TrainConfig)}
    values = {}
    for pair in pairs:
        key, _, text = pair.partition("=")
        key = key.replace("-", "_")
        if key not in fields or not text:
            raise ValueError(f"--set {pair!r}: expected KEY=VALUE with KEY a TrainConfig field")
        kind = {"int": int, "float": float, "str": str, "bool": lambda t: t.lower() in ("1", "true", "yes")}[fields[key].type]
        values[key] = kind(text)
    return values


def train(algo: str, args, store: LeagueStore, overrides: dict) -> tuple[TrainConfig, list[dict], float]:
    """Train one algorithm (or reuse its complete run); its config, curve points and wall seconds."""
    values = dict(preset(algo), total_steps=args.total_steps, seed=args.seed, league=store.uri,
                  run_id=f"{algo}-seed{args.seed}", num_workers=args.num_workers, quiet=True,
                  logdir=os.path.join(args.out, "tensorboard", f"{algo}-seed{args.seed}"))
    values.update(overrides)
    config = TrainConfig(**values).validate()
    if config.save_every == 10:  # the preset: aim at about ten snapshots for the curves
        config.save_every = max(1, config.num_updates // 10)
    curve_path = os.path.join(args.out, f"{config.run_id}-curves.json")
    if store.has_run(config.run_id) and os.path.exists(curve_path):
        saved = json.load(open(curve_path))
        if saved["steps"] >= config.num_updates * config.batch_steps:
            print(f"{algo}: reusing the complete run {config.run_id}", flush=True)
            return config, saved["points"], saved["seconds"]
    from torch.utils.tensorboard import SummaryWriter

    from selfplay.trainer import report_scalars

    trainer = Trainer(config, backend="local" if args.local else "ray")
    writer = SummaryWriter(config.logdir)
    points = []
    begin = time.perf_counter()

    def on_update(report, path):
        g, m = report.games, report.learner
        points.append({"steps": report.steps, "main_return": g["main_return"], "win_rate": g["win_rate"],
                       "draw_rate": g["draw_rate"], "loss_rate": g["loss_rate"], "episode_length": g["episode_length"],
                       "alpha": g["alpha"], "entropy": m["entropy"], "value_loss": m["value_loss"],
                       "policy_loss": m["policy_loss"], "kl_self_1": float(np.atleast_1d(m["kl_self"])[0])})
        for tag, value in report_scalars(report, config.batch_steps).items():
            writer.add_scalar(tag, value, report.steps)
        print(f"{algo}: update {report.update}/{config.num_updates} steps {report.steps:,} "
              f"len {g['episode_length']:.0f} draw {g['draw_rate']:.2f} ent {m['entropy']:.2f} "
              f"vf {m['value_loss']:.3g} ({time.perf_counter() - begin:.0f} s)", flush=True)

    try:
        trainer.run(on_update=on_update)
    finally:
        trainer.close()
        writer.close()
    seconds = time.perf_counter() - begin
    json.dump({"steps": trainer.steps, "points": points, "seconds": seconds}, open(curve_path, "w"))
    return config, points, seconds


def evaluate(config: TrainConfig, store: LeagueStore, args) -> dict:
    """Scores of every snapshot against random and still, the final one in each mode, and vs-history."""
    rules = dict(games=args.games, max_steps=args.max_steps, seed=args.seed)
    use_ray = not args.local
    out = {"curves": {}, "final": {}, "approach": {}}
    for opponent in ("random", "still"):
        plan = plan_vs_reference(store, config.run_id, opponent, stochastic=args.modes[0] == "stochastic", **rules)
        results, _, _ = run_tournament(store, plan, use_ray=use_ray, progress=False)
        out["curves"][opponent] = [(r.player.step, r.score) for r in results]
        for mode in args.modes:
            if mode == args.modes[0]:
                last = results[-1]
            else:
                final = plan_vs_reference(store, config.run_id, opponent, stochastic=mode == "stochastic", **rules)
                final.pairings = final.pairings[-1:]
                last = play_tournament(store, final, use_ray=use_ray, progress=False)[0]
            out["final"][(opponent, mode)] = last.score
            out["approach"][(opponent, mode)] = last.closest_approach
    history = plan_vs_history(store, config.run_id, stochastic=args.modes[0] == "stochastic", **rules)
    results, _, _ = run_tournament(store, history, use_ray=use_ray, progress=False)
    out["history"] = [(r.opponent.step, r.score) for r in results]
    return out


def plot(path: str, title: str, xlabel: str, ylabel: str, series: dict, ylim=None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4), dpi=100)
    for label, (x, y) in series.items():
        ax.plot(x, y, "o-", markersize=3, label=label)
    ax.set_title(title)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if ylim:
        ax.set_ylim(*ylim)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def settings_note(args) -> str:
    overrides = args.overrides
    if not overrides:
        return ""
    return " with " + ", ".join(f"`{k}={v}`" for k, v in overrides.items() if k != "torch_threads")


def write_report(args, rows: list[dict]) -> None:
    lines = [f"# Learning benchmark: {args.total_steps:,} steps, seed {args.seed}", "",
             f"Paper self-play presets{settings_note(args)}, "
             f"{'one process' if args.local else f'Ray with {args.num_workers} workers'}; "
             f"evaluation: {args.games} games a match, {args.max_steps}-step limit.", "",
             "| algo | steps | train wall | vs random (" + ", ".join(args.modes) + ") | vs still (" + ", ".join(args.modes)
             + ") | closest approach to still (" + ", ".join(args.modes) + ") | vs own history (mean) | last episode length "
             "| last draw rate |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for row in rows:
        f = row["eval"]["final"]
        rand = " / ".join(f"{f[('random', m)]:.2f}" for m in args.modes)
        still = " / ".join(f"{f[('still', m)]:.2f}" for m in args.modes)
        approach = " / ".join(f"{row['eval']['approach'][('still', m)]:.2f}" for m in args.modes)
        history = np.mean([s for _, s in row["eval"]["history"]]) if row["eval"]["history"] else float("nan")
        last = row["points"][-1]
        lines.append(f"| {row['algo']} | {row['steps']:,} | {row['seconds'] / 60:.1f} min | {rand} | {still} | {approach} | "
                     f"{history:.2f} | {last['episode_length']:.0f} | {last['draw_rate']:.2f} |")
    lines += ["", "![main return](learning-curves.png)", "![win and draw rates](game-rates.png)",
              "![score vs references](vs-references.png)", "![vs history](vs-history.png)", ""]
    open(os.path.join(args.out, "report.md"), "w").write("\n".join(lines))
    plot(os.path.join(args.out, "learning-curves.png"), "seat 0's main return per finished game", "env steps",
         "main return", {r["algo"]: ([p["steps"] for p in r["points"]], [p["main_return"] for p in r["points"]])
                         for r in rows})
    series = {}
    for r in rows:
        series[f"{r['algo']} win"] = ([p["steps"] for p in r["points"]], [p["win_rate"] for p in r["points"]])
        series[f"{r['algo']} draw"] = ([p["steps"] for p in r["points"]], [p["draw_rate"] for p in r["points"]])
    plot(os.path.join(args.out, "game-rates.png"), "self-play games (seat 0)", "env steps", "rate", series, (-0.05, 1.05))
    series = {}
    for r in rows:
        for opponent in ("random", "still"):
            points = r["eval"]["curves"][opponent]
            series[f"{r['algo']} vs {opponent}"] = ([s for s, _ in points], [v for _, v in points])
    plot(os.path.join(args.out, "vs-references.png"), f"snapshots against references ({args.modes[0]} actions)",
         "training step of the snapshot", "score", series, (-0.05, 1.05))
    plot(os.path.join(args.out, "vs-history.png"), "final snapshot against its history", "step of the opponent",
         "score", {r["algo"]: ([s for s, _ in r["eval"]["history"]], [v for _, v in r["eval"]["history"]])
                   for r in rows}, (-0.05, 1.05))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algos", default=",".join(ALGORITHMS), help="comma-separated algorithms")
    parser.add_argument("--total-steps", type=int, default=2_000_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--local", action="store_true", help="train and play in this process (no Ray)")
    parser.add_argument("--num-workers", type=int, default=2)
    parser.add_argument("--eval-actions", default="deterministic,stochastic",
                        help="deterministic, stochastic, or both (comma-separated; the first is the headline)")
    parser.add_argument("--games", type=int, default=30)
    parser.add_argument("--max-steps", type=int, default=500)
    parser.add_argument("--out", default="bench-results/learning", help="folder of the report, plots and league")
    parser.add_argument("--settings", choices=sorted(SETTINGS), default="paper",
                        help="paper: the presets as they are; small-budget: SMALL_BUDGET on top of them")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a training field")
    args = parser.parse_args()
    algos = [a for a in args.algos.split(",") if a]
    bad = [a for a in algos if a not in ALGORITHMS]
    if bad or not algos:
        parser.error(f"--algos must be among {', '.join(ALGORITHMS)}, got {args.algos!r}")
    args.modes = [m for m in args.eval_actions.split(",") if m]
    if not args.modes or any(m not in ("deterministic", "stochastic") for m in args.modes):
        parser.error(f"--eval-actions must be deterministic and/or stochastic, got {args.eval_actions!r}")
    try:
        args.overrides = dict(SETTINGS[args.settings], **parse_overrides(args.set))
    except ValueError as error:
        parser.error(str(error))
    os.makedirs(args.out, exist_ok=True)
    store = LeagueStore(os.path.join(os.path.abspath(args.out), "league"))
    if not args.local:
        import ray

        ray.init(log_to_driver=False)
    rows = []
    for algo in algos:
        config, points, seconds = train(algo, args, store, args.overrides)
        evaluation = evaluate(config, store, args)
        rows.append({"algo": algo, "steps": config.num_updates * config.batch_steps, "seconds": seconds,
                     "points": points, "eval": evaluation})
        write_report(args, rows)  # after each algorithm, so a long run shows what it has
        f = evaluation["final"]
        print(f"{algo}: vs_random={f[('random', args.modes[0])]:.2f} vs_still={f[('still', args.modes[0])]:.2f} "
              f"(report: {os.path.join(args.out, 'report.md')})", flush=True)
    for row in rows:
        f = row["eval"]["final"]
        print(f"{row['algo']} vs_random={f[('random', args.modes[0])]:.2f} vs_still={f[('still', args.modes[0])]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
