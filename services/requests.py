"""What the league service accepts: a tournament request as a typed, checked value, and the bounds on it.

``TournamentRequest.parse`` turns the JSON body of ``POST /api/tournaments`` into a frozen
dataclass, refusing (``RequestError``, an HTTP status with it) an unknown field, a wrong type or a
value beyond the service's ``Limits`` before anything is planned. The league's own checks (a run
that exists, a snapshot that loads) follow when the request is planned (``LeagueIndex.plan``).
"""

from __future__ import annotations

import dataclasses

from league.arrays import short
from league.match import REFERENCE_PLAYERS, MatchRules

KINDS = ("vs_history", "cross", *(f"vs_{player}" for player in REFERENCE_PLAYERS))
"""The tournaments a request may ask for: a snapshot against its history, two runs at equal stages, or every
snapshot of a run against a reference player."""
MAX_SEED = 2**63 - 1
MAX_POLICY_INDEX = 63


class RequestError(ValueError):
    """A request the service refuses; ``status`` is the HTTP code to answer with."""

    def __init__(self, message: str, status: int = 400):
        super().__init__(message)
        self.status = status


@dataclasses.dataclass(frozen=True)
class Limits:
    """Bounds on the work one request may start (each a flag ``--limit-*`` of the command)."""

    games: int = 200
    """Games per match (the paper's tests: 30; each game holds a MuJoCo model in memory)."""
    max_steps: int = 20_000
    """Control steps per game (the paper's tests: 5000)."""
    history_sample: int = 64
    """Snapshots of history a vs-history tournament plays."""
    jobs: int = 2
    """Tournaments running at once; more are refused (429) until one ends or is cancelled."""

    def __post_init__(self):
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"--limit-{field.name.replace('_', '-')} must be an integer >= 1, got {value!r}")


def _integer(body: dict, name: str, default, low: int, high: int):
    value = body.get(name, default)
    if value is None and default is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
        raise RequestError(f"{name} must be an integer in [{low}, {high}], got {short(value)}")
    return value


@dataclasses.dataclass(frozen=True)
class TournamentRequest:
    """One tournament to play, as ``POST /api/tournaments`` asks for it (``parse``)."""

    kind: str
    """One of ``KINDS``."""
    run: str
    """The run whose snapshots play."""
    run_b: str | None = None
    """cross: the other run."""
    at: int | None = None
    """vs_history and the references: only the snapshot at this step (default: vs_history the latest, the
    references every snapshot)."""
    policy_index: int = 0
    """The cascade's policy that plays (0: the visible one)."""
    history_sample: int | None = None
    """vs_history: snapshots of history played (an even sample; default: the service's limit)."""
    games: int = MatchRules.games
    max_steps: int = MatchRules.max_steps
    seed: int = MatchRules.seed

    @classmethod
    def fields(cls) -> list[str]:
        return [field.name for field in dataclasses.fields(cls)]

    @classmethod
    def parse(cls, body, limits: Limits) -> "TournamentRequest":
        """The request a JSON body asks for, checked field by field against ``limits`` (``RequestError``)."""
        if isinstance(body, cls):
            body = dataclasses.asdict(body)
        if not isinstance(body, dict):
            raise RequestError("the request body must be a JSON object")
        known = cls.fields()
        unknown = sorted(str(key) for key in body if key not in known)
        if unknown:
            raise RequestError(f"unknown field {short(unknown[0])} (the fields: {', '.join(sorted(known))})")
        kind = body.get("kind")
        if kind not in KINDS:
            raise RequestError(f"kind must be one of {', '.join(KINDS)}, got {short(kind)}")
        run, run_b, at = body.get("run"), body.get("run_b"), body.get("at")
        if not isinstance(run, str):
            raise RequestError("run (a run id) is required")
        if at is not None and (isinstance(at, bool) or not isinstance(at, int)):
            raise RequestError(f"at must be a snapshot step, got {short(at)}")
        if kind == "cross" and not isinstance(run_b, str):
            raise RequestError("run_b is required for a cross tournament")
        if kind != "cross" and run_b is not None:
            raise RequestError(f"run_b (the other run of a cross tournament) does not apply to {kind}")
        if kind == "cross" and at is not None:
            raise RequestError(
                "at (one snapshot of the run) does not apply to a cross tournament, which plays "
                "the two runs' snapshots at equal stages"
            )
        return cls(
            kind=kind,
            run=run,
            run_b=run_b,
            at=at,
            games=_integer(body, "games", MatchRules.games, 1, limits.games),
            max_steps=_integer(body, "max_steps", MatchRules.max_steps, 1, limits.max_steps),
            seed=_integer(body, "seed", MatchRules.seed, 0, MAX_SEED),
            policy_index=_integer(body, "policy_index", 0, 0, MAX_POLICY_INDEX),
            history_sample=_integer(body, "history_sample", None, 1, limits.history_sample),
        )

    @property
    def rules(self) -> dict:
        """The match rules the request sets (``league.match.MatchRules``' fields)."""
        return {"games": self.games, "max_steps": self.max_steps, "seed": self.seed}
