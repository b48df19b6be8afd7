"""GAE, the alpha schedule, the observation normaliser and the reward scaling against hand-computed values."""

import numpy as np
import pytest
import torch

from agent.networks import ReturnNormaliser, RunningNormaliser
from selfplay.learner import compute_gae
from selfplay.rollout import shaping_alpha


def test_gae_by_hand():
    gamma, lam = 0.9, 0.8
    rewards = np.array([[1.0], [2.0], [3.0], [4.0]])
    values = np.array([[0.5], [1.0], [1.5], [2.0]])
    dones = np.array([[False], [True], [False], [False]])  # the game ends with transition 1
    last = np.array([3.0])
    # Backwards, by hand:
    d3 = 4.0 + gamma * 3.0 - 2.0
    a3 = d3
    d2 = 3.0 + gamma * 2.0 - 1.5
    a2 = d2 + gamma * lam * a3
    d1 = 2.0 + 0.0 - 1.0  # terminal: no bootstrap
    a1 = d1
    d0 = 1.0 + gamma * 1.0 - 0.5
    a0 = d0 + gamma * lam * a1
    advantages, returns = compute_gae(rewards, values, dones, last, gamma=gamma, lam=lam)
    np.testing.assert_allclose(advantages[:, 0], [a0, a1, a2, a3], rtol=1e-12)
    np.testing.assert_allclose(returns, advantages + values, rtol=1e-12)


def test_gae_streams_are_independent():
    rng = np.random.default_rng(0)
    rewards, values = rng.normal(size=(20, 3)), rng.normal(size=(20, 3))
    dones, last = rng.random((20, 3)) < 0.2, rng.normal(size=3)
    together, _ = compute_gae(rewards, values, dones, last, gamma=0.99, lam=0.95)
    for s in range(3):
        alone, _ = compute_gae(
            rewards[:, s : s + 1], values[:, s : s + 1], dones[:, s : s + 1], last[s : s + 1], gamma=0.99, lam=0.95
        )
        np.testing.assert_allclose(together[:, s], alone[:, 0])


def test_alpha_falls_linearly_over_the_first_fraction():
    total = 1_000_000
    assert shaping_alpha(0, total, 0.15) == 1.0
    assert shaping_alpha(75_000, total, 0.15) == pytest.approx(0.5)
    assert shaping_alpha(150_000, total, 0.15) == 0.0
    assert shaping_alpha(900_000, total, 0.15) == 0.0
    assert shaping_alpha(10, total, 0.0) == 0.0
    steps = np.arange(0, 150_001, 15_000)
    alphas = np.array([shaping_alpha(s, total, 0.15) for s in steps])
    np.testing.assert_allclose(np.diff(alphas), -0.1, atol=1e-12)


def test_normaliser_matches_the_statistics_of_everything_seen():
    rng = np.random.default_rng(0)
    data = rng.normal(3.0, 2.0, size=(1000, 5)) * np.arange(1, 6)
    norm = RunningNormaliser(5)
    for chunk in np.array_split(data, 7):
        norm.update(chunk)
    np.testing.assert_allclose(norm.mean, data.mean(axis=0), rtol=1e-10)
    np.testing.assert_allclose(norm.var, data.var(axis=0), rtol=1e-10)
    out = norm.normalise(torch.as_tensor(data, dtype=torch.float64)).numpy()
    np.testing.assert_allclose(out.mean(axis=0), 0.0, atol=1e-9)
    np.testing.assert_allclose(out.std(axis=0), 1.0, atol=1e-6)
    far = norm.normalise(torch.full((1, 5), 1e9, dtype=torch.float64))
    assert torch.all(far == 10.0)  # clipped


def test_normaliser_state_round_trip():
    norm = RunningNormaliser(3)
    norm.update(np.arange(12.0).reshape(4, 3))
    other = RunningNormaliser(3)
    other.load_state_dict(norm.state_dict())
    assert np.array_equal(other.mean, norm.mean) and np.array_equal(other.var, norm.var)
    assert other.count == norm.count
    with pytest.raises(ValueError, match="size"):
        RunningNormaliser(4).load_state_dict(norm.state_dict())


def test_reward_scaling_divides_by_the_std_of_the_discounted_returns_seen():
    gamma = 0.9
    rewards = np.array([[1.0, -2.0], [3.0, 0.5], [-1.0, 4.0], [2.0, 1.0]])
    dones = np.array([[0, 0], [1, 0], [0, 0], [0, 1]], dtype=bool)
    # discounted returns by hand, reset after each game's last transition
    returns = np.array([[1.0, -2.0], [3.9, -1.3], [-1.0, 2.83], [1.1, 3.547]])
    scaling = ReturnNormaliser(2, gamma)
    scaled = scaling(rewards, dones)
    np.testing.assert_allclose(scaling.scale, np.sqrt(returns.var() + 1e-8), rtol=1e-12)
    np.testing.assert_allclose(scaled, rewards / np.sqrt(returns.var() + 1e-8), rtol=1e-12)
    np.testing.assert_allclose(scaling.returns, [1.1, 0.0])  # carried into the next batch


def test_reward_scaling_in_two_batches_equals_one_and_survives_a_round_trip():
    rng = np.random.default_rng(1)
    rewards = rng.normal(0, 500, size=(40, 3))
    dones = rng.random((40, 3)) < 0.1
    whole = ReturnNormaliser(3, 0.99)
    whole(rewards, dones)
    first = ReturnNormaliser(3, 0.99)
    first(rewards[:25], dones[:25])
    second = ReturnNormaliser(3, 0.99)
    second.load_state_dict(first.state_dict())
    second(rewards[25:], dones[25:])
    np.testing.assert_allclose(second.returns, whole.returns, rtol=1e-12)
    np.testing.assert_allclose(second.scale, whole.scale, rtol=1e-9)
    assert whole.scale > 100  # rewards of ~500 scaled to ~1
    with pytest.raises(ValueError, match="streams"):
        whole(rewards[:, :2], dones[:, :2])


def split_batch(T=30, S=3, seed=0):
    """A batch of random rewards and two-stream values, with alpha falling over it."""
    from selfplay.batch import Batch

    rng = np.random.default_rng(seed)
    return Batch(
        obs=np.zeros((T, S, 2), np.float32),
        actions=np.zeros((T, S, 1), np.float32),
        log_probs=np.zeros((T, S), np.float32),
        values=rng.normal(size=(T, S, 2)),
        rewards=np.zeros((T, S)),
        main_rewards=rng.normal(size=(T, S)) * 100,
        shaping_rewards=rng.normal(size=(T, S)),
        dones=rng.random((T, S)) < 0.1,
        last_values=rng.normal(size=(S, 2)),
        old_mean=np.zeros((1, T, S, 1), np.float32),
        old_log_std=np.zeros((1, 1, 1), np.float32),
        alpha=np.linspace(0.9, 0.6, T),
    )


@pytest.mark.parametrize("normalise", [False, True])
def test_split_value_streams_mix_each_streams_advantage_by_alpha(normalise):
    from selfplay.config import TrainConfig
    from selfplay.learner import Learner

    batch = split_batch()
    learner = Learner(
        TrainConfig().replace(
            algo="clip", num_policies=1, num_envs=3, value_streams="split", normalise_rewards=normalise, compile=False
        )
    )
    advantages, returns = learner.split_advantages(batch)
    main, shaping = batch.main_rewards, batch.shaping_rewards
    main_scale = shaping_scale = 1.0
    if normalise:  # each stream scaled on its own, as a fresh normaliser does
        main_scale = ReturnNormaliser(3, 0.995)
        main = main_scale(batch.main_rewards, batch.dones)
        shaping_scale = ReturnNormaliser(3, 0.995)
        shaping = shaping_scale(batch.shaping_rewards, batch.dones)
        main_scale, shaping_scale = main_scale.scale, shaping_scale.scale
        assert shaping_scale < 0.1 * main_scale  # the streams' scales differ: one scale would not do
    a_main, r_main = compute_gae(
        main, batch.values[..., 0], batch.dones, batch.last_values[:, 0], gamma=0.995, lam=0.95
    )
    a_shaping, r_shaping = compute_gae(
        shaping, batch.values[..., 1], batch.dones, batch.last_values[:, 1], gamma=0.995, lam=0.95
    )
    alpha = batch.alpha[:, None]
    np.testing.assert_allclose(
        advantages, alpha * shaping_scale * a_shaping + (1 - alpha) * main_scale * a_main, rtol=1e-12
    )
    np.testing.assert_allclose(returns, np.stack([r_main, r_shaping], -1), rtol=1e-12)


def test_split_advantages_at_a_constant_alpha_are_the_advantages_of_the_mixed_reward():
    """GAE is linear: with the mixed value alpha * V_shaping + (1 - alpha) * V_main, one value of the mixed reward
    gives the same advantages as the two streams mixed: splitting changes what is fitted, not what is followed."""
    from selfplay.config import TrainConfig
    from selfplay.learner import Learner

    batch = split_batch()
    batch.alpha = np.full(30, 0.7)
    learner = Learner(
        TrainConfig().replace(algo="clip", num_policies=1, num_envs=3, value_streams="split", compile=False)
    )
    advantages, _ = learner.split_advantages(batch)
    mixed = lambda main, shaping: 0.7 * shaping + 0.3 * main  # noqa: E731
    expected, _ = compute_gae(
        mixed(batch.main_rewards, batch.shaping_rewards),
        mixed(batch.values[..., 0], batch.values[..., 1]),
        batch.dones,
        mixed(batch.last_values[:, 0], batch.last_values[:, 1]),
        gamma=0.995,
        lam=0.95,
    )
    np.testing.assert_allclose(advantages, expected, rtol=1e-9)
    batch.alpha = None
    with pytest.raises(ValueError, match="alpha"):
        learner.split_advantages(batch)
