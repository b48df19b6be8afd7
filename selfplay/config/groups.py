"""The groups of ``TrainConfig``: each a dataclass of the knobs of one concern, with its own checks.

``algo`` (the algorithm and what couples to it), ``recipe`` (what the learner is paid, whom it meets,
how it optimises and what it is made of; ``recipe.dense``: the dense shaping's weights), ``run`` (which
run, its budget, where it is stored) and ``cluster`` (where it runs and how fast: workers, devices,
threads, compilation, the physics backend). Every field keeps one name across the
tree, which is its flag (``--beta``, ``--lr``) and its key in a flat stored ``run.json``. Each group's
``validate()`` raises ``ValueError`` naming the flag and the value of the first bad one; the checks
across groups are ``TrainConfig.validate``'s.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import re
import typing
from typing import Literal

from agent.opponents import HISTORY_KINDS
from selfplay.config.mixtures import LateMixture, Mixture, mixture_error

Algorithm = Literal["pc", "fixed_kl", "adaptive_kl", "clip"]
Shaping = Literal["robosumo", "dense"]
Features = Literal["raw", "egocentric", "egocentric-timed"]
ValueNet = Literal["shared", "separate"]
ValueStreams = Literal["combined", "split"]
KLDirection = Literal["reverse", "forward"]
LearnFrom = Literal["seat0", "both"]
PhysicsBackend = Literal["mujoco", "warp"]
Device = Literal["cpu", "cuda"]
LrSchedule = Literal["constant", "adaptive"]
CompileMode = Literal["default", "reduce-overhead"]
HistoryWeighting = Literal["uniform", "pfsp"]
ALGORITHMS = typing.get_args(Algorithm)
SHAPINGS = typing.get_args(Shaping)
FEATURES = typing.get_args(Features)
MAX_TORCH_THREADS = 1024
"""More threads than this are refused (torch crashes creating 100,000)."""
FLOAT32_MAX = 3.4028234663852886e38
PAPER_BATCH = 16 * 8192


def resumable(default=dataclasses.MISSING, *, factory=dataclasses.MISSING):
    """A field a resumed run may change (``--resume`` refuses a change of any other); ``factory`` for a
    mutable default."""
    return dataclasses.field(default=default, default_factory=factory, metadata={"resumable": True})


def flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def refuse(group, name: str, rule: str):
    """Raise the ``ValueError`` of field ``name`` of ``group``: its flag, the rule, the value."""
    raise ValueError(f"{flag(name)} {rule}, got {getattr(group, name)!r}")


@functools.cache
def _choices(group_type: type) -> dict[str, tuple]:
    hints = typing.get_type_hints(group_type)
    return {name: typing.get_args(hint) for name, hint in hints.items() if typing.get_origin(hint) is Literal}


def check_choices(group) -> None:
    """The ``Literal`` fields' choices: tyro refuses another on the command line, this one in code."""
    for name, choices in _choices(type(group)).items():
        if getattr(group, name) not in choices:
            refuse(group, name, f"must be one of {', '.join(choices)}")


def check_positive(group, names) -> None:
    for name in names:
        if not getattr(group, name) > 0 or not math.isfinite(getattr(group, name)):
            refuse(group, name, "must be a positive number")


def check_non_negative(group, names) -> None:
    for name in names:
        if not getattr(group, name) >= 0 or not math.isfinite(getattr(group, name)):
            refuse(group, name, "must be >= 0")


def check_at_least_one(group, names) -> None:
    for name in names:
        if getattr(group, name) < 1:
            refuse(group, name, "must be >= 1")


def check_finite(group, names) -> None:
    for name in names:
        if not math.isfinite(getattr(group, name)):
            refuse(group, name, "must be finite")


@dataclasses.dataclass
class AlgoConfig:
    """The algorithm and the coefficients that couple to it (defaults: the paper's PC)."""

    algo: Algorithm = "pc"
    """Algorithm: pc (policy consolidation), fixed_kl, adaptive_kl or clip (PPO baselines)."""
    num_policies: int = 8
    """Policies in the cascade, the visible one included (pc: 8, i.e. 7 hidden; baselines: 1)."""
    beta: float = 0.1
    """KL coefficient of the visible policy (pc: beta_k = beta * omega^(k-1)); adaptive_kl: its start."""
    omega: float = 4.0
    """Ratio of timescales of consecutive policies of the cascade."""
    omega_12: float = 0.25
    """Weight of KL(pi_1 || pi_2,old): how much the visible policy is pulled to its history."""
    kl_direction: KLDirection = "reverse"
    """Self KL terms: reverse = KL(pi || pi_old) (the paper's main results), forward = KL(pi_old || pi)."""
    d_targ: float = 0.01
    """adaptive_kl: target KL; beta doubles above 1.5 * d_targ and halves below d_targ / 1.5."""
    clip_coef: float = 0.2
    """clip: the clipping range of the probability ratio."""

    def validate(self) -> AlgoConfig:
        from agent.policy import MAX_POLICIES  # here, not above: --help imports no torch

        check_choices(self)
        check_at_least_one(self, ("num_policies",))
        if self.num_policies > MAX_POLICIES:
            refuse(self, "num_policies", f"must be at most {MAX_POLICIES}")
        if self.algo != "pc" and self.num_policies != 1:
            refuse(self, "num_policies", f"must be 1 for {self.algo} (only pc has a cascade)")
        check_positive(self, ("beta", "clip_coef", "d_targ"))
        check_non_negative(self, ("omega_12",))
        if not self.omega >= 1 or not math.isfinite(self.omega):
            refuse(self, "omega", "must be >= 1")
        # The loss's coefficients live in float32 tensors: beyond its range they cannot even be built.
        if self.omega_12 > FLOAT32_MAX:
            refuse(self, "omega_12", f"must be at most {FLOAT32_MAX:.3g} (float32)")
        if math.log(self.beta) + (self.num_policies - 1) * math.log(self.omega) > math.log(FLOAT32_MAX):
            raise ValueError(
                f"--omega gives beta * omega^(num_policies - 1) beyond {FLOAT32_MAX:.3g} (float32) "
                f"with --beta {self.beta} and --num-policies {self.num_policies}, got {self.omega!r}"
            )
        return self


@dataclasses.dataclass
class DenseConfig:
    """The weights of ``--shaping dense``'s terms (selfplay/shaping.py's ``DenseWeights`` reads each by name)."""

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
    loss_penalty: float = 0.0
    """dense: cost paid once, on the step the agent loses (falls, steps out): without it a loss only ends the survival bonus."""
    zero_sum_shaping: bool = False
    """dense: pay the approach, push, alive and loss terms as the agent's own minus its opponent's (selfplay/shaping.py): a stand-off in which both approach and survive pays nothing, a win pays the survival the opponent lost."""
    approach_potential: float = 0.0
    """Either shaping: a potential-based closing term paid with the main reward (weighted 1 - alpha, as it is, not faded by alpha): this coefficient * (d - gamma * d') per step, d and d' the torsos' distance before and after it, d' taken as 0 when the game ends (selfplay/shaping.py). Its discounted sum over a game is the constant coefficient * (the start distance), so it changes no policy's value ordering (Ng et al. 1999; in games it keeps the Nash equilibria, Devlin & Kudenko 2011), only how soon closing in is paid. 0: none."""

    def validate(self) -> DenseConfig:
        from selfplay.shaping import DenseWeights  # here, not above: --help imports no MuJoCo

        check_finite(self, (*DenseWeights.weight_fields(), "approach_potential"))
        if self.loss_penalty < 0:
            refuse(self, "loss_penalty", "must be >= 0 (a negative penalty would pay for losing)")
        if self.approach_potential < 0:
            refuse(self, "approach_potential", "must be >= 0 (a negative one would pay for keeping away)")
        return self


@dataclasses.dataclass
class RecipeConfig:
    """What the learner is paid, whom it meets, how it optimises and what it is made of (defaults: the paper)."""

    # --- optimisation ---
    lr: float = 1e-4
    """Adam step size of the visible policy; policy k gets omega^(1-k) * lr."""
    adam_eps: float = 1e-8
    """Adam epsilon."""
    lr_schedule: LrSchedule = "constant"
    """constant: every policy's step size stays ``lr * omega^(1-k)`` (the paper); adaptive: after each update all of them are divided by 1.5 when the visible policy's KL to its old self (the mean over the update's minibatches) exceeded 2 x --kl-target, and multiplied by 1.5 when it was below half of it (rl_games' rule, as Isaac Gym's sumo ants train): the size of an update in units of the action std stays near the target as the std shrinks."""
    kl_target: float = 0.008
    """The KL per update that ``--lr-schedule adaptive`` aims at."""
    max_grad_norm: float = 0.5
    """Gradient-norm clip, applied to each policy of the cascade on its own."""
    vf_coef: float = 0.5
    """Coefficient of the value loss."""
    ent_coef: float = 0.0
    """Coefficient of the visible policy's entropy bonus (the paper: 0)."""
    action_bound_coef: float = 0.0
    """Coefficient of the bound loss: the visible policy's mean action beyond the motors' range [-1, 1], squared and summed over the motors (0: none, the paper). Beyond the range MuJoCo clamps the action, so the noise there changes nothing and no gradient brings the mean back."""
    gamma: float = 0.995
    """Discount factor."""
    gae_lambda: float = 0.95
    """GAE parameter lambda."""
    epochs: int = 6
    """Passes over each batch per update."""
    minibatches: int = 32
    """Minibatches per epoch."""
    normalise_rewards: bool = False
    """Divide rewards by the running std of the discounted return before GAE (baselines' VecNormalize; the paper: off)."""

    # --- network and inputs ---
    hidden: int = 64
    """Width of both hidden layers of every policy."""
    init_log_std: float = 0.0
    """Initial log standard deviation of every policy's actions (0: std 1, as in the paper's code)."""
    value_net: ValueNet = "shared"
    """The value head on pi_1's trunk (shared: the paper) or on a trunk of its own, its gradient clipped apart (separate: the value's fit of outcomes it cannot predict then moves neither pi_1's features nor its gradient budget)."""
    value_streams: ValueStreams = "combined"
    """combined: one value, of the return of what the learner is paid (alpha * shaping + (1 - alpha) * main; the paper); split: two outputs of the value head, the main reward's return and the shaping's, each fitted (and with --normalise-rewards scaled) on its own, the advantage alpha * A_shaping + (1 - alpha) * A_main in reward units: neither value's target moves as alpha falls, and the game's outcome is predicted apart from the shaping's dense terms."""
    log_std_floor: float = resumable(-20.0)
    """Every policy acts and learns with max(log_std, this floor): exploration that cannot collapse, and PC's KL terms, measured in units of the std, that cannot explode (-20: none). A resumed run may change it (lowered for the last part of training, the mean actions carry more of what the noise did): each snapshot keeps the floor it was saved with and plays with it, as a history opponent too."""
    obs_clip: float = 10.0
    """Normalised observations are clipped to [-obs_clip, obs_clip]."""
    features: Features = "raw"
    """Policy input: raw (the 120 observed numbers), egocentric (plus the opponent, the centre and the own velocity in the torso's frame, and distances to the edge: agent/features.py) or egocentric-timed (plus the fraction of the game's step limit still to play: a draw at the limit is then foreseen)."""

    # --- the training games ---
    num_envs: int = 16
    """Games played at once; both seats of each are played by the current policy."""
    horizon: int = 8192
    """Control steps per game per update (a batch holds num_envs * horizon steps)."""
    learn_from: LearnFrom = "seat0"
    """Whose experience is learnt from: seat0 (the paper) or both seats."""
    max_cycles: int = 500
    """Control steps after which a training game is a draw."""
    draw_reward: float = -2000.0
    """Main reward of a draw (the paper's training counts a draw as a loss)."""
    win_needs_contact: bool = False
    """Pay a training game's win only if the two ants touched during it (Bansal et al. 2018): a win without contact, the opponent falling or stepping out by itself, pays the winner --draw-reward (the loser still loses). Standing off while a noisy opponent leaves the mat then wins nothing. Matches are not changed (a win is a win)."""
    fall_z_offset: float = 0.0
    """Training games' fall rule: added to the torso z before the fall test (RoboSumo's demos: -0.5, so a flipped ant on the mat loses); matches of the run's snapshots use the same value."""
    close_start_radius: float = 1.15
    """Training games start with the torsos this far from the centre while alpha is 1, moving out to the rules' 1.15 as alpha falls to 0: contact, hence pushing, happens early (1.15: the rules throughout; at least 0.6)."""

    # --- shaping ---
    shaping: Shaping = "robosumo"
    """Dense reward mixed in by alpha: robosumo (the environment's terms) or dense (the *_coef terms below, see selfplay/shaping.py)."""
    shaping_fraction: float = 0.15
    """Alpha falls linearly from 1 to 0 over this fraction of total_steps; then the main reward alone. Above 1 alpha is still 1 - 1/fraction at the end of the run (5: 0.8): the main reward never takes over."""
    dense: DenseConfig = dataclasses.field(default_factory=DenseConfig)
    """The dense shaping's weights."""

    # --- opponents ---
    opponents: Mixture = resumable(factory=lambda: {"latest": 1.0})
    """Who plays seat 1 of each training game, drawn when a game starts: a mixture of latest (the current policy), history (one of this run's snapshots, drawn as --history-weighting says), history-mean (one drawn the same way, playing its mean action as matches play it: a past self without its noise, which may stand frozen), still, random, e.g. latest=0.5,history=0.2,still=0.2,random=0.1. A resumed run may change it: the games under way keep their opponents, the next ones draw from the new mixture."""
    opponents_late: LateMixture = dataclasses.field(default_factory=dict)
    """A second mixture like --opponents that the weights move to, linearly in env steps, reaching it at --opponents-late-steps and keeping it after (e.g. mostly still opponents early, to learn to walk up and push, and mostly history late, to learn to beat the pushers it became); empty: --opponents throughout."""
    opponents_late_steps: int = 0
    """The env step at which --opponents-late is reached (in steps, not a fraction of the budget, so a resumed run with another budget keeps its schedule)."""
    history_weighting: HistoryWeighting = "uniform"
    """How a history opponent is drawn from the run's snapshots: uniform (every snapshot alike; Bansal et al.'s best for Ant), or pfsp (prioritised fictitious self-play: a snapshot is drawn with weight (1 - s)^2 + 0.02, s the rollout worker's running score against it, so that the games go to the past selves it does not beat yet, the ones a vs-history tournament counts against it)."""

    @property
    def batch_steps(self) -> int:
        """Environment steps per update."""
        return self.num_envs * self.horizon

    @property
    def seats_learnt(self) -> int:
        return 2 if self.learn_from == "both" else 1

    def drawn_opponents(self) -> set[str]:
        """Every opponent kind a training game may draw, early or late."""
        return set(self.opponents) | set(self.opponents_late)

    def validate(self) -> RecipeConfig:
        from agent.policy import MAX_HIDDEN  # here, not above: --help imports no torch

        check_choices(self)
        for name, allow_empty in (("opponents", False), ("opponents_late", True)):
            error = mixture_error(getattr(self, name), allow_empty=allow_empty)
            if error:
                raise ValueError(f"{flag(name)} {error}")
        if self.opponents_late and self.opponents_late_steps < 1:
            refuse(self, "opponents_late_steps", "must be >= 1 with --opponents-late (the step at which it is reached)")
        if self.opponents_late_steps and not self.opponents_late:
            refuse(self, "opponents_late_steps", "needs --opponents-late (the mixture reached at that step)")
        drawn = self.drawn_opponents()
        if self.history_weighting != "uniform" and not drawn & set(HISTORY_KINDS):
            refuse(self, "history_weighting", "needs history opponents in --opponents or --opponents-late")
        if self.learn_from == "both" and drawn != {"latest"}:
            refuse(
                self,
                "learn_from",
                "must be seat0 when --opponents or --opponents-late hold others than latest "
                "(seat 1 is then not the learner)",
            )
        self.dense.validate()
        if self.dense.zero_sum_shaping and self.shaping != "dense":
            refuse(
                self.dense,
                "zero_sum_shaping",
                "needs --shaping dense (it pays the dense terms as own minus the opponent's)",
            )
        check_finite(self, ("fall_z_offset", "init_log_std", "draw_reward"))
        if not 0.6 <= self.close_start_radius <= 1.15:
            refuse(self, "close_start_radius", "must be in [0.6, 1.15] (1.15: the rules' start)")
        check_at_least_one(self, ("epochs", "minibatches", "hidden", "num_envs", "horizon", "max_cycles"))
        if self.hidden > MAX_HIDDEN:
            refuse(self, "hidden", f"must be at most {MAX_HIDDEN}")
        if not -20.0 <= self.log_std_floor <= self.init_log_std:
            refuse(self, "log_std_floor", f"must be in [-20, --init-log-std ({self.init_log_std})]")
        check_positive(self, ("lr", "adam_eps", "max_grad_norm", "obs_clip", "kl_target"))
        check_non_negative(self, ("vf_coef", "ent_coef", "action_bound_coef"))
        for name in ("gamma", "gae_lambda"):
            if not 0 <= getattr(self, name) <= 1:
                refuse(self, name, "must be in [0, 1]")
        if not 0 <= self.shaping_fraction < math.inf:
            refuse(self, "shaping_fraction", "must be a finite number >= 0")
        samples = self.batch_steps * self.seats_learnt
        if samples % self.minibatches:
            refuse(self, "minibatches", f"must divide the batch of {samples} samples")
        return self


@dataclasses.dataclass
class RunConfig:
    """Which run this is, its budget, and where it is stored and logged."""

    run_id: str = ""
    """Name of the run in the league; empty: ALGO-seedSEED."""
    seed: int = 0
    """Seed of everything: networks, actions, minibatches, games."""
    total_steps: int = resumable(10 * PAPER_BATCH)
    """Environment steps (games x control steps) of the run; the paper: 600,000,000."""
    save_every: int = 10
    """A snapshot every this many updates (and one at the end)."""
    league: str = resumable("runs")
    """Where snapshots and training state go: a folder, file://..., or s3://bucket/prefix."""
    s3_endpoint: str = resumable("")
    """S3 endpoint (host:port or URL) for an S3-compatible server; empty: AWS."""
    resume: bool = resumable(False)
    """Continue the run from its saved training state."""
    logdir: str = resumable("")
    """TensorBoard folder; empty: <league>/<run_id>/tensorboard for a local league, else runs/<run_id>/tensorboard."""
    quiet: bool = resumable(False)
    """Print no progress lines (TensorBoard still gets the metrics)."""

    def validate(self) -> RunConfig:
        check_at_least_one(self, ("total_steps", "save_every"))
        if self.seed < 0:
            refuse(self, "seed", "must be >= 0")
        if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9._-]*", self.run_id):
            refuse(self, "run_id", "must be letters, digits, '.', '_' or '-'")
        if len(self.run_id) > 100:
            raise ValueError(f"--run-id must be at most 100 characters, got {len(self.run_id)}")
        if not self.league:
            refuse(self, "league", "must be a folder or a URI")
        return self


@dataclasses.dataclass
class ClusterConfig:
    """Where the run's games and learner run, and how fast (the physics backend, devices, Ray, threads, compilation)."""

    backend: PhysicsBackend = "mujoco"
    """Physics of the training games: mujoco (MuJoCo's C library on CPU cores, the rollout workers) or warp (MuJoCo Warp: every game, the policy's actions and the batch stay on --device; needs the gpu extra, docs/gpu.md)."""
    device: Device = resumable("cpu")
    """Torch device of the learner, and with --backend warp of the games and the rollout: cpu or cuda."""
    num_workers: int = resumable(2)
    """Ray rollout actors sharing the num_envs games (without --local)."""
    overlap: bool = resumable(False)
    """Ray: collect the next batch with the previous weights while the learner updates."""
    learner_gpus: float = resumable(0.0)
    """Ray: GPUs for the learner actor (0: it runs on a CPU)."""
    rollout_gpus: float = resumable(0.0)
    """Ray with --backend warp --device cuda: GPUs for each rollout actor (e.g. 0.5 with --learner-gpus 0.5: one GPU shared)."""
    league_service: str = resumable("")
    """Ray: name of the league service actor to register each snapshot with (empty: none)."""
    torch_threads: int = resumable(0)
    """Threads of torch's CPU kernels; 0: torch's default."""
    compile: bool = resumable(True)
    """Compile the learner's minibatch loss, forward and backward, with torch.compile: its many small operations fused into a few kernels (the update about twice as fast on a CPU, docs/benchmarks.md), at a one-off cost of about 20 s per learner process (seconds once torch's cache in /tmp holds the graph). --no-compile: eager PyTorch."""
    compile_mode: CompileMode = resumable("default")
    """torch.compile's mode for the learner's loss: default, or reduce-overhead (on CUDA its kernels are replayed as a CUDA graph, one launch per minibatch instead of one per kernel; on a CPU the same as default). bench/gpu_check.py times both on the GPU."""

    def validate(self) -> ClusterConfig:
        check_choices(self)
        if not 0 <= self.torch_threads <= MAX_TORCH_THREADS:
            refuse(self, "torch_threads", f"must be between 0 and {MAX_TORCH_THREADS}")
        if self.num_workers < 1:
            refuse(self, "num_workers", "must be >= 1")
        for name in ("learner_gpus", "rollout_gpus"):
            if not getattr(self, name) >= 0 or not math.isfinite(getattr(self, name)):
                refuse(self, name, "must be a finite number >= 0")
        return self
