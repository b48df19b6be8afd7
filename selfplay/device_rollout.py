"""The rollout on one device: MuJoCo Warp games, the policy's actions and the batch never leave it.

``DeviceRolloutCollector`` is ``selfplay.rollout.RolloutCollector`` for the games of
``envs.warp_vector.WarpSumoAntVectorEnv``: the same loop, ``selfplay.collect.Collector.collect``
(pi_1 acts in both seats, seat 1's opponent drawn per game, the same shaping and features,
alpha * shaping + (1 - alpha) * main), on torch tensors; this module holds its torch pieces. Nothing is read back to the host while it steps: the finished games are counted
into tensors and read once at the end of the collection, so a GPU runs the whole horizon without
waiting for Python. The ``Batch`` it returns holds tensors on the device, which
``selfplay.learner.Learner`` on the same device takes as it is.

What differs from the C rollout, and why:

- Opponents: every kind, one mixture for the whole run (no ``--opponents-late``), history
  snapshots drawn uniformly (no pfsp, whose running scores would be read on the host). The
  history games are played by the snapshot pool on the device (``agent.pool``): its forward runs
  over every game each step and its actions are kept where the game's opponent is a snapshot, so
  no step waits to learn which games those are (the cost: a pool's forward over all M games,
  gathering each game's snapshot weights, about 52 kB a game for the 64-wide network).
- Random streams are torch generators on the device (the games' resets, the action noise, the
  opponents' draws and actions), so a seeded run repeats on the same device and software, and
  differs from the same seed on the C backend (whose physics differ anyway: float32).
"""

from __future__ import annotations

import numpy as np
import torch

from agent.opponents import HISTORY_KINDS, SCRIPTED
from agent.policy import Policy
from agent.pool import SnapshotPool
from envs.game import ACTION_SIZE, Outcome
from selfplay.batch import Batch, StepBuffers
from selfplay.collect import Collector
from selfplay.config import OPPONENT_KINDS, TrainConfig
from selfplay.rollout import CollectorSettings, EpisodeStats

OUTCOMES = len(Outcome)


def device_seed(run_seed: int, worker: int, stream: int) -> int:
    """Seed of one of a device rollout worker's random streams: 0 resets, 1 action noise, 2 opponents,
    3 + g the resets after its g-th restart."""
    return int(np.random.SeedSequence([run_seed, 4, worker, stream]).generate_state(1)[0])


class DeviceTally:
    """The device's count of a collection's finished games: tensors on the device, added to at every step
    without a look at which games ended, and read in one copy to the host at the end (``stats``)."""

    def __init__(self, device: torch.device):
        zeros = lambda *shape, dtype=torch.float32: torch.zeros(shape, dtype=dtype, device=device)  # noqa: E731
        self.counts = zeros(len(OPPONENT_KINDS) * OUTCOMES, dtype=torch.int64)
        """Seat 0's finished games by (opponent kind, outcome)."""
        self.total_length = zeros(dtype=torch.int64)
        self.total_main, self.total_shaping = zeros(dtype=torch.float64), zeros(dtype=torch.float64)
        self.term_sums = {}

    def add_terms(self, terms: dict, seats: slice) -> None:
        for name, term in terms.items():
            self.term_sums[name] = self.term_sums.get(name, 0.0) + term[:, seats].sum(dtype=torch.float64)

    def count_games(self, ended, step, main_return, shaping_return, kind) -> None:
        self.counts.index_add_(0, kind * OUTCOMES + step.outcome[:, 0].to(torch.int64), ended.to(torch.int64))
        self.total_length += (step.episode_length * ended).sum()
        self.total_main += (main_return * ended).sum()
        self.total_shaping += (shaping_return * ended).sum()

    def stats(self, alpha: float, samples: int) -> EpisodeStats:
        """The collection's ``EpisodeStats`` from the device's counters, read in one copy to the host
        (as float64: the counts are exact in it)."""
        counts, term_sums = self.counts, self.term_sums
        names = list(term_sums)
        read = torch.cat(
            [
                counts.to(torch.float64),
                torch.stack(
                    [
                        self.total_length.to(torch.float64),
                        self.total_main,
                        self.total_shaping,
                        *(term_sums[n] for n in names),
                    ]
                ),
            ]
        )
        read = read.cpu().numpy()
        by_kind = read[: counts.numel()].round().astype(np.int64).reshape(len(OPPONENT_KINDS), OUTCOMES)
        total_length, total_main, total_shaping = read[counts.numel() : counts.numel() + 3]
        term_sums = dict(zip(names, read[counts.numel() + 3 :]))
        win, loss, draw, unstable = (
            int(by_kind[:, o].sum()) for o in (Outcome.WIN, Outcome.LOSS, Outcome.DRAW, Outcome.UNSTABLE)
        )
        by_opponent = {}
        for k, kind in enumerate(OPPONENT_KINDS):
            games = int(by_kind[k].sum())
            if games:
                by_opponent[kind] = [
                    games,
                    int(by_kind[k, Outcome.WIN]),
                    int(by_kind[k, Outcome.DRAW]),
                    int(by_kind[k, Outcome.LOSS]),
                ]
        return EpisodeStats(
            games=int(by_kind.sum()),
            wins=win,
            draws=draw,
            losses=loss,
            total_length=int(round(total_length)),
            total_main_return=float(total_main),
            total_shaping_return=float(total_shaping),
            alpha=alpha,
            unstable=unstable,
            by_opponent=by_opponent,
            term_sums={k: float(v) for k, v in term_sums.items()},
            samples=samples,
        )


class DeviceRolloutCollector(Collector):
    """``Collector`` on the games of a ``WarpSumoAntVectorEnv``: torch tensors on its device, opponents drawn
    and played by masks over every game, the finished games counted in a ``DeviceTally``."""

    xp = torch

    def __init__(self, env, settings: CollectorSettings, opponent_seed: int = 0):
        if settings.opponents_late:
            raise ValueError("--backend warp plays one opponent mixture (no --opponents-late)")
        if settings.history_weighting != "uniform":
            raise ValueError("--backend warp draws history opponents uniformly (no --history-weighting pfsp)")
        self.env = env
        self.settings = settings
        self.device = env.device
        self.kinds = torch.tensor([OPPONENT_KINDS.index(k) for k in settings.mixture], device=self.device)
        self.probabilities = torch.tensor(list(settings.mixture.values()), dtype=torch.float64, device=self.device)
        self.scripted = [(OPPONENT_KINDS.index(name), SCRIPTED[name]) for name in settings.mixture if name in SCRIPTED]
        """(code, player) of the scripted kinds the mixture draws."""
        self.opponent_rng = torch.Generator(device=self.device).manual_seed(opponent_seed)
        """Draws of opponents and the random opponent's actions."""
        self.kind = torch.zeros(env.num_games, dtype=torch.int64, device=self.device)
        """Index into OPPONENT_KINDS of each game's opponent in seat 1."""
        self.plays_history = bool(set(settings.mixture) & set(HISTORY_KINDS))
        self.plays_mean = "history-mean" in settings.mixture
        self.history_codes = torch.tensor([OPPONENT_KINDS.index(k) for k in HISTORY_KINDS], device=self.device)
        self.pool = SnapshotPool(self.device)
        """The run's stored snapshots, oldest first, that history opponents are drawn from."""
        self.snapshot = torch.zeros(env.num_games, dtype=torch.int64, device=self.device)
        """For history opponents: the snapshot's place in the pool (0 for the other games)."""
        self.obs: torch.Tensor | None = None
        self.main_return = torch.zeros(env.num_games, dtype=torch.float64, device=self.device)
        self.shaping_return = torch.zeros(env.num_games, dtype=torch.float64, device=self.device)

    def draw_opponents(self, games: torch.Tensor, run_step: int = 0) -> None:
        """New opponents for the games of the mask ``games`` (M,) (drawn for all, kept where the mask is set);
        one mixture for the whole run, whatever ``run_step``."""
        if self.settings.latest_only:
            return
        M = self.env.num_games
        drawn = self.kinds[torch.multinomial(self.probabilities, M, replacement=True, generator=self.opponent_rng)]
        if self.plays_history:
            history = torch.isin(drawn, self.history_codes)
            if len(self.pool):  # the pool's size is known here: nothing is read from the device
                snapshot = torch.randint(len(self.pool), (M,), generator=self.opponent_rng, device=self.device)
                self.snapshot = torch.where(games & history, snapshot, self.snapshot)
            else:  # nothing stored yet: the current policy, as on C
                drawn = torch.where(history, OPPONENT_KINDS.index("latest"), drawn)
        self.kind = torch.where(games, drawn, self.kind)

    def reset(self, seed: int, alpha: float = 1.0) -> None:
        self.env.start_radius = self.settings.start_radius(alpha)
        self.obs = self.env.reset(seed=seed)
        self.main_return.zero_()
        self.shaping_return.zero_()
        self.draw_opponents(torch.ones(self.env.num_games, dtype=torch.bool, device=self.device))

    def opponent_actions(self, action: torch.Tensor, inputs: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        """Seat 1's actions (M, 2, A) replaced in the games whose opponent is not the current policy;
        ``inputs`` (M, 2, input) the step's policy inputs, ``generator`` the action noise's."""
        if self.settings.latest_only:
            return action
        seat1 = action[:, 1]
        if self.plays_history and len(self.pool):
            mean_for = self.kind == OPPONENT_KINDS.index("history-mean") if self.plays_mean else None
            pooled = self.pool.sample(inputs[:, 1], self.snapshot, generator, check=False, mean_for=mean_for)
            seat1 = torch.where(torch.isin(self.kind, self.history_codes)[:, None], pooled, seat1)
        for code, scripted in self.scripted:  # masks, not indices: nothing waits for the device
            actions = scripted.torch_actions(tuple(seat1.shape), self.opponent_rng, self.device)
            seat1 = torch.where((self.kind == code)[:, None], actions, seat1)
        return torch.stack([action[:, 0], seat1], dim=1)

    def new_buffers(self, horizon: int, games: int, in_size: int, values: int) -> StepBuffers:
        return StepBuffers.on_device(self.device, horizon, games, self.settings.seats, in_size, ACTION_SIZE, values)

    def alpha_array(self, alpha: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(alpha, dtype=torch.float32, device=self.device)

    def new_tally(self) -> DeviceTally:
        return DeviceTally(self.device)

    def state_dict(self) -> dict[str, np.ndarray]:
        """The games, the returns so far and the opponents, as host arrays."""
        env = self.env.get_state()
        arrays = {
            f"env_{key}": (value.cpu().numpy() if key != "generator" else value.numpy())
            for key, value in env.items()
            if value is not None
        }
        arrays.update(
            main_return=self.main_return.cpu().numpy(),
            shaping_return=self.shaping_return.cpu().numpy(),
            opponent_kind=self.kind.cpu().numpy(),
            opponent_snapshot=self.snapshot.cpu().numpy(),
            opponent_rng=self.opponent_rng.get_state().numpy(),
        )
        return arrays

    def load_state_dict(self, arrays: dict[str, np.ndarray]) -> None:
        tensor = lambda key: torch.as_tensor(np.array(arrays[key]), device=self.device)  # noqa: E731
        env = {key[len("env_") :]: tensor(key) for key in arrays if key.startswith("env_") and key != "env_generator"}
        env["generator"] = torch.from_numpy(np.array(arrays["env_generator"]))
        env.setdefault("obs", None)
        self.env.set_state(env)
        self.obs = None if env["obs"] is None else env["obs"].clone()
        self.main_return.copy_(tensor("main_return"))
        self.shaping_return.copy_(tensor("shaping_return"))
        self.kind.copy_(tensor("opponent_kind"))
        if "opponent_snapshot" in arrays:  # states saved before history opponents played here hold none
            self.snapshot.copy_(tensor("opponent_snapshot"))
        self.opponent_rng.set_state(torch.from_numpy(np.array(arrays["opponent_rng"])))


class DeviceRolloutWorker:
    """``num_games`` games of a run on one device and the copy of the policy that plays them (``RolloutWorker``'s
    role): locally one worker holds every game; on Ray each rollout actor holds its share."""

    def __init__(
        self, config: TrainConfig, device: str | torch.device, worker_index: int = 0, num_games: int | None = None
    ):
        from envs.warp_vector import WarpSumoAntVectorEnv  # the gpu extra: imported only when asked for

        self.config = config
        self.worker_index = worker_index
        num_games = config.recipe.num_envs if num_games is None else num_games
        self.env = WarpSumoAntVectorEnv(
            num_games,
            device,
            check_actions=False,
            max_cycles=config.recipe.max_cycles,
            draw_reward=config.recipe.draw_reward,
            fall_z_offset=config.recipe.fall_z_offset,
            win_needs_contact=config.recipe.win_needs_contact,
        )
        self.device = self.env.device
        self.collector = DeviceRolloutCollector(
            self.env, CollectorSettings.from_config(config), opponent_seed=device_seed(config.run.seed, worker_index, 2)
        )
        self.collector.reset(seed=device_seed(config.run.seed, worker_index, 0))
        self.policy = Policy.build(config.network_spec(), self.device)
        self.generator = torch.Generator(device=self.device).manual_seed(device_seed(config.run.seed, worker_index, 1))
        """The action noise."""

    def collect(self, weights: dict | None, start_step: int) -> tuple[Batch, EpisodeStats]:
        if weights is not None:
            self.policy.load_state_dict(weights)
        return self.collector.collect(self.policy, start_step, self.generator)

    def restart_games(self, generation: int, first_game: int = 0, run_step: int = 0) -> None:
        """New games after a restart of this worker, seeded apart from the ones it played before; their
        start radius as at env step ``run_step`` of the run."""
        self.collector.reset(
            seed=device_seed(self.config.run.seed, self.worker_index, 3 + generation),
            alpha=self.collector.settings.alpha(run_step),
        )

    def add_opponent(self, weights: dict) -> None:
        """A snapshot's acting state (``agent.policy.acting_state``: its visible policy, floored as it was saved)
        joins the history opponents' pool."""
        self.collector.pool.add_state(self.config.network_spec(), weights)

    def set_opponent_pool(self, *pool: dict) -> None:
        """The whole pool at once (after a restart)."""
        self.collector.pool = SnapshotPool(self.device)
        for weights in pool:
            self.add_opponent(weights)

    def state_dict(self) -> tuple[dict[str, np.ndarray], dict]:
        arrays = self.collector.state_dict()
        arrays["generator"] = self.generator.get_state().numpy()
        return arrays, {"backend": "warp", "device": self.device.type}

    def load_state_dict(self, arrays: dict[str, np.ndarray], metadata: dict) -> str | None:
        """Continue the saved games; games saved on another kind of device (whose generators' states this
        one cannot take) are not continued: it keeps new games and returns a note saying so."""
        saved = metadata.get("device", self.device.type)
        if saved != self.device.type:
            return (
                f"worker {self.worker_index}'s games were saved on {saved} and this run plays on "
                f"{self.device.type}: it starts new games"
            )
        self.collector.load_state_dict(arrays)
        self.generator.set_state(torch.from_numpy(np.array(arrays["generator"])))
        return None
