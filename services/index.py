"""The league's index: its runs, snapshots and results, and the tournaments played on it (the service's core).

``LeagueIndex`` is a plain class, used in one process (``--no-ray``, tests) or as the body of a named
Ray actor (``services.league_service.start_actor``). It keeps the index of runs, snapshots and
tournament results of a ``LeagueStore``, takes snapshot registrations from training runs
(``train.py --league-service NAME``), and schedules tournaments (``services.jobs``, played as Ray
tasks when Ray is running, else in this process), on demand and, with ``auto_tournaments``, whenever a
run adds a snapshot: the newest snapshot against an even sample of its history. Requests are checked
by ``services.requests``; the page is drawn by ``services.page``.
"""

from __future__ import annotations

import logging
import threading

import numpy as np

from league.arrays import CheckpointError, short
from league.match import MatchRules, load_player
from league.ratings import fit_ratings, plot_ratings
from league.results import ResultsCache, tournament_path
from league.store import LeagueStore, run_config_value
from league.tournament import (
    TournamentError,
    TournamentPlan,
    plan_cross,
    plan_vs_history,
    plan_vs_reference,
    run_tournament,
)
from services.jobs import JobRunner
from services.page import render_page
from services.requests import Limits, RequestError, TournamentRequest

_log = logging.getLogger("league_service")


class LeagueIndex:
    """Runs, snapshots and results of one league, and the tournaments played on it."""

    def __init__(
        self,
        uri: str,
        s3_endpoint: str = "",
        *,
        auto_tournaments: bool = False,
        history_sample: int = 8,
        auto_rules: dict | None = None,
        limits: Limits | None = None,
    ):
        self.store = LeagueStore(uri, s3_endpoint)
        self.s3_endpoint = s3_endpoint
        self.auto_tournaments = auto_tournaments
        self.history_sample = history_sample
        paper = MatchRules()
        self.auto_rules = {"games": paper.games, "max_steps": paper.max_steps, "seed": paper.seed, **(auto_rules or {})}
        self.limits = limits or Limits()
        self._lock = threading.Lock()
        self._snapshots: dict[str, set[int]] = {}
        self._registered: dict[str, set[int]] = {}
        """Steps registered by training runs (a second registration of one starts nothing)."""
        self._jobs = JobRunner(self.limits.jobs)
        """The tournaments started here, played in the background."""
        self._results_cache = ResultsCache()
        """The results tables as last read, each read again only when its file changes."""
        self._ratings: tuple[tuple | None, list[dict]] = (None, [])
        """The ratings and the signature of the results they were fitted from."""
        self._problems: dict[str, None] = {}
        """Entries of the store that were skipped, in the order found (each logged once)."""
        self.refresh()

    # --- the index ------------------------------------------------------------------------
    def _report(self, problems: list[str]) -> None:
        """Keep and log (once each) the entries of the store that were skipped."""
        with self._lock:
            new = [p for p in problems if p not in self._problems]
            self._problems.update(dict.fromkeys(new))
        for problem in new:
            _log.warning("skipped: %s", problem)

    def problems(self) -> list[str]:
        """Every entry of the store skipped so far: a bad entry is reported, never fatal."""
        self.refresh()
        self._results()
        with self._lock:
            return list(self._problems)

    def refresh(self) -> None:
        """Re-read every run's snapshots from the store (what was written without registering)."""
        problems: list[str] = []
        found = {run: {s.step for s in self.store.snapshots(run)} for run in self.store.runs(problems)}
        self._report(problems)
        with self._lock:
            for run, steps in found.items():
                self._snapshots.setdefault(run, set()).update(steps)

    def runs(self) -> list[dict]:
        self.refresh()
        with self._lock:
            index = {run: sorted(steps) for run, steps in self._snapshots.items()}
        rows, problems = [], []
        for run, steps in sorted(index.items()):
            try:
                config = self.store.read_run_config(run)
            except CheckpointError as error:
                problems.append(f"run {run!r} skipped: {error}")
                continue
            rows.append(
                {
                    "run": run,
                    "algo": run_config_value(config, "algo"),
                    "snapshots": len(steps),
                    "latest_step": steps[-1] if steps else None,
                }
            )
        self._report(problems)
        return rows

    def snapshots(self, run: str) -> list[int]:
        self._check_run(run)
        self.refresh()
        with self._lock:
            return sorted(self._snapshots.get(run, ()))

    def _check_run(self, run: str) -> None:
        try:
            known = self.store.has_run(run)
        except ValueError as error:
            raise RequestError(str(error)) from None
        if not known:
            raise RequestError(f"unknown run {run!r}", status=404)

    def register_snapshot(self, run: str, step: int) -> dict:
        """A training run saved a snapshot: index it (and start the automatic tournament).

        Idempotent: registering a step again (a retry, a replayed request) starts no new
        tournament, and neither does a step whose automatic tournament is stored already.
        """
        if isinstance(step, bool) or not isinstance(step, int) or not 0 <= step < 2**63:
            raise RequestError(f"step must be a non-negative integer, got {short(step)}")
        self._check_run(run)
        path = self.store.snapshot_path(run, step)
        if not self.store.exists(path):
            raise RequestError(f"run {run!r} has no snapshot file at step {step}", status=404)
        if not self.store.is_regular_file(path):
            raise RequestError(f"{path}: not a regular file (a link, a FIFO or a folder), not a snapshot", status=422)
        with self._lock:
            self._snapshots.setdefault(run, set()).add(step)
            count = len(self._snapshots[run])
            again = step in self._registered.setdefault(run, set())
            self._registered[run].add(step)
        job = skipped = None
        if self.auto_tournaments and count >= 2 and not again:
            request = {
                "kind": "vs_history",
                "run": run,
                "at": step,
                "history_sample": self.history_sample,
                **self.auto_rules,
            }
            try:
                plan = self.plan(request)
                if not self.store.exists(tournament_path(self.store, plan.tournament_id, "parquet")):
                    job = self.start_tournament(request)["job"]
            except RequestError as error:  # the league is busy, or a snapshot is damaged: training goes on
                skipped = str(error)
                _log.warning("no automatic tournament for %s at step %d: %s", run, step, error)
        return {
            "run": run,
            "step": step,
            "snapshots": count,
            "job": job,
            "registered_before": again,
            "tournament_skipped": skipped,
        }

    # --- tournaments --------------------------------------------------------------------
    def plan(self, request: dict | TournamentRequest) -> TournamentPlan:
        """The tournament a request asks for, planned on the league; ``RequestError`` for a bad one, before
        anything is played (a damaged snapshot, or a policy index it lacks, is found here)."""
        request = TournamentRequest.parse(request, self.limits)
        rules, run = request.rules, request.run
        try:
            if request.kind == "vs_history":
                history = request.history_sample or self.limits.history_sample
                plan = plan_vs_history(self.store, run, request.at, request.policy_index, history, **rules)
            elif request.kind == "cross":
                plan = plan_cross(self.store, run, request.run_b, request.policy_index, **rules)
            else:
                reference = request.kind[len("vs_") :]
                plan = plan_vs_reference(self.store, run, reference, request.policy_index, request.at, **rules)
            for player in sorted({p for pairing in plan.pairings for p in pairing}, key=lambda p: p.label):
                load_player(self.store, player)
            return plan
        except TournamentError as error:
            raise RequestError(str(error), status=404 if "unknown run" in str(error) else 400) from None
        except CheckpointError as error:  # a damaged or foreign snapshot: named, and nothing is played
            raise RequestError(str(error), status=422) from None
        except ValueError as error:
            raise RequestError(str(error)) from None

    def start_tournament(self, request: dict | TournamentRequest) -> dict:
        """Plan now (refusing a bad request at once), play in the background; returns the job id."""
        plan = self.plan(request)
        description = {"tournament": plan.tournament_id, "kind": plan.kind, "matches": len(plan.pairings)}
        job = self._jobs.submit(description, lambda should_stop: self._play(plan, should_stop))
        return {"job": job, "tournament": plan.tournament_id, "matches": len(plan.pairings)}

    def _play(self, plan: TournamentPlan, should_stop) -> dict:
        """Play and store the tournament (as Ray tasks when Ray is running); what its finished job reports."""
        try:
            import ray

            use_ray = ray.is_initialized()
        except ImportError:
            use_ray = False
        results, table_path, plot_path = run_tournament(
            self.store, plan, use_ray=use_ray, s3_endpoint=self.s3_endpoint, progress=False, should_stop=should_stop
        )
        self._plot_ratings()
        return {"results": [r.summary() for r in results], "table": table_path, "plot": plot_path}

    def cancel(self, job: str) -> dict:
        """Stop a running job (its matches are abandoned, nothing of it is stored); returns its state."""
        return self._jobs.cancel(job)

    def job(self, job: str) -> dict:
        return self._jobs.job(job)

    def wait(self, job: str, timeout: float = 600.0) -> dict:
        """Block until the job is no longer running (for scripts and tests)."""
        return self._jobs.wait(job, timeout)

    def _results(self):
        """Every stored result (skipping, and reporting, files that are not results tables): only the files
        changed since the last request are read."""
        return self._results_signed()[0]

    def _results_signed(self):
        problems: list[str] = []
        table, signature = self._results_cache.load(self.store, problems)
        self._report(problems)
        return table, signature

    def tournaments(self) -> dict:
        table = self._results()
        stored = []
        if table is not None:
            rows = table.to_pylist()
            for tid in sorted({r["tournament"] for r in rows}):
                mine = [r for r in rows if r["tournament"] == tid]
                stored.append(
                    {
                        "tournament": tid,
                        "kind": mine[0]["kind"],
                        "matches": len(mine),
                        "mean_score": _mean([r["score"] for r in mine]),
                        "created_at": mine[0]["created_at"],
                    }
                )
        return {"stored": stored, "jobs": self._jobs.jobs()}

    # --- ratings and the page -----------------------------------------------------------
    def ratings(self) -> list[dict]:
        """The ratings of every player, fitted again only when the stored results changed."""
        table, signature = self._results_signed()
        with self._lock:
            if self._ratings[0] == signature:
                return list(self._ratings[1])
        ratings = (
            []
            if table is None
            else [
                {"run": r.run, "step": r.step, "policy_index": r.policy_index, "rating": r.rating, "games": r.games}
                for r in fit_ratings(table)
            ]
        )
        with self._lock:
            self._ratings = (signature, ratings)
        return list(ratings)

    def _plot_ratings(self) -> None:
        table = self._results()
        if table is not None:
            self.store.write_bytes(f"{self.store.root}/ratings.png", plot_ratings(fit_ratings(table)))

    def plot(self, name: str) -> bytes:
        if len(name) > 250 or not name.replace("-", "").replace("_", "").replace(".", "").isalnum():
            raise RequestError(f"bad plot name {short(name)}")
        path = f"{self.store.root}/ratings.png" if name == "ratings" else f"{self.store.root}/tournaments/{name}.png"
        try:
            return self.store.read_bytes(path)
        except CheckpointError:
            raise RequestError(f"no plot named {name!r}", status=404) from None

    def page(self) -> str:
        """The standings, the latest payoff matrix and the plots, as one HTML page (``services.page``)."""
        return render_page(self.store.uri, self.ratings(), self._results(), self.problems())


def _mean(values) -> float | None:
    """The mean of the numbers that are not NaN (a match whose every game was unstable has none); None if none."""
    numbers = [v for v in values if v == v]
    return float(np.mean(numbers)) if numbers else None
