"""The self-play study: runs of each algorithm measured against each other and their own past, over seeds.

    python -m league.study --league league/pretrained             # the measures, from the stored results
    python -m league.study --league LEAGUE --play --runs A,B,...   # play the matches first (those not stored)
    python -m league.study --league league/pretrained --recheck   # play the stored matches again and compare
    python -m league.study --league LEAGUE --runs A,B,... --ship league/pretrained   # copy what they rest on
    python -m league.study --league league/pretrained --agents    # the runs as stored: draw rates, curve by 1M

The runs of a study share their snapshot steps (same batch, same ``save_every``). Its **stages** are
``--stages`` of those steps spread evenly, the last one (the *final*) included. What is played (every
match deterministic, seeded, under the fall rule the runs trained with):

| measure | matches |
| --- | --- |
| generalisation | each final against ``still`` and ``random`` (30 games, 500 steps) |
| history (figure 5a) | each final against its own run's snapshots at the earlier stages (20 of them; 10 games of 5000 steps each) |
| ladder | at every stage every run against every other, and each run's snapshot against its own of the stage before |
| curve | every snapshot the runs have in common against ``still`` (10 games, 500 steps): the approach over training |

From them, each with a 95 % interval over seeds (Student's t, the seeds of an algorithm as its units):

- **cross-play** (figure 5b): the ladder's games of algorithm A's runs against B's, the mean score over the
  stages of the last third of training, for every pair of seeds; the interval has A's seeds as units (each
  one's mean against all of B's);
- **history**: each final's mean score against its history, and the trend of its score with the opponent's
  age (the slope of a line fitted to score against (final step - opponent step), per million steps);
- **ratings**: Bradley-Terry ratings (``league.ratings``) of every snapshot played, all runs together,
  against training step per algorithm; the **growth over the second half** is each run's rating at its
  final minus at the stage nearest half of it;
- **generalisation**: each final's score against ``still`` and ``random`` and its closest approach to ``still``;
- **the curve against still**: each run's snapshots by fifth of the final (mean score, wins, median closest
  approach), and per algorithm each fifth's mean score with its interval over seeds (these games are left out
  of the ratings: they would tie every snapshot to ``still``);
- **how games ended**, both sides: wins by toppling the opponent and by pushing it out, losses by falling
  and by stepping out, draws (frozen ones apart), per algorithm over its finals' matches.

The report (``report.md``, ``study.json``, PNG plots) goes to ``--out``. ``--ship DIR`` copies each run's
``run.json``, its final snapshot, its other snapshots (their visible policy) and the study's results
tables into the league ``DIR`` (the repository's ``league/pretrained``): the measures are then computed from it alone, and ``--recheck`` plays again every
stored match whose players are shipped and reports any that differ (matches are seeded: none should).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import re
import sys

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from league.arrays import decode_arrays, flatten_state
from league.match import PlayerSpec
from league.ratings import fit_ratings
from league.results import checked_results, load_all_results, tournament_path
from league.store import LeagueStore, add_store_arguments, run_config_value
from league.study_report import Interval, write_report
from league.tournament import (
    TournamentError,
    TournamentPlan,
    plan_ladder,
    plan_vs_history,
    plan_vs_reference,
    play_tournament,
    run_tournament,
    sample_evenly,
)


@dataclasses.dataclass(frozen=True)
class StudyRules:
    """Games per match and step limits of the study's three kinds of match."""

    reference: tuple[int, int] = (30, 500)
    """Generalisation (against still and random): the learning goal's 30 games of at most 500 steps."""
    history: tuple[int, int] = (10, 5000)
    """Against the history: the paper's 5000-step test games, 10 a match (200 over the 20 opponents: a
    deterministic final that freezes plays each draw to the limit, so 30 a match would cost hours)."""
    ladder: tuple[int, int] = (30, 500)
    """The ladder's matches."""
    curve: tuple[int, int] = (10, 500)
    """Every snapshot against still: 10 games a snapshot (a run has a hundred or more; 30 would triple the
    cost for a curve that is read by fifths of the run, 200 or more games each)."""

    def of(self, kind: str) -> dict:
        games, max_steps = getattr(self, kind)
        return dict(games=games, max_steps=max_steps)


STAGES = 21
"""The final and 20 earlier stages: the history the final meets, and the ladder's rungs."""
CURVE_SPANS = 5
"""The curve against still is read by fifths of the final's step."""
CURVE_KIND = "curve_vs_still"
"""The kind of the curve's rows (apart from the finals' ``vs_still``, and left out of the ratings)."""


@dataclasses.dataclass
class Study:
    """The runs of a study, grouped by algorithm, and the stages they are measured at."""

    store: LeagueStore
    runs: dict[str, list[str]]
    """Algorithm -> its runs, in the order given (one per seed)."""
    stages: list[int]
    """The snapshot steps every run has, spread evenly; the last is the final."""
    steps: list[int]
    """Every snapshot step the runs have in common (the curve's)."""
    rules: StudyRules = StudyRules()

    @classmethod
    def of(cls, store: LeagueStore, runs: list[str], stages: int = STAGES, rules: StudyRules = StudyRules()) -> "Study":
        if not runs:
            raise TournamentError("a study needs runs: none given")
        by_algo: dict[str, list[str]] = {}
        common: set[int] | None = None
        for run in runs:
            if not store.has_run(run):
                raise TournamentError(f"unknown run {run!r} in the league {store.uri!r} (runs: {store.runs()})")
            algo = run_config_value(store.read_run_config(run), "algo")
            by_algo.setdefault(str(algo), []).append(run)
            steps = {s.step for s in store.snapshots(run)}
            common = steps if common is None else common & steps
        if not common:
            raise TournamentError(f"runs {runs} have no snapshot step in common")
        ordered = dict(sorted(by_algo.items(), key=lambda item: (item[0] != "pc", item[0])))  # PC first: "pc vs clip"
        return cls(store, ordered, sample_evenly(sorted(common), stages), sorted(common), rules)

    @property
    def all_runs(self) -> list[str]:
        return [run for runs in self.runs.values() for run in runs]

    @property
    def final(self) -> int:
        return self.stages[-1]

    def algo_of(self, run: str) -> str:
        return next(algo for algo, runs in self.runs.items() if run in runs)

    def history_plan(self, run: str) -> TournamentPlan:
        """The run's final against its snapshots at the earlier stages (its own id: ``league.tournament``'s
        vs-history of the same final may sample other steps)."""
        plan = plan_vs_history(self.store, run, at=self.final, **self.rules.of("history"))
        final = PlayerSpec(run, self.final)
        return dataclasses.replace(
            plan,
            tournament_id=f"study-{plan.tournament_id}_{len(self.stages) - 1}stages",
            pairings=[(final, PlayerSpec(run, s)) for s in self.stages[:-1]],
        )

    def curve_plan(self, run: str) -> TournamentPlan:
        """The run's snapshots at every step of the study against still (its id names the last step, so a run
        that trained on is a new curve, not a stale one)."""
        plan = plan_vs_reference(self.store, run, "still", **self.rules.of("curve"))
        return dataclasses.replace(
            plan,
            tournament_id=f"study-curve-{plan.tournament_id}_to{self.final}",
            kind=CURVE_KIND,
            pairings=[(PlayerSpec(run, s), PlayerSpec("still")) for s in self.steps],
        )

    def plans(self) -> list[TournamentPlan]:
        """Every tournament the measures need (ids fixed by the runs, steps and rules: stored once)."""
        plans = []
        for run in self.all_runs:
            for opponent in ("still", "random"):
                plans.append(plan_vs_reference(self.store, run, opponent, at=self.final, **self.rules.of("reference")))
            plans.append(self.history_plan(run))
            plans.append(self.curve_plan(run))
        if len(self.all_runs) > 1:
            plans.append(plan_ladder(self.store, self.all_runs, self.stages, **self.rules.of("ladder")))
        return plans


# --- playing -----------------------------------------------------------------------------------
def stored_ids(store: LeagueStore) -> set[str]:
    results = load_all_results(store)
    return set() if results is None else set(results.column("tournament").to_pylist())


def play(study: Study, *, use_ray: bool = False, progress: bool = True) -> list[str]:
    """Play and store the study's tournaments that are not stored yet; returns the ids played."""
    have = stored_ids(study.store)
    played = []
    for plan in study.plans():
        if plan.tournament_id in have:
            continue
        print(f"playing {plan.tournament_id}: {len(plan.pairings)} matches", flush=True)
        run_tournament(study.store, plan, use_ray=use_ray, progress=progress)
        played.append(plan.tournament_id)
    return played


def recheck(study: Study, *, use_ray: bool = False, progress: bool = True) -> list[str]:
    """Play again every stored match of the study whose players are all in the store, and compare its counts
    with the stored ones; returns a line for each match that differs (none: the results are reproduced)."""
    results = load_all_results(study.store)
    stored = (
        {}
        if results is None
        else {
            (row["tournament"], row["player_run"], row["player_step"], row["opponent_run"], row["opponent_step"]): row
            for row in results.to_pylist()
        }
    )
    shipped = {(run, s.step) for run in study.all_runs for s in study.store.snapshots(run)}
    differ, checked = [], 0
    for plan in study.plans():
        pairings = [
            (a, b)
            for a, b in plan.pairings
            if all(p.is_reference or (p.run, p.step) in shipped for p in (a, b))
            and (plan.tournament_id, a.run, a.step, b.run, b.step) in stored
        ]
        if not pairings:
            continue
        part = dataclasses.replace(plan, pairings=pairings)
        for r in play_tournament(study.store, part, use_ray=use_ray, progress=progress):
            row = stored[(plan.tournament_id, r.player.run, r.player.step, r.opponent.run, r.opponent.step)]
            checked += 1
            now = (r.wins, r.draws, r.losses, r.falls, r.outs)
            before = (row["wins"], row["draws"], row["losses"], row["falls"], row["outs"])
            if now != before:
                differ.append(
                    f"{plan.tournament_id}: {r.player.label} vs {r.opponent.label}: stored "
                    f"{before}, played {now} (wins, draws, losses, falls, outs)"
                )
    print(f"recheck: {checked} stored matches played again, {len(differ)} differ", flush=True)
    return differ


# --- the measures ------------------------------------------------------------------------------
def study_rows(study: Study) -> list[dict]:
    """The stored rows of the study's tournaments."""
    ids = {plan.tournament_id for plan in study.plans()}
    results = load_all_results(study.store)
    rows = [] if results is None else [r for r in results.to_pylist() if r["tournament"] in ids]
    missing = sorted(ids - {r["tournament"] for r in rows})
    if missing:
        raise TournamentError(
            f"the study's tournaments {missing[:3]}{' ...' if len(missing) > 3 else ''} are not "
            f"stored: play them first (--play)"
        )
    return rows


def measure(study: Study) -> dict:
    """Every measure of the module docstring, as plain numbers (JSON), from the stored results."""
    rows = study_rows(study)
    kind = lambda k: [r for r in rows if r["kind"] == k]  # noqa: E731
    out: dict = {"runs": study.runs, "stages": study.stages, "final": study.final}

    # generalisation
    general = {}
    for run in study.all_runs:
        still = next(r for r in kind("vs_still") if r["player_run"] == run)
        rand = next(r for r in kind("vs_random") if r["player_run"] == run)
        general[run] = {"vs_still": still["score"], "approach": still["closest_approach"], "vs_random": rand["score"]}
    out["generalisation"] = general

    # history: mean score and the trend with the opponent's age
    history = {}
    for run in study.all_runs:
        games = sorted((r for r in kind("vs_history") if r["player_run"] == run), key=lambda r: r["opponent_step"])
        ages = np.array([(study.final - r["opponent_step"]) / 1e6 for r in games])
        scores = np.array([r["score"] for r in games])
        slope = float(np.polyfit(ages, scores, 1)[0]) if len(games) > 1 else math.nan
        history[run] = {
            "mean": float(scores.mean()),
            "slope_per_million_steps": slope,
            "curve": [[int(r["opponent_step"]), float(r["score"])] for r in games],
        }
    out["history"] = history

    # ratings: all the study's games together but the curve's
    ratings = fit_ratings(pa.Table.from_pylist([r for r in rows if r["kind"] != CURVE_KIND]))
    by_player = {(r.run, r.step): r.rating for r in ratings if r.policy_index == 0}
    half = min(study.stages, key=lambda s: abs(s - study.final / 2))
    out["ratings"] = {
        run: [[s, by_player[(run, s)]] for s in study.stages if (run, s) in by_player] for run in study.all_runs
    }
    out["references"] = {run: rating for (run, step), rating in by_player.items() if step < 0}
    out["rating_growth"] = {run: by_player[(run, study.final)] - by_player[(run, half)] for run in study.all_runs}
    out["half"] = half

    # cross-play over the last third, every seed of one algorithm against every seed of another
    last_third = [s for s in study.stages if s >= 2 * study.final / 3]
    cross = {}
    algos = list(study.runs)
    for i, a in enumerate(algos):
        for b in algos[i + 1 :]:
            matrix = {}
            for ra in study.runs[a]:
                for rb in study.runs[b]:
                    scores = []
                    for r in kind("ladder"):
                        if r["player_step"] != r["opponent_step"] or r["player_step"] not in last_third:
                            continue
                        if (r["player_run"], r["opponent_run"]) == (ra, rb):
                            scores.append(r["score"])
                        elif (r["player_run"], r["opponent_run"]) == (rb, ra):
                            scores.append(1.0 - r["score"])
                    matrix[f"{ra} vs {rb}"] = float(np.mean(scores)) if scores else math.nan
            per_seed = [np.nanmean([matrix[f"{ra} vs {rb}"] for rb in study.runs[b]]) for ra in study.runs[a]]
            cross[f"{a} vs {b}"] = {
                "pairs": matrix,
                "per_seed": [float(v) for v in per_seed],
                "interval": dataclasses.asdict(Interval.of(per_seed)),
                "stages": last_third,
            }
    out["cross"] = cross

    # the curve against still, by fifth of the final
    bounds = [study.final * i / CURVE_SPANS for i in range(CURVE_SPANS + 1)]
    curve = {}
    for run in study.all_runs:
        games = [r for r in kind(CURVE_KIND) if r["player_run"] == run]
        spans = []
        for low, high in zip(bounds, bounds[1:]):
            spans.append(curve_cell([r for r in games if low < r["player_step"] <= high]))
        curve[run] = {"spans": spans}
    out["curve"] = {"bounds": bounds, "runs": curve, "rules": list(study.rules.curve)}

    # how games ended, for both sides, over each algorithm's finals' matches (references and history)
    ended = {}
    for algo, runs in study.runs.items():
        mine = [
            r
            for r in rows
            if r["player_run"] in runs
            and r["player_step"] == study.final
            and r["kind"] in ("vs_still", "vs_random", "vs_history")
        ]
        counts = {
            name: int(sum(max(r[name], 0) for r in mine))
            for name in (
                "games",
                "wins",
                "opponent_falls",
                "opponent_outs",
                "losses",
                "falls",
                "outs",
                "draws",
                "frozen_draws",
            )
        }
        ended[algo] = counts
    out["games_ended"] = ended

    # per algorithm: the intervals over its seeds
    out["by_algo"] = {
        algo: {
            "vs_still": dataclasses.asdict(Interval.of([general[r]["vs_still"] for r in runs])),
            "vs_random": dataclasses.asdict(Interval.of([general[r]["vs_random"] for r in runs])),
            "approach": dataclasses.asdict(Interval.of([general[r]["approach"] for r in runs])),
            "vs_history": dataclasses.asdict(Interval.of([history[r]["mean"] for r in runs])),
            "history_slope": dataclasses.asdict(Interval.of([history[r]["slope_per_million_steps"] for r in runs])),
            "rating_growth": dataclasses.asdict(Interval.of([out["rating_growth"][r] for r in runs])),
            "curve_spans": [
                dataclasses.asdict(Interval.of([curve[r]["spans"][i]["score"] for r in runs]))
                for i in range(CURVE_SPANS)
            ],
        }
        for algo, runs in study.runs.items()
    }
    return out


def curve_cell(rows: list[dict]) -> dict:
    """One cell of a curve against still, over the snapshots' matches in ``rows``: their mean score, the wins
    and games summed, and their median closest approach (score and approach None when there are none)."""
    return {
        "score": float(np.mean([r["score"] for r in rows])) if rows else None,
        "wins": int(sum(r["wins"] for r in rows)),
        "games": int(sum(r["games"] for r in rows)),
        "closest_approach": float(np.median([r["closest_approach"] for r in rows])) if rows else None,
    }


def curve_by_span(
    rows: list[dict], run: str, every: int = 1_000_000, total: int = 0, rules: StudyRules = StudyRules()
) -> dict[int, dict]:
    """A run's curve against still by spans of ``every`` steps, from stored result ``rows``: its snapshots'
    deterministic matches against still under the curve's rules (``StudyRules.curve``, whichever tournament
    played them: the study's curve or ``league.tournament --opponent still``), one per snapshot (the latest
    stored). Span ``k`` holds the snapshots at steps in (k * every, (k + 1) * every] (step 0 in span 0, and a
    snapshot past the budget ``total``, if given, in its last span, as ``training_draw_rates`` counts), each span a
    ``curve_cell``. Lets a run be read over training before it is part of a study, or when it is one alone."""
    games, max_steps = rules.curve
    latest: dict[int, dict] = {}
    for r in rows:
        if (
            r["player_run"] == run
            and r["player_policy_index"] == 0
            and r["opponent_run"] == "still"
            and r["kind"] in ("vs_still", CURVE_KIND)
            and (r["games"], r["max_steps"]) == (games, max_steps)
            and not r["stochastic"]
        ):
            step = r["player_step"]
            if step not in latest or r["created_at"] > latest[step]["created_at"]:
                latest[step] = r
    spans: dict[int, list[dict]] = {}
    for step, r in latest.items():
        spans.setdefault(span_of(step, every, total), []).append(r)
    return {span: curve_cell(spans[span]) for span in sorted(spans)}


def curve_table(
    store: LeagueStore, runs: list[str], every: int = 1_000_000, problems: list[str] | None = None
) -> list[str]:
    """A Markdown table of each of ``runs``' curve against still (``curve_by_span``) from the league's stored
    results, a column per span of ``every`` steps (cells: mean score, wins/games, median closest approach; "-"
    where no snapshot of the span was played). Empty when none of the runs has a snapshot played so. A results
    table that cannot be read is skipped and said in ``problems``."""
    results = load_all_results(store, problems)
    rows = [] if results is None else results.to_pylist()
    curves = {}
    for run in runs:
        total = int(run_config_value(store.read_run_config(run), "total_steps", 0))
        curve = curve_by_span(rows, run, every, total)
        if curve:
            curves[run] = curve
    if not curves:
        return []
    columns = max(max(curve) for curve in curves.values()) + 1

    def label(span: int) -> str:
        return f"{span * every / 1e6:g}-{(span + 1) * every / 1e6:g}M"

    def text(cell: dict | None) -> str:
        if cell is None:
            return "-"
        return f"{cell['score']:.2f} {cell['wins']}/{cell['games']} {cell['closest_approach']:.2f}"

    lines = ["| run | " + " | ".join(label(c) for c in range(columns)) + " |", "| --- |" + " --- |" * columns]
    for run, curve in curves.items():
        lines.append(f"| {run} | " + " | ".join(text(curve.get(c)) for c in range(columns)) + " |")
    return lines


# --- shipping ----------------------------------------------------------------------------------
def ship(study: Study, into: LeagueStore) -> list[str]:
    """Copy into ``into`` each run's run.json, its final snapshot (byte for byte), its other snapshots at the
    study's steps (the curve plays them all) reduced to their visible policy (``agent.policy.visible_policy``: they play as the full ones
    do, at an eighth of a PC snapshot's size), and the study's results tables; returns the paths written
    (each write atomic). What ``into`` holds of other runs is left alone, and so is a snapshot it
    already holds with the same visible policy (a whole one kept by ``keep`` stays whole)."""
    from agent.policy import visible_policy

    written = []
    for run in study.all_runs:
        into.write_run_config(run, study.store.read_run_config(run))
        written.append(into.run_path(run) + "/run.json")
        for step in study.steps:
            source, target = study.store.snapshot_path(run, step), into.snapshot_path(run, step)
            if step == study.final:
                into.write_bytes(target, study.store.read_bytes(source))
            else:
                reduced = visible_policy(*study.store.load_snapshot(run, step))
                if into.exists(target) and _same_policy(visible_policy(*into.load_snapshot(run, step)), reduced):
                    continue
                into.save_snapshot(run, step, *reduced)
            written.append(target)
    rows = study_rows(study)
    for tournament_id in sorted({r["tournament"] for r in rows}):
        table = pa.Table.from_pylist([r for r in rows if r["tournament"] == tournament_id])
        sink = pa.BufferOutputStream()
        pq.write_table(checked_results(table), sink)
        path = tournament_path(into, tournament_id, "parquet")
        into.write_bytes(path, sink.getvalue().to_pybytes())
        written.append(path)
    return written


def _same_policy(a: tuple[dict, dict], b: tuple[dict, dict]) -> bool:
    """Whether two (state, metadata) pairs hold the same arrays (the same names, shapes and values)."""
    first, second = flatten_state(a[0]), flatten_state(b[0])
    return first.keys() == second.keys() and all(np.array_equal(first[k], second[k]) for k in first)


def keep(store: LeagueStore, into: LeagueStore, run: str) -> list[str]:
    """Copy ``run`` as it stands into ``into``, so that ``--resume`` continues it there exactly: its run.json,
    training state and log byte for byte, its latest snapshot whole and every earlier one reduced to its visible
    policy (all a history opponent plays; ``visible_policy``), about 60 kB each. Snapshots ``into`` already has
    are left alone. Safe while the run trains: the training state is read first and only the snapshots up to its
    step are copied (a trainer writes a snapshot before the state of its step). Returns the paths written."""
    from agent.policy import visible_policy

    if not store.has_run(run):
        raise TournamentError(f"unknown run {run!r} in the league {store.uri!r} (runs: {store.runs()})")
    written = []
    into.write_run_config(run, store.read_run_config(run))
    written.append(into.run_path(run) + "/run.json")
    state_path = store.training_state_path(run)
    if store.exists(state_path):
        state = store.read_bytes(state_path)
        saved_step = int(decode_arrays(state, where=state_path, kind="training_state")[1]["step"])  # checked
        into.write_bytes(into.training_state_path(run), state)
        written.append(into.training_state_path(run))
        snapshots = [s for s in store.snapshots(run) if s.step <= saved_step]
    else:
        snapshots = store.snapshots(run)
    for index, snapshot in enumerate(snapshots):
        target = into.snapshot_path(run, snapshot.step)
        if into.exists(target):
            continue
        if index == len(snapshots) - 1:
            into.write_bytes(target, store.read_bytes(snapshot.path))
        else:
            into.save_snapshot(run, snapshot.step, *visible_policy(*store.load_snapshot(run, snapshot.step)))
        written.append(target)
    log = f"{store.root}/{run}.log"
    if store.exists(log):
        into.write_bytes(f"{into.root}/{run}.log", store.read_bytes(log, limit=1 << 30))
        written.append(f"{into.root}/{run}.log")
    return written


def agents_table(store: LeagueStore, runs: list[str]) -> list[str]:
    """A Markdown table of ``runs`` as the league holds them: algorithm, seed, steps trained of the run's budget
    (its training state's step, else its latest snapshot's), snapshots (count, first and last step), and
    which of them are whole (the others reduced to their visible policy, as ``keep`` and ``ship`` store them)."""
    lines = [
        "| run | algorithm | seed | steps trained | of | snapshots | first, last | whole |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for run in runs:
        if not store.has_run(run):
            raise TournamentError(f"unknown run {run!r} in the league {store.uri!r} (runs: {store.runs()})")
        config = store.read_run_config(run)
        snapshots = store.snapshots(run)
        if store.exists(store.training_state_path(run)):
            trained = int(store.load_training_state(run)[1]["step"])
        else:
            trained = snapshots[-1].step if snapshots else 0
        whole = [s.step for s in snapshots if store.load_snapshot(run, s.step)[1].get("visible_of") is None]
        whole_text = "all" if len(whole) == len(snapshots) else ", ".join(f"{step:,}" for step in whole) or "none"
        span = f"{snapshots[0].step:,}, {snapshots[-1].step:,}" if snapshots else "-"
        lines.append(
            f"| {run} | {run_config_value(config, 'algo')} | {run_config_value(config, 'seed')} | {trained:,} "
            f"| {int(run_config_value(config, 'total_steps', 0)):,} "
            f"| {len(snapshots)} | {span} | {whole_text} |"
        )
    return lines


UPDATE_LINE = re.compile(r"^update \d+/\d+\s+steps ([\d,]+) .*?\bgames (\d+): win \S+ draw (\S+) ")
"""An update's first line in a run's log, as ``selfplay/train.py``'s ``progress_line`` prints it: the step it
reached, the training games that ended in it and the share of them seat 0 drew."""


def span_of(step: int, every: int, total: int = 0) -> int:
    """The span of ``every`` steps that ``step`` falls in: span ``k`` holds (k * every, (k + 1) * every], step 0
    span 0, and a step past the budget ``total`` (if given) its last span (a run ends on the first update at or
    past its budget: 10,000,384 steps for 10M)."""
    span = max(step - 1, 0) // every
    return span if total <= 0 else min(span, (total - 1) // every)


def training_draw_rates(log: str, every: int = 500_000, total: int = 0) -> tuple[dict[int, float], int]:
    """Seat 0's draw rate in training by spans of ``every`` steps, from a run's log: span ``k`` holds the
    updates that reached a step in (k * every, (k + 1) * every], each weighted by its games, and the last span
    of the budget ``total`` (if given) also the update that passed it (a run ends on the first update at or
    past its budget: 10,000,384 steps for 10M). A log holds every
    session of a run; an update logged twice (run again after a resume from an earlier state) counts as its
    last logging, the one the run went on from. Returns the rates by span and the last step logged."""
    by_step: dict[int, tuple[int, float]] = {}
    for line in log.splitlines():
        match = UPDATE_LINE.match(line)
        if match:
            by_step[int(match.group(1).replace(",", ""))] = (int(match.group(2)), float(match.group(3)))
    games: dict[int, int] = {}
    draws: dict[int, float] = {}
    for step, (count, rate) in by_step.items():
        if count and math.isfinite(rate):
            span = span_of(step, every, total)
            games[span] = games.get(span, 0) + count
            draws[span] = draws.get(span, 0.0) + count * rate
    return {span: draws[span] / games[span] for span in sorted(games)}, max(by_step, default=0)


def training_draws_table(store: LeagueStore, runs: list[str], every: int = 500_000, per_column: int = 4) -> list[str]:
    """A Markdown table of seat 0's draw rate in training (``training_draw_rates``) of each of ``runs`` whose log
    the league holds (``<run>.log``, as ``keep`` stores it), ``per_column`` spans of ``every`` steps a column;
    a span without games shows as "-", and a run not trained to its budget has its last span marked with the
    step its log reaches."""
    rows = []
    width = every * per_column
    columns = 0
    for run in runs:
        log = f"{store.root}/{run}.log"
        if not store.exists(log):
            continue
        total = int(run_config_value(store.read_run_config(run), "total_steps", 0))
        rates, last = training_draw_rates(store.read_bytes(log, limit=1 << 30).decode(errors="replace"), every, total)
        if not rates:
            continue
        cells: dict[int, list[str]] = {}  # a span without games, before the last one, shows as "-"
        for span in range(max(rates) + 1):
            cells.setdefault(span // per_column, []).append(f"{rates[span]:.2f}" if span in rates else "-")
        if last < total:
            cells[max(cells)][-1] += f" (to {last / 1e6:.2f}M)"
        columns = max(columns, max(cells) + 1)
        rows.append((run, cells))
    if not rows:
        return []

    def label(column: int) -> str:
        low, high = column * width / 1e6, (column + 1) * width / 1e6
        return f"to {high:g}M" if column == 0 else f"{low:g}-{high:g}M"

    lines = [
        "| run | " + " | ".join(label(c) for c in range(columns)) + " |",
        "| --- |" + " --- |" * columns,
    ]
    for run, cells in rows:
        lines.append(f"| {run} | " + " | ".join(", ".join(cells.get(c, [])) for c in range(columns)) + " |")
    return lines


# --- the command -------------------------------------------------------------------------------
def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m league.study", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    add_store_arguments(parser)
    parser.add_argument("--runs", default="", help="comma-separated runs of the study (default: every run stored)")
    parser.add_argument("--stages", type=int, default=STAGES, help="stages the ladder plays (default %(default)s)")
    parser.add_argument("--play", action="store_true", help="play the study's tournaments not stored yet")
    parser.add_argument(
        "--recheck",
        action="store_true",
        help="play the stored matches again (those whose snapshots are stored) and compare",
    )
    parser.add_argument("--ship", default="", metavar="LEAGUE", help="copy what the study rests on into LEAGUE")
    parser.add_argument(
        "--keep",
        default="",
        metavar="LEAGUE",
        help="only copy each run as it stands into LEAGUE, to continue there (its state, snapshots and log)",
    )
    parser.add_argument(
        "--agents",
        action="store_true",
        help="only print tables of the runs as the league holds them, their training games' draw rate and their "
        "snapshots' score against still by 1M steps (those played)",
    )
    parser.add_argument("--ray", action="store_true", help="spread the matches over Ray (ray.init())")
    parser.add_argument("--out", default="bench-results/study", help="folder of report.md, study.json, study.png")
    args = parser.parse_args(argv)
    if args.stages < 2:
        parser.error(f"--stages must be >= 2, got {args.stages}")
    try:
        store = LeagueStore(args.league, args.s3_endpoint)
        runs = [r for r in args.runs.split(",") if r] or store.runs()
        if args.agents:
            print("\n".join(agents_table(store, runs)))
            draws = training_draws_table(store, runs)
            if draws:
                print(f"\nSeat 0's draw rate in training by {500_000:,} steps (the runs' logs):\n")
                print("\n".join(draws))
            problems: list[str] = []
            curve = curve_table(store, runs, problems=problems)
            for problem in problems:
                print(f"warning: {problem}", file=sys.stderr)
            if curve:
                games, max_steps = StudyRules().curve
                print(
                    f"\nEvery snapshot played against still ({games} games of {max_steps} steps, deterministic) "
                    f"by {1_000_000:,} steps; cells: mean score, wins/games, median closest approach:\n"
                )
                print("\n".join(curve))
            return 0
        if args.keep:
            target = LeagueStore(args.keep)
            for run in runs:
                print(f"{run}: kept {len(keep(store, target, run))} files in {target.uri}")
            return 0
        study = Study.of(store, runs, args.stages)
        if args.ray:
            import ray

            ray.init(log_to_driver=False)
        if args.play:
            play(study, use_ray=args.ray)
        if args.recheck:
            differ = recheck(study, use_ray=args.ray)
            for line in differ:
                print(f"differs: {line}")
            if differ:
                return 1
        measures = measure(study)
        if args.ship:
            target = LeagueStore(args.ship)
            print(f"shipped {len(ship(study, target))} files into {target.uri}")
    except (TournamentError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    for line in write_report(measures, args.out):
        print(line)
    print(f"report: {os.path.join(args.out, 'report.md')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
