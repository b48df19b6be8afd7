"""Each algorithm learns, through the trainer's own update code, on a task whose answer is known.

A one-step continuous bandit: every episode is one action, rewarded -||a - a*||^2 for a fixed
target a*, so the best policy's mean is a*. A wrong sign in a loss term, or a gradient that does
not reach the policy, leaves the mean where it started (or sends it away). The sumo benchmark
(bench/learning.py) does the rest.
"""

import numpy as np
import pytest
import torch

from agent.policy import Policy
from selfplay.batch import Batch
from selfplay.config import TrainConfig
from selfplay.learner import Learner
from selfplay.presets import preset

OBS, ACT = 6, 3
TARGET = np.array([0.6, -0.4, 0.3])


def bandit_batch(model: Policy, generator: torch.Generator, rng: np.random.Generator, samples: int) -> Batch:
    obs = rng.normal(size=(samples, OBS)).astype(np.float32)
    action, log_prob, value = model.sample(obs, generator)
    action = action.numpy()
    reward = -np.square(action - TARGET).sum(axis=1)
    old_mean, old_log_std = model.distributions(obs)
    one = lambda a: a.reshape((1, samples) + a.shape[1:])  # noqa: E731  one step of `samples` streams
    return Batch(
        obs=one(obs),
        actions=one(action.astype(np.float32)),
        log_probs=one(log_prob.numpy()),
        values=one(value.numpy()),
        rewards=one(reward),
        main_rewards=one(reward),
        shaping_rewards=one(np.zeros(samples)),
        dones=np.ones((1, samples), dtype=bool),
        last_values=np.zeros(samples),
        old_mean=old_mean[:, None],
        old_log_std=old_log_std,
    )


def bandit_learner(algo: str, **changes) -> Learner:
    """A learner of ``algo``'s preset on the bandit's batches (updates of 512 samples, 4 epochs of 4 minibatches)."""
    config = preset(algo).replace(epochs=4, minibatches=4, num_envs=8, horizon=64, total_steps=512, seed=0, **changes)
    config.validate()
    torch.manual_seed(0)
    return Learner(config, policy=Policy.build(config.network_spec(), obs_size=OBS, action_size=ACT))


@pytest.mark.parametrize("algo", ["pc", "fixed_kl", "adaptive_kl", "clip"])
def test_every_algorithm_moves_its_policy_to_the_best_action(algo):
    learner = bandit_learner(algo, lr=3e-3)
    model = learner.policy
    generator, rng = torch.Generator().manual_seed(0), np.random.default_rng(0)
    probe = rng.normal(size=(256, OBS)).astype(np.float32)

    def distance() -> float:
        mean, _ = model.distributions(probe)
        return float(np.linalg.norm(mean[0] - TARGET, axis=1).mean())

    before = distance()
    rewards = []
    for _ in range(40):
        batch = bandit_batch(model, generator, rng, 512)
        rewards.append(batch.rewards.mean())
        learner.update(batch)
    after = distance()
    assert after < 0.4 * before, f"{algo}: mean action {before:.3f} -> {after:.3f} from the best one"
    assert np.mean(rewards[-5:]) > np.mean(rewards[:5]) + 0.3


def test_the_bound_loss_brings_a_mean_beyond_the_motors_range_back():
    """A mean action beyond [-1, 1] is clamped by MuJoCo, so no reward can tell the policy; the bound loss does."""
    probe = np.random.default_rng(1).normal(size=(64, OBS)).astype(np.float32)

    def train_out_of_range(coef: float):
        """30 updates without reward from a policy whose first two mean actions are about +3 and -3."""
        learner = bandit_learner("clip", lr=1e-2, action_bound_coef=coef)
        with torch.no_grad():
            learner.policy.cascade.mean_head.biases[0][0] += torch.tensor([3.0, -3.0, 0.0])
        assert np.abs(learner.policy.distributions(probe)[0][0][:, :2]).min() > 2.0
        generator, rng = torch.Generator().manual_seed(0), np.random.default_rng(0)
        for _ in range(30):
            batch = bandit_batch(learner.policy, generator, rng, 512)
            batch.rewards[:] = 0.0  # no reward: only the bound loss can move the mean
            metrics = learner.update(batch)
        return np.abs(learner.policy.distributions(probe)[0][0][:, :2]), metrics

    mean, metrics = train_out_of_range(1.0)
    assert mean.mean() < 1.0 and (mean > 1.2).mean() < 0.05, mean[:3]
    assert metrics.bound_loss < 0.1
    mean, metrics = train_out_of_range(0.0)
    assert mean.mean() > 2.0, (mean.mean(), mean.min())  # without it the mean stays out (the trunk drifts a little)
    assert metrics.bound_loss > 1.0  # measured (and logged) with the coefficient at 0 too


@pytest.mark.parametrize("algo", ["pc", "clip"])
def test_the_adaptive_learning_rate_holds_the_kl_per_update_near_its_target(algo):
    """--lr-schedule adaptive: an update whose KL is beyond 2 x the target divides every step size by 1.5,
    one below half of it multiplies them; the cascade keeps its omega ratios; a reloaded learner continues."""

    def learner_for(kl_target: float) -> Learner:
        return bandit_learner(algo, lr=3e-3, lr_schedule="adaptive", kl_target=kl_target)

    def step_sizes(learner: Learner) -> list[float]:
        return learner.optimiser.step_sizes()

    for kl_target, factor in ((1e-9, 1 / 1.5), (1e3, 1.5)):  # every update's KL is beyond / below the target
        learner = learner_for(kl_target)
        generator, rng = torch.Generator().manual_seed(0), np.random.default_rng(0)
        first = step_sizes(learner)
        metrics = [learner.update(bandit_batch(learner.policy, generator, rng, 512)) for _ in range(3)]
        assert step_sizes(learner) == pytest.approx([lr * factor**3 for lr in first])
        assert [m.learning_rate for m in metrics] == pytest.approx([first[0] * factor**n for n in (1, 2, 3)])
    # the step sizes come back with the learner's state (a resumed run continues the schedule)
    state, metadata = learner.state_dict()
    again = learner_for(1e3)
    again.load_state_dict(state, metadata)
    assert again.lr_scale == learner.lr_scale and step_sizes(again) == step_sizes(learner)
    # a KL within [target / 2, 2 x target] changes nothing; the scale is bounded
    learner.adapt_learning_rate(learner.config.recipe.kl_target)
    assert step_sizes(learner) == step_sizes(again)
    for _ in range(100):
        learner.adapt_learning_rate(0.0)
    assert learner.lr_scale == Learner.LR_SCALE_RANGE[1]
    with pytest.raises(ValueError, match="kl_target|kl-target"):
        TrainConfig().replace(kl_target=0.0).validate()
