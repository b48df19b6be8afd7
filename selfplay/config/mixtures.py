"""Opponent mixtures: who plays seat 1 of a training game, as {kind: probability}.

``parse_opponents`` is the one reader of the text form ``kind=weight,...``: the command line's
``--opponents`` and ``--opponents-late`` (``Mixture``, a tyro primitive spec), a configuration given a
string in code (``TrainConfig.replace``, ``TrainConfig.from_dict`` of a run stored before the mixtures
were typed) and nothing else; ``mixture_error`` checks one built in code.
"""

from __future__ import annotations

import math
from typing import Annotated

from tyro.constructors import PrimitiveConstructorSpec

from agent.opponents import KINDS as OPPONENT_KINDS


def parse_opponents(text: str, *, allow_empty: bool = False) -> dict[str, float]:
    """``kind=weight,...`` as {kind: probability} (weights normalised to sum 1, zero weights dropped);
    ``allow_empty``: the empty text is the empty mixture (``--opponents-late``'s none)."""
    if allow_empty and not text.strip():
        return {}
    weights: dict[str, float] = {}
    for part in text.split(","):
        kind, sep, value = part.strip().partition("=")
        if not sep or kind not in OPPONENT_KINDS:
            raise ValueError(f"must be KIND=WEIGHT,... with KIND among {', '.join(OPPONENT_KINDS)}, got {text!r}")
        if kind in weights:
            raise ValueError(f"names {kind} twice in {text!r}")
        try:
            weight = float(value)
        except ValueError:
            raise ValueError(f"weight of {kind} is not a number in {text!r}") from None
        if not (math.isfinite(weight) and weight >= 0):
            raise ValueError(f"weight of {kind} must be a finite number >= 0 in {text!r}")
        weights[kind] = weight
    total = sum(weights.values())
    if total <= 0:
        raise ValueError(f"needs a positive weight, got {text!r}")
    return {kind: w / total for kind, w in weights.items() if w > 0}


def format_opponents(mixture: dict[str, float]) -> str:
    """The text form of a mixture, to 12 significant digits (``parse_opponents`` reads it back)."""
    return ",".join(f"{kind}={weight:.12g}" for kind, weight in mixture.items())


def mixture_error(mixture, *, allow_empty: bool = False) -> str:
    """Why ``mixture`` (a configuration's, perhaps built in code) is not a mixture; empty when it is one."""
    if not isinstance(mixture, dict):
        return f"must be a mapping of KIND to probability, got {mixture!r}"
    if not mixture and allow_empty:
        return ""
    if any(kind not in OPPONENT_KINDS for kind in mixture):
        return f"must name kinds among {', '.join(OPPONENT_KINDS)}, got {mixture!r}"
    weights = list(mixture.values())
    if not all(isinstance(w, (int, float)) and math.isfinite(w) and w > 0 for w in weights):
        return f"must hold finite probabilities > 0, got {mixture!r}"
    if not math.isclose(sum(weights), 1.0, rel_tol=1e-9):
        return f"must hold probabilities summing to 1, got {mixture!r}"
    return ""


def _spec(allow_empty: bool) -> PrimitiveConstructorSpec:
    return PrimitiveConstructorSpec(
        nargs=1,
        metavar="KIND=WEIGHT,...",
        instance_from_str=lambda args: parse_opponents(args[0], allow_empty=allow_empty),
        is_instance=lambda value: isinstance(value, dict),
        str_from_instance=lambda mixture: [format_opponents(mixture)],
    )


Mixture = Annotated[dict[str, float], _spec(allow_empty=False)]
"""A mixture of opponent kinds; on the command line its text form ``kind=weight,...``."""
LateMixture = Annotated[dict[str, float], _spec(allow_empty=True)]
"""The same, or none (the empty text)."""


def opponent_mixture(early: dict[str, float], late: dict[str, float], late_steps: int, step: int) -> dict[str, float]:
    """The opponent mixture in force at env step ``step``: ``early``'s weights moving linearly to ``late``'s,
    reached at ``late_steps`` and kept after (``late`` empty: ``early`` throughout). Its kinds: ``early``'s,
    then those only ``late`` names, each kept (with weight 0 where it has none), so draws stay aligned."""
    if not late:
        return dict(early)
    f = min(1.0, step / late_steps)
    kinds = list(early) + [k for k in late if k not in early]
    return {k: (1.0 - f) * early.get(k, 0.0) + f * late.get(k, 0.0) for k in kinds}


def plays_latest_only(early: dict[str, float], late: dict[str, float], late_steps: int) -> bool:
    """Seat 1 is the current policy throughout (the paper): no mixture in force ever names another kind."""
    return list(opponent_mixture(early, late, late_steps, 0)) == ["latest"]
