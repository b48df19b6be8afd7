"""Policy consolidation's loss against the paper's formula, and the learner's wiring of it."""

import math

import numpy as np
import pytest
import torch
from torch.distributions import Independent, Normal, kl_divergence

from agent.gaussian import gaussian_entropy, gaussian_log_prob
from agent.networks import Cascade
from envs.game import ACTION_SIZE, OBS_SIZE
from selfplay.batch import Batch
from selfplay.config import TrainConfig
from selfplay.learner import Learner
from selfplay.optim import CascadeAdam
from selfplay.pc import cascade_kl_penalty, cascade_kl_terms, gaussian_kl
from selfplay.presets import preset


def kl_1d(mp, sp, mq, sq):
    """KL(N(mp, sp^2) || N(mq, sq^2)) by hand."""
    return math.log(sq / sp) + (sp**2 + (mp - mq) ** 2) / (2 * sq**2) - 0.5


def test_gaussian_kl_matches_torch():
    g = torch.Generator().manual_seed(0)
    mp, mq = torch.randn(5, 7, 3, generator=g), torch.randn(5, 7, 3, generator=g)
    lp, lq = torch.randn(5, 7, 3, generator=g) * 0.5, torch.randn(5, 7, 3, generator=g) * 0.5
    ours = gaussian_kl(mp, lp, mq, lq)
    theirs = kl_divergence(Independent(Normal(mp, lp.exp()), 1), Independent(Normal(mq, lq.exp()), 1))
    torch.testing.assert_close(ours, theirs, rtol=1e-5, atol=1e-6)


def test_log_prob_and_entropy_match_torch():
    g = torch.Generator().manual_seed(1)
    mean, log_std, action = (
        torch.randn(4, 8, generator=g),
        torch.randn(8, generator=g) * 0.3,
        torch.randn(4, 8, generator=g),
    )
    dist = Independent(Normal(mean, log_std.exp()), 1)
    torch.testing.assert_close(gaussian_log_prob(mean, log_std, action), dist.log_prob(action))
    torch.testing.assert_close(gaussian_entropy(log_std), dist.entropy()[0])


# A three-policy cascade, one state (B = 1) and one action dimension, numbers chosen by hand.
MEAN = [0.3, -0.2, 0.5]
STD = [1.0, 0.8, 1.2]
OLD_MEAN = [0.0, 0.1, 0.4]
OLD_STD = [0.9, 1.0, 1.1]


def tensors():
    t = lambda xs: torch.tensor(xs, dtype=torch.float64).view(3, 1, 1)  # noqa: E731
    return t(MEAN), t(STD).log(), t(OLD_MEAN), t(OLD_STD).log()


def hand_penalty(beta, omega, omega_12, reverse=True):
    """L^PPO + L^CASC written out term by term from docs/policy-consolidation.md, for N = 3."""
    m, s, om, os_ = MEAN, STD, OLD_MEAN, OLD_STD
    if reverse:
        self_terms = [kl_1d(m[k], s[k], om[k], os_[k]) for k in range(3)]
    else:
        self_terms = [kl_1d(om[k], os_[k], m[k], s[k]) for k in range(3)]
    ppo = sum(beta * omega**k * self_terms[k] for k in range(3))
    casc = omega_12 * kl_1d(m[0], s[0], om[1], os_[1])
    casc += omega * kl_1d(m[1], s[1], om[0], os_[0]) + kl_1d(m[1], s[1], om[2], os_[2])  # k = 2
    casc += omega * kl_1d(m[2], s[2], om[1], os_[1]) + 0.0  # k = N = 3: pi_4,old := pi_3, KL = 0
    return ppo + casc


@pytest.mark.parametrize("reverse", [True, False])
@pytest.mark.parametrize("beta, omega, omega_12", [(0.1, 4.0, 0.25), (0.5, 4.0, 1.0), (2.0, 1.5, 0.0)])
def test_penalty_matches_the_paper_formula(beta, omega, omega_12, reverse):
    mean, log_std, old_mean, old_log_std = tensors()
    ours = cascade_kl_penalty(
        mean, log_std, old_mean, old_log_std, beta=beta, omega=omega, omega_12=omega_12, reverse=reverse
    )
    assert ours.dim() == 0
    assert float(ours) == pytest.approx(hand_penalty(beta, omega, omega_12, reverse), rel=1e-12)


def test_penalty_is_the_batch_mean_and_broadcasts_log_std():
    g = torch.Generator().manual_seed(2)
    n, b, a = 4, 6, 3
    mean, old_mean = torch.randn(n, b, a, generator=g), torch.randn(n, b, a, generator=g)
    log_std, old_log_std = torch.randn(n, 1, a, generator=g) * 0.2, torch.randn(n, 1, a, generator=g) * 0.2
    kwargs = dict(beta=0.1, omega=4.0, omega_12=0.25)
    whole = cascade_kl_penalty(mean, log_std, old_mean, old_log_std, **kwargs)
    per_state = [
        cascade_kl_penalty(mean[:, i : i + 1], log_std, old_mean[:, i : i + 1], old_log_std, **kwargs) for i in range(b)
    ]
    torch.testing.assert_close(whole, torch.stack(per_state).mean())


def test_one_policy_is_fixed_kl():
    g = torch.Generator().manual_seed(3)
    mean, old_mean = torch.randn(1, 9, 8, generator=g), torch.randn(1, 9, 8, generator=g)
    log_std, old_log_std = torch.zeros(1, 1, 8), torch.full((1, 1, 8), 0.1)
    for omega_12 in (0.0, 0.7):  # pi_2,old := pi_1 when N = 1: the cross term vanishes
        penalty = cascade_kl_penalty(mean, log_std, old_mean, old_log_std, beta=0.5, omega=4.0, omega_12=omega_12)
        expected = 0.5 * gaussian_kl(mean, log_std.expand_as(mean), old_mean, old_log_std.expand_as(mean)).mean()
        torch.testing.assert_close(penalty, expected)


def test_penalty_is_zero_when_nothing_moved_and_all_equal():
    mean = torch.randn(8, 5, 8).expand(8, 5, 8).clone()
    mean[:] = mean[0]
    log_std = torch.zeros(8, 1, 8)
    assert float(cascade_kl_penalty(mean, log_std, mean, log_std, beta=0.1, omega=4, omega_12=0.25)) == pytest.approx(
        0, abs=1e-12
    )
    terms = cascade_kl_terms(mean, log_std, mean, log_std)
    assert terms.to_deeper[-1] == 0 and terms.to_shallower[0] == 0


def perturbed_cascade(num_policies, value_net="shared", seed=0):
    """A cascade whose levels all differ (a fresh one holds copies of the visible policy)."""
    torch.manual_seed(seed)
    cascade = Cascade(num_policies, OBS_SIZE, ACTION_SIZE, value_net=value_net)
    with torch.no_grad():
        for p in cascade.parameters():
            p.add_(0.1 * torch.randn_like(p))
    return cascade


def reference_policy(arrays, k, obs):
    """Level k from its stored arrays, as the per-level network of earlier code computed it."""
    a = {
        name.removeprefix(f"policies.{k}."): torch.from_numpy(v)
        for name, v in arrays.items()
        if name.startswith(f"policies.{k}.")
    }
    trunk = torch.relu(
        torch.nn.functional.linear(
            torch.relu(torch.nn.functional.linear(obs, a["layer1.weight"], a["layer1.bias"])),
            a["layer2.weight"],
            a["layer2.bias"],
        )
    )
    mean = torch.nn.functional.linear(trunk, a["mean_head.weight"], a["mean_head.bias"])
    return mean, a["log_std"], trunk


@pytest.mark.parametrize("value_net", ["shared", "separate"])
def test_the_stacked_cascade_computes_each_stored_policy(value_net):
    """All levels at once, one level alone, and the per-level network of the stored arrays agree."""
    cascade = perturbed_cascade(5, value_net)
    arrays = cascade.arrays()
    assert arrays["policies.3.layer1.weight"].shape == (64, OBS_SIZE) and "policies.3.value_head.weight" not in arrays
    obs = torch.randn(7, OBS_SIZE)
    mean, log_std, value = cascade(obs)
    for k in range(5):
        expected_mean, expected_log_std, trunk = reference_policy(arrays, k, obs)
        torch.testing.assert_close(mean[k], expected_mean)
        torch.testing.assert_close(log_std[k, 0], expected_log_std)
        level_mean, level_log_std = cascade.level(k, obs)
        torch.testing.assert_close(level_mean, expected_mean)
        torch.testing.assert_close(level_log_std, expected_log_std)
        if k == 0:
            if value_net == "separate":
                w = {n: torch.from_numpy(v) for n, v in arrays.items()}
                trunk = torch.relu(
                    torch.nn.functional.linear(
                        torch.relu(
                            torch.nn.functional.linear(
                                obs, w["policies.0.value_trunk.0.weight"], w["policies.0.value_trunk.0.bias"]
                            )
                        ),
                        w["policies.0.value_trunk.2.weight"],
                        w["policies.0.value_trunk.2.bias"],
                    )
                )
            expected_value = torch.nn.functional.linear(
                trunk,
                torch.from_numpy(arrays["policies.0.value_head.weight"]),
                torch.from_numpy(arrays["policies.0.value_head.bias"]),
            ).squeeze(-1)
            torch.testing.assert_close(value, expected_value)
            torch.testing.assert_close(cascade.visible(obs)[2], expected_value)
    again = Cascade(5, OBS_SIZE, ACTION_SIZE, value_net=value_net)
    again.load_arrays(arrays)
    torch.testing.assert_close(again(obs)[0], mean)
    with pytest.raises(ValueError, match="missing \\['policies.4.log_std'\\]"):
        again.load_arrays({n: v for n, v in arrays.items() if n != "policies.4.log_std"})


def test_a_separate_value_trunk_keeps_the_value_loss_off_the_policy():
    for value_net, reaches_the_policy in (("shared", True), ("separate", False)):
        torch.manual_seed(0)
        cascade = Cascade(3, OBS_SIZE, ACTION_SIZE, value_net=value_net)
        _, _, value = cascade(torch.randn(16, OBS_SIZE))
        (1000.0 * value.square().mean()).backward()
        grads = [p.grad for p in cascade.policy_parameters()]
        assert any(g is not None and bool(g.abs().sum() > 0) for g in grads) == reaches_the_policy
        assert cascade.value_head.weights[0].grad.abs().sum() > 0


def cascade_adam(cascade, max_grad_norm=0.5, lr=1e-3, omega=4.0):
    return CascadeAdam(
        cascade, lr, [omega**-k for k in range(cascade.num_policies)], eps=1e-8, max_grad_norm=max_grad_norm, fused=True
    )


def test_a_separate_value_trunk_is_clipped_apart_from_the_policy():
    """A huge value gradient leaves the policy's clipped gradient as it is; on a shared trunk, one clip scales both."""
    torch.manual_seed(0)
    obs = torch.randn(16, OBS_SIZE)

    def policy_grads(cascade, optimiser, value_weight):
        mean, log_std, value = cascade(obs)
        optimiser.backward(mean.square().sum() + log_std.sum() + value_weight * value.square().mean())
        optimiser.clip_grads()
        return [optimiser.grad_of(p).clone() for p in cascade.policy_parameters()]

    separate, shared = Cascade(1, OBS_SIZE, ACTION_SIZE, value_net="separate"), Cascade(1, OBS_SIZE, ACTION_SIZE)
    separate_adam, shared_adam = cascade_adam(separate), cascade_adam(shared)
    for a, b in zip(policy_grads(separate, separate_adam, 1e6), policy_grads(separate, separate_adam, 0.0)):
        torch.testing.assert_close(a, b)
    with_value, without = policy_grads(shared, shared_adam, 1e6), policy_grads(shared, shared_adam, 0.0)
    assert shared.policy_parameters()[0] is shared.log_std  # the value does not reach it, its clip does
    assert with_value[0].norm() < 1e-3 * without[0].norm()


def test_the_value_net_is_part_of_what_describes_a_policy_and_unknown_ones_are_refused():
    from agent.policy import Policy

    policy = Policy.build(TrainConfig().replace(value_net="separate").network_spec())
    assert policy.describe()["value_net"] == "separate"
    loaded = Policy.from_state(policy.state_dict(), policy.metadata)
    inputs = torch.randn(4, policy.cascade.obs_size)
    torch.testing.assert_close(loaded.values(inputs), policy.values(inputs))
    assert loaded.cascade.value_trunk is not None
    with pytest.raises(ValueError, match="value_net must be one of shared, separate, got 'deep'"):
        Policy.from_state(policy.state_dict(), dict(policy.metadata, value_net="deep"))
    with pytest.raises(ValueError, match="arrays the declared model does not have: cascade/policies.0.value_trunk"):
        Policy.from_state(policy.state_dict(), dict(policy.metadata, value_net="shared"))
    with pytest.raises(ValueError, match="--value-net must be one of shared, separate, got 'deep'"):
        TrainConfig().replace(value_net="deep").validate()


def test_split_value_streams_are_two_outputs_that_describe_and_reload_the_policy():
    from agent.policy import Policy

    policy = Policy.build(TrainConfig().replace(value_streams="split").network_spec())
    inputs = torch.randn(4, policy.cascade.obs_size)
    assert policy.describe()["value_streams"] == "split" and policy.values(inputs).shape == (4, 2)
    loaded = Policy.from_state(policy.state_dict(), policy.metadata)
    torch.testing.assert_close(loaded.values(inputs), policy.values(inputs))
    combined = dict(policy.metadata)
    del combined["value_streams"]  # a snapshot written before the option: one value, which these arrays do not fit
    with pytest.raises(ValueError, match="value_head.weight has shape"):
        Policy.from_state(policy.state_dict(), combined)
    with pytest.raises(ValueError, match="value_streams must be one of combined, split, got 'three'"):
        Policy.from_state(policy.state_dict(), dict(policy.metadata, value_streams="three"))


def test_a_network_spec_is_the_configs_network_fields_with_its_defaults():
    import dataclasses

    from agent.policy import NetworkSpec, Policy

    defaults = TrainConfig()
    assert NetworkSpec() == defaults.network_spec()  # the spec's defaults are TrainConfig's
    config = TrainConfig().replace(
        num_policies=3,
        hidden=16,
        features="egocentric",
        init_log_std=-1.0,
        log_std_floor=-2.0,
        value_net="separate",
        value_streams="split",
        obs_clip=5.0,
    )
    spec = config.network_spec()
    assert dataclasses.asdict(spec) == {field.name: config.flat()[field.name] for field in dataclasses.fields(spec)}
    policy = Policy.build(spec)
    assert policy.describe() == dict(
        num_policies=3,
        obs_size=policy.cascade.obs_size,
        action_size=ACTION_SIZE,
        hidden=16,
        features="egocentric",
        log_std_floor=-2.0,
        value_net="separate",
        value_streams="split",
    )
    assert policy.normaliser.clip == 5.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        spec.hidden = 32


def test_hidden_policies_start_as_copies():
    torch.manual_seed(0)
    cascade = Cascade(8, OBS_SIZE, ACTION_SIZE)
    arrays = cascade.arrays()
    for name, value in arrays.items():
        if not name.startswith("policies.0."):
            assert np.array_equal(value, arrays["policies.0." + name.split(".", 2)[2]])


@pytest.mark.parametrize("value_net", ["shared", "separate"])
def test_one_adam_over_the_stacked_cascade_steps_as_one_adam_and_one_clip_per_level(value_net):
    """The paper's optimiser: policy k has its own Adam at omega^(1-k) * lr and its own gradient clip (the value
    head clipped with the visible policy on a shared trunk, on its own with a separate one)."""
    levels, lr, omega, max_norm = 4, 1e-3, 4.0, 0.5
    cascade = perturbed_cascade(levels, value_net)
    optimiser = cascade_adam(cascade, max_norm, lr, omega)
    assert optimiser.step_sizes() == pytest.approx([lr * omega**-k for k in range(levels)])
    start = cascade.arrays()
    names = [name for name, _, _ in cascade.level_arrays()]
    level_of = {name: int(name.split(".")[1]) for name in names}
    value_names = [n for n in names if ".value_" in n]
    groups = [[n for n in names if level_of[n] == k and n not in value_names] for k in range(levels)]
    if value_net == "shared":
        groups[0] += value_names
    else:
        groups.append(value_names)
    reference = {n: torch.nn.Parameter(torch.from_numpy(start[n].copy())) for n in names}
    adams = [
        torch.optim.Adam(
            [reference[n] for n in group],
            lr=lr * omega ** -min(level_of[group[0]], levels - 1)
            if group is not groups[-1] or value_net == "shared"
            else lr,
            eps=1e-8,
        )
        for group in groups
    ]
    g = torch.Generator().manual_seed(1)
    for step in range(3):
        grads = {n: torch.randn(start[n].shape, generator=g) * (10.0 if step == 1 else 0.01) for n in names}
        set_level_grads(optimiser, grads)
        optimiser.apply()
        for group, adam in zip(groups, adams):
            for n in group:
                reference[n].grad = grads[n].clone()
            torch.nn.utils.clip_grad_norm_([reference[n] for n in group], max_norm)
            adam.step()
        got = cascade.arrays()
        for n in names:
            torch.testing.assert_close(
                torch.from_numpy(got[n]), reference[n].detach(), rtol=1e-5, atol=1e-8, msg=f"{n} after step {step}"
            )
    state = optimiser.state_arrays()
    assert sorted(state, key=int) == [str(k) for k in range(levels)]
    for group, adam in zip(groups, adams):
        for n in group:
            number = [m for m in names if level_of[m] == level_of[n]].index(n)
            np.testing.assert_allclose(
                state[str(level_of[n])][str(number)]["exp_avg_sq"],
                adam.state[reference[n]]["exp_avg_sq"].numpy(),
                rtol=1e-5,
            )
    again = perturbed_cascade(levels, value_net, seed=5)
    reloaded = cascade_adam(again, max_norm, lr, omega)
    again.load_arrays(cascade.arrays())
    reloaded.load_state_arrays(state)
    for other in (optimiser, reloaded):  # the same next step from the saved state
        set_level_grads(other, grads)
        other.apply()
    for n, value in cascade.arrays().items():
        np.testing.assert_array_equal(again.arrays()[n], value)


def set_level_grads(optimiser, grads):
    """Gradients given per level in the stored format, stacked into the optimiser's buffers."""
    stacked = {p: torch.zeros_like(p) for p in optimiser.parameters}
    for name, parameter, k in optimiser.cascade.level_arrays():
        stacked[parameter][k] = grads[name]
    optimiser.set_grads([stacked[p] for p in optimiser.parameters])


def test_a_parameter_the_loss_does_not_reach_gets_a_zero_gradient():
    cascade = perturbed_cascade(2)
    optimiser = cascade_adam(cascade)
    optimiser.backward(cascade(torch.randn(4, OBS_SIZE))[2].sum())  # the value only
    assert (
        optimiser.grad_of(cascade.log_std).abs().sum() == 0
        and optimiser.grad_of(cascade.value_head.weights[0]).abs().sum() > 0
    )
    before = cascade.arrays()
    optimiser.apply()
    after = cascade.arrays()
    assert np.array_equal(after["policies.1.log_std"], before["policies.1.log_std"])
    assert not np.array_equal(after["policies.0.value_head.weight"], before["policies.0.value_head.weight"])


def random_batch(seed=0, steps=64, streams=4, num_policies=1, learner=None):
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(steps, streams, OBS_SIZE)).astype(np.float32)
    if learner is not None:
        old_mean, old_log_std = learner.policy.distributions(obs.reshape(-1, OBS_SIZE))
        old_mean = old_mean.reshape(num_policies, steps, streams, ACTION_SIZE)
    actions = rng.normal(size=(steps, streams, ACTION_SIZE)).astype(np.float32)
    return Batch(
        obs=obs,
        actions=actions,
        log_probs=rng.normal(-11, 0.5, size=(steps, streams)).astype(np.float32),
        values=rng.normal(size=(steps, streams)).astype(np.float32),
        rewards=rng.normal(size=(steps, streams)),
        main_rewards=np.zeros((steps, streams)),
        shaping_rewards=np.zeros((steps, streams)),
        dones=rng.random((steps, streams)) < 0.05,
        last_values=np.zeros(streams),
        old_mean=old_mean,
        old_log_std=old_log_std,
    )


def updated_parameters(config):
    torch.manual_seed(0)
    learner = Learner(config)
    batch = random_batch(learner=learner, num_policies=config.algo.num_policies)
    learner.update(batch)
    return [p[0].detach().clone() for p in learner.cascade.parameters()], learner


@pytest.mark.parametrize("algo", ["pc", "clip"])
def test_the_compiled_loss_updates_as_the_eager_one(algo):
    """--compile changes how the loss is computed, not what: an update on the same batch moves the networks
    the same (within float32 rounding of differently fused arithmetic)."""
    config = dict(epochs=2, minibatches=4, num_envs=4, horizon=64, total_steps=256)
    results = []
    for compiled in (True, False):
        learner_config = preset(algo).replace(**config, compile=compiled).validate()
        torch.manual_seed(0)
        learner = Learner(learner_config)
        metrics = [
            learner.update(random_batch(seed=s, learner=learner, num_policies=learner_config.algo.num_policies))
            for s in range(2)
        ]
        results.append((learner.cascade.arrays(), metrics[-1]))
    (compiled, compiled_metrics), (eager, eager_metrics) = results
    for name in eager:
        np.testing.assert_allclose(compiled[name], eager[name], rtol=1e-4, atol=1e-6, err_msg=name)
    assert compiled_metrics.loss == pytest.approx(eager_metrics.loss, rel=1e-3, abs=1e-5)
    assert compiled_metrics.kl_self == pytest.approx(eager_metrics.kl_self, rel=1e-3, abs=1e-7)


def test_pc_with_one_policy_and_no_history_equals_fixed_kl():
    common = dict(beta=0.7, epochs=2, minibatches=4, num_envs=4, horizon=64, total_steps=256)
    pc, _ = updated_parameters(TrainConfig().replace(algo="pc", num_policies=1, omega_12=0.0, **common).validate())
    fixed, _ = updated_parameters(
        TrainConfig().replace(algo="fixed_kl", num_policies=1, omega_12=0.0, **common).validate()
    )
    for a, b in zip(pc, fixed):
        assert torch.equal(a, b)
    # and the cascade does change the update when it has hidden policies
    cascade, _ = updated_parameters(
        TrainConfig().replace(algo="pc", num_policies=3, omega_12=0.25, **common).validate()
    )
    assert any(not torch.equal(a, b) for a, b in zip(cascade, fixed))


def test_history_flows_one_level_deeper_per_update():
    """Hidden policies are pulled only by *old* neighbours, so update u moves policies 1 .. u."""
    config = preset("pc").replace(epochs=2, minibatches=4, num_envs=4, horizon=64, total_steps=256).validate()
    torch.manual_seed(0)
    learner = Learner(config)
    levels = lambda: [[p[k].detach().clone() for p in learner.cascade.policy_parameters()] for k in range(8)]  # noqa: E731
    initial = levels()
    for update in range(1, 4):
        batch = random_batch(seed=update, learner=learner, num_policies=8)
        old = batch.old_mean.copy()
        metrics = learner.update(batch)
        assert np.array_equal(batch.old_mean, old)  # the old distributions stay fixed during an update
        moved = [any(not torch.equal(a, b) for a, b in zip(now, before)) for now, before in zip(levels(), initial)]
        assert moved == [k < update for k in range(8)]
        assert metrics.kl_self.shape == (8,) and np.all(np.isfinite(metrics.kl_self))


def test_adaptive_beta_doubles_and_halves():
    config = preset("adaptive_kl").replace(num_envs=4, horizon=64, total_steps=256, minibatches=4).validate()
    learner = Learner(config)
    obs = torch.randn(32, OBS_SIZE)
    mean, log_std, _ = learner.cascade(obs)
    far = (mean + 1.0).detach()
    learner.beta = 1.0
    kl = learner.adapt_beta(obs, far, log_std.detach())
    assert kl > 1.5 * 0.01 and learner.beta == 2.0
    learner.adapt_beta(obs, mean.detach(), log_std.detach())  # no change at all: KL 0 < d_targ / 1.5
    assert learner.beta == 1.0
    near = (mean + np.sqrt(2 * 0.01 / 8)).detach()  # KL = 8 * d^2 / 2 = 0.01, inside the band
    learner.adapt_beta(obs, near, log_std.detach())
    assert learner.beta == 1.0


def test_clip_loss_is_the_clipped_surrogate():
    config = preset("clip").replace(num_envs=4, horizon=64, total_steps=256, minibatches=4).validate()
    learner = Learner(config)
    g = torch.Generator().manual_seed(0)
    obs, actions = torch.randn(16, OBS_SIZE, generator=g), torch.randn(16, ACTION_SIZE, generator=g)
    mean, log_std, _ = learner.cascade(obs)
    logp = gaussian_log_prob(mean[0], log_std[0], actions).detach()
    old_logp = logp + torch.randn(16, generator=g) * 0.3
    adv = torch.randn(16, generator=g)
    terms = learner.loss_terms(obs, actions, old_logp, adv, torch.zeros(16), mean.detach(), log_std.detach())
    ratio = torch.exp(logp - old_logp)
    a = (adv - adv.mean()) / (adv.std() + 1e-8)
    expected = -torch.min(ratio * a, torch.clamp(ratio, 0.8, 1.2) * a).mean()
    torch.testing.assert_close(terms["policy_loss"], expected)
    assert float(terms["kl_penalty"]) == 0.0
