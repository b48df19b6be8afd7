"""Tournament results as stored: one checked Parquet table per tournament, and reading them all back.

A tournament's results go to ``<league>/tournaments/<id>.parquet``, one row per match
(``RESULT_COLUMNS``: both players, the games' counts, the score, how games ended, the rules).
Reading is defensive: ``checked_results`` refuses a table whose columns, types or counts cannot be
(a file of junk, a missing column, more wins than games) and ``ResultsCache`` skips and names such
a file, so that one bad file hides none of the others; it reads each file once per version.
Tables stored by earlier versions, without the newer columns, read with those columns'
``_RESULT_DEFAULTS``.
"""

from __future__ import annotations

import datetime
import io
import threading
from typing import TYPE_CHECKING

import pyarrow as pa
import pyarrow.parquet as pq

from league.arrays import CheckpointError
from league.match import MatchResult
from league.store import LeagueStore

if TYPE_CHECKING:
    from league.tournament import TournamentPlan

RESULT_COLUMNS = (
    "tournament",
    "kind",
    "player_run",
    "player_step",
    "player_policy_index",
    "opponent_run",
    "opponent_step",
    "opponent_policy_index",
    "games",
    "wins",
    "draws",
    "losses",
    "score",
    "closest_approach",
    "seed",
    "max_steps",
    "stochastic",
    "created_at",
    "unstable",
    "fall_z_offset",
    "falls",
    "outs",
    "frozen_draws",
    "opponent_falls",
    "opponent_outs",
)
_RESULT_TYPES = {
    "score": pa.float64(),
    "closest_approach": pa.float64(),
    "stochastic": pa.bool_(),
    "fall_z_offset": pa.float64(),
    **{name: pa.string() for name in ("tournament", "kind", "player_run", "opponent_run", "created_at")},
}
"""Types of the result columns that are not int64."""
_RESULT_DEFAULTS = {
    "closest_approach": float("nan"),
    "unstable": 0,
    "fall_z_offset": 0.0,
    "falls": -1,
    "outs": -1,
    "frozen_draws": -1,
    "opponent_falls": -1,
    "opponent_outs": -1,
}
"""Columns a table stored by an earlier version may lack, and their value there (-1: not recorded)."""


def results_table(plan: TournamentPlan, results: list[MatchResult]) -> pa.Table:
    created = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    rows = {name: [] for name in RESULT_COLUMNS}
    for r in results:
        values = dict(
            tournament=plan.tournament_id,
            kind=plan.kind,
            player_run=r.player.run,
            player_step=r.player.step,
            player_policy_index=r.player.policy_index,
            opponent_run=r.opponent.run,
            opponent_step=r.opponent.step,
            opponent_policy_index=r.opponent.policy_index,
            games=r.games,
            wins=r.wins,
            draws=r.draws,
            losses=r.losses,
            score=r.score,
            closest_approach=r.closest_approach,
            seed=r.seed,
            max_steps=r.max_steps,
            stochastic=plan.rules.stochastic,
            created_at=created,
            unstable=r.unstable,
            fall_z_offset=plan.fall_z_offset,
            falls=r.falls,
            outs=r.outs,
            frozen_draws=r.frozen_draws,
            opponent_falls=r.opponent_falls,
            opponent_outs=r.opponent_outs,
        )
        for name in RESULT_COLUMNS:
            rows[name].append(values[name])
    return pa.table(rows)


def tournament_path(store: LeagueStore, tournament_id: str, ext: str) -> str:
    return f"{store.root}/tournaments/{tournament_id}.{ext}"


def save_results(store: LeagueStore, table: pa.Table) -> str:
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink)
    path = tournament_path(store, table.column("tournament")[0].as_py(), "parquet")
    store.write_bytes(path, sink.getvalue().to_pybytes())
    return path


MAX_RESULT_ROWS = 100_000
"""The most matches one results table may hold (a tournament of every pair of 300 snapshots has 45,000)."""
MAX_RESULTS_BYTES = 2**26
"""The largest results file read (64 MiB: 100,000 rows take a few MB)."""
MAX_MATCH_GAMES = 1_000_000
"""The most games one match may count (the service allows 1,000 per match)."""
COUNT_COLUMNS = ("games", "wins", "draws", "losses", "unstable")
OPTIONAL_COUNTS = ("falls", "outs", "frozen_draws", "opponent_falls", "opponent_outs")
"""Counts that a table stored before they were recorded holds as -1."""


def checked_results(table: pa.Table) -> pa.Table:
    """``table`` with the result columns in order and of their types, its rows checked: no nulls, at most
    ``MAX_RESULT_ROWS`` rows, counts of games that are whole numbers in range and add up (``ValueError``
    naming the first that does not: one such table is skipped whole, so no ratings rest on it)."""
    if table.num_rows > MAX_RESULT_ROWS:
        raise ValueError(f"{table.num_rows:,} rows, more than the {MAX_RESULT_ROWS:,} a results table may hold")
    for name, value in _RESULT_DEFAULTS.items():
        if name not in table.column_names:
            table = table.append_column(name, pa.array([value] * table.num_rows, _RESULT_TYPES.get(name, pa.int64())))
    missing = [name for name in RESULT_COLUMNS if name not in table.column_names]
    if missing:
        raise ValueError(f"no column {', '.join(missing)}")
    schema = pa.schema([(name, _RESULT_TYPES.get(name, pa.int64())) for name in RESULT_COLUMNS])
    table = table.select(list(RESULT_COLUMNS)).cast(schema)
    for name in RESULT_COLUMNS:
        if name != "closest_approach" and table.column(name).null_count:  # a NaN approach: no game had one
            raise ValueError(f"column {name} has {table.column(name).null_count} nulls")
    counts = {name: table.column(name).to_numpy() for name in COUNT_COLUMNS + OPTIONAL_COUNTS}
    games = counts["games"]
    if table.num_rows and not ((games >= 1) & (games <= MAX_MATCH_GAMES)).all():
        raise ValueError(
            f"games must be between 1 and {MAX_MATCH_GAMES:,}, got {int(games[(games < 1) | (games > MAX_MATCH_GAMES)][0])}"
        )
    for name in COUNT_COLUMNS[1:]:
        bad = (counts[name] < 0) | (counts[name] > games)
        if bad.any():
            raise ValueError(f"{name} must be between 0 and the match's games, got {int(counts[name][bad][0])}")
    for name in OPTIONAL_COUNTS:
        bad = (counts[name] < -1) | (counts[name] > games)
        if bad.any():
            raise ValueError(
                f"{name} must be between -1 (not recorded) and the match's games, got {int(counts[name][bad][0])}"
            )
    total = counts["wins"] + counts["draws"] + counts["losses"] + counts["unstable"]
    if (total > games).any():
        raise ValueError(
            f"wins + draws + losses + unstable exceed the games of a match ({int(total[total > games][0])} "
            f"> {int(games[total > games][0])})"
        )
    return table


class ResultsCache:
    """The tables of a league's results folder, each read and checked once per version of its file (its path,
    size and modification time): a service answering many requests lists the folder on each, and reads only
    what changed since. Safe to share between threads."""

    def __init__(self):
        self._files: dict[str, tuple[tuple, pa.Table | None, str | None]] = {}
        self._lock = threading.Lock()

    def load(self, store: LeagueStore, problems: list[str] | None = None) -> tuple[pa.Table | None, tuple]:
        """Every stored tournament's rows in one table (None when there are none), and the signature of the
        files it was read from (equal signatures: the same table). A file that is not a results table (junk, a
        missing column, a wrong type, counts that cannot be) is skipped, and said in ``problems`` when given:
        one bad file must not hide the others."""
        import pyarrow.fs as pafs

        folder = f"{store.root}/tournaments"
        if not store.exists(folder):
            return None, ()
        infos = sorted(
            (i for i in store.fs.get_file_info(pafs.FileSelector(folder)) if i.path.endswith(".parquet")),
            key=lambda i: i.path,
        )
        tables, signature = [], []
        with self._lock:
            for path in set(self._files) - {i.path for i in infos}:
                del self._files[path]
            for info in infos:
                version = (info.size, info.mtime_ns)
                cached = self._files.get(info.path)
                if cached is None or cached[0] != version:
                    cached = (version, *self._read(store, info.path))
                    self._files[info.path] = cached
                _, table, problem = cached
                signature.append((info.path, version))
                if table is not None:
                    tables.append(table)
                elif problems is not None:
                    problems.append(problem)
        return (pa.concat_tables(tables) if tables else None), tuple(signature)

    @staticmethod
    def _read(store: LeagueStore, path: str) -> tuple[pa.Table | None, str | None]:
        try:
            data = store.read_bytes(path, limit=MAX_RESULTS_BYTES)
            return checked_results(pq.read_table(io.BytesIO(data))), None
        except (CheckpointError, pa.ArrowException, ValueError, OSError) as error:
            return None, f"{path}: skipped, not a table of results ({str(error)[:200]})"


def load_all_results(store: LeagueStore, problems: list[str] | None = None) -> pa.Table | None:
    """Every stored tournament's rows in one table (None when there are none); see ``ResultsCache.load``."""
    return ResultsCache().load(store, problems)[0]
