"""The policy: a cascade, its observation normaliser and what describes them, in one object.

The learner trains one, every rollout worker acts with a copy, history opponents and matches play
stored ones, and snapshots are one saved. A snapshot holds the whole cascade (every policy, hidden
ones included, so that any of them can be played: the paper's section 4.3.1), the value head, the
observation normaliser, the algorithm's name and configuration, and the step count.
"""

from __future__ import annotations

import copy
import dataclasses
import math

import numpy as np
import torch

from agent.features import FEATURE_SIZES, input_size, policy_input
from agent.gaussian import gaussian_log_prob
from agent.networks import NO_LOG_STD_FLOOR, VALUE_NETS, VALUE_STREAMS, Cascade, RunningNormaliser
from envs.game import ACTION_SIZE

MAX_HIDDEN = 1024
MAX_POLICIES = 64
"""The largest networks a run may have: every snapshot and training state of one stays loadable
(under the store's file size limit; ``MODEL_LIMITS`` refuses larger ones)."""
NETWORK_KEYS = (
    "num_policies",
    "obs_size",
    "action_size",
    "hidden",
    "features",
    "log_std_floor",
    "value_net",
    "value_streams",
)
"""The metadata entries that describe a policy's networks (``Policy.describe``)."""
MODEL_LIMITS = {"num_policies": MAX_POLICIES, "obs_size": 10_000, "action_size": 1_000, "hidden": MAX_HIDDEN}
"""The largest value of each ``Policy.describe`` entry a stored model may declare."""


@dataclasses.dataclass(frozen=True)
class NetworkSpec:
    """What ``Policy.build`` makes a run's initial policy of (``TrainConfig.network_spec``); defaults: TrainConfig's."""

    num_policies: int = 8
    """Policies in the cascade, the visible one included."""
    hidden: int = 64
    """Width of both hidden layers of every policy."""
    features: str = "raw"
    """What the policy's input is made of (a key of ``agent.features.FEATURE_SIZES``)."""
    init_log_std: float = 0.0
    """Initial log standard deviation of every policy's actions."""
    log_std_floor: float = NO_LOG_STD_FLOOR
    """Every policy acts and learns with max(log_std, this floor) (``NO_LOG_STD_FLOOR``: none)."""
    value_net: str = "shared"
    """Where the value head sits: on the visible policy's trunk (shared) or its own (separate): ``VALUE_NETS``."""
    value_streams: str = "combined"
    """What the value head predicts: one return (combined) or the main reward's and the shaping's (split)."""
    obs_clip: float = 10.0
    """Normalised inputs are clipped to [-obs_clip, obs_clip]."""


def check_model(state: dict, metadata: dict) -> None:
    """Refuse (``ValueError`` naming it) metadata beyond ``MODEL_LIMITS`` or a state that does not fit it.

    The network is built from the metadata, so a crafted file could declare a huge one; this
    compares the declared shapes with the arrays present, without allocating (torch's meta device).
    """
    for name, limit in MODEL_LIMITS.items():
        value = metadata.get(name)
        if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= limit:
            raise ValueError(f"{name} must be an integer in [1, {limit}], got {str(value)[:40]!r}")
    features = metadata.get("features", "raw")
    if features not in FEATURE_SIZES or metadata["obs_size"] != FEATURE_SIZES[features]:
        raise ValueError(
            f"features {str(features)[:40]!r} with an input of {metadata['obs_size']} numbers: "
            f"known features and their sizes are {FEATURE_SIZES}"
        )
    floor = metadata.get("log_std_floor", NO_LOG_STD_FLOOR)
    if isinstance(floor, bool) or not isinstance(floor, (int, float)) or not math.isfinite(floor):
        raise ValueError(f"log_std_floor must be a finite number, got {str(floor)[:40]!r}")
    if metadata.get("value_net", "shared") not in VALUE_NETS:
        raise ValueError(f"value_net must be one of {', '.join(VALUE_NETS)}, got {str(metadata['value_net'])[:40]!r}")
    if metadata.get("value_streams", "combined") not in VALUE_STREAMS:
        raise ValueError(
            f"value_streams must be one of {', '.join(VALUE_STREAMS)}, got {str(metadata['value_streams'])[:40]!r}"
        )
    shapes = {("cascade", name): shape for name, shape in _declared_cascade(metadata).array_shapes().items()}
    shapes.update({("normaliser", name): (metadata["obs_size"],) for name in ("mean", "var")})
    shapes.update({("normaliser", name): () for name in ("count", "clip", "eps")})
    for part in ("cascade", "normaliser"):
        if not isinstance(state.get(part), dict):
            raise ValueError(f"the {part}'s arrays are missing")
    for (part, name), shape in shapes.items():
        label = f"{part}/{name}"
        if name not in state[part]:
            raise ValueError(f"array {label} is missing")
        array = state[part][name]
        if not isinstance(array, np.ndarray) or array.shape != shape or array.dtype.kind not in "fiu":
            raise ValueError(
                f"array {label} has shape {np.shape(array)} and dtype {getattr(array, 'dtype', None)}; "
                f"the metadata declares shape {shape} of numbers"
            )
        if not np.isfinite(array).all():
            raise ValueError(f"array {label} holds non-finite numbers")
    unknown = sorted(
        f"{part}/{name}" for part in ("cascade", "normaliser") for name in state[part] if (part, name) not in shapes
    )
    if unknown:
        raise ValueError(f"arrays the declared model does not have: {', '.join(unknown[:5])}")


def snapshot_log_std_floor(metadata: dict) -> float:
    """The log-std floor a snapshot was saved with (its metadata's; none for snapshots older than the floor)."""
    return float(metadata.get("log_std_floor", NO_LOG_STD_FLOOR))


def _declared_cascade(metadata: dict) -> Cascade:
    """The declared cascade on torch's meta device: shapes only, nothing allocated or initialised."""
    with torch.device("meta"):
        return Cascade(
            metadata["num_policies"],
            metadata["obs_size"],
            metadata["action_size"],
            metadata["hidden"],
            log_std_floor=snapshot_log_std_floor(metadata),
            value_net=metadata.get("value_net", "shared"),
            value_streams=metadata.get("value_streams", "combined"),
        )


class Policy:
    """A cascade of Gaussian policies and the normaliser of their inputs, with the metadata describing them.

    ``sample``, ``values`` and ``distributions`` work on policy inputs (what the rollout records and
    the learner trains on); ``act`` on raw observations, making the inputs as in training (its
    ``features``), as a match or a replay plays it. ``policy_index`` and ``stochastic`` are how it
    plays by default (``playing`` sets them).
    """

    def __init__(self, cascade: Cascade, normaliser: RunningNormaliser, metadata: dict | None = None):
        self.cascade = cascade
        self.normaliser = normaliser
        metadata = dict(metadata or {})
        metadata.update(
            num_policies=cascade.num_policies,
            obs_size=cascade.obs_size,
            action_size=cascade.action_size,
            hidden=cascade.hidden,
            features=metadata.get("features", "raw"),
            log_std_floor=cascade.log_std_floor,
            value_net=cascade.value_net,
            value_streams=cascade.value_streams,
        )
        self.metadata = metadata
        """What describes it: its networks (``describe``), and for a snapshot the algorithm, step, configuration.
        Snapshots written before features existed have raw ones, before value_net a shared value trunk, before value_streams one value."""
        self.policy_index = 0
        self.stochastic = False

    @classmethod
    def build(
        cls,
        spec: NetworkSpec,
        device: str | torch.device = "cpu",
        *,
        obs_size: int | None = None,
        action_size: int = ACTION_SIZE,
    ) -> "Policy":
        """The initial policy of a run (weights from torch's global generator: seed it first).

        Its input is the size of ``spec.features`` unless ``obs_size`` says otherwise (a test's own task).
        """
        obs_size = input_size(spec.features) if obs_size is None else obs_size
        cascade = Cascade(
            spec.num_policies,
            obs_size,
            action_size,
            spec.hidden,
            init_log_std=spec.init_log_std,
            log_std_floor=spec.log_std_floor,
            value_net=spec.value_net,
            value_streams=spec.value_streams,
        ).to(device)
        return cls(cascade, RunningNormaliser(obs_size, clip=spec.obs_clip), {"features": spec.features})

    @classmethod
    def from_state(cls, state: dict, metadata: dict) -> "Policy":
        """A policy rebuilt from ``state_dict`` output and its metadata, both checked first (``ValueError``).

        The cascade is allocated empty and filled from the arrays: no time is spent initialising
        weights that are overwritten, and it takes no more memory than the arrays already do.
        """
        check_model(state, metadata)
        policy = cls(
            _declared_cascade(metadata).to_empty(device="cpu"), RunningNormaliser(metadata["obs_size"]), metadata
        )
        policy.load_state_dict(state)
        policy.cascade.eval()
        return policy

    # --- what it is ---------------------------------------------------------------------------
    def describe(self) -> dict:
        """What rebuilds the networks: the cascade's shape, its log-std floor, where its value head sits,
        and the features its input is made of (``obs_size`` is the size of that input)."""
        return {name: self.metadata[name] for name in NETWORK_KEYS}

    @property
    def features(self) -> str:
        return self.metadata["features"]

    @property
    def step(self) -> int:
        return int(self.metadata["step"])

    @property
    def algo(self) -> str:
        return self.metadata["algo"]

    # --- saving -------------------------------------------------------------------------------
    def state_dict(self) -> dict:
        """The cascade's parameters and the normaliser's statistics, as nested arrays (copies)."""
        return {"cascade": self.cascade.arrays(), "normaliser": self.normaliser.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        """Copy ``state_dict`` output into this policy (of the same shape)."""
        self.cascade.load_arrays(state["cascade"])
        self.normaliser.load_state_dict(state["normaliser"])

    def copy(self) -> "Policy":
        return copy.deepcopy(self)

    # --- acting on policy inputs (training) ----------------------------------------------------
    # Inputs are NumPy arrays (the C rollout: results as NumPy arrays, ``sample``'s as CPU tensors)
    # or torch tensors on the cascade's device (the GPU rollout: results stay there).
    def _inputs(self, inputs) -> torch.Tensor:
        return self.normaliser.normalise(torch.as_tensor(inputs, dtype=torch.float32))

    @torch.no_grad()
    def sample(self, inputs, generator: torch.Generator):
        """Stochastic actions of pi_1 for (B, input) policy inputs: actions, log-probs, values (tensors).

        The noise is drawn from ``generator`` on the inputs' device."""
        mean, log_std, value = self.cascade.visible(self._inputs(inputs))
        noise = torch.randn(mean.shape, generator=generator, device=mean.device)
        action = mean + torch.exp(log_std) * noise
        return action, gaussian_log_prob(mean, log_std, action), value

    @torch.no_grad()
    def values(self, inputs):
        value = self.cascade.visible(self._inputs(inputs))[2]
        return value if isinstance(inputs, torch.Tensor) else value.numpy()

    @torch.no_grad()
    def distributions(self, inputs):
        """Every cascade level's mean (N, B, A) and log-std (N, 1, A) on policy inputs (B, input)."""
        mean, log_std, _ = self.cascade(self._inputs(inputs))
        return (mean, log_std) if isinstance(inputs, torch.Tensor) else (mean.numpy(), log_std.numpy())

    # --- playing on raw observations (matches, replays) -----------------------------------------
    def playing(self, policy_index: int = 0, stochastic: bool = False) -> "Policy":
        """This policy (the same networks) playing policy ``policy_index`` of its cascade, sampled or the mean."""
        if not 0 <= policy_index < self.cascade.num_policies:
            raise ValueError(
                f"--policy-index {policy_index} is out of range: the snapshot's cascade has "
                f"{self.cascade.num_policies} policies (0 is the visible one)"
            )
        player = copy.copy(self)
        player.policy_index, player.stochastic = policy_index, stochastic
        return player

    @torch.no_grad()
    def act(
        self,
        obs,
        generator: torch.Generator | None = None,
        *,
        deterministic: bool | None = None,
        policy_index: int | None = None,
        time_left=None,
    ) -> np.ndarray:
        """Actions for raw observations (..., 120): the mean, or a sample when not deterministic.

        By default as it plays (``playing``): policy ``policy_index``, deterministic unless ``stochastic``.
        ``time_left``: the fraction of the game's step limit still to play (``agent.features.time_left``),
        which a policy with timed features needs and the others ignore.
        """
        policy_index = self.policy_index if policy_index is None else policy_index
        deterministic = not self.stochastic if deterministic is None else deterministic
        if not 0 <= policy_index < self.cascade.num_policies:
            raise ValueError(f"policy_index must be in [0, {self.cascade.num_policies}), got {policy_index}")
        obs = policy_input(obs, self.features, time_left)
        x = self.normaliser.normalise(torch.from_numpy(obs.reshape(-1, obs.shape[-1])))
        mean, log_std = self.cascade.level(policy_index, x)
        if not deterministic:
            mean = mean + torch.exp(log_std) * torch.randn(mean.shape, generator=generator)
        return mean.numpy().reshape(obs.shape[:-1] + (mean.shape[-1],))


def visible_policy(state: dict, metadata: dict) -> tuple[dict, dict]:
    """A snapshot's state and metadata reduced to its visible policy (a one-policy cascade): what plays as the
    snapshot does by default, in an eighth of a PC snapshot's size (a league shipped in a repository keeps
    its runs' history this way). The metadata keeps everything else and says ``visible_of`` (the cascade's
    policies before); the hidden policies are gone, so ``playing(k)`` for k > 0 is refused."""
    check_model(state, metadata)
    if int(metadata["num_policies"]) == 1:  # already one policy: as it is (its visible_of kept)
        return state, metadata
    return visible_state(state), dict(metadata, num_policies=1, visible_of=int(metadata["num_policies"]))


def visible_state(state: dict) -> dict:
    """``Policy.state_dict`` output (any cascade's) reduced to the visible policy's arrays and the normaliser:
    the state of a one-policy cascade that acts as the whole one does by default."""
    prefix = "policies.0."
    cascade = {name: array for name, array in state["cascade"].items() if name.startswith(prefix)}
    return {"cascade": cascade, "normaliser": dict(state["normaliser"])}


def acting_state(state: dict, log_std_floor: float) -> dict:
    """``visible_state`` with the log-std raised to ``log_std_floor`` as the policy acted with it: a snapshot as
    a history opponent plays it (``agent.pool.SnapshotPool``), with its own floor, whatever the floor of the run
    that plays against it now (a resumed run may have changed its floor)."""
    acting = visible_state(state)
    name = "policies.0.log_std"
    acting["cascade"][name] = np.maximum(np.asarray(acting["cascade"][name]), np.float32(log_std_floor))
    return acting
