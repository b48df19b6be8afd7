"""``TrainConfig``: the tree of the groups, the checks across them, and its stored forms.

A field has one name in the whole tree (``GROUP_OF``): its flag, and its key in a ``run.json`` stored
before the tree (flat: every field at the top level). ``to_dict`` is the nested form (one JSON object
per group, ``recipe.dense`` inside ``recipe``); ``from_dict`` reads either; ``replace`` makes a
configuration with fields changed by name, wherever they sit.
"""

from __future__ import annotations

import dataclasses
import math
from typing import TYPE_CHECKING, Annotated

import tyro

from selfplay.config.groups import AlgoConfig, ClusterConfig, RecipeConfig, RunConfig, flag
from selfplay.config.mixtures import parse_opponents

if TYPE_CHECKING:
    from agent.policy import NetworkSpec

Group = tyro.conf.OmitArgPrefixes
"""Every group's flags are its fields' names alone (``--lr``, not ``--recipe.lr``); ``--help`` shows a panel
per group."""


@dataclasses.dataclass
class TrainConfig:
    """Everything a self-play training run depends on. Defaults: the paper's PC self-play preset."""

    algo: Annotated[AlgoConfig, Group] = dataclasses.field(default_factory=AlgoConfig)
    recipe: Annotated[RecipeConfig, Group] = dataclasses.field(default_factory=RecipeConfig)
    run: Annotated[RunConfig, Group] = dataclasses.field(default_factory=RunConfig)
    cluster: Annotated[ClusterConfig, Group] = dataclasses.field(default_factory=ClusterConfig)

    def __post_init__(self):
        if not self.run.run_id:
            self.run.run_id = self.default_run_id()

    def default_run_id(self) -> str:
        """The run's name when none is given: ALGO-seedSEED."""
        return f"{self.algo.algo}-seed{self.run.seed}"

    @property
    def num_updates(self) -> int:
        return math.ceil(self.run.total_steps / self.recipe.batch_steps)

    def network_spec(self) -> NetworkSpec:
        """The fields of this configuration that ``agent.policy.Policy.build`` makes the run's initial policy of."""
        from agent.policy import NetworkSpec  # here, not above: --help imports no torch

        fields = self.flat()
        return NetworkSpec(**{field.name: fields[field.name] for field in dataclasses.fields(NetworkSpec)})

    def validate(self) -> TrainConfig:
        """Raise ``ValueError`` naming the first bad value (each group's checks, then those across groups);
        return self."""
        for group in (self.algo, self.recipe, self.run, self.cluster):
            group.validate()
        recipe, cluster = self.recipe, self.cluster
        if self.run.total_steps < recipe.batch_steps:
            raise ValueError(
                f"--total-steps must hold at least one batch ({recipe.batch_steps} steps), got {self.run.total_steps!r}"
            )
        if not cluster.num_workers <= recipe.num_envs:
            raise ValueError(
                f"--num-workers must be between 1 and --num-envs ({recipe.num_envs}), got {cluster.num_workers!r}"
            )
        if cluster.backend == "warp" and recipe.opponents_late:
            raise ValueError(
                "--opponents-late is not played by --backend warp (its opponents' weights are fixed), "
                f"got {recipe.opponents_late!r}"
            )
        if cluster.backend == "warp" and recipe.history_weighting != "uniform":
            raise ValueError(
                "--history-weighting must be uniform with --backend warp (pfsp keeps a running score per snapshot "
                f"from every finished game, read on the host), got {recipe.history_weighting!r}"
            )
        return self

    # --- by name, and the stored forms -------------------------------------------------------------
    def flat(self) -> dict:
        """Every field by its name, as ``to_dict`` holds it (the flat form: what a resumed run compares)."""
        return flatten(self.to_dict())

    def to_dict(self) -> dict:
        """The nested form: one JSON object per group (``run.json``), each mixture a list of [kind, probability]
        pairs (a JSON object would lose the kinds' order, which the opponents' draws follow, to the store's
        sorted keys)."""
        values = dataclasses.asdict(self)
        for name in MIXTURES:
            values["recipe"][name] = [[kind, p] for kind, p in values["recipe"][name].items()]
        return values

    @classmethod
    def from_dict(cls, values: dict) -> TrainConfig:
        """A configuration from its nested form (``to_dict``) or its flat one (a run stored before the groups:
        each key a field's name), the fields not named at their defaults; ``ValueError`` for an unknown key."""
        fields = flatten(values)
        return cls().replace(**dict(fields, run_id=fields.get("run_id", "")))

    def replace(self, **changes) -> TrainConfig:
        """A copy with the named fields changed, each found in its group by name (a mixture may be given as
        ``kind=weight,...`` text). Without a ``run_id`` among them, a run named by default (ALGO-seedSEED) is
        named anew from the algorithm and seed it then has."""
        unknown = sorted(set(changes) - set(GROUP_OF))
        if unknown:
            raise ValueError(f"unknown configuration keys: {unknown}")
        changes = {name: coerce(name, value) for name, value in changes.items()}
        if "run_id" not in changes and self.run.run_id == self.default_run_id():
            changes["run_id"] = ""

        def rebuild(group, path):
            own = {name: value for name, value in changes.items() if GROUP_OF[name] == path}
            for field in dataclasses.fields(group):
                if group_type(field) is not None:
                    own[field.name] = rebuild(getattr(group, field.name), path + (field.name,))
            return dataclasses.replace(group, **own)

        return rebuild(self, ())


MIXTURES = ("opponents", "opponents_late")
"""The fields that are opponent mixtures ({kind: probability}; stored as [kind, probability] pairs, or as text
before the groups)."""


def coerce(name: str, value):
    """A field's value given in code or stored: a mixture's text read by ``parse_opponents``, its stored pairs
    made a mapping again; the rest as given."""
    if name not in MIXTURES:
        return value
    if isinstance(value, str):
        try:
            return parse_opponents(value, allow_empty=name == "opponents_late")
        except ValueError as error:
            raise ValueError(f"{flag(name)} {error}") from None
    if isinstance(value, (list, tuple)) and all(isinstance(pair, (list, tuple)) and len(pair) == 2 for pair in value):
        return {kind: p for kind, p in value}
    return value


def group_type(field: dataclasses.Field) -> type | None:
    """The dataclass of a field that is a group of the tree (its default is one), else None."""
    factory = field.default_factory
    return factory if isinstance(factory, type) and dataclasses.is_dataclass(factory) else None


def _walk_tree(kind: type, path: tuple[str, ...] = ()):
    for field in dataclasses.fields(kind):
        sub = group_type(field)
        if sub is None:
            yield field.name, path, None
        else:
            yield field.name, path, sub
            yield from _walk_tree(sub, path + (field.name,))


GROUP_TYPES: dict[tuple[str, ...], type] = {
    path + (name,): sub for name, path, sub in _walk_tree(TrainConfig) if sub is not None
}
"""Each group's path in the tree, and its dataclass."""
GROUP_OF: dict[str, tuple[str, ...]] = {name: path for name, path, sub in _walk_tree(TrainConfig) if sub is None}
"""Each field's name, and the path of the group that holds it."""
assert len(GROUP_OF) == sum(1 for _, _, sub in _walk_tree(TrainConfig) if sub is None), "a field name is repeated"


def flatten(values: dict) -> dict:
    """A stored configuration (nested or flat) as {field name: value}, the keys it holds only (a key that
    names no field is kept, for the caller to refuse or ignore)."""

    def walk(node: dict, path: tuple[str, ...], into: dict) -> dict:
        for key, value in node.items():
            if path + (key,) in GROUP_TYPES and isinstance(value, dict):
                walk(value, path + (key,), into)
            else:
                into[key] = value
        return into

    return walk(values, (), {})


def stored_fields(stored: dict) -> dict:
    """A stored ``run.json`` (either form) as the flat form ``TrainConfig.flat`` gives, the keys it holds only
    (a mixture stored as text read as one, in its pairs): what a resumed run's configuration is compared with."""
    fields = flatten(stored)
    for name in MIXTURES:
        if name in fields:
            mixture = coerce(name, fields[name])
            fields[name] = [[kind, p] for kind, p in mixture.items()] if isinstance(mixture, dict) else mixture
    return fields


def resumable_fields() -> tuple[str, ...]:
    """The fields marked ``resumable``: they may differ when a run is resumed; every other must match the stored run."""
    return tuple(
        field.name
        for path, group in GROUP_TYPES.items()
        for field in dataclasses.fields(group)
        if field.metadata.get("resumable")
    )


def shaping_span(total_steps: int, shaping_fraction: float) -> float:
    """The env step at which alpha reaches 0 (``shaping_fraction * total_steps``): alpha's whole schedule."""
    return shaping_fraction * total_steps


def resume_schedule_changes(stored: dict, config: TrainConfig) -> tuple[tuple[str, ...], str]:
    """What a resumed run may change of alpha's schedule, and a warning if its schedule moves.

    ``stored``: the stored configuration, flat (``stored_fields``). ``shaping_fraction`` may change when
    ``total_steps`` changes with it so that alpha's schedule stays the same (a run asked for more, or fewer,
    steps continues exactly as it would have); asking only for another ``total_steps`` is allowed (the run's
    budget is resumable) but moves alpha's schedule, which the warning says, with the fraction that would
    keep it."""
    if "total_steps" not in stored or "shaping_fraction" not in stored:
        return (), ""
    total_steps, shaping_fraction = config.run.total_steps, config.recipe.shaping_fraction
    before = shaping_span(stored["total_steps"], stored["shaping_fraction"])
    after = shaping_span(total_steps, shaping_fraction)
    if math.isclose(before, after, rel_tol=1e-9):
        return ("shaping_fraction",), ""
    if shaping_fraction != stored["shaping_fraction"]:
        return (), ""  # the store refuses the changed fraction, naming both values
    keep = before / total_steps
    return (), (
        f"--resume with total_steps {total_steps:,} (stored {stored['total_steps']:,}) moves alpha's "
        f"schedule: it reaches 0 at step {after:,.0f} instead of {before:,.0f}; "
        f"shaping_fraction={keep:.6g} keeps it"
    )
