"""The rollout and learner on torch tensors (``--backend warp``, ``--device``).

The device rollout's loop is checked against the C rollout's on the same physics: a torch view of
the C games stands in for MuJoCo Warp, so the same actions give the same games and both
collectors must return the same batch. The learner must update alike on a batch of tensors and
on the same batch as NumPy arrays. The ``warp`` tier then trains on MuJoCo Warp's CPU device:
a short run, its repetition from the seed, and its exact resumption.
"""

import dataclasses

import numpy as np
import pytest
import torch

from agent.networks import ReturnNormaliser, RunningNormaliser
from agent.policy import Policy
from envs.vector import SumoAntVectorEnv, VectorStep
from selfplay.batch import Batch
from selfplay.collect import Collector
from selfplay.config import TrainConfig
from selfplay.device_rollout import DeviceRolloutCollector
from selfplay.learner import Learner, compute_gae, explained_variance
from selfplay.presets import preset
from selfplay.rollout import CollectorSettings, RolloutCollector
from selfplay.shaping import DenseWeights
from selfplay.trainer import Trainer


def cascade_arrays(policy: Policy) -> list[np.ndarray]:
    return [t.detach().cpu().numpy().copy() for t in policy.cascade.state_dict().values()]


class TorchGames:
    """C games behind the device env's interface: tensors in, tensors out (a stand-in for MuJoCo Warp)."""

    def __init__(self, num_games: int, **game_kwargs):
        self.c = SumoAntVectorEnv(num_games, **game_kwargs)
        self.num_games, self.config, self.device = num_games, self.c.config, torch.device("cpu")

    @property
    def start_radius(self):
        return self.c.games.start_radius

    @start_radius.setter
    def start_radius(self, value):
        self.c.games.start_radius = value

    @property
    def steps(self):
        return torch.from_numpy(self.c.steps.copy())

    def reset(self, seed):
        return torch.from_numpy(self.c.reset(seed=seed))

    def step(self, actions):
        step = self.c.step(actions.numpy())
        fields = {}
        for f in dataclasses.fields(VectorStep):
            value = getattr(step, f.name)
            fields[f.name] = (
                {k: torch.from_numpy(v) for k, v in value.items()}
                if isinstance(value, dict)
                else None
                if value is None
                else torch.from_numpy(np.asarray(value))
            )
        return VectorStep(**fields)


def collectors(shaping: str, features: str, opponents: dict, learn_from: str = "seat0", approach_potential=0.0):
    settings = CollectorSettings(
        approach_potential=approach_potential,
        gamma=0.99,
        horizon=24,
        learn_from=learn_from,
        total_steps=400,
        shaping_fraction=0.5,
        run_games=3,
        shaping=shaping,
        features=features,
        opponents=tuple(opponents.items()),
        dense_weights=DenseWeights(approach=100, push=100, alive=0.5, ctrl=0.1, centre=0.2),
        close_start_radius=0.8,
    )
    c_env = SumoAntVectorEnv(3, max_cycles=30, fall_z_offset=-0.5)
    c = RolloutCollector(c_env, settings)
    c.reset(seed=11)
    device = DeviceRolloutCollector(TorchGames(3, max_cycles=30, fall_z_offset=-0.5), settings)
    device.reset(seed=11)
    return c, device


def test_both_rollouts_run_the_one_collect_loop():
    """A change to the collection step is made once: neither collector has a loop of its own."""
    assert RolloutCollector.collect is Collector.collect
    assert DeviceRolloutCollector.collect is Collector.collect
    assert (RolloutCollector.xp, DeviceRolloutCollector.xp) == (np, torch)


@pytest.mark.parametrize(
    "shaping, features, opponents, learn_from, approach_potential",
    [
        ("robosumo", "raw", {"latest": 1.0}, "seat0", 0.0),
        ("dense", "egocentric", {"still": 1.0}, "seat0", 0.0),
        ("dense", "raw", {"latest": 1.0}, "both", 50.0),
        ("dense", "egocentric-timed", {"latest": 1.0}, "seat0", 0.0),
    ],
)
def test_the_device_rollout_collects_the_batch_of_the_c_rollout(
    shaping, features, opponents, learn_from, approach_potential
):
    c, device = collectors(shaping, features, opponents, learn_from, approach_potential)
    torch.manual_seed(3)
    policy = Policy.build(TrainConfig().replace(num_policies=3, features=features, init_log_std=-1.0).network_spec())
    for start in (0, 72):  # two collections: the games (and their returns) carry over
        c_batch, c_stats = c.collect(policy, start, torch.Generator().manual_seed(start))
        d_batch, d_stats = device.collect(policy, start, torch.Generator().manual_seed(start))
        for f in dataclasses.fields(Batch):
            expected, got = getattr(c_batch, f.name), getattr(d_batch, f.name)
            assert isinstance(got, torch.Tensor), f.name
            assert tuple(got.shape) == expected.shape, f.name
            np.testing.assert_allclose(
                got.numpy().astype(np.float64), expected.astype(np.float64), rtol=1e-5, atol=2e-4, err_msg=f.name
            )
        assert c_stats.games > 0 or start == 0  # max_cycles 30: every game ends in the second
        for name in ("games", "wins", "draws", "losses", "unstable", "total_length", "by_opponent", "samples"):
            assert getattr(d_stats, name) == getattr(c_stats, name), name
        for name in ("total_main_return", "total_shaping_return", "alpha"):
            assert getattr(d_stats, name) == pytest.approx(getattr(c_stats, name), rel=1e-5, abs=1e-3), name
        assert d_stats.term_sums.keys() == c_stats.term_sums.keys()
        for name, total in c_stats.term_sums.items():
            assert d_stats.term_sums[name] == pytest.approx(total, rel=1e-4, abs=1e-3), name


def test_device_opponents_are_drawn_by_the_mixture_and_play_as_their_kind():
    env = TorchGames(64, max_cycles=10)
    settings = CollectorSettings(
        horizon=10,
        learn_from="seat0",
        total_steps=10_000,
        shaping_fraction=0.5,
        run_games=64,
        opponents=(("latest", 0.5), ("still", 0.3), ("random", 0.2)),
    )
    collector = DeviceRolloutCollector(env, settings, opponent_seed=4)
    collector.reset(seed=0)
    kinds = collector.kind.numpy()
    assert set(kinds) == {0, 2, 3}  # latest, still, random (OPPONENT_KINDS' indices)
    assert abs((kinds == 0).mean() - 0.5) < 0.2
    action = torch.full((64, 2, 8), 0.7)
    played = collector.opponent_actions(action, torch.zeros(64, 2, 120), torch.Generator()).numpy()
    np.testing.assert_array_equal(played[:, 0], np.float32(0.7))
    np.testing.assert_array_equal(played[kinds == 0, 1], np.float32(0.7))
    np.testing.assert_array_equal(played[kinds == 2, 1], 0.0)
    random = played[kinds == 3, 1]
    assert np.all(np.abs(random) <= 1.0) and len(np.unique(random)) == random.size
    torch.manual_seed(0)
    policy = Policy.build(TrainConfig().replace(num_policies=1).network_spec())
    _, stats = collector.collect(policy, 0, torch.Generator().manual_seed(0))
    assert stats.games == 64 and sum(c[0] for c in stats.by_opponent.values()) == 64
    assert set(stats.by_opponent) <= {"latest", "still", "random"}
    assert not np.array_equal(collector.kind.numpy(), kinds)  # the games that ended drew again


def test_device_history_opponents_play_their_snapshot_from_the_pool_on_the_device():
    settings = CollectorSettings(
        horizon=4,
        learn_from="seat0",
        total_steps=100,
        shaping_fraction=0.5,
        run_games=64,
        opponents=(("latest", 0.4), ("history", 0.3), ("history-mean", 0.3)),
    )
    collector = DeviceRolloutCollector(TorchGames(64, max_cycles=10), settings, opponent_seed=1)
    collector.reset(seed=0)
    history, latest, mean = 1, 0, 4  # OPPONENT_KINDS' indices
    assert set(collector.kind.tolist()) == {latest}  # nothing stored yet: the current policy, as on C
    torch.manual_seed(0)
    snapshots = [Policy.build(TrainConfig().replace(num_policies=1).network_spec()) for _ in range(3)]
    for snapshot in snapshots:
        collector.pool.add(snapshot)
    collector.draw_opponents(torch.ones(64, dtype=torch.bool))
    kinds, drawn = collector.kind.numpy(), collector.snapshot.numpy()
    assert set(kinds) == {latest, history, mean} and set(drawn[kinds == history]) == {0, 1, 2}
    assert set(drawn[kinds == mean]) == {0, 1, 2}
    inputs = torch.randn(64, 2, 120)
    action = torch.full((64, 2, 8), 0.7)
    played = collector.opponent_actions(action, inputs, torch.Generator().manual_seed(5)).numpy()
    np.testing.assert_array_equal(played[:, 0], np.float32(0.7))
    np.testing.assert_array_equal(played[kinds == latest, 1], np.float32(0.7))
    expected = collector.pool.sample(inputs[:, 1], drawn, torch.Generator().manual_seed(5)).numpy()
    np.testing.assert_array_equal(played[kinds == history, 1], expected[kinds == history])
    means = collector.pool.sample(inputs[:, 1], drawn, torch.Generator(), mean_for=np.ones(64, bool)).numpy()
    np.testing.assert_array_equal(played[kinds == mean, 1], means[kinds == mean])  # history-mean: no noise
    snapshot = snapshots[drawn[kinds == mean][0]]
    one = np.flatnonzero(kinds == mean)[0]
    np.testing.assert_allclose(  # the snapshot's own mean action
        played[one, 1], snapshot.act(inputs[one, 1].numpy()[None], deterministic=True)[0], rtol=1e-5, atol=1e-6
    )
    with pytest.raises(ValueError, match="pfsp"):
        DeviceRolloutCollector(TorchGames(2), dataclasses.replace(settings, history_weighting="pfsp"))
    with pytest.raises(ValueError, match="--history-weighting must be uniform with --backend warp"):
        TrainConfig().replace(backend="warp", opponents="latest=0.5,history=0.5", history_weighting="pfsp").validate()


def test_a_cuda_device_is_refused_where_there_is_none_and_on_ray_without_gpus(tmp_path, monkeypatch):
    from league.store import LeagueStore
    from selfplay.distributed import ray_backend

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    config = (
        TrainConfig()
        .replace(device="cuda", league=str(tmp_path), num_envs=2, horizon=4, minibatches=1, total_steps=8)
        .validate()
    )
    with pytest.raises(ValueError, match="--device cuda"):
        Trainer(config)
    assert not LeagueStore(str(tmp_path)).has_run(config.run.run_id)  # nothing written, the lease given back
    with pytest.raises(ValueError, match="--learner-gpus"):
        ray_backend(config)
    warp = TrainConfig().replace(device="cuda", backend="warp", learner_gpus=0.5, league=str(tmp_path)).validate()
    with pytest.raises(ValueError, match="--rollout-gpus"):
        ray_backend(warp)


# --- the learner on tensors ---------------------------------------------------------------------
def test_gae_and_the_normalisers_agree_on_arrays_and_tensors():
    rng = np.random.default_rng(0)
    rewards, values = rng.normal(size=(20, 6)), rng.normal(size=(20, 6))
    dones, last = rng.random((20, 6)) < 0.1, rng.normal(size=6)
    adv, ret = compute_gae(rewards, values, dones, last, gamma=0.99, lam=0.95)
    t_adv, t_ret = compute_gae(*map(torch.from_numpy, (rewards, values, dones, last)), gamma=0.99, lam=0.95)
    np.testing.assert_allclose(t_adv.numpy(), adv, rtol=1e-12)
    np.testing.assert_allclose(t_ret.numpy(), ret, rtol=1e-12)
    assert explained_variance(torch.from_numpy(values[:, 0]), torch.from_numpy(ret[:, 0])) == pytest.approx(
        explained_variance(values[:, 0], ret[:, 0]), rel=1e-12
    )
    a, b = ReturnNormaliser(6, 0.99), ReturnNormaliser(6, 0.99)
    for _ in range(2):
        scaled = a(rewards * 100, dones)
        t_scaled = b(torch.from_numpy(rewards * 100), torch.from_numpy(dones))
        np.testing.assert_allclose(t_scaled.numpy(), scaled, rtol=1e-10)
    np.testing.assert_allclose(b.returns, a.returns, rtol=1e-10)
    n, m = RunningNormaliser(6), RunningNormaliser(6)
    n.update(rewards)
    m.update(torch.from_numpy(rewards).float())
    np.testing.assert_allclose(m.mean, n.mean, rtol=1e-6)
    np.testing.assert_allclose(m.var, n.var, rtol=1e-5)


def test_the_learner_updates_alike_on_a_batch_of_tensors():
    c, _ = collectors("dense", "egocentric", {"latest": 1.0})
    config = preset("pc").replace(
        num_policies=3,
        num_envs=3,
        horizon=24,
        minibatches=4,
        epochs=2,
        normalise_rewards=True,
        features="egocentric",
    )
    torch.manual_seed(1)
    policy = Policy.build(config.network_spec())
    batch, _ = c.collect(policy, 0, torch.Generator().manual_seed(0))
    tensors = Batch(**{f.name: torch.from_numpy(np.asarray(getattr(batch, f.name))) for f in dataclasses.fields(Batch)})
    learners = []
    for given in (batch, tensors):
        learner = Learner(config, policy=policy.copy())
        metrics = learner.update(given)
        learners.append((learner, metrics))
    (a, ma), (b, mb) = learners
    for name in ("loss", "policy_loss", "kl_penalty", "value_loss", "entropy", "explained_variance", "reward_scale"):
        assert getattr(mb, name) == pytest.approx(getattr(ma, name), rel=1e-5, abs=1e-6), name
    for x, y in zip(cascade_arrays(a.policy), cascade_arrays(b.policy)):
        np.testing.assert_allclose(y, x, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(b.normaliser.mean, a.normaliser.mean, rtol=1e-6)


# --- training on MuJoCo Warp (its CPU device) ----------------------------------------------------
def warp_config(tmp_path, **overrides) -> TrainConfig:
    values = dict(
        backend="warp",
        num_envs=4,
        horizon=8,
        minibatches=4,
        epochs=2,
        save_every=2,
        total_steps=4 * 8 * 4,
        max_cycles=20,
        league=str(tmp_path),
        quiet=True,
        torch_threads=1,
        shaping="dense",
        features="egocentric",
        opponents="latest=0.5,still=0.3,random=0.2",
        normalise_rewards=True,
        shaping_fraction=0.5,
        seed=2,
        run_id="warp",
    )
    values.update(overrides)
    return preset("pc").replace(**values).validate()


def train(config, stop_after=None):
    trainer = Trainer(config)
    reports = []
    try:
        trainer.run(stop_after=stop_after, on_update=lambda report, path: reports.append(report))
        return reports, cascade_arrays(trainer.learner.policy)
    finally:
        trainer.close()


@pytest.mark.warp
def test_a_short_training_run_on_warp_learns_saves_and_repeats(tmp_path):
    reports, weights = train(warp_config(tmp_path / "a"))
    assert len(reports) == 4
    assert sum(r.games["games"] for r in reports) > 0  # max_cycles 20: every game ends within 3 updates
    assert all(np.isfinite(r.learner.loss) for r in reports)
    torch.manual_seed(2)  # the run's seed: its networks as they began
    initial = cascade_arrays(Policy.build(warp_config(tmp_path / "c").network_spec()))
    assert any(not np.array_equal(x, y) for x, y in zip(initial, weights))  # the policy moved
    from league.store import LeagueStore

    assert [s.step for s in LeagueStore(str(tmp_path / "a")).snapshots("warp")] == [64, 128]
    again, again_weights = train(warp_config(tmp_path / "b"))
    for x, y in zip(weights, again_weights):
        np.testing.assert_array_equal(x, y)
    assert [r.games for r in again] == [r.games for r in reports]


@pytest.mark.warp
def test_games_saved_on_another_kind_of_device_are_not_continued(tmp_path):
    from selfplay.device_rollout import DeviceRolloutWorker

    worker = DeviceRolloutWorker(warp_config(tmp_path), "cpu")
    other = DeviceRolloutWorker(warp_config(tmp_path, seed=5), "cpu")
    arrays, metadata = other.state_dict()
    assert metadata["device"] == "cpu"
    mine = worker.collector.obs.clone()
    assert not torch.equal(mine, other.collector.obs)
    note = worker.load_state_dict(arrays, dict(metadata, device="cuda"))
    assert "saved on cuda" in note and "new games" in note
    assert torch.equal(worker.collector.obs, mine)  # its own games go on
    assert worker.load_state_dict(arrays, metadata) is None
    assert torch.equal(worker.collector.obs, other.collector.obs)


SELFPLAY_ON_WARP = dict(
    opponents="latest=0.5,history=0.5",
    value_streams="split",
    zero_sum_shaping=True,
    win_needs_contact=True,
    approach_potential=50.0,
    close_start_radius=0.6,  # the ants meet
    features="egocentric-timed",
)
"""The self-play study's own levers: history opponents (played from the pool on the device), split values, and
the screens' wins only by contact (its flags part of the games' saved state), closing term and timed inputs."""


@pytest.mark.warp
@pytest.mark.parametrize("recipe, stop_after", [({}, 1), (SELFPLAY_ON_WARP, 3)])
def test_a_warp_run_resumed_continues_exactly(tmp_path, recipe, stop_after):
    # with history opponents it stops after update 3, past the first snapshot (update 2): the resumed
    # run rebuilds its pool from the stored snapshots
    _, whole = train(warp_config(tmp_path / "whole", **recipe))
    train(warp_config(tmp_path / "split", **recipe), stop_after=stop_after)
    _, resumed = train(warp_config(tmp_path / "split", resume=True, **recipe))
    for x, y in zip(whole, resumed):
        np.testing.assert_array_equal(x, y)


def test_a_batch_moves_its_tensors_and_leaves_its_arrays():
    tensors = {f.name: torch.zeros(2, 3) for f in dataclasses.fields(Batch) if f.name != "alpha"}
    batch = Batch(**dict(tensors, obs=np.zeros((2, 3, 4), dtype=np.float32)))
    moved = batch.to("meta")  # a device this machine has without a GPU: the tensors go, the arrays stay
    assert all(getattr(moved, name).device.type == "meta" for name in tensors if name != "obs")
    assert moved.obs is batch.obs and moved.alpha is None
    assert all(getattr(batch, name).device.type == "cpu" for name in tensors if name != "obs")  # a copy
