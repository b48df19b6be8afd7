"""The trainer's configuration: one typed dataclass and its command line.

``TrainConfig`` holds every knob with a docstring (choices as ``Literal`` types; the fields a
resumed run may change are marked ``resumable``); its defaults on the command line come from
``selfplay.presets`` (``preset(algo, settings)``: the paper's column for the algorithm, a named
preset on top); ``parse_args`` makes the command line from the dataclass with ``tyro`` (``--algo`` and
``--settings`` pick the defaults, every other flag overrides one field) and refuses a bad value
with a message naming it before anything starts.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import re
import sys
import typing
from typing import TYPE_CHECKING, Annotated, Literal

import tyro

from agent.opponents import KINDS as OPPONENT_KINDS
from selfplay.presets import SETTINGS, preset

if TYPE_CHECKING:
    from agent.policy import NetworkSpec

Algorithm = Literal["pc", "fixed_kl", "adaptive_kl", "clip"]
Shaping = Literal["robosumo", "dense"]
Features = Literal["raw", "egocentric"]
ValueNet = Literal["shared", "separate"]
ValueStreams = Literal["combined", "split"]
KLDirection = Literal["reverse", "forward"]
LearnFrom = Literal["seat0", "both"]
SettingsName = Literal["paper", "small-budget", "fast", "selfplay"]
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


def resumable(default):
    """A field a resumed run may change (``--resume`` refuses a change of any other)."""
    return dataclasses.field(default=default, metadata={"resumable": True})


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


@dataclasses.dataclass
class TrainConfig:
    """Everything a self-play training run depends on. Defaults: the paper's PC self-play preset."""

    # --- algorithm ---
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
    hidden: int = 64
    """Width of both hidden layers of every policy."""
    init_log_std: float = 0.0
    """Initial log standard deviation of every policy's actions (0: std 1, as in the paper's code)."""
    value_net: ValueNet = "shared"
    """The value head on pi_1's trunk (shared: the paper) or on a trunk of its own, its gradient clipped apart (separate: the value's fit of outcomes it cannot predict then moves neither pi_1's features nor its gradient budget)."""
    value_streams: ValueStreams = "combined"
    """combined: one value, of the return of what the learner is paid (alpha * shaping + (1 - alpha) * main; the paper); split: two outputs of the value head, the main reward's return and the shaping's, each fitted (and with --normalise-rewards scaled) on its own, the advantage alpha * A_shaping + (1 - alpha) * A_main in reward units: neither value's target moves as alpha falls, and the game's outcome is predicted apart from the shaping's dense terms."""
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
    total_steps: int = resumable(10 * PAPER_BATCH)
    """Environment steps (games x control steps) of the run; the paper: 600,000,000."""
    shaping_fraction: float = 0.15
    """Alpha falls linearly from 1 to 0 over this fraction of total_steps; then the main reward alone. Above 1 alpha is still 1 - 1/fraction at the end of the run (5: 0.8): the main reward never takes over."""
    learn_from: LearnFrom = "seat0"
    """Whose experience is learnt from: seat0 (the paper) or both seats."""
    max_cycles: int = 500
    """Control steps after which a training game is a draw."""
    draw_reward: float = -2000.0
    """Main reward of a draw (the paper's training counts a draw as a loss)."""
    fall_z_offset: float = 0.0
    """Training games' fall rule: added to the torso z before the fall test (RoboSumo's demos: -0.5, so a flipped ant on the mat loses); matches of the run's snapshots use the same value."""

    # --- learning recipe (what the learner is paid and whom it meets; defaults: the paper) ---
    shaping: Shaping = "robosumo"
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
    loss_penalty: float = 0.0
    """dense: cost paid once, on the step the agent loses (falls, steps out): without it a loss only ends the survival bonus."""
    zero_sum_shaping: bool = False
    """dense: pay the approach, push, alive and loss terms as the agent's own minus its opponent's (selfplay/shaping.py): a stand-off in which both approach and survive pays nothing, a win pays the survival the opponent lost."""
    close_start_radius: float = 1.15
    """Training games start with the torsos this far from the centre while alpha is 1, moving out to the rules' 1.15 as alpha falls to 0: contact, hence pushing, happens early (1.15: the rules throughout; at least 0.6)."""
    opponents: str = "latest=1"
    """Who plays seat 1 of each training game, drawn when a game starts: a mixture of latest (the current policy), history (one of this run's snapshots, drawn as --history-weighting says), still, random, e.g. latest=0.5,history=0.2,still=0.2,random=0.1."""
    opponents_late: str = ""
    """A second mixture like --opponents that the weights move to, linearly in env steps, reaching it at --opponents-late-steps and keeping it after (e.g. mostly still opponents early, to learn to walk up and push, and mostly history late, to learn to beat the pushers it became); empty: --opponents throughout."""
    opponents_late_steps: int = 0
    """The env step at which --opponents-late is reached (in steps, not a fraction of the budget, so a resumed run with another budget keeps its schedule)."""
    history_weighting: HistoryWeighting = "uniform"
    """How a history opponent is drawn from the run's snapshots: uniform (every snapshot alike; Bansal et al.'s best for Ant), or pfsp (prioritised fictitious self-play: a snapshot is drawn with weight (1 - s)^2 + 0.02, s the rollout worker's running score against it, so that the games go to the past selves it does not beat yet, the ones a vs-history tournament counts against it)."""
    features: Features = "raw"
    """Policy input: raw (the 120 observed numbers) or egocentric (plus the opponent, the centre and the own velocity in the torso's frame, and distances to the edge: agent/features.py)."""

    # --- run ---
    seed: int = 0
    """Seed of everything: networks, actions, minibatches, games."""
    run_id: str = ""
    """Name of the run in the league; empty: ALGO-seedSEED."""
    league: str = resumable("runs")
    """Where snapshots and training state go: a folder, file://..., or s3://bucket/prefix."""
    s3_endpoint: str = resumable("")
    """S3 endpoint (host:port or URL) for an S3-compatible server; empty: AWS."""
    save_every: int = 10
    """A snapshot every this many updates (and one at the end)."""
    resume: bool = resumable(False)
    """Continue the run from its saved training state."""
    logdir: str = resumable("")
    """TensorBoard folder; empty: <league>/<run_id>/tensorboard for a local league, else runs/<run_id>/tensorboard."""
    torch_threads: int = resumable(0)
    """Threads of torch's CPU kernels; 0: torch's default."""
    compile: bool = resumable(True)
    """Compile the learner's minibatch loss, forward and backward, with torch.compile: its many small operations fused into a few kernels (the update about twice as fast on a CPU, docs/benchmarks.md), at a one-off cost of about 20 s per learner process (seconds once torch's cache in /tmp holds the graph). --no-compile: eager PyTorch."""
    compile_mode: CompileMode = resumable("default")
    """torch.compile's mode for the learner's loss: default, or reduce-overhead (on CUDA its kernels are replayed as a CUDA graph, one launch per minibatch instead of one per kernel; on a CPU the same as default). bench/gpu_check.py times both on the GPU."""
    quiet: bool = resumable(False)
    """Print no progress lines (TensorBoard still gets the metrics)."""

    # --- where it runs ---
    backend: PhysicsBackend = "mujoco"
    """Physics of the training games: mujoco (MuJoCo's C library on CPU cores, the rollout workers) or warp (MuJoCo Warp: every game, the policy's actions and the batch stay on --device; needs the gpu extra, docs/gpu.md)."""
    device: Device = resumable("cpu")
    """Torch device of the learner, and with --backend warp of the games and the rollout: cpu or cuda."""

    # --- distributed (Ray) ---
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

    def network_spec(self) -> NetworkSpec:
        """The fields of this configuration that ``agent.policy.Policy.build`` makes the run's initial policy of."""
        from agent.policy import NetworkSpec  # here, not above: --help imports no torch

        return NetworkSpec(**{field.name: getattr(self, field.name) for field in dataclasses.fields(NetworkSpec)})

    def opponent_mixtures(self) -> tuple[dict[str, float], dict[str, float]]:
        """``--opponents`` and ``--opponents-late`` as {kind: probability} (the late one empty when not given);
        ``ValueError`` naming the flag of a bad one. The one place the mixtures' text is read."""
        mixtures = []
        for flag, text in (("--opponents", self.opponents), ("--opponents-late", self.opponents_late)):
            try:
                mixtures.append(parse_opponents(text) if text or flag == "--opponents" else {})
            except ValueError as error:
                raise ValueError(f"{flag} {error}") from None
        return mixtures[0], mixtures[1]

    def drawn_opponents(self) -> set[str]:
        """Every opponent kind a training game may draw, early or late."""
        early, late = self.opponent_mixtures()
        return set(early) | set(late)

    def validate(self) -> "TrainConfig":
        """Raise ``ValueError`` naming the first bad value; return self."""
        from agent.policy import MAX_HIDDEN, MAX_POLICIES  # here, not above: --help imports no torch

        def bad(name, rule):
            raise ValueError(f"--{name.replace('_', '-')} {rule}, got {getattr(self, name)!r}")

        hints = typing.get_type_hints(TrainConfig)
        for field in dataclasses.fields(self):  # the choices (Literal types): checked here too, for configs not parsed
            choices = typing.get_args(hints[field.name]) if typing.get_origin(hints[field.name]) is Literal else ()
            if choices and getattr(self, field.name) not in choices:
                bad(field.name, f"must be one of {', '.join(choices)}")
        _, late = self.opponent_mixtures()
        if late and self.opponents_late_steps < 1:
            bad("opponents_late_steps", "must be >= 1 with --opponents-late (the step at which it is reached)")
        if self.opponents_late_steps and not late:
            bad("opponents_late_steps", "needs --opponents-late (the mixture reached at that step)")
        drawn = self.drawn_opponents()
        if self.history_weighting != "uniform" and "history" not in drawn:
            bad("history_weighting", "needs history opponents in --opponents or --opponents-late")
        if self.learn_from == "both" and drawn != {"latest"}:
            bad(
                "learn_from",
                "must be seat0 when --opponents or --opponents-late hold others than latest "
                "(seat 1 is then not the learner)",
            )
        from selfplay.shaping import DenseWeights  # here, not above: --help imports no MuJoCo

        for name in DenseWeights.weight_fields():
            if not math.isfinite(getattr(self, name)):
                bad(name, "must be finite")
        if self.zero_sum_shaping and self.shaping != "dense":
            bad("zero_sum_shaping", "needs --shaping dense (it pays the dense terms as own minus the opponent's)")
        if self.loss_penalty < 0:
            bad("loss_penalty", "must be >= 0 (a negative penalty would pay for losing)")
        if not math.isfinite(self.fall_z_offset):
            bad("fall_z_offset", "must be finite")
        if not 0.6 <= self.close_start_radius <= 1.15:
            bad("close_start_radius", "must be in [0.6, 1.15] (1.15: the rules' start)")
        for name in (
            "num_policies",
            "epochs",
            "minibatches",
            "hidden",
            "num_envs",
            "horizon",
            "total_steps",
            "max_cycles",
            "save_every",
        ):
            if getattr(self, name) < 1:
                bad(name, "must be >= 1")
        if not 0 <= self.torch_threads <= MAX_TORCH_THREADS:
            bad("torch_threads", f"must be between 0 and {MAX_TORCH_THREADS}")
        if self.seed < 0:
            bad("seed", "must be >= 0")
        if self.hidden > MAX_HIDDEN or self.num_policies > MAX_POLICIES:
            bad(
                "hidden" if self.hidden > MAX_HIDDEN else "num_policies",
                f"must be at most {MAX_HIDDEN if self.hidden > MAX_HIDDEN else MAX_POLICIES}",
            )
        if not 1 <= self.num_workers <= self.num_envs:
            bad("num_workers", f"must be between 1 and --num-envs ({self.num_envs})")
        for name in ("learner_gpus", "rollout_gpus"):
            if not getattr(self, name) >= 0 or not math.isfinite(getattr(self, name)):
                bad(name, "must be a finite number >= 0")
        if self.backend == "warp" and late:
            bad("opponents_late", "is not played by --backend warp (its opponents' weights are fixed)")
        if self.backend == "warp" and self.history_weighting != "uniform":
            bad(
                "history_weighting",
                "must be uniform with --backend warp (pfsp keeps a running score per snapshot from every "
                "finished game, read on the host)",
            )
        if self.algo != "pc" and self.num_policies != 1:
            bad("num_policies", f"must be 1 for {self.algo} (only pc has a cascade)")
        if not math.isfinite(self.init_log_std):
            bad("init_log_std", "must be finite")
        if not -20.0 <= self.log_std_floor <= self.init_log_std:
            bad("log_std_floor", f"must be in [-20, --init-log-std ({self.init_log_std})]")
        for name in ("beta", "lr", "adam_eps", "max_grad_norm", "clip_coef", "d_targ", "obs_clip", "kl_target"):
            if not getattr(self, name) > 0 or not math.isfinite(getattr(self, name)):
                bad(name, "must be a positive number")
        for name in ("vf_coef", "ent_coef", "omega_12", "action_bound_coef"):
            if not getattr(self, name) >= 0 or not math.isfinite(getattr(self, name)):
                bad(name, "must be >= 0")
        if not self.omega >= 1 or not math.isfinite(self.omega):
            bad("omega", "must be >= 1")
        # The loss's coefficients live in float32 tensors: beyond its range they cannot even be built.
        if self.omega_12 > FLOAT32_MAX:
            bad("omega_12", f"must be at most {FLOAT32_MAX:.3g} (float32)")
        if math.log(self.beta) + (self.num_policies - 1) * math.log(self.omega) > math.log(FLOAT32_MAX):
            bad(
                "omega",
                f"gives beta * omega^(num_policies - 1) beyond {FLOAT32_MAX:.3g} (float32) "
                f"with --beta {self.beta} and --num-policies {self.num_policies}",
            )
        for name in ("gamma", "gae_lambda"):
            if not 0 <= getattr(self, name) <= 1:
                bad(name, "must be in [0, 1]")
        if not 0 <= self.shaping_fraction < math.inf:
            bad("shaping_fraction", "must be a finite number >= 0")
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


# --- the command line ----------------------------------------------------------------------------
@dataclasses.dataclass
class TrainCommand:
    """What ``selfplay/train.py`` is asked: where to run, what after, and the run's configuration."""

    config: Annotated[TrainConfig, tyro.conf.OmitArgPrefixes, tyro.conf.arg(name="")]
    local: bool = False
    """Run in this one process (no Ray)."""
    dashboard: bool = False
    """When this command starts Ray itself (no RAY_ADDRESS): start Ray's dashboard too (on 127.0.0.1). Off by default: a laptop run pays for none of its processes."""
    final_eval: bool = False
    """After training: the final snapshot against still and random (deterministic actions) and a GIF of a game against still."""
    final_eval_games: int = 30
    """Games of each of --final-eval's matches (30: the learning goal's count)."""
    final_eval_max_steps: int = 500
    """Step limit of --final-eval's games and of its replay (500: the learning goal's)."""
    settings: SettingsName = "paper"
    """Named preset on top of --algo's paper preset: paper (none), small-budget, fast (the recipe that learns within 10M steps, mostly against a still ant) or selfplay (self-play alone: the latest policy and its own history; see docs/learning.md)."""


PROG = "selfplay/train.py"


def parse_args(argv=None) -> tuple[TrainConfig, TrainCommand]:
    """The configuration asked for on the command line: the preset of --algo and --settings, then each flag.

    A bad value (of a type, a choice, or a rule of ``TrainConfig.validate``) exits with status 2 and a
    message naming the flag, as argparse does.
    """
    argv = sys.argv[1:] if argv is None else list(argv)
    chosen, _ = _PRESET_FLAGS.parse_known_args(argv)
    algo = chosen.algo if chosen.algo in ALGORITHMS else "pc"  # else tyro refuses it below, naming --algo
    settings = chosen.settings if chosen.settings in SETTINGS else "paper"
    defaults = TrainConfig(**preset(algo, settings))
    defaults.run_id = ""  # made from the algorithm and seed parsed
    command = tyro.cli(
        TrainCommand,
        args=argv,
        prog=PROG,
        default=TrainCommand(defaults, settings=settings),
        description="Self-play training of sumo ants with policy consolidation or a PPO baseline.",
    )
    try:
        command.config.validate()
        for flag, value in (
            ("--final-eval-games", command.final_eval_games),
            ("--final-eval-max-steps", command.final_eval_max_steps),
        ):
            if value < 1:
                raise ValueError(f"{flag} must be at least 1, got {value}")
    except ValueError as error:
        print(f"usage: {PROG} [-h] [OPTIONS]\n{PROG}: error: {error}", file=sys.stderr)
        raise SystemExit(2) from None
    return command.config, command


_PRESET_FLAGS = argparse.ArgumentParser(add_help=False, allow_abbrev=False)
"""Reads the two flags that choose the defaults of every other one, before the command line is parsed."""
_PRESET_FLAGS.add_argument("--algo")
_PRESET_FLAGS.add_argument("--settings")


def resumable_fields() -> tuple[str, ...]:
    """The fields marked ``resumable``: they may differ when a run is resumed; every other must match the stored run."""
    return tuple(f.name for f in dataclasses.fields(TrainConfig) if f.metadata.get("resumable"))


def shaping_span(total_steps: int, shaping_fraction: float) -> float:
    """The env step at which alpha reaches 0 (``shaping_fraction * total_steps``): alpha's whole schedule."""
    return shaping_fraction * total_steps


def resume_schedule_changes(stored: dict, config: "TrainConfig") -> tuple[tuple[str, ...], str]:
    """What a resumed run may change of alpha's schedule, and a warning if its schedule moves.

    ``shaping_fraction`` may change when ``total_steps`` changes with it so that alpha's schedule stays
    the same (a run asked for more, or fewer, steps continues exactly as it would have); asking only
    for another ``total_steps`` is allowed (the run's budget is resumable) but moves alpha's schedule,
    which the warning says, with the fraction that would keep it."""
    if "total_steps" not in stored or "shaping_fraction" not in stored:
        return (), ""
    before = shaping_span(stored["total_steps"], stored["shaping_fraction"])
    after = shaping_span(config.total_steps, config.shaping_fraction)
    if math.isclose(before, after, rel_tol=1e-9):
        return ("shaping_fraction",), ""
    if config.shaping_fraction != stored["shaping_fraction"]:
        return (), ""  # the store refuses the changed fraction, naming both values
    keep = before / config.total_steps
    return (), (
        f"--resume with total_steps {config.total_steps:,} (stored {stored['total_steps']:,}) moves alpha's "
        f"schedule: it reaches 0 at step {after:,.0f} instead of {before:,.0f}; "
        f"shaping_fraction={keep:.6g} keeps it"
    )
