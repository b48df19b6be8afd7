"""Tournaments: a run against its own history, or two runs at equal training stages (figure 5).

    python -m league.tournament --vs-history --run RUN [--at STEP] [--league URI]
    python -m league.tournament --cross RUN_A RUN_B [--league URI]
    python -m league.tournament --run RUN --opponent random|still
    python -m league.tournament --finals RUN_A RUN_B [--league URI]

``--vs-history``: the final snapshot of RUN (or the one at ``--at``) against every earlier snapshot
(figure 5a). ``--cross``: each snapshot of A against B's snapshot at the same step (figure 5b).
``--opponent``: every snapshot of RUN against a reference player. ``--finals``: A's final snapshot
against B's, one match, whatever their steps (an ablated run against the recipe it reverts a knob
of). ``--policy-index K`` plays policy K of the cascade (0 the visible one; the paper's section
4.3.1) for the run under test. Every match uses the tournament's seed, so all start from the same
positions.

Results go to the league as a Parquet table (``<league>/tournaments/<id>.parquet``: both players,
games, wins, draws, losses, score, closest approach, seed), are printed as a table and drawn as a
PNG in the style of figure 5 (score against the opponent's training step, with a moving average).
Matches run in this process, or as Ray tasks over the cluster with ``--ray``; the results are the
same.
"""

from __future__ import annotations

import argparse
import dataclasses
import io
import json
import math
import sys

import numpy as np
from rich import box
from rich.console import Console
from rich.progress import Progress
from rich.table import Table

from league.arrays import CheckpointError
from league.match import (
    REFERENCE_PLAYERS,
    MatchCancelled,
    MatchResult,
    MatchRules,
    PlayerSpec,
    load_player,
    play_match,
)
from league.results import results_table, save_results, tournament_path
from league.store import LeagueStore, add_store_arguments, run_config_value


@dataclasses.dataclass
class TournamentPlan:
    """Which matches a tournament plays, and under what rules."""

    tournament_id: str
    kind: str
    pairings: list[tuple[PlayerSpec, PlayerSpec]]
    rules: MatchRules = MatchRules()
    fall_z_offset: float = 0.0
    """The fall rule of every game (``envs.game.GameConfig``): by default the one the runs trained with."""


class TournamentError(ValueError):
    """A tournament that cannot be played as asked (unknown run, empty history, ...)."""


def _steps(store: LeagueStore, run: str) -> list[int]:
    if not store.has_run(run):
        known = ", ".join(store.runs()) or "none"
        raise TournamentError(f"unknown run {run!r} in the league {store.uri!r} (runs: {known})")
    steps = [s.step for s in store.snapshots(run)]
    if not steps:
        raise TournamentError(f"run {run!r} has no snapshots yet")
    return steps


def training_fall_z_offset(store: LeagueStore, runs: list[str]) -> float:
    """The fall rule the runs trained with (their stored configuration; runs made before it existed: 0)."""
    offsets = {}
    for run in runs:
        try:
            offset = run_config_value(store.read_run_config(run), "fall_z_offset", 0.0)
        except FileNotFoundError:  # a run written by hand, without run.json
            offset = 0.0
        if isinstance(offset, bool) or not isinstance(offset, (int, float)) or not math.isfinite(offset):
            raise TournamentError(
                f"run {run!r}: its run.json's fall_z_offset must be a finite number, got {str(offset)[:40]!r}"
            )
        offsets[run] = float(offset)
    if len(set(offsets.values())) > 1:
        raise TournamentError(
            f"the runs trained under different fall rules ({offsets}): choose one with --fall-z-offset"
        )
    return next(iter(offsets.values()))


def _plan(
    store: LeagueStore, name: str, kind: str, pairings: list, runs: list[str], policy_index: int, rules: dict
) -> TournamentPlan:
    """A plan from the keywords of a plan function: the ``MatchRules`` fields asked for (the rest the defaults) and
    the fall rule asked for, else the one the runs trained with. Its id is ``name`` plus whatever else decides
    its games (the hidden policy played, sampled actions, games per match and step limit where they are not the
    defaults, a fall rule asked for, the seed), so a tournament played under other rules is stored beside the
    first one, not over it."""
    rules = dict(rules)
    asked_fall_z_offset = rules.pop("fall_z_offset", None)
    match = MatchRules(**rules)
    default = MatchRules()
    name += f"-pi{policy_index + 1}" if policy_index else ""
    name += "-stochastic" if match.stochastic else ""
    name += f"_{match.games}games" if match.games != default.games else ""
    name += f"_max{match.max_steps}" if match.max_steps != default.max_steps else ""
    name += f"_fall{asked_fall_z_offset:g}" if asked_fall_z_offset is not None else ""
    fall_z_offset = training_fall_z_offset(store, runs) if asked_fall_z_offset is None else asked_fall_z_offset
    return TournamentPlan(f"{name}_seed{match.seed}", kind, pairings, match, fall_z_offset)


def sample_evenly(items: list, count: int | None) -> list:
    """At most ``count`` of ``items``, spread evenly and always keeping the last one."""
    if count is None or len(items) <= count:
        return list(items)
    picks = np.unique(np.linspace(len(items) - 1, 0, count).round().astype(int))
    return [items[i] for i in picks]


def _check_step(steps: list[int], run: str, step: int) -> int:
    """``step``, if ``run`` has a snapshot there (``TournamentError`` naming the steps it has if not)."""
    if step not in steps:
        raise TournamentError(f"run {run!r} has no snapshot at step {step} (it has {steps})")
    return step


def plan_vs_history(
    store: LeagueStore,
    run: str,
    at: int | None = None,
    policy_index: int = 0,
    history_sample: int | None = None,
    **rules,
) -> TournamentPlan:
    """``history_sample``: play only that many earlier snapshots, spread evenly (default: all of them)."""
    steps = _steps(store, run)
    final = steps[-1] if at is None else _check_step(steps, run, at)
    history = sample_evenly([s for s in steps if s < final], history_sample)
    if not history:
        raise TournamentError(f"run {run!r} has no snapshot before step {final}: its history is empty")
    player = PlayerSpec(run, final, policy_index)
    pairings = [(player, PlayerSpec(run, s)) for s in history]
    return _plan(store, f"vs-history_{run}_at{final}", "vs_history", pairings, [run], policy_index, rules)


def plan_cross(store: LeagueStore, run_a: str, run_b: str, policy_index: int = 0, **rules) -> TournamentPlan:
    steps_a, steps_b = _steps(store, run_a), set(_steps(store, run_b))
    common = [s for s in steps_a if s in steps_b]
    if not common:
        raise TournamentError(f"runs {run_a!r} and {run_b!r} have no snapshot at the same step")
    pairings = [(PlayerSpec(run_a, s, policy_index), PlayerSpec(run_b, s)) for s in common]
    return _plan(store, f"cross_{run_a}_vs_{run_b}", "cross", pairings, [run_a, run_b], policy_index, rules)


def plan_ladder(store: LeagueStore, runs: list[str], steps: list[int], **rules) -> TournamentPlan:
    """The matches that put the snapshots of several runs on one rating scale: at each of ``steps`` (which every
    run must have), every run against every other (they are tied across runs at equal stages), and each run's
    snapshot against its own at the stage before (tied along the run). The order of ``runs`` picks who is the
    player of each pair."""
    if len(runs) < 2 or len(set(runs)) != len(runs):
        raise TournamentError(f"a ladder needs two or more different runs, got {runs}")
    steps = sorted(set(steps))
    for run in runs:
        have = set(_steps(store, run))
        missing = [s for s in steps if s not in have]
        if missing:
            raise TournamentError(f"run {run!r} has no snapshot at steps {missing[:5]}")
    pairings = [(PlayerSpec(a, s), PlayerSpec(b, s)) for s in steps for i, a in enumerate(runs) for b in runs[i + 1 :]]
    pairings += [
        (PlayerSpec(run, later), PlayerSpec(run, earlier)) for run in runs for earlier, later in zip(steps, steps[1:])
    ]
    return _plan(store, f"ladder_{'+'.join(runs)}_{len(steps)}stages", "ladder", pairings, list(runs), 0, rules)


def plan_finals(store: LeagueStore, run_a: str, run_b: str, policy_index: int = 0, **rules) -> TournamentPlan:
    """The final snapshot of ``run_a`` against the final snapshot of ``run_b``: one match comparing where two runs
    ended, whatever their steps (a run of an ablation, its batch size changed, ends at another step)."""
    final_a, final_b = _steps(store, run_a)[-1], _steps(store, run_b)[-1]
    return _plan(
        store,
        f"finals_{run_a}_at{final_a}_vs_{run_b}_at{final_b}",
        "finals",
        [(PlayerSpec(run_a, final_a, policy_index), PlayerSpec(run_b, final_b))],
        [run_a, run_b],
        policy_index,
        rules,
    )


def plan_vs_reference(
    store: LeagueStore, run: str, opponent: str, policy_index: int = 0, at: int | None = None, **rules
) -> TournamentPlan:
    """Every snapshot of ``run`` against a reference opponent, or only the one at step ``at``."""
    if opponent not in REFERENCE_PLAYERS:
        raise TournamentError(f"--opponent must be one of {', '.join(REFERENCE_PLAYERS)}, got {opponent!r}")
    steps = _steps(store, run)
    if at is not None:
        steps = [_check_step(steps, run, at)]
    pairings = [(PlayerSpec(run, s, policy_index), PlayerSpec(opponent)) for s in steps]
    only = f"_at{at}" if at is not None else ""
    return _plan(store, f"vs-{opponent}_{run}{only}", f"vs_{opponent}", pairings, [run], policy_index, rules)


def run_match(
    store: LeagueStore,
    player: PlayerSpec,
    opponent: PlayerSpec,
    plan: TournamentPlan,
    on_game_end=None,
    should_stop=None,
) -> MatchResult:
    rules = plan.rules
    return play_match(
        load_player(store, player, rules.stochastic),
        load_player(store, opponent, rules.stochastic),
        games=rules.games,
        max_steps=rules.max_steps,
        seed=rules.seed,
        player_spec=player,
        opponent_spec=opponent,
        on_game_end=on_game_end,
        should_stop=should_stop,
        fall_z_offset=plan.fall_z_offset,
    )


def _match_task(
    store_uri: str, s3_endpoint: str, player: PlayerSpec, opponent: PlayerSpec, plan: TournamentPlan
) -> MatchResult:
    return run_match(LeagueStore(store_uri, s3_endpoint), player, opponent, plan)


def play_tournament(
    store: LeagueStore,
    plan: TournamentPlan,
    *,
    use_ray: bool = False,
    s3_endpoint: str = "",
    progress: bool = True,
    console: Console | None = None,
    should_stop=None,
    on_result=None,
) -> list[MatchResult]:
    """Every match of ``plan``, in this process or as Ray tasks, with a progress bar.

    ``should_stop()`` True (asked every control step here, every second on Ray) abandons the
    tournament with ``MatchCancelled``; its Ray tasks are cancelled. ``on_result(result)`` is called
    as each match ends (in the order they end).
    """
    console = console or Console(stderr=True)
    results: list[MatchResult] = []
    with Progress(console=console, disable=not progress) as bar:
        if use_ray:
            import ray

            task = ray.remote(num_cpus=1)(_match_task)
            refs = [task.remote(store.uri, s3_endpoint, a, b, plan) for a, b in plan.pairings]
            job = bar.add_task(f"{plan.kind}: matches", total=len(refs))
            order = {ref: i for i, ref in enumerate(refs)}
            done = [None] * len(refs)
            pending = list(refs)
            while pending:
                if should_stop is not None and should_stop():
                    for ref in pending:
                        ray.cancel(ref, force=True)
                    raise MatchCancelled(f"tournament cancelled with {len(pending)} matches unplayed")
                ready, pending = ray.wait(pending, num_returns=1, timeout=1.0)
                for ref in ready:
                    done[order[ref]] = ray.get(ref)
                    bar.advance(job)
                    if on_result is not None:
                        on_result(done[order[ref]])
            results = done
        else:
            job = bar.add_task(f"{plan.kind}: games", total=len(plan.pairings) * plan.rules.games)
            for a, b in plan.pairings:
                results.append(
                    run_match(store, a, b, plan, on_game_end=lambda: bar.advance(job), should_stop=should_stop)
                )
                if on_result is not None:
                    on_result(results[-1])
    return results


# --- results -----------------------------------------------------------------------------------
def print_results(plan: TournamentPlan, results: list[MatchResult], console: Console) -> None:
    table = Table(
        title=f"{plan.tournament_id}: {plan.rules.games} games a match, {plan.rules.max_steps}-step limit",
        box=box.SIMPLE_HEAD,
        show_edge=False,
        pad_edge=False,
        collapse_padding=True,
    )
    columns = ("player", "opponent", "won", "drawn", "frozen", "lost", "fell", "out", "score")
    labels = {
        "player": max(len(r.player.label) for r in results),
        "opponent": max(len(r.opponent.label) for r in results),
    }
    for column in columns:  # every label and header whole, even on an 80-column pipe
        table.add_column(
            column,
            justify="left" if column in labels else "right",
            no_wrap=True,
            min_width=labels.get(column, len(column)),
        )
    for r in results:
        table.add_row(
            r.player.label,
            r.opponent.label,
            str(r.wins),
            str(r.draws),
            str(r.frozen_draws),
            str(r.losses),
            str(r.falls),
            str(r.outs),
            f"{r.score:.3f}",
        )
    console.print(table)


def moving_average(values: np.ndarray, window: int) -> np.ndarray:
    window = max(1, min(window, len(values)))
    padded = np.pad(values, (window // 2, window - 1 - window // 2), mode="edge")
    return np.convolve(padded, np.ones(window) / window, mode="valid")


def plot_results(plan: TournamentPlan, results: list[MatchResult], window: int = 5) -> bytes:
    """A PNG in the style of figure 5: score against the opponent's training step, and its moving average."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = np.array([r.opponent.step if not r.opponent.is_reference else r.player.step for r in results], dtype=float)
    y = np.array([r.score for r in results])
    fig, ax = plt.subplots(figsize=(7, 4), dpi=100)
    ax.plot(x, y, "o", alpha=0.45, label="score of a match")
    ax.plot(x, moving_average(y, window), "-", linewidth=2, label=f"moving average ({window})")
    ax.axhline(0.5, color="grey", linewidth=0.8, linestyle="--")
    ax.set_ylim(-0.05, 1.05)
    first = results[0]
    if plan.kind == "vs_history":
        ax.set_xlabel("training step of the historical opponent")
        ax.set_title(f"{first.player.label} against its history")
    elif plan.kind == "cross":
        ax.set_xlabel("training step (both runs)")
        ax.set_title(f"{first.player.run} against {first.opponent.run} at equal steps")
    elif plan.kind == "finals":
        ax.set_xlabel(f"training step of {first.player.run}")
        ax.set_title(f"{first.player.label} against {first.opponent.label}")
    else:
        ax.set_xlabel("training step of the snapshot")
        ax.set_title(f"{first.player.run} against {first.opponent.run}")
    ax.set_ylabel("score (win 1, draw 0.5, loss 0)")
    ax.legend(loc="lower left")
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png")
    plt.close(fig)
    return buffer.getvalue()


# --- a tournament's progress, kept while it plays ---------------------------------------------
def progress_path(store: LeagueStore, tournament_id: str) -> str:
    """The matches played so far of a tournament not yet stored: JSON lines, one ``MatchResult`` each (not a
    ``.parquet`` file, so no reader of the results takes it for a table)."""
    return tournament_path(store, tournament_id, "progress.jsonl")


def _result_line(result: MatchResult) -> str:
    return json.dumps(dataclasses.asdict(result), sort_keys=True)


def _result_of(line: str) -> MatchResult:
    """The ``MatchResult`` of a progress line (``ValueError`` or ``TypeError`` when it is not one)."""
    values = json.loads(line)
    player, opponent = (PlayerSpec(**values.pop(seat)) for seat in ("player", "opponent"))
    result = MatchResult(player, opponent, **values)
    counts = {
        k: v for k, v in dataclasses.asdict(result).items() if k not in ("player", "opponent", "closest_approach")
    }
    specs = (player.run, player.step, player.policy_index, opponent.run, opponent.step, opponent.policy_index)
    if (
        not all(type(v) is int and v >= (-1 if k == "decided_without_contact" else 0) for k, v in counts.items())
        or [type(v) for v in specs] != [str, int, int, str, int, int]
        or type(result.closest_approach) not in (int, float)
        or result.wins + result.draws + result.losses + result.unstable > result.games
    ):
        raise ValueError(f"not a match's result: {line[:200]!r}")
    return result


def played_so_far(store: LeagueStore, plan: TournamentPlan, problems: list[str] | None = None) -> dict:
    """The matches of ``plan`` a stopped run of it played (its progress file), by pairing: only those of its
    pairings under its rules. A progress file that cannot be read is ignored whole (and said in ``problems``):
    its matches are played again."""
    path = progress_path(store, plan.tournament_id)
    if not store.exists(path):
        return {}
    try:
        results = [_result_of(line) for line in store.read_bytes(path).decode().splitlines() if line.strip()]
    except (CheckpointError, OSError, UnicodeDecodeError, ValueError, TypeError, AttributeError) as error:
        if problems is not None:
            problems.append(f"{path}: ignored, its matches are played again ({str(error)[:200]})")
        return {}
    wanted, rules = set(plan.pairings), plan.rules
    return {
        (r.player, r.opponent): r
        for r in results
        if (r.player, r.opponent) in wanted
        and (r.games, r.seed, r.max_steps) == (rules.games, rules.seed, rules.max_steps)
    }


def run_tournament(
    store: LeagueStore,
    plan: TournamentPlan,
    *,
    use_ray=False,
    s3_endpoint="",
    progress=True,
    console: Console | None = None,
    should_stop=None,
) -> tuple[list[MatchResult], str, str]:
    """Play, store the table and the plot; returns the results and both paths.

    Each match is kept as it ends (``progress_path``): a tournament stopped part way (cancelled, killed, the
    machine gone) plays only the matches it lacks when it is run again, and its table is the same. The
    progress file goes once the table is stored."""
    console = console or Console(stderr=True)
    problems: list[str] = []
    done = played_so_far(store, plan, problems)
    for problem in problems:
        console.print(problem)
    if done:
        console.print(f"{plan.tournament_id}: {len(done)} of {len(plan.pairings)} matches played before, kept")
    path = progress_path(store, plan.tournament_id)

    def keep(result: MatchResult) -> None:
        done[(result.player, result.opponent)] = result
        store.write_bytes(path, "".join(_result_line(r) + "\n" for r in done.values()).encode())

    todo = [pairing for pairing in plan.pairings if pairing not in done]
    if todo:
        play_tournament(
            store,
            dataclasses.replace(plan, pairings=todo),
            use_ray=use_ray,
            s3_endpoint=s3_endpoint,
            progress=progress,
            console=console,
            should_stop=should_stop,
            on_result=keep,
        )
    results = [done[pairing] for pairing in plan.pairings]
    table_path = save_results(store, results_table(plan, results))
    plot_path = tournament_path(store, plan.tournament_id, "png")
    store.write_bytes(plot_path, plot_results(plan, results))
    if store.exists(path):
        store.fs.delete_file(path)
    return results, table_path, plot_path


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m league.tournament", description=__doc__.split("\n\n")[0])
    kind = parser.add_mutually_exclusive_group(required=True)
    kind.add_argument("--vs-history", action="store_true", help="the run's final snapshot against its history")
    kind.add_argument("--cross", nargs=2, metavar=("RUN_A", "RUN_B"), help="A against B at equal steps")
    kind.add_argument("--finals", nargs=2, metavar=("RUN_A", "RUN_B"), help="A's final snapshot against B's")
    kind.add_argument("--opponent", choices=REFERENCE_PLAYERS, help="every snapshot of --run against a reference")
    parser.add_argument("--run", help="the run under test (--vs-history, --opponent)")
    parser.add_argument(
        "--at",
        type=int,
        help="the snapshot step to test (--vs-history: default the last; --opponent: default every snapshot)",
    )
    parser.add_argument(
        "--history-sample",
        type=int,
        default=None,
        help="--vs-history: play only this many earlier snapshots, spread evenly (default: all; "
        "the learning bench plays 20)",
    )
    add_store_arguments(parser)
    parser.add_argument("--games", type=int, default=MatchRules.games, help="games per match (default %(default)s)")
    parser.add_argument(
        "--max-steps", type=int, default=MatchRules.max_steps, help="control steps before a draw (default %(default)s)"
    )
    parser.add_argument("--seed", type=int, default=MatchRules.seed, help="seed of the games' starting positions")
    parser.add_argument("--policy-index", type=int, default=0, help="policy of the cascade to play (0: visible)")
    parser.add_argument("--stochastic", action="store_true", help="sample actions instead of playing the mean")
    parser.add_argument(
        "--fall-z-offset",
        type=float,
        default=None,
        help="the fall rule of the games (default: the one the runs trained with)",
    )
    parser.add_argument("--ray", action="store_true", help="spread the matches over Ray (ray.init())")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    for name in ("games", "max_steps"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.policy_index < 0:
        parser.error(f"--policy-index must be >= 0, got {args.policy_index}")
    if args.history_sample is not None and args.history_sample < 1:
        parser.error(f"--history-sample must be >= 1, got {args.history_sample}")
    if args.history_sample is not None and not args.vs_history:
        parser.error("--history-sample goes with --vs-history only")
    if args.at is not None and (args.cross or args.finals):
        parser.error(
            "--at goes with --vs-history or --opponent, not --cross (it plays every common step) or "
            "--finals (it plays the last ones)"
        )
    if (args.vs_history or args.opponent) and not args.run:
        parser.error("--run RUN is needed with --vs-history and --opponent")
    console = Console()
    try:
        store = LeagueStore(args.league, args.s3_endpoint)
        rules = dict(
            games=args.games,
            max_steps=args.max_steps,
            seed=args.seed,
            stochastic=args.stochastic,
            fall_z_offset=args.fall_z_offset,
        )
        if args.vs_history:
            plan = plan_vs_history(store, args.run, args.at, args.policy_index, args.history_sample, **rules)
        elif args.cross:
            plan = plan_cross(store, *args.cross, args.policy_index, **rules)
        elif args.finals:
            plan = plan_finals(store, *args.finals, args.policy_index, **rules)
        else:
            plan = plan_vs_reference(store, args.run, args.opponent, args.policy_index, args.at, **rules)
        # Refuse a damaged snapshot, or a policy index the run's cascade does not have, before any game is played.
        for player in {p for pairing in plan.pairings for p in pairing}:
            load_player(store, player)
        if args.ray:
            import ray

            ray.init(log_to_driver=False)
        results, table_path, plot_path = run_tournament(
            store, plan, use_ray=args.ray, s3_endpoint=args.s3_endpoint, progress=not args.quiet
        )
    except (TournamentError, CheckpointError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print_results(plan, results, console)
    console.print(f"results: {table_path}\nplot: {plot_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
