"""The snapshot pool: history opponents of many games played by one batched forward (agent.pool)."""

import copy

import numpy as np
import pytest
import torch

from agent.policy import NetworkSpec, Policy
from agent.pool import SnapshotPool

SPEC = NetworkSpec(num_policies=3, hidden=16, features="egocentric", init_log_std=-1.0, log_std_floor=-1.5)


def trained_like(seed: int, spec: NetworkSpec = SPEC) -> Policy:
    """A policy whose weights, log-std and normaliser all differ from a fresh one's (and from other seeds')."""
    torch.manual_seed(seed)
    policy = Policy.build(spec)
    with torch.no_grad():
        for parameter in policy.cascade.parameters():
            parameter.add_(0.3 * torch.randn_like(parameter))
    rng = np.random.default_rng(seed)
    policy.normaliser.update(rng.normal(seed, 1.0 + seed, (64, policy.cascade.obs_size)))
    return policy


def test_each_game_is_played_by_its_own_snapshot_as_that_snapshot_samples():
    policies = [trained_like(seed) for seed in range(3)]
    pool = SnapshotPool()
    for policy in policies:
        pool.add(policy)
    assert len(pool) == 3
    rng = np.random.default_rng(0)
    inputs = rng.normal(size=(7, policies[0].cascade.obs_size)).astype(np.float32)
    snapshot = np.array([2, 0, 1, 1, 2, 0, 2])
    actions = pool.sample(inputs, snapshot, torch.Generator().manual_seed(4)).numpy()
    noise = torch.randn((7, 8), generator=torch.Generator().manual_seed(4))
    for i, s in enumerate(snapshot):
        mean, log_std, _ = policies[s].cascade.visible(policies[s]._inputs(inputs[[i]]))
        expected = (mean + torch.exp(log_std) * noise[i]).detach().numpy()[0]
        np.testing.assert_allclose(actions[i], expected, rtol=1e-5, atol=1e-5)
    # one game: the same noise as the snapshot's own sample, so the same action
    alone = pool.sample(inputs[[3]], [1], torch.Generator().manual_seed(1)).numpy()
    own = policies[1].sample(inputs[[3]], torch.Generator().manual_seed(1))[0].numpy()
    np.testing.assert_allclose(alone, own, rtol=1e-5, atol=1e-5)


def test_the_pool_keeps_a_copy_and_refuses_other_shapes_and_indices():
    policy = trained_like(0)
    pool = SnapshotPool()
    pool.add(policy)
    inputs = np.ones((1, policy.cascade.obs_size), dtype=np.float32)
    before = pool.sample(inputs, [0], torch.Generator().manual_seed(0))
    with torch.no_grad():
        policy.cascade.trunk.weights[0].add_(1.0)  # training moves on: the pooled snapshot does not
    torch.testing.assert_close(pool.sample(inputs, [0], torch.Generator().manual_seed(0)), before)
    with pytest.raises(ValueError, match="hidden"):
        pool.add(Policy.build(NetworkSpec(num_policies=3, hidden=32, features="egocentric")))
    with pytest.raises(ValueError, match="features"):
        pool.add(Policy.build(NetworkSpec(num_policies=3, hidden=16, features="raw")))
    pool.add(
        trained_like(
            1, NetworkSpec(num_policies=1, hidden=16, features="egocentric", init_log_std=-1.0, log_std_floor=-1.5)
        )
    )
    with pytest.raises(IndexError, match=r"\[0, 2\)"):
        pool.sample(np.ones((2, policy.cascade.obs_size), dtype=np.float32), [0, 2], torch.Generator())


def test_a_copied_or_reloaded_cascade_acts_with_its_own_weights():
    policy = trained_like(2)
    inputs = torch.randn(5, policy.cascade.obs_size)
    twin = copy.deepcopy(policy)
    with torch.no_grad():
        twin.cascade.trunk.weights[1].mul_(0.5)
    assert not torch.equal(twin.cascade.level(0, inputs)[0], policy.cascade.level(0, inputs)[0])
    reloaded = Policy.from_state(policy.state_dict(), dict(policy.metadata, **policy.describe(), algo="pc", step=0))
    for k in range(3):
        torch.testing.assert_close(reloaded.cascade.level(k, inputs)[0], policy.cascade.level(k, inputs)[0])


def test_every_scripted_kind_has_a_code_and_acts_alike_in_each_form():
    from agent.opponents import HISTORY_KINDS, KINDS, SCRIPTED

    assert set(KINDS) == {"latest", *HISTORY_KINDS, *SCRIPTED}  # a code for each, stored in training states
    rng, generator = np.random.default_rng(0), torch.Generator().manual_seed(0)
    for name, player in SCRIPTED.items():
        forms = (
            player.numpy_actions((5, 8), rng),
            player.torch_actions((5, 8), generator).numpy(),
            player.act(np.zeros((5, 120)), generator),
        )
        for actions in forms:
            assert actions.shape == (5, 8) and np.all(np.abs(actions) <= 1.0), name
    assert np.all(SCRIPTED["still"].act(np.zeros((3, 120)), generator) == 0.0)
    spread = SCRIPTED["random"].numpy_actions((2000, 8), rng)
    assert spread.min() < -0.95 and spread.max() > 0.95 and abs(spread.mean()) < 0.05
