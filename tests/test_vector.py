"""The batched form plays exactly the games of the PettingZoo form, and resets itself."""

import numpy as np
import pytest

from envs import sumo_ant_v0
from envs.game import Outcome
from envs.vector import SumoAntVectorEnv

AGENTS = ("ant_0", "ant_1")
LABELS = {"win": Outcome.WIN, "loss": Outcome.LOSS, "draw": Outcome.DRAW}


def test_batched_form_matches_the_pettingzoo_form_step_by_step():
    games, seed, max_cycles = 3, 20, 60
    vector = SumoAntVectorEnv(games, max_cycles=max_cycles, draw_reward=-2000.0)
    singles = [sumo_ant_v0.parallel_env(max_cycles=max_cycles, draw_reward=-2000.0) for _ in range(games)]
    obs = vector.reset(seed=seed)
    assert obs.shape == (games, 2, 120)
    for m, env in enumerate(singles):
        observations, _ = env.reset(seed=seed + m)
        for i, agent in enumerate(AGENTS):
            assert np.array_equal(obs[m, i], observations[agent])
    rng = np.random.default_rng(0)
    ended = 0
    for _ in range(150):  # long enough for every game to end and restart at least twice
        actions = rng.uniform(-1.2, 1.2, size=(games, 2, 8))
        step = vector.step(actions)
        for m, env in enumerate(singles):
            observations, rewards, terminations, truncations, infos = env.step(
                {agent: actions[m, i] for i, agent in enumerate(AGENTS)}
            )
            assert step.terminated[m] == terminations["ant_0"] == terminations["ant_1"]
            assert step.episode_length[m] == infos["ant_0"]["step"]
            for i, agent in enumerate(AGENTS):
                assert np.array_equal(step.final_obs[m, i], observations[agent])
                assert step.reward[m, i] == rewards[agent]
                assert step.main_reward[m, i] == infos[agent]["main_reward"]
                assert step.shaping_reward[m, i] == infos[agent]["shaping_reward"]
                for name, values in step.shaping_terms.items():
                    assert values[m, i] == infos[agent][name]
                expected = LABELS[infos[agent]["outcome"]] if terminations[agent] else Outcome.NONE
                assert step.outcome[m, i] == expected
            if terminations["ant_0"]:
                ended += 1
                observations, _ = env.reset()  # continues its seeded generator, as the vector does
                for i, agent in enumerate(AGENTS):
                    assert np.array_equal(step.obs[m, i], observations[agent])
            else:
                assert np.array_equal(step.obs[m], step.final_obs[m])
    assert ended >= 2 * games


def test_arrays_have_the_documented_shapes():
    vector = SumoAntVectorEnv(4)
    vector.reset(seed=0)
    step = vector.step(np.zeros((4, 2, 8)))
    assert step.obs.shape == step.final_obs.shape == (4, 2, 120)
    for array in (step.reward, step.main_reward, step.shaping_reward, step.outcome):
        assert array.shape == (4, 2)
    assert step.terminated.shape == step.episode_length.shape == (4,)
    assert step.terminated.dtype == bool
    assert vector.single_observation_space.shape == (120,)
    assert vector.single_action_space.shape == (8,)


def test_the_step_limit_ends_and_restarts_every_game():
    vector = SumoAntVectorEnv(2, max_cycles=5)
    vector.reset(seed=1)
    for t in range(1, 6):
        step = vector.step(np.zeros((2, 2, 8)))
    assert step.terminated.all() and (step.episode_length == 5).all()
    assert (step.outcome == Outcome.DRAW).all() and (step.main_reward == -1000.0).all()
    step = vector.step(np.zeros((2, 2, 8)))
    assert (step.episode_length == 1).all() and not step.terminated.any()


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match="num_games"):
        SumoAntVectorEnv(0)
    with pytest.raises(ValueError, match="max_cycles"):
        SumoAntVectorEnv(2, max_cycles=-1)
    vector = SumoAntVectorEnv(2)
    with pytest.raises(RuntimeError, match="reset"):
        vector.step(np.zeros((2, 2, 8)))
    vector.reset(seed=0)
    with pytest.raises(ValueError, match=r"shape \(2, 2, 8\)"):
        vector.step(np.zeros((3, 2, 8)))
    bad = np.zeros((2, 2, 8))
    bad[1, 0, 4] = np.nan
    with pytest.raises(ValueError, match="agent 0 in game 1"):
        vector.step(bad)
    with pytest.raises(ValueError, match="2 seeds"):
        vector.reset(seed=[1, 2, 3])


def test_saved_state_continues_bit_for_bit():
    rng = np.random.default_rng(5)
    actions = rng.uniform(-1, 1, size=(80, 3, 2, 8))
    vector = SumoAntVectorEnv(3, max_cycles=30)
    vector.reset(seed=7)
    for a in actions[:40]:
        vector.step(a)
    saved = vector.get_state()
    straight = [vector.step(a) for a in actions[40:]]
    resumed_env = SumoAntVectorEnv(3, max_cycles=30)
    resumed_env.set_state(saved)
    resumed = [resumed_env.step(a) for a in actions[40:]]
    assert sum(s.terminated.sum() for s in straight) > 0  # resets happen after the restore too
    for a, b in zip(straight, resumed):
        assert np.array_equal(a.obs, b.obs) and np.array_equal(a.reward, b.reward)
        assert np.array_equal(a.outcome, b.outcome)
