"""Evidence that it learns: train each algorithm, then play its snapshots against reference opponents.

    python bench/learning.py --algos pc,fixed_kl,adaptive_kl,clip --total-steps 2000000 --out bench-results

For each algorithm (the paper's self-play preset, on Ray with ``--num-workers`` workers, or
``--local``): train for ``--total-steps`` with ``--seed``; play every snapshot against ``random``
and ``still`` (``--games`` games, ``--max-steps`` 500), the final one in each ``--eval-actions``
mode, noting how close it came to ``still`` (the mean closest approach of the torsos, 2.3 at the
start); run the vs-history tournament of the final snapshot. Writes into ``--out``: ``report.md``
(the table of figures, budget and wall time, and how the final snapshot's games ended badly: its losses
by falling or stepping out, its draws frozen standing), PNG plots (learning curves of the main return and
of win/draw rates against steps; score against random and still over the snapshots; the
vs-history curve), the curves and each run's evaluation as JSON, and the league holding runs and results. It ends by
printing one line per algorithm: ``ALGO vs_random=X.XX vs_still=Y.YY ...`` (the first eval mode; then the mean
score of the last five snapshots against still, steadier than the final one's, the approach and the rest).

``python bench/learning.py study --league league/pretrained`` prints the self-play study's measures over
seeds, with their intervals, from the runs and results a league holds (``league/study.py``: its options
play the matches, recheck them and ship the runs).

A run already complete in the league is not trained again (delete it, or pass another --seed); one
that stopped before its budget (Ctrl-C or SIGTERM save its state and its curve first), or that is asked
for more ``--total-steps``, continues where it stopped: the same command picks a long bench up again
(a complete run's evaluation is reused too while its snapshots and the match settings are the same).
``--settings NAME`` applies one of ``selfplay.presets.SETTINGS`` on top of every preset (``fast``:
the recipe that learns within 10M steps; ``small-budget``: what learnt best in 2M steps with the
paper's rules and shaping); ``--set KEY=VALUE`` overrides any training field (e.g. ``--set
horizon=2048``). Matches are played under the fall rule each run trained with.

``--ablate KNOB,...`` also trains the settings with each knob reverted to the paper's value in turn
(``ABLATION_KNOBS`` names the fields of each knob) and adds a table of the final scores, with each such
run's final snapshot played against the settings' own final one (a direct measure of what the knob is
worth: each run's vs-history score is against a history of its own); a knob the
settings leave at the paper's value (``lr`` under ``fast``) is refused, as it would train the same run again.
Two benches with the same ``--out`` may share the ablation's rows (one core each, the knobs in another order):
a row the other one is training (its lease held) is skipped and named at the end, and the rows after it go on;
the same command run again once both are done writes the report with every row.
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import os
import sys
import time

import numpy as np

from league.lease import RunBusyError
from league.store import LeagueStore, run_config_value, write_file_atomically
from league.tournament import (
    plan_cross,
    plan_finals,
    plan_vs_history,
    plan_vs_reference,
    play_tournament,
    run_tournament,
    training_fall_z_offset,
)
from selfplay.backend import local_backend
from selfplay.config import ALGORITHMS, OPPONENT_KINDS, RunConfig, TrainConfig, format_opponents
from selfplay.distributed import ray_backend
from selfplay.presets import SETTINGS, preset, settings_changes
from selfplay.train import StopRequest, format_levels
from selfplay.trainer import Trainer

ABLATION_KNOBS = {
    "fall_rule": ("fall_z_offset",),
    "shaping": ("shaping",),
    "opponents": ("opponents",),
    "features": ("features",),
    "batch": ("horizon",),
    "lr": ("lr",),
    "reward_scaling": ("normalise_rewards",),
    "shaping_fraction": ("shaping_fraction",),
    "init_log_std": ("init_log_std",),
    "log_std_floor": ("log_std_floor",),
    "bound_loss": ("action_bound_coef",),
}
"""Each knob of the ablation and the training fields it reverts to the paper's values together."""


def paper_value(algo: str, field: str):
    return preset(algo).flat()[field]


def parse_overrides(pairs: list[str]) -> dict:
    """``--set KEY=VALUE`` pairs as {field: value}, each value of its field's type (an opponent mixture read
    by ``TrainConfig.replace``: its text form, as the trainer's flag takes it)."""
    defaults = TrainConfig().flat()
    values = {}
    for pair in pairs:
        key, _, text = pair.partition("=")
        key = key.replace("-", "_")
        if key not in defaults or not text:
            raise ValueError(f"--set {pair!r}: expected KEY=VALUE with KEY a TrainConfig field")
        default = defaults[key]
        if isinstance(default, bool):
            values[key] = text.lower() in ("1", "true", "yes")
        elif isinstance(default, dict):
            values[key] = text  # a mixture's text, which TrainConfig.replace reads
        else:
            values[key] = type(default)(text)
    return values


def ablation_save_every(row: TrainConfig, settings: TrainConfig) -> int:
    """The save interval, in updates, that stores a row of the ablation's snapshots as far apart in steps as
    the settings' own: a knob that changes the batch (the paper's horizon, 64 times `fast`'s) would otherwise
    save its final snapshot only, leaving it no curve and no history to play."""
    return max(1, round(settings.run.save_every * settings.recipe.batch_steps / row.recipe.batch_steps))


def save_interval(config: TrainConfig, settings: TrainConfig | None, stored: dict | None) -> int:
    """The save interval, in updates, a bench run trains with (``stored``: the stored run's config, if any).

    A row of the ablation (``settings`` given) saves as far apart in steps as the settings' run
    (`ablation_save_every`), and keeps its interval when it continues. The preset's interval aims at about
    ten snapshots for the curves, as the run began (when it continues with more steps: the stored run's
    interval, which a resumed run keeps). An interval asked with --set stays."""
    if settings is not None:
        if stored:
            return run_config_value(stored, "save_every")
        return ablation_save_every(config, settings.replace(save_every=save_interval(settings, None, None)))
    if config.run.save_every == RunConfig.save_every:  # the preset's default
        return run_config_value(stored, "save_every") if stored else max(1, config.num_updates // 10)
    return config.run.save_every


def train(
    algo: str, args, store: LeagueStore, overrides: dict, variant: str = ""
) -> tuple[TrainConfig, list[dict], float]:
    """Train one algorithm (or reuse its complete run); its config, curve points and wall seconds.

    ``variant`` names a run of the ablation (the knob reverted); empty for the settings as they are."""
    run_id = f"{algo}-seed{args.seed}" + (f"-{variant}" if variant else "")
    base = dict(
        total_steps=2_000_000,
        seed=args.seed,
        league=store.uri,
        run_id=run_id,
        num_workers=args.num_workers,
        quiet=True,
        logdir=os.path.join(args.out, "tensorboard", run_id),
    )
    values = dict(base, **overrides)
    if args.total_steps:
        values["total_steps"] = args.total_steps
    config = preset(algo).replace(**values).validate()
    stored = store.has_run(run_id)
    settings = (
        preset(algo).replace(**dict(base, **args.overrides) | {"total_steps": values["total_steps"]})
        if variant
        else None
    )  # the settings' own run, whose snapshot spacing a row of the ablation keeps
    config.run.save_every = save_interval(config, settings, store.read_run_config(run_id) if stored else None)
    curve_path = os.path.join(args.out, f"{config.run.run_id}-curves.json")
    saved = {"steps": 0, "points": [], "seconds": 0.0}
    if stored:
        if os.path.exists(curve_path):
            with open(curve_path) as handle:
                saved = json.load(handle)
        if saved["steps"] >= config.num_updates * config.recipe.batch_steps:
            print(f"{config.run.run_id}: reusing the complete run", flush=True)
            return config, saved["points"], saved["seconds"]
        config.run.resume = True  # stopped before its budget (or asked for more steps): it continues
    from torch.utils.tensorboard import SummaryWriter

    from selfplay.trainer import report_scalars

    trainer = Trainer(config, backend=local_backend if args.local else ray_backend)
    if config.run.resume:
        print(f"{config.run.run_id}: continuing from step {trainer.steps:,}", flush=True)
        if trainer.resume_warning:
            print(f"{config.run.run_id}: warning: {trainer.resume_warning}", flush=True)
    writer = SummaryWriter(config.run.logdir)
    points = [p for p in saved["points"] if p["steps"] <= trainer.steps]  # the curve up to the saved state
    begin = time.perf_counter() - saved["seconds"]

    def save_curves(steps: int) -> None:
        """The curve up to ``steps`` (the training state's), written atomically: a stopped bench continues from it."""
        kept = [p for p in points if p["steps"] <= steps]
        curve = {"steps": steps, "points": kept, "seconds": time.perf_counter() - begin}
        write_file_atomically(curve_path, json.dumps(curve).encode())

    def on_update(report, path):
        g, m = report.games, report.learner
        points.append(
            {
                "steps": report.steps,
                "main_return": g["main_return"],
                "win_rate": g["win_rate"],
                "draw_rate": g["draw_rate"],
                "loss_rate": g["loss_rate"],
                "episode_length": g["episode_length"],
                "alpha": g["alpha"],
                "entropy": m.entropy,
                "value_loss": m.value_loss,
                "policy_loss": m.policy_loss,
                "kl_self_1": float(np.atleast_1d(m.kl_self)[0]),
                **{k: v for k, v in g.items() if k.startswith("vs_")},
            }
        )
        for tag, value in report_scalars(report, config.recipe.batch_steps).items():
            writer.add_scalar(tag, value, report.steps)
        scores = "".join(f" vs_{k} {g[f'vs_{k}_score']:.2f}" for k in OPPONENT_KINDS if f"vs_{k}_score" in g)
        print(
            f"{config.run.run_id}: update {report.update}/{config.num_updates} steps {report.steps:,} "
            f"{config.recipe.batch_steps / report.sampling_seconds:,.0f} steps/s alpha {g['alpha']:.2f} "
            f"len {g['episode_length']:.0f} draw {g['draw_rate']:.2f}{scores} ent {m.entropy:.2f} "
            f"vf {m.value_loss:.3g} KL self {format_levels(m.kl_self)} ({time.perf_counter() - begin:.0f} s)",
            flush=True,
        )
        if path is not None:  # a snapshot, and the training state beside it
            save_curves(report.steps)

    stop = StopRequest()
    stop.install()
    try:
        trainer.run(on_update=on_update, should_stop=lambda: stop.requested)
        if trainer.updates < config.num_updates:  # stopped by a signal: the state is saved at this step
            save_curves(trainer.steps)
            raise SystemExit(f"{config.run.run_id}: stopped at step {trainer.steps:,}; the same command continues it")
    finally:
        trainer.close()
        writer.close()
        stop.uninstall()
    save_curves(trainer.steps)
    return config, points, time.perf_counter() - begin


def evaluate(config: TrainConfig, store: LeagueStore, args, against: str | None = None) -> dict:
    """Scores of every snapshot against random and still, the final one in each mode, and vs-history; with
    ``against`` (a run of the ablation: the settings' own run), its final snapshot against that run's final one."""
    rules = dict(games=args.games, max_steps=args.max_steps, seed=args.seed)  # fall rule: the run's own
    use_ray = not args.local
    out = {"curves": {}, "final": {}, "approach": {}, "faults": {}}
    for opponent in ("random", "still"):
        plan = plan_vs_reference(store, config.run.run_id, opponent, stochastic=args.modes[0] == "stochastic", **rules)
        results, _, _ = run_tournament(store, plan, use_ray=use_ray, progress=False)
        out["curves"][opponent] = [(r.player.step, r.score) for r in results]
        for mode in args.modes:
            if mode == args.modes[0]:
                last = results[-1]
            else:
                final = plan_vs_reference(
                    store,
                    config.run.run_id,
                    opponent,
                    at=results[-1].player.step,
                    stochastic=mode == "stochastic",
                    **rules,
                )
                last = play_tournament(store, final, use_ray=use_ray, progress=False)[0]
            out["final"][(opponent, mode)] = last.score
            out["approach"][(opponent, mode)] = last.closest_approach
            out["faults"][(opponent, mode)] = faults([last])
    out["history"] = []
    if args.history_max_steps and len(store.snapshots(config.run.run_id)) > 1:
        history = plan_vs_history(
            store,
            config.run.run_id,
            stochastic=args.modes[0] == "stochastic",
            history_sample=args.history_sample,
            **dict(rules, max_steps=args.history_max_steps),
        )
        results, _, _ = run_tournament(store, history, use_ray=use_ray, progress=False)
        out["history"] = [(r.opponent.step, r.score) for r in results]
        out["faults"]["history"] = faults(results)
    if against:  # under the settings' fall rule: the `fall_rule` knob's run trained under another
        finals = plan_finals(
            store,
            config.run.run_id,
            against,
            stochastic=args.modes[0] == "stochastic",
            **dict(
                rules,
                max_steps=args.history_max_steps or args.max_steps,
                fall_z_offset=training_fall_z_offset(store, [against]),
            ),
        )
        results, _, _ = run_tournament(store, finals, use_ray=use_ray, progress=False)
        out["vs_settings"] = results[0].score
        out["faults"]["settings"] = faults(results)
    return out


def snapshots_digest(store: LeagueStore, run: str) -> str:
    """SHA-256 of all the run's snapshot bytes, in step order (a run deleted and trained again has another)."""
    digest = hashlib.sha256()
    for snapshot in store.snapshots(run):
        digest.update(store.read_bytes(snapshot.path))
    return digest.hexdigest()


def evaluation_settings(config: TrainConfig, store: LeagueStore, args, against: str | None = None) -> dict:
    """What an evaluation depends on: the snapshots played (their steps and bytes), those of the run it is
    compared with (``against``), and the bench's match settings."""
    return {
        "snapshots": [s.step for s in store.snapshots(config.run.run_id)],
        "snapshots_sha256": snapshots_digest(store, config.run.run_id),
        "games": args.games,
        "max_steps": args.max_steps,
        "history_max_steps": args.history_max_steps,
        "history_sample": args.history_sample,
        "modes": args.modes,
        "seed": args.seed,
        **({"against": against, "against_sha256": snapshots_digest(store, against)} if against else {}),
    }


KEYED = ("final", "approach", "faults")
"""The parts of an evaluation keyed by (opponent, mode) (and, for faults, "history" and "settings"): pairs in its
JSON."""


def stored_evaluation(config: TrainConfig, store: LeagueStore, args, against: str | None = None) -> dict:
    """``evaluate``'s figures, reused from ``--out`` when the run's snapshots and the match settings are those they
    were measured with (a bench picked up again does not replay the tournaments of its complete runs), else
    measured and stored there (atomically)."""
    path = os.path.join(args.out, f"{config.run.run_id}-evaluation.json")
    settings = evaluation_settings(config, store, args, against)
    if os.path.exists(path):
        with open(path) as handle:
            stored = json.load(handle)
        if stored["settings"] == settings:
            print(f"{config.run.run_id}: reusing its evaluation ({path})", flush=True)
            e = stored["evaluation"]
            return {
                "curves": {o: [tuple(p) for p in points] for o, points in e["curves"].items()},
                "history": [tuple(p) for p in e["history"]],
                **({"vs_settings": e["vs_settings"]} if "vs_settings" in e else {}),
                **{name: {tuple(k) if isinstance(k, list) else k: v for k, v in e[name]} for name in KEYED},
            }
    out = evaluate(config, store, args, against)
    encoded = {
        "curves": out["curves"],
        "history": out["history"],  # keys (opponent, mode), "history"...: pairs
        **({"vs_settings": out["vs_settings"]} if "vs_settings" in out else {}),
        **{name: [[list(k) if isinstance(k, tuple) else k, v] for k, v in out[name].items()] for name in KEYED},
    }
    write_file_atomically(
        path, json.dumps({"settings": settings, "evaluation": encoded}, default=lambda number: number.item()).encode()
    )  # numpy scalars
    return out


def faults(results) -> str:
    """How the player's games ended badly over ``results``: its losses by falling and by stepping out, its frozen
    draws (it stood still to the end), e.g. ``fell 2 + out 1 of 3 losses, 6 of 6 draws frozen``."""
    falls, outs, losses, frozen, draws = (
        sum(getattr(r, name) for r in results) for name in ("falls", "outs", "losses", "frozen_draws", "draws")
    )
    return f"fell {falls} + out {outs} of {losses} losses, {frozen} of {draws} draws frozen"


def self_play_draw_rate(points: list[dict]) -> float:
    """Draw rate of the games against the current policy over the last tenth of the updates (of every
    game where the run has no ``latest`` opponent kind; an update that finished no such game has none)."""
    last = points[-max(1, len(points) // 10) :]
    key = "vs_latest_draw_rate" if any("vs_latest_draw_rate" in p for p in last) else "draw_rate"
    return float(np.mean([p[key] for p in last if key in p]))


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
    image = io.BytesIO()
    fig.savefig(image, format="png")
    plt.close(fig)
    write_file_atomically(path, image.getvalue())


def settings_note(args) -> str:
    overrides = dict(args.overrides, **({"total_steps": args.total_steps} if args.total_steps else {}))
    if not overrides:
        return "the paper's self-play presets"
    return f"`--settings {args.settings}`: " + ", ".join(
        f"`{k}={format_opponents(dict(v)) if isinstance(v, list) else v}`"
        for k, v in overrides.items()
        if k != "torch_threads"
    )


RECENT_SNAPSHOTS = 5
"""How many of a run's last snapshots the steadier score against still averages: one snapshot's score moves by
+-0.1 from one snapshot to the next (0.52 to 0.72 over the last five of the 3M reference run)."""


def recent_score(curve: list[tuple[int, float]], count: int = RECENT_SNAPSHOTS) -> float:
    """Mean score of the last ``count`` snapshots of a curve of (step, score), the final one among them."""
    return float(np.mean([score for _, score in sorted(curve)[-count:]]))


def history_score(evaluation: dict) -> float:
    """Mean score of the final snapshot against its history (NaN when the tournament was not played)."""
    return float(np.mean([score for _, score in evaluation["history"]])) if evaluation["history"] else float("nan")


def row_line(row: dict, modes: list[str]) -> str:
    f, e = row["eval"]["final"], row["eval"]
    rand = " / ".join(f"{f[('random', m)]:.2f}" for m in modes)
    still = " / ".join(f"{f[('still', m)]:.2f}" for m in modes)
    approach = " / ".join(f"{e['approach'][('still', m)]:.2f}" for m in modes)
    recent = recent_score(e["curves"]["still"])
    last = row["points"][-1]
    ends = "; ".join(
        f"{name}: {e['faults'][key]}"
        for name, key in (("still", ("still", modes[0])), ("history", "history"), ("settings' run", "settings"))
        if key in e["faults"]
    )
    versus = f" {e['vs_settings']:.2f} |" if "vs_settings" in e else ""
    return (
        f"| {row['label']} | {row['steps']:,} | {row['seconds'] / 60:.1f} min | {rand} | {still} | "
        f"{recent:.2f} | {approach} | {history_score(e):.2f} |{versus} {last['episode_length']:.0f} | "
        f"{self_play_draw_rate(row['points']):.2f} | {ends} |"
    )


def table_header(modes: list[str], versus: bool = False) -> list[str]:
    """The report's table head; ``versus``: with the column of a run of the ablation against the settings' run."""
    joined = ", ".join(modes)
    columns = (
        [
            "run",
            "steps",
            "train wall",
            f"vs random ({joined})",
            f"vs still ({joined})",
            f"vs still, last {RECENT_SNAPSHOTS} snapshots ({modes[0]}, mean)",
            f"closest approach to still ({joined})",
            "vs own history (mean)",
        ]
        + (["final vs the settings' final"] if versus else [])
        + ["last episode length", "self-play draw rate (last 10 %)", f"final snapshot's bad ends ({modes[0]})"]
    )
    return ["| " + " | ".join(columns) + " |", "|" + " --- |" * len(columns)]


def write_report(args, rows: list[dict], ablation: list[dict], cross: list | None) -> None:
    lines = [
        f"# Learning benchmark: seed {args.seed}",
        "",
        f"Settings: {settings_note(args)}; {'one process' if args.local else f'Ray with {args.num_workers} workers'}; "
        f"evaluation: {args.games} games a match, {args.max_steps}-step limit against the references, "
        f"{args.history_max_steps}-step limit against the history, under the fall rule each run trained with.",
        "",
        *table_header(args.modes),
    ]
    lines += [row_line(row, args.modes) for row in rows]
    if ablation:
        lines += [
            "",
            "## Ablation: each knob reverted to the paper's value",
            "",
            f"Each run's final snapshot also plays the final one of {rows[0]['label']} (the settings as they "
            f"are), {args.games} games of {args.history_max_steps or args.max_steps} steps at most, under "
            f"{rows[0]['label']}'s fall rule: below 0.5, reverting the knob made a weaker wrestler.",
            "",
            *table_header(args.modes, versus=True),
        ]
        lines += [row_line(row, args.modes) for row in ablation]
    if cross:
        lines += [
            "",
            "## Cross-play at equal stages",
            "",
            "| step | " + cross[0]["label"] + " score |",
            "| --- | --- |",
        ]
        lines += [f"| {step:,} | {score:.2f} |" for step, score in cross[0]["points"]]
        lines += ["", "![cross-play](cross-play.png)"]
    lines += [
        "",
        "![main return](learning-curves.png)",
        "![win and draw rates](game-rates.png)",
        "![score vs references](vs-references.png)",
        "![vs history](vs-history.png)",
        "",
    ]
    write_file_atomically(os.path.join(args.out, "report.md"), "\n".join(lines).encode())
    everything = rows + ablation
    plot(
        os.path.join(args.out, "learning-curves.png"),
        "seat 0's main return per finished game",
        "env steps",
        "main return",
        {r["label"]: ([p["steps"] for p in r["points"]], [p["main_return"] for p in r["points"]]) for r in everything},
    )
    series = {}
    for r in rows:
        for kind in ("latest", "still", "random", "history"):
            key = f"vs_{kind}_score"
            if any(key in p for p in r["points"]):
                points = [p for p in r["points"] if key in p]
                series[f"{r['label']} vs {kind}"] = ([p["steps"] for p in points], [p[key] for p in points])
        series[f"{r['label']} draw"] = ([p["steps"] for p in r["points"]], [p["draw_rate"] for p in r["points"]])
    plot(
        os.path.join(args.out, "game-rates.png"),
        "training games (seat 0): score by opponent, draw rate",
        "env steps",
        "rate",
        series,
        (-0.05, 1.05),
    )
    series = {}
    for r in everything:
        for opponent in ("random", "still"):
            points = r["eval"]["curves"][opponent]
            series[f"{r['label']} vs {opponent}"] = ([s for s, _ in points], [v for _, v in points])
    plot(
        os.path.join(args.out, "vs-references.png"),
        f"snapshots against references ({args.modes[0]} actions)",
        "training step of the snapshot",
        "score",
        series,
        (-0.05, 1.05),
    )
    plot(
        os.path.join(args.out, "vs-history.png"),
        "final snapshot against its history",
        "step of the opponent",
        "score",
        {r["label"]: ([s for s, _ in r["eval"]["history"]], [v for _, v in r["eval"]["history"]]) for r in everything},
        (-0.05, 1.05),
    )
    if cross:
        plot(
            os.path.join(args.out, "cross-play.png"),
            cross[0]["label"],
            "training step (both runs)",
            "score",
            {cross[0]["label"]: ([s for s, _ in cross[0]["points"]], [v for _, v in cross[0]["points"]])},
            (-0.05, 1.05),
        )


def headline(row: dict, modes: list[str]) -> str:
    f, e = row["eval"]["final"], row["eval"]
    return (
        f"{row['label']} vs_random={f[('random', modes[0])]:.2f} vs_still={f[('still', modes[0])]:.2f} "
        f"vs_still_last{RECENT_SNAPSHOTS}={recent_score(e['curves']['still']):.2f} "
        f"approach={e['approach'][('still', modes[0])]:.2f} vs_history={history_score(e):.2f} "
        f"self_play_draws={self_play_draw_rate(row['points']):.2f}"
        + (f" vs_settings={e['vs_settings']:.2f}" if "vs_settings" in e else "")
    )


def main() -> int:
    if sys.argv[1:2] == ["study"]:  # the self-play study's measures over seeds: league/study.py
        from league.study import main as study_main

        return study_main(sys.argv[2:])
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algos", default=",".join(ALGORITHMS), help="comma-separated algorithms")
    parser.add_argument(
        "--total-steps",
        type=int,
        default=None,
        help="steps of each run (default: the settings' budget; paper and small-budget: 2M)",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--local", action="store_true", help="train and play in this process (no Ray)")
    parser.add_argument("--num-workers", type=int, default=2)
    parser.add_argument(
        "--eval-actions",
        default="deterministic,stochastic",
        help="deterministic, stochastic, or both (comma-separated; the first is the headline)",
    )
    parser.add_argument("--games", type=int, default=30)
    parser.add_argument("--max-steps", type=int, default=500, help="step limit of the games against the references")
    parser.add_argument(
        "--history-max-steps",
        type=int,
        default=5000,
        help="step limit of the vs-history tournament (the paper's tests: 5000; 0: no tournament)",
    )
    parser.add_argument(
        "--history-sample",
        type=int,
        default=20,
        help="earlier snapshots the final one meets, spread evenly (default 20)",
    )
    parser.add_argument("--out", default="bench-results/learning", help="folder of the report, plots and league")
    parser.add_argument(
        "--settings",
        choices=sorted(SETTINGS),
        default="paper",
        help="named settings on top of every preset (selfplay.presets.SETTINGS)",
    )
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a training field")
    parser.add_argument(
        "--ablate",
        default="",
        help=f"comma-separated knobs among {', '.join(ABLATION_KNOBS)}: "
        "also train with each reverted to the paper's value (first algorithm only)",
    )
    parser.add_argument(
        "--cross",
        action="store_true",
        help="cross-play the first two algorithms at equal stages (figure 5b) after training",
    )
    args = parser.parse_args()
    algos = [a for a in args.algos.split(",") if a]
    bad = [a for a in algos if a not in ALGORITHMS]
    if bad or not algos:
        parser.error(f"--algos must be among {', '.join(ALGORITHMS)}, got {args.algos!r}")
    args.modes = [m for m in args.eval_actions.split(",") if m]
    if not args.modes or any(m not in ("deterministic", "stochastic") for m in args.modes):
        parser.error(f"--eval-actions must be deterministic and/or stochastic, got {args.eval_actions!r}")
    knobs = [k for k in args.ablate.split(",") if k]
    if any(k not in ABLATION_KNOBS for k in knobs):
        parser.error(f"--ablate must name knobs among {', '.join(ABLATION_KNOBS)}, got {args.ablate!r}")
    if args.cross and len(algos) < 2:
        parser.error("--cross needs two algorithms in --algos")
    for name in ("games", "max_steps", "history_sample"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    try:
        args.overrides = dict(settings_changes(args.settings), **parse_overrides(args.set))
        for algo in algos:  # every run's configuration is checked before the first one starts
            preset(algo).replace(**args.overrides).validate()
    except ValueError as error:
        parser.error(str(error))
    trained = preset(algos[0]).replace(**args.overrides).flat()
    for knob in knobs:  # a knob the settings leave at the paper's value would train the same run twice
        if all(trained.get(f, paper_value(algos[0], f)) == paper_value(algos[0], f) for f in ABLATION_KNOBS[knob]):
            parser.error(
                f"--ablate {knob}: the settings already use the paper's value ("
                + ", ".join(f"{f}={paper_value(algos[0], f)!r}" for f in ABLATION_KNOBS[knob])
                + ")"
            )
    os.makedirs(args.out, exist_ok=True)
    store = LeagueStore(os.path.join(os.path.abspath(args.out), "league"))
    if not args.local:
        import ray

        ray.init(log_to_driver=False)
    rows, ablation, cross, skipped = [], [], None, []

    def run(algo: str, overrides: dict, variant: str, into: list, against: str | None = None) -> None:
        try:
            config, points, seconds = train(algo, args, store, overrides, variant)
        except RunBusyError as busy:
            if against is None:  # the settings' own run: every row of the ablation is measured against it
                raise SystemExit(f"{busy}: this bench needs it complete; run the same command once it is done")
            skipped.append(busy.run_id)  # another bench is training this row: go on with the others
            print(f"skipped: {busy}", flush=True)
            return
        evaluation = stored_evaluation(config, store, args, against)
        into.append(
            {
                "label": config.run.run_id,
                "algo": algo,
                "steps": config.num_updates * config.recipe.batch_steps,
                "seconds": seconds,
                "points": points,
                "eval": evaluation,
            }
        )
        write_report(args, rows, ablation, cross)  # after each run, so a long bench shows what it has
        print(headline(into[-1], args.modes) + f" (report: {os.path.join(args.out, 'report.md')})", flush=True)

    for algo in algos:
        run(algo, args.overrides, "", rows)
    for knob in knobs:
        reverted = {field: paper_value(algos[0], field) for field in ABLATION_KNOBS[knob]}
        run(algos[0], dict(args.overrides, **reverted), f"no-{knob.replace('_', '-')}", ablation, rows[0]["label"])
    if args.cross:
        plan = plan_cross(
            store,
            rows[0]["label"],
            rows[1]["label"],
            games=args.games,
            seed=args.seed,
            max_steps=args.history_max_steps or args.max_steps,
            stochastic=args.modes[0] == "stochastic",
        )
        results, _, _ = run_tournament(store, plan, use_ray=not args.local, progress=False)
        cross = [
            {
                "label": f"{rows[0]['label']} against {rows[1]['label']} at equal steps",
                "points": [(r.player.step, r.score) for r in results],
            }
        ]
        write_report(args, rows, ablation, cross)
        print(
            f"cross-play {rows[0]['label']} vs {rows[1]['label']}: mean score "
            f"{np.mean([r.score for r in results]):.2f} over {len(results)} stages"
        )
    for row in rows + ablation:
        print(headline(row, args.modes))
    if skipped:
        print(
            f"skipped, being trained by another process: {', '.join(skipped)}; the report lacks them until "
            "the same command runs again once they are done",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
