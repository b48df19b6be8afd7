"""The trainer's configuration: one typed dataclass, presets from the paper, and its command line.

``TrainConfig`` holds every knob with a docstring; ``preset(algo)`` gives the paper's self-play
column of table S1 for each algorithm; ``parse_args`` builds the command line from the dataclass
(``--algo`` picks the preset, every other flag overrides one field) and refuses a bad value with
a message naming it before anything starts.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import math
import re
import textwrap

ALGORITHMS = ("pc", "fixed_kl", "adaptive_kl", "clip")
SHAPINGS = ("robosumo", "dense")
FEATURES = ("raw", "egocentric")
OPPONENT_KINDS = ("latest", "history", "still", "random")
MAX_TORCH_THREADS = 1024
"""More threads than this are refused (torch crashes creating 100,000)."""
FLOAT32_MAX = 3.4028234663852886e38
MAX_HIDDEN = 1024
MAX_POLICIES = 64
"""The largest networks a run may have: every snapshot and training state of one stays loadable
(under the store's file size limit; ``selfplay.policy.MODEL_LIMITS`` refuses larger ones)."""
PAPER_BATCH = 16 * 8192


def parse_opponents(text: str) -> dict[str, float]:
    """``kind=weight,...`` as {kind: probability} (weights normalised to sum 1, zero weights dropped)."""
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


@dataclasses.dataclass
class TrainConfig:
    """Everything a self-play training run depends on. Defaults: the paper's PC self-play preset."""

    # --- algorithm ---
    algo: str = "pc"
    """Algorithm: pc (policy consolidation), fixed_kl, adaptive_kl or clip (PPO baselines)."""
    num_policies: int = 8
    """Policies in the cascade, the visible one included (pc: 8, i.e. 7 hidden; baselines: 1)."""
    beta: float = 0.1
    """KL coefficient of the visible policy (pc: beta_k = beta * omega^(k-1)); adaptive_kl: its start."""
    omega: float = 4.0
    """Ratio of timescales of consecutive policies of the cascade."""
    omega_12: float = 0.25
    """Weight of KL(pi_1 || pi_2,old): how much the visible policy is pulled to its history."""
    kl_direction: str = "reverse"
    """Self KL terms: reverse = KL(pi || pi_old) (the paper's main results), forward = KL(pi_old || pi)."""
    d_targ: float = 0.01
    """adaptive_kl: target KL; beta doubles above 1.5 * d_targ and halves below d_targ / 1.5."""
    clip_coef: float = 0.2
    """clip: the clipping range of the probability ratio."""
    lr: float = 1e-4
    """Adam step size of the visible policy; policy k gets omega^(1-k) * lr."""
    adam_eps: float = 1e-8
    """Adam epsilon."""
    max_grad_norm: float = 0.5
    """Gradient-norm clip, applied to each policy of the cascade on its own."""
    vf_coef: float = 0.5
    """Coefficient of the value loss."""
    ent_coef: float = 0.0
    """Coefficient of the visible policy's entropy bonus (the paper: 0)."""
    gamma: float = 0.995
    """Discount factor."""
    gae_lambda: float = 0.95
    """GAE parameter lambda."""
    epochs: int = 6
    """Passes over each batch per update."""
    minibatches: int = 32
    """Minibatches per epoch."""
    hidden: int = 64
    """Width of both hidden layers of every policy."""
    init_log_std: float = 0.0
    """Initial log standard deviation of every policy's actions (0: std 1, as in the paper's code)."""
    log_std_floor: float = -20.0
    """Every policy acts and learns with max(log_std, this floor): exploration that cannot collapse, and PC's KL terms, measured in units of the std, that cannot explode (-20: none)."""
    normalise_rewards: bool = False
    """Divide rewards by the running std of the discounted return before GAE (baselines' VecNormalize; the paper: off)."""
    obs_clip: float = 10.0
    """Normalised observations are clipped to [-obs_clip, obs_clip]."""

    # --- self-play ---
    num_envs: int = 16
    """Games played at once; both seats of each are played by the current policy."""
    horizon: int = 8192
    """Control steps per game per update (a batch holds num_envs * horizon steps)."""
    total_steps: int = 10 * PAPER_BATCH
    """Environment steps (games x control steps) of the run; the paper: 600,000,000."""
    shaping_fraction: float = 0.15
    """Alpha falls linearly from 1 to 0 over this fraction of total_steps; then the main reward alone."""
    learn_from: str = "seat0"
    """Whose experience is learnt from: seat0 (the paper) or both seats."""
    max_cycles: int = 500
    """Control steps after which a training game is a draw."""
    draw_reward: float = -2000.0
    """Main reward of a draw (the paper's training counts a draw as a loss)."""
    fall_z_offset: float = 0.0
    """Training games' fall rule: added to the torso z before the fall test (RoboSumo's demos: -0.5, so a flipped ant on the mat loses); matches of the run's snapshots use the same value."""

    # --- learning recipe (what the learner is paid and whom it meets; defaults: the paper) ---
    shaping: str = "robosumo"
    """Dense reward mixed in by alpha: robosumo (the environment's terms) or dense (the *_coef terms below, see selfplay/shaping.py)."""
    approach_coef: float = 20.0
    """dense: paid per metre the agent's torso moves towards the opponent (negative when it moves away)."""
    push_coef: float = 20.0
    """dense: paid per metre the opponent's torso moves towards the edge (max(|x|, |y|) grows)."""
    alive_bonus: float = 1.0
    """dense: paid per control step the agent has not lost; a game won early also pays the steps left to the limit."""
    ctrl_coef: float = 0.1
    """dense: cost per unit of the squared action clamped to [-1, 1], summed over the motors."""
    centre_coef: float = 0.0
    """dense: cost per metre of the agent's own max(|x|, |y|), per step (stay near the centre)."""
    close_start_radius: float = 1.15
    """Training games start with the torsos this far from the centre while alpha is 1, moving out to the rules' 1.15 as alpha falls to 0: contact, hence pushing, happens early (1.15: the rules throughout; at least 0.6)."""
    opponents: str = "latest=1"
    """Who plays seat 1 of each training game, drawn when a game starts: a mixture of latest (the current policy), history (a uniform draw from this run's snapshots), still, random, e.g. latest=0.5,history=0.2,still=0.2,random=0.1."""
    features: str = "raw"
    """Policy input: raw (the 120 observed numbers) or egocentric (plus the opponent, the centre and the own velocity in the torso's frame, and distances to the edge: selfplay/features.py)."""

    # --- run ---
    seed: int = 0
    """Seed of everything: networks, actions, minibatches, games."""
    run_id: str = ""
    """Name of the run in the league; empty: ALGO-seedSEED."""
    league: str = "runs"
    """Where snapshots and training state go: a folder, file://..., or s3://bucket/prefix."""
    s3_endpoint: str = ""
    """S3 endpoint (host:port or URL) for an S3-compatible server; empty: AWS."""
    save_every: int = 10
    """A snapshot every this many updates (and one at the end)."""
    resume: bool = False
    """Continue the run from its saved training state."""
    logdir: str = ""
    """TensorBoard folder; empty: <league>/<run_id>/tensorboard for a local league, else runs/<run_id>/tensorboard."""
    torch_threads: int = 0
    """Threads of torch's CPU kernels; 0: torch's default."""
    quiet: bool = False
    """Print no progress lines (TensorBoard still gets the metrics)."""

    # --- distributed (Ray) ---
    num_workers: int = 2
    """Ray rollout actors sharing the num_envs games (without --local)."""
    overlap: bool = False
    """Ray: collect the next batch with the previous weights while the learner updates."""
    learner_gpus: float = 0.0
    """Ray: GPUs for the learner actor (0: it runs on a CPU)."""
    league_service: str = ""
    """Ray: name of the league service actor to register each snapshot with (empty: none)."""

    def __post_init__(self):
        if not self.run_id:
            self.run_id = f"{self.algo}-seed{self.seed}"

    @property
    def batch_steps(self) -> int:
        """Environment steps per update."""
        return self.num_envs * self.horizon

    @property
    def num_updates(self) -> int:
        return math.ceil(self.total_steps / self.batch_steps)

    @property
    def seats_learnt(self) -> int:
        return 2 if self.learn_from == "both" else 1

    def validate(self) -> "TrainConfig":
        """Raise ``ValueError`` naming the first bad value; return self."""
        def bad(name, rule):
            raise ValueError(f"--{name.replace('_', '-')} {rule}, got {getattr(self, name)!r}")

        if self.algo not in ALGORITHMS:
            bad("algo", f"must be one of {', '.join(ALGORITHMS)}")
        if self.kl_direction not in ("reverse", "forward"):
            bad("kl_direction", "must be reverse or forward")
        if self.learn_from not in ("seat0", "both"):
            bad("learn_from", "must be seat0 or both")
        if self.shaping not in SHAPINGS:
            bad("shaping", f"must be one of {', '.join(SHAPINGS)}")
        if self.features not in FEATURES:
            bad("features", f"must be one of {', '.join(FEATURES)}")
        try:
            mixture = parse_opponents(self.opponents)
        except ValueError as error:
            raise ValueError(f"--opponents {error}") from None
        if self.learn_from == "both" and mixture != {"latest": 1.0}:
            bad("learn_from", "must be seat0 when --opponents holds others than latest (seat 1 is then not the learner)")
        for name in ("approach_coef", "push_coef", "alive_bonus", "ctrl_coef", "centre_coef"):
            if not math.isfinite(getattr(self, name)):
                bad(name, "must be finite")
        if not math.isfinite(self.fall_z_offset):
            bad("fall_z_offset", "must be finite")
        if not 0.6 <= self.close_start_radius <= 1.15:
            bad("close_start_radius", "must be in [0.6, 1.15] (1.15: the rules' start)")
        for name in ("num_policies", "epochs", "minibatches", "hidden", "num_envs", "horizon",
                     "total_steps", "max_cycles", "save_every"):
            if getattr(self, name) < 1:
                bad(name, "must be >= 1")
        if not 0 <= self.torch_threads <= MAX_TORCH_THREADS:
            bad("torch_threads", f"must be between 0 and {MAX_TORCH_THREADS}")
        if self.seed < 0:
            bad("seed", "must be >= 0")
        if self.hidden > MAX_HIDDEN or self.num_policies > MAX_POLICIES:
            bad("hidden" if self.hidden > MAX_HIDDEN else "num_policies",
                f"must be at most {MAX_HIDDEN if self.hidden > MAX_HIDDEN else MAX_POLICIES}")
        if not 1 <= self.num_workers <= self.num_envs:
            bad("num_workers", f"must be between 1 and --num-envs ({self.num_envs})")
        if not self.learner_gpus >= 0:
            bad("learner_gpus", "must be >= 0")
        if self.algo != "pc" and self.num_policies != 1:
            bad("num_policies", f"must be 1 for {self.algo} (only pc has a cascade)")
        if not math.isfinite(self.init_log_std):
            bad("init_log_std", "must be finite")
        if not -20.0 <= self.log_std_floor <= self.init_log_std:
            bad("log_std_floor", f"must be in [-20, --init-log-std ({self.init_log_std})]")
        for name in ("beta", "lr", "adam_eps", "max_grad_norm", "clip_coef", "d_targ", "obs_clip"):
            if not getattr(self, name) > 0 or not math.isfinite(getattr(self, name)):
                bad(name, "must be a positive number")
        for name in ("vf_coef", "ent_coef", "omega_12"):
            if not getattr(self, name) >= 0 or not math.isfinite(getattr(self, name)):
                bad(name, "must be >= 0")
        if not self.omega >= 1 or not math.isfinite(self.omega):
            bad("omega", "must be >= 1")
        # The loss's coefficients live in float32 tensors: beyond its range they cannot even be built.
        if self.omega_12 > FLOAT32_MAX:
            bad("omega_12", f"must be at most {FLOAT32_MAX:.3g} (float32)")
        if math.log(self.beta) + (self.num_policies - 1) * math.log(self.omega) > math.log(FLOAT32_MAX):
            bad("omega", f"gives beta * omega^(num_policies - 1) beyond {FLOAT32_MAX:.3g} (float32) "
                         f"with --beta {self.beta} and --num-policies {self.num_policies}")
        for name in ("gamma", "gae_lambda"):
            if not 0 <= getattr(self, name) <= 1:
                bad(name, "must be in [0, 1]")
        if not 0 <= self.shaping_fraction <= 1:
            bad("shaping_fraction", "must be in [0, 1]")
        if not math.isfinite(self.draw_reward):
            bad("draw_reward", "must be finite")
        samples = self.batch_steps * self.seats_learnt
        if samples % self.minibatches:
            bad("minibatches", f"must divide the batch of {samples} samples")
        if self.total_steps < self.batch_steps:
            bad("total_steps", f"must hold at least one batch ({self.batch_steps} steps)")
        if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9._-]*", self.run_id):
            bad("run_id", "must be letters, digits, '.', '_' or '-'")
        if len(self.run_id) > 100:
            raise ValueError(f"--run-id must be at most 100 characters, got {len(self.run_id)}")
        if not self.league:
            bad("league", "must be a folder or a URI")
        return self

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> "TrainConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(values) - known
        if unknown:
            raise ValueError(f"unknown configuration keys: {sorted(unknown)}")
        return cls(**values)


def preset(algo: str) -> dict:
    """The paper's self-play settings (table S1) for ``algo``, as overrides of ``TrainConfig``."""
    presets = {
        "pc": dict(num_policies=8, beta=0.1, omega=4.0, omega_12=0.25),
        "fixed_kl": dict(num_policies=1, beta=1.0, omega_12=0.0),
        "adaptive_kl": dict(num_policies=1, beta=1.0, omega_12=0.0, d_targ=0.01),
        "clip": dict(num_policies=1, clip_coef=0.2, omega_12=0.0),
    }
    if algo not in presets:
        raise ValueError(f"--algo must be one of {', '.join(ALGORITHMS)}, got {algo!r}")
    return dict(algo=algo, **presets[algo])


SMALL_BUDGET = dict(horizon=512, lr=3e-4, normalise_rewards=True, shaping_fraction=0.5, init_log_std=-0.5)
"""For a budget of a few million steps: 245 updates of 8,192 steps instead of 16 of 131,072 in 2M steps,
a 3x step size, rewards scaled by the std of the return (the value loss shares pi_1's trunk and gradient
clip), alpha falling over half the run instead of 15 %, and an initial action std of 0.61 instead of 1."""

FAST = dict(SMALL_BUDGET, total_steps=10_000_000, save_every=20, fall_z_offset=-0.5, shaping="dense",
            opponents="latest=0.4,history=0.2,still=0.3,random=0.1", features="egocentric")
"""The recipe that learns to approach and push within 10M steps on a laptop (docs/learning.md): the
small-budget optimisation, a flipped ant loses (fall offset -0.5), the dense shaping (approach, push,
survival, clamped control cost), a mixture of opponents (the still one makes walking up and pushing a
single-agent task; history keeps old strategies beaten) and egocentric inputs."""

SETTINGS = {"paper": {}, "small-budget": SMALL_BUDGET, "fast": FAST}
"""Named presets applied on top of the algorithm's paper preset; flags given on the command line win."""


def field_docs(cls) -> dict[str, str]:
    """The docstring written under each field of a dataclass, by field name."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body = tree.body[0].body
    docs = {}
    for node, following in zip(body, body[1:]):
        if (isinstance(node, ast.AnnAssign) and isinstance(following, ast.Expr)
                and isinstance(following.value, ast.Constant) and isinstance(following.value.value, str)):
            docs[node.target.id] = " ".join(following.value.value.split())
    return docs


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="selfplay/train.py",
        description="Self-play training of sumo ants with policy consolidation or a PPO baseline.",
    )
    parser.add_argument("--local", action="store_true", help="run in this one process (no Ray)")
    parser.add_argument("--final-eval", action="store_true",
                        help="after training: the final snapshot against still and random (30 games, 500 steps) "
                             "and a GIF of a game against still")
    parser.add_argument("--settings", choices=sorted(SETTINGS), default="paper",
                        help="named preset on top of --algo's paper preset: paper (none), small-budget, or fast "
                             "(the recipe that learns within 10M steps; see docs/learning.md) (default: paper)")
    docs = field_docs(TrainConfig)
    for field in dataclasses.fields(TrainConfig):
        flag = "--" + field.name.replace("_", "-")
        help_text = docs.get(field.name, "")
        if field.type in ("bool", bool):
            parser.add_argument(flag, action="store_true", default=None, help=help_text)
        else:
            kind = {"int": int, "float": float, "str": str}[field.type if isinstance(field.type, str) else field.type.__name__]
            parser.add_argument(flag, type=kind, default=None, help=f"{help_text} (default: %(default)s)")
    return parser


def parse_args(argv=None) -> tuple[TrainConfig, argparse.Namespace]:
    """The configuration asked for on the command line: the preset of --algo, then each flag."""
    parser = build_parser()
    args = parser.parse_args(argv)
    values = preset(args.algo or "pc") if (args.algo or "pc") in ALGORITHMS else {"algo": args.algo}
    values.update(SETTINGS[args.settings])
    for field in dataclasses.fields(TrainConfig):
        given = getattr(args, field.name)
        if given is not None:
            values[field.name] = given
    try:
        config = TrainConfig(**values).validate()
    except ValueError as error:
        parser.error(str(error))
    return config, args
