"""The trainer's configuration: a tree of typed dataclasses and its command line.

``TrainConfig`` (``tree.py``) holds four groups (``groups.py``): ``algo`` (the algorithm and its
coefficients), ``recipe`` (optimisation, network and inputs, the training games, shaping, with the
dense terms' weights in ``recipe.dense``, and opponents), ``run`` (name, seed, budget, store) and
``cluster`` (workers, devices, threads, compilation, physics backend). Every field has a docstring and
one name in the whole tree: its flag (``--lr``, not ``--recipe.lr``) and its key in a flat ``run.json``
stored before the tree; choices are ``Literal`` types; the fields a resumed run may change are marked
``resumable``. Each group checks its own fields (``validate``), the tree what couples groups. The
opponent mixtures are typed ({kind: probability}) and read from their text form in one place
(``mixtures.py``). The command line (``cli.py``) is made from the tree by ``tyro``, its defaults from
``selfplay.presets`` (``preset(algo, settings)``, a ``TrainConfig``).
"""

from selfplay.config.cli import PROG, TrainCommand, parse_args
from selfplay.config.groups import (
    ALGORITHMS,
    FEATURES,
    MAX_TORCH_THREADS,
    PAPER_BATCH,
    SHAPINGS,
    AlgoConfig,
    ClusterConfig,
    DenseConfig,
    RecipeConfig,
    RunConfig,
)
from selfplay.config.mixtures import (
    OPPONENT_KINDS,
    format_opponents,
    opponent_mixture,
    parse_opponents,
    plays_latest_only,
)
from selfplay.config.tree import (
    GROUP_OF,
    TrainConfig,
    resumable_fields,
    resume_schedule_changes,
    shaping_span,
    stored_fields,
)

__all__ = [
    "ALGORITHMS",
    "FEATURES",
    "GROUP_OF",
    "MAX_TORCH_THREADS",
    "OPPONENT_KINDS",
    "PAPER_BATCH",
    "PROG",
    "SHAPINGS",
    "AlgoConfig",
    "ClusterConfig",
    "DenseConfig",
    "RecipeConfig",
    "RunConfig",
    "TrainCommand",
    "TrainConfig",
    "format_opponents",
    "opponent_mixture",
    "parse_args",
    "parse_opponents",
    "plays_latest_only",
    "resumable_fields",
    "resume_schedule_changes",
    "shaping_span",
    "stored_fields",
]
