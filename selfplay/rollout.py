"""The rollout loop: sumo games with both seats played by the current visible policy.

``RolloutCollector`` (the loop of ``selfplay.collect.Collector`` on NumPy arrays, with its host
pieces here) steps a ``SumoAntVectorEnv`` for ``horizon`` control steps with stochastic
actions of pi_1 in both seats, keeps the experience of the seats learnt from (seat 0, or both),
mixes the reward as the paper does (alpha * shaping + (1 - alpha) * main, alpha from
``shaping_alpha``), and returns a ``Batch`` that also holds every cascade level's distribution at
collection (what the cascade's KL terms compare against). It tracks seat 0's finished games for
the progress line: wins, draws, losses, lengths, returns.

``RolloutWorker`` is a share of a run's games with its own copy of the policy and its own random
stream: the local trainer runs one holding every game, the Ray trainer one per actor. The batch
of an update is the concatenation of the workers' fragments (``selfplay.batch.concatenate``).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import torch

from agent.opponents import HISTORY_KINDS, SCRIPTED
from agent.policy import Policy
from agent.pool import SnapshotPool
from envs.game import ACTION_SIZE, START_RADIUS, Outcome
from envs.vector import SumoAntVectorEnv
from selfplay.batch import Batch, StepBuffers
from selfplay.collect import Collector
from selfplay.config import OPPONENT_KINDS, TrainConfig, plays_latest_only, shaping_span
from selfplay.opponent_draw import GAME_SCORE, OpponentDraw
from selfplay.shaping import DENSE_TERMS, DenseWeights, approach_potential_term, dense_terms

HISTORY_CODES = [OPPONENT_KINDS.index(kind) for kind in HISTORY_KINDS]
"""The codes of the kinds a stored snapshot plays (``agent.opponents.HISTORY_KINDS``)."""


def shaping_alpha(step: int, total_steps: int, fraction: float) -> float:
    """Weight of the shaping reward at env step ``step``: 1 falling linearly to 0 at fraction * total."""
    if fraction <= 0:
        return 0.0
    return max(0.0, 1.0 - step / shaping_span(total_steps, fraction))


def curriculum_start_radius(alpha: float, close_start_radius: float) -> float:
    """Start radius of the games reset at shaping weight ``alpha``: ``close_start_radius`` at 1, the rules' at 0."""
    return START_RADIUS - alpha * (START_RADIUS - close_start_radius)


def training_game_seed(run_seed: int, game: int) -> int:
    """Seed of game ``game`` (its index in the whole run) of a run seeded with ``run_seed``."""
    return int(np.random.SeedSequence([run_seed, 0, game]).generate_state(1)[0])


def restart_game_seed(run_seed: int, generation: int, game: int) -> int:
    """Seed of game ``game`` when its worker starts new games for the ``generation``-th time (after a restart)."""
    return int(np.random.SeedSequence([run_seed, 3, generation, game]).generate_state(1)[0])


def worker_seed(run_seed: int, worker: int) -> int:
    """Seed of the action noise of worker ``worker``."""
    return int(np.random.SeedSequence([run_seed, 1, worker]).generate_state(1)[0])


def opponent_seed(run_seed: int, worker: int) -> np.random.SeedSequence:
    """Seed of worker ``worker``'s draws of opponents and of the random opponent's actions."""
    return np.random.SeedSequence([run_seed, 2, worker])


@dataclasses.dataclass(frozen=True)
class CollectorSettings:
    """What a collector plays and pays, from the run's configuration: one object for the C rollout
    and the device rollout (``selfplay.device_rollout``), so both read every option from one place."""

    horizon: int
    """Control steps per game per collection."""
    learn_from: str
    """``both`` seats, or ``seat0`` only."""
    total_steps: int
    """The run's budget, which alpha's schedule is a fraction of."""
    shaping_fraction: float
    """Alpha falls from 1 to 0 over this fraction of ``total_steps``."""
    run_games: int
    """Games of the whole run (all workers): a control step advances the run by this many steps."""
    shaping: str = "robosumo"
    """``robosumo`` (the environment's terms) or ``dense`` (``selfplay.shaping.dense_terms``)."""
    dense_weights: DenseWeights = DenseWeights()
    features: str = "raw"
    """What the policy sees (``agent.features.policy_input``)."""
    opponents: tuple[tuple[str, float], ...] = (("latest", 1.0),)
    """Seat 1's opponent mixture, as (kind, probability) pairs."""
    opponents_late: tuple[tuple[str, float], ...] = ()
    """The mixture that ``opponents`` moves to, reached at env step ``opponents_late_steps``; empty: none."""
    opponents_late_steps: int = 0
    history_weighting: str = "uniform"
    """How a history opponent is drawn from the pool (``OpponentDraw``)."""
    close_start_radius: float = START_RADIUS
    """Start radius of games reset while alpha is 1; it moves out to the rules' as alpha falls."""
    approach_potential: float = 0.0
    """The potential-based closing term's coefficient (``selfplay.shaping.approach_potential_term``); 0: none."""
    gamma: float = 0.995
    """The discount of the learner's returns, which the potential-based term must use to leave them unchanged."""

    DERIVED = ("run_games", "dense_weights", "opponents", "opponents_late")
    """The fields made from the configuration's; every other is ``TrainConfig``'s field of the same name, so a new
    rollout knob is a field here and there (and its use), nothing in ``from_config``."""

    @classmethod
    def from_config(cls, config: TrainConfig) -> "CollectorSettings":
        fields = config.flat()
        same = {f.name: fields[f.name] for f in dataclasses.fields(cls) if f.name not in cls.DERIVED}
        return cls(
            **same,
            run_games=config.recipe.num_envs,
            dense_weights=DenseWeights.from_config(config.recipe.dense),
            opponents=tuple(config.recipe.opponents.items()),
            opponents_late=tuple(config.recipe.opponents_late.items()),
        )

    @property
    def seats(self) -> slice:
        """The seats whose experience goes into the batch (0, or 0 and 1), as a slice: on a device, indexing
        with a list would copy the list there, waiting for it, at every use."""
        return slice(0, self.seats_learnt)

    @property
    def seats_learnt(self) -> int:
        return 2 if self.learn_from == "both" else 1

    @property
    def mixture(self) -> dict[str, float]:
        """The mixture at the run's start."""
        return dict(self.opponents)

    def opponent_draw(self, num_games: int, seed) -> "OpponentDraw":
        return OpponentDraw(
            self.mixture,
            num_games,
            seed,
            late=dict(self.opponents_late),
            late_steps=self.opponents_late_steps,
            history_weighting=self.history_weighting,
        )

    @property
    def latest_only(self) -> bool:
        """Seat 1 is always the current policy (the paper): no opponent is ever drawn."""
        return plays_latest_only(self.mixture, dict(self.opponents_late), self.opponents_late_steps)

    def alpha(self, run_step: int) -> float:
        """The shaping weight at env step ``run_step`` of the run."""
        return shaping_alpha(run_step, self.total_steps, self.shaping_fraction)

    def start_radius(self, alpha: float) -> float:
        return curriculum_start_radius(alpha, self.close_start_radius)

    def step_shaping(self, obs_before, step, action, max_cycles: int):
        """The shaping terms of one control step by name, and their sum (M, 2): NumPy or torch, as the step."""
        if self.shaping != "dense":
            return step.shaping_terms, step.shaping_reward
        terms = dense_terms(
            self.dense_weights, obs_before, step.final_obs, action, step.outcome, step.episode_length, max_cycles
        )
        return terms, sum(terms[name] for name in DENSE_TERMS)

    def step_main(self, obs_before, step):
        """The main reward the learner is paid for one control step (M, 2): the game's, plus the potential-based
        closing term with ``approach_potential``; and that term, or None."""
        if not self.approach_potential:
            return step.main_reward, None
        term = approach_potential_term(self.approach_potential, self.gamma, obs_before, step.final_obs, step.terminated)
        return step.main_reward + term, term


@dataclasses.dataclass
class EpisodeStats:
    """Seat 0's games that ended during one collection."""

    games: int = 0
    wins: int = 0
    draws: int = 0
    losses: int = 0
    total_length: int = 0
    total_main_return: float = 0.0
    total_shaping_return: float = 0.0
    alpha: float = 0.0
    """Shaping weight at the last step of the collection."""
    unstable: int = 0
    """Games MuJoCo reset as unstable (counted in ``games``, not as a win, draw or loss)."""
    seconds: float = 0.0
    """Wall time of the collection inside the worker (the slowest worker's, once merged)."""
    by_opponent: dict = dataclasses.field(default_factory=dict)
    """Seat 0's finished games by the kind of opponent in seat 1: {kind: [games, wins, draws, losses]}."""
    term_sums: dict = dataclasses.field(default_factory=dict)
    """Each shaping term summed over the learnt-from steps of the collection, by name."""
    samples: int = 0
    """Learnt-from steps of the collection (the term sums' count)."""
    history_hardest: float = math.nan
    """The lowest running score against a snapshot of the history pool (``OpponentDraw.history_score``) at
    the end of the collection, NaN without a pool; merged: the lowest of the workers'."""

    def count_games(self, outcomes, lengths, main_returns, shaping_returns, kinds) -> None:
        """Seat 0's games that ended at one step: their ``Outcome`` codes, lengths, returns and the index in
        ``OPPONENT_KINDS`` of each one's opponent (arrays over those games)."""
        self.games += len(outcomes)
        self.wins += int(np.count_nonzero(outcomes == int(Outcome.WIN)))
        self.draws += int(np.count_nonzero(outcomes == int(Outcome.DRAW)))
        self.losses += int(np.count_nonzero(outcomes == int(Outcome.LOSS)))
        self.unstable += int(np.count_nonzero(outcomes == int(Outcome.UNSTABLE)))
        self.total_length += int(np.sum(lengths))
        self.total_main_return += float(np.sum(main_returns))
        self.total_shaping_return += float(np.sum(shaping_returns))
        for kind in np.unique(kinds):
            against = outcomes[kinds == kind]
            counts = self.by_opponent.setdefault(OPPONENT_KINDS[kind], [0, 0, 0, 0])
            for i, code in enumerate((None, Outcome.WIN, Outcome.DRAW, Outcome.LOSS)):
                counts[i] += len(against) if code is None else int(np.count_nonzero(against == code))

    def merge(self, other: "EpisodeStats") -> "EpisodeStats":
        merged = {}
        for f in dataclasses.fields(self):
            mine, theirs = getattr(self, f.name), getattr(other, f.name)
            if f.name == "by_opponent":
                merged[f.name] = {
                    k: [a + b for a, b in zip(mine.get(k, [0] * 4), theirs.get(k, [0] * 4))]
                    for k in OPPONENT_KINDS
                    if k in mine or k in theirs
                }
            elif f.name == "term_sums":
                merged[f.name] = {k: mine.get(k, 0.0) + theirs.get(k, 0.0) for k in {**mine, **theirs}}
            else:
                merged[f.name] = mine + theirs
        merged["alpha"] = other.alpha
        merged["history_hardest"] = float(np.fmin(self.history_hardest, other.history_hardest))
        merged["seconds"] = max(self.seconds, other.seconds)
        return EpisodeStats(**merged)

    def summary(self) -> dict[str, float]:
        n = max(self.games, 1)
        summary = {
            "games": self.games,
            "win_rate": self.wins / n,
            "draw_rate": self.draws / n,
            "loss_rate": self.losses / n,
            "episode_length": self.total_length / n,
            "main_return": self.total_main_return / n,
            "shaping_return": self.total_shaping_return / n,
            "alpha": self.alpha,
        }
        for kind, (games, wins, draws, _) in self.by_opponent.items():
            summary[f"vs_{kind}_games"] = games
            summary[f"vs_{kind}_score"] = (wins + 0.5 * draws) / max(games, 1)
            summary[f"vs_{kind}_draw_rate"] = draws / max(games, 1)
        for name, total in self.term_sums.items():
            summary[f"shaping_{name}"] = total / max(self.samples, 1)
        if not math.isnan(self.history_hardest):
            summary["vs_history_hardest_score"] = self.history_hardest
        return summary


class HostTally:
    """The host's count of a collection's finished games: Python numbers in an ``EpisodeStats``, and seat 0's
    score of each game against a history snapshot recorded at once (``OpponentDraw.record``: pfsp draws by it)."""

    def __init__(self, opponents: OpponentDraw, pool_size: int):
        self.opponents, self.pool_size = opponents, pool_size
        self.episodes = EpisodeStats(by_opponent={}, term_sums={})

    def add_terms(self, terms: dict, seats: slice) -> None:
        for name, term in terms.items():
            self.episodes.term_sums[name] = self.episodes.term_sums.get(name, 0.0) + float(term[:, seats].sum())

    def count_games(self, ended, step, main_return, shaping_return, kind) -> None:
        games = np.flatnonzero(ended)
        if not len(games):
            return
        kinds = kind[games]
        self.episodes.count_games(
            step.outcome[games, 0], step.episode_length[games], main_return[games], shaping_return[games], kinds
        )
        for m in games[np.isin(kinds, HISTORY_CODES)]:
            score = GAME_SCORE.get(Outcome(int(step.outcome[m, 0])))
            if score is not None:
                self.opponents.record(int(self.opponents.index[m]), score)

    def stats(self, alpha: float, samples: int) -> EpisodeStats:
        self.episodes.alpha, self.episodes.samples = alpha, samples
        if self.pool_size:
            self.episodes.history_hardest = float(self.opponents.scores(self.pool_size).min())
        return self.episodes


class RolloutCollector(Collector):
    """``Collector`` on the C games (``SumoAntVectorEnv``): NumPy arrays on the host.

    Seat 1's opponents are drawn by ``OpponentDraw`` (from its NumPy generator) and played by the
    indices of their games. The shaping paid is the environment's (``robosumo``) or
    ``selfplay.shaping.dense_terms`` (``dense``).
    """

    xp = np

    def __init__(self, env: SumoAntVectorEnv, settings: CollectorSettings, opponent_seed=0):
        self.env = env
        self.settings = settings
        self.opponents = settings.opponent_draw(env.num_games, opponent_seed)
        self.pool = SnapshotPool()
        """Stored snapshots that history opponents are drawn from, oldest first."""
        self.obs: np.ndarray | None = None
        self.main_return = np.zeros(env.num_games)
        self.shaping_return = np.zeros(env.num_games)

    @property
    def kind(self) -> np.ndarray:
        """Index into OPPONENT_KINDS of each game's opponent (``OpponentDraw.kind``)."""
        return self.opponents.kind

    def reset(self, seed, alpha: float = 1.0, run_step: int = 0) -> None:
        """New games; ``alpha`` and ``run_step``: the run's shaping weight and env step, which choose
        the games' start radius and opponents."""
        self.env.start_radius = self.settings.start_radius(alpha)
        self.obs = self.env.reset(seed=seed)
        self.main_return[:] = 0.0
        self.shaping_return[:] = 0.0
        self.opponents.draw(range(self.env.num_games), len(self.pool), run_step)

    def new_buffers(self, horizon: int, games: int, in_size: int, values: int) -> StepBuffers:
        return StepBuffers.on_host(horizon, games, self.settings.seats, in_size, ACTION_SIZE, values)

    def alpha_array(self, alpha: np.ndarray) -> np.ndarray:
        return alpha

    def new_tally(self) -> HostTally:
        return HostTally(self.opponents, len(self.pool))

    def opponent_actions(self, action: np.ndarray, inputs: np.ndarray, generator: torch.Generator) -> np.ndarray:
        """Seat 1's actions (M, 2, A) replaced, in place, in the games whose opponent is not the current policy."""
        if self.opponents.latest_only:
            return action
        kind, index = self.opponents.kind, self.opponents.index
        for name, scripted in SCRIPTED.items():
            games = np.flatnonzero(kind == OPPONENT_KINDS.index(name))
            if len(games):
                action[games, 1] = scripted.numpy_actions((len(games), action.shape[-1]), self.opponents.rng)
        history = np.flatnonzero(np.isin(kind, HISTORY_CODES))
        if len(history):  # one forward for all of them, each game against its own snapshot
            mean_for = kind[history] == OPPONENT_KINDS.index("history-mean")
            action[history, 1] = self.pool.sample(
                inputs[history, 1], index[history], generator, mean_for=mean_for if mean_for.any() else None
            ).numpy()
        return action

    def draw_opponents(self, games: np.ndarray, run_step: int = 0) -> None:
        ended = np.flatnonzero(games)
        if len(ended):
            self.opponents.draw(ended, len(self.pool), run_step)

    def get_state(self) -> dict:
        opponent_arrays, opponent_rng = self.opponents.get_state()
        return {
            "env": self.env.get_state(),
            "main_return": self.main_return.copy(),
            "shaping_return": self.shaping_return.copy(),
            "opponents": opponent_arrays,
            "opponent_rng": opponent_rng,
        }

    def set_state(self, state: dict) -> None:
        self.env.set_state(state["env"])
        self.obs = None if state["env"]["obs"] is None else np.array(state["env"]["obs"])
        self.main_return[:] = state["main_return"]
        self.shaping_return[:] = state["shaping_return"]
        if state.get("opponent_rng") is not None:  # states saved before opponents existed hold none
            self.opponents.set_state(state["opponents"], state["opponent_rng"])


class RolloutWorker:
    """Games ``first_game .. first_game + num_games - 1`` of a run and a copy of its policy.

    ``collect(weights, start_step)`` loads the weights (``Policy.state_dict``)
    and returns this worker's fragment of the batch and its finished games. ``add_opponent``
    adds a stored snapshot to the pool that history opponents are drawn from.
    """

    def __init__(self, config: TrainConfig, worker_index: int, first_game: int, num_games: int):
        self.config = config
        self.worker_index = worker_index
        self.env = SumoAntVectorEnv(
            num_games,
            max_cycles=config.recipe.max_cycles,
            draw_reward=config.recipe.draw_reward,
            fall_z_offset=config.recipe.fall_z_offset,
            win_needs_contact=config.recipe.win_needs_contact,
        )
        self.collector = RolloutCollector(
            self.env, CollectorSettings.from_config(config), opponent_seed=opponent_seed(config.run.seed, worker_index)
        )
        self.collector.reset(seed=[training_game_seed(config.run.seed, first_game + m) for m in range(num_games)])
        self.policy = Policy.build(config.network_spec())
        self.generator = torch.Generator().manual_seed(worker_seed(config.run.seed, worker_index))

    def set_weights(self, weights: dict) -> None:
        self.policy.load_state_dict(weights)

    def add_opponent(self, weights: dict) -> None:
        """A snapshot's acting state (``agent.policy.acting_state``: its visible policy, floored as it was saved)
        joins the history opponents' pool."""
        self.collector.pool.add_state(self.config.network_spec(), weights)

    def set_opponent_pool(self, *pool: dict) -> None:
        """The whole pool at once (after a restart)."""
        self.collector.pool = SnapshotPool()
        for weights in pool:
            self.add_opponent(weights)

    def restart_games(self, generation: int, first_game: int, run_step: int = 0) -> None:
        """New games after a restart of this worker's process, seeded apart from the ones the dead process
        played; their start radius and opponents as at env step ``run_step`` of the run."""
        seeds = [restart_game_seed(self.config.run.seed, generation, first_game + m) for m in range(self.env.num_games)]
        self.collector.reset(seed=seeds, alpha=self.collector.settings.alpha(run_step), run_step=run_step)

    def collect(self, weights: dict | None, start_step: int) -> tuple[Batch, EpisodeStats]:
        if weights is not None:
            self.set_weights(weights)
        return self.collector.collect(self.policy, start_step, self.generator)

    def state_dict(self) -> tuple[dict[str, np.ndarray], dict]:
        """Arrays and JSON metadata that let ``load_state_dict`` continue this worker exactly."""
        state = self.collector.get_state()
        env = state["env"]
        arrays = {
            "physics": env["games"]["physics"],
            "steps": env["games"]["steps"],
            "xy": env["games"]["xy"],
            "touched": env["games"]["touched"],
            "obs": env["obs"],
            "main_return": state["main_return"],
            "shaping_return": state["shaping_return"],
            "generator": self.generator.get_state().numpy(),
            **state["opponents"],
        }
        return arrays, {"rngs": env["rngs"], "opponent_rng": state["opponent_rng"]}

    def load_state_dict(self, arrays: dict[str, np.ndarray], metadata: dict) -> None:
        self.collector.set_state(
            {
                "env": {
                    "games": {
                        "physics": arrays["physics"],
                        "steps": arrays["steps"],
                        "xy": arrays["xy"],
                        # a state saved before the contact rule has none: no game tracked it
                        "touched": arrays.get("touched", np.zeros(len(arrays["steps"]), dtype=bool)),
                    },
                    "rngs": metadata["rngs"],
                    "obs": arrays["obs"],
                },
                "main_return": arrays["main_return"],
                "shaping_return": arrays["shaping_return"],
                "opponents": {
                    k: arrays[k] for k in ("opponent_kind", "opponent_index", "opponent_history_score") if k in arrays
                },
                "opponent_rng": metadata.get("opponent_rng"),
            }
        )
        self.generator.set_state(torch.from_numpy(np.array(arrays["generator"])))


def split_games(num_envs: int, num_workers: int) -> list[tuple[int, int]]:
    """(first game, number of games) of each worker, as even as possible."""
    base, extra = divmod(num_envs, num_workers)
    shares, first = [], 0
    for w in range(num_workers):
        count = base + (1 if w < extra else 0)
        shares.append((first, count))
        first += count
    return shares
