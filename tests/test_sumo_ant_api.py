"""PettingZoo's own tests of the sumo-ant environment, and our API contract on top of them."""

import numpy as np
import pytest
from pettingzoo.test import api_test, max_cycles_test, parallel_api_test, parallel_seed_test

from envs import sumo_ant_v0


def test_parallel_api():
    parallel_api_test(sumo_ant_v0.parallel_env(), num_cycles=1000)


def test_aec_api():
    api_test(sumo_ant_v0.env(), num_cycles=1000)


def test_max_cycles():
    max_cycles_test(sumo_ant_v0)


def test_parallel_seed():
    parallel_seed_test(sumo_ant_v0.parallel_env)


def test_spaces_are_stable_and_as_specified():
    env = sumo_ant_v0.parallel_env()
    assert env.possible_agents == ["ant_0", "ant_1"]
    for agent in env.possible_agents:
        obs_space, act_space = env.observation_space(agent), env.action_space(agent)
        assert obs_space is env.observation_space(agent)
        assert act_space is env.action_space(agent)
        assert obs_space.shape == (120,) and obs_space.dtype == np.float64
        assert np.all(obs_space.low == -np.inf) and np.all(obs_space.high == np.inf)
        assert act_space.shape == (8,)
        assert np.all(act_space.low == -1.0) and np.all(act_space.high == 1.0)
    with pytest.raises(KeyError, match="ant_7"):
        env.observation_space("ant_7")
    assert env.metadata["render_fps"] == 20
    assert "rgb_array" in env.metadata["render_modes"]


def test_observations_match_their_space():
    env = sumo_ant_v0.parallel_env()
    observations, infos = env.reset(seed=0)
    assert set(infos) == {"ant_0", "ant_1"}
    for agent, obs in observations.items():
        assert obs.dtype == np.float64
        assert env.observation_space(agent).contains(obs)


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        ({"max_cycles": 0}, ValueError, "max_cycles"),
        ({"max_cycles": 2.5}, TypeError, "max_cycles"),
        ({"max_cycles": True}, TypeError, "max_cycles"),
        ({"win_reward": float("nan")}, ValueError, "win_reward"),
        ({"draw_reward": "a lot"}, TypeError, "draw_reward"),
        ({"fall_z_offset": float("inf")}, ValueError, "fall_z_offset"),
        ({"render_mode": "human"}, ValueError, "render_mode"),
        ({"render_width": 0}, ValueError, "render_width"),
        ({"colour": "red"}, TypeError, "colour"),
    ],
)
def test_bad_arguments_are_refused_by_name(kwargs, error, match):
    with pytest.raises(error, match=match):
        sumo_ant_v0.parallel_env(**kwargs)


def test_step_needs_an_action_for_each_agent():
    env = sumo_ant_v0.parallel_env()
    with pytest.raises(RuntimeError, match="reset"):
        env.step({"ant_0": np.zeros(8), "ant_1": np.zeros(8)})
    env.reset(seed=0)
    with pytest.raises(KeyError, match="ant_1"):
        env.step({"ant_0": np.zeros(8)})
    with pytest.raises(ValueError, match=r"shape \(8,\)"):
        env.step({"ant_0": np.zeros(7), "ant_1": np.zeros(8)})


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_actions_raise_before_anything_moves(bad):
    env = sumo_ant_v0.parallel_env()
    env.reset(seed=0)
    before = env.data.qpos.copy(), env.data.qvel.copy(), env.data.time, env.num_steps
    action = np.zeros(8)
    action[3] = bad
    with pytest.raises(ValueError, match="not finite"):
        env.step({"ant_0": np.zeros(8), "ant_1": action})
    assert np.array_equal(env.data.qpos, before[0]) and np.array_equal(env.data.qvel, before[1])
    assert env.data.time == before[2] and env.num_steps == before[3]


@pytest.mark.parametrize(
    "bad, named",
    [
        (np.full(8, 1 + 1j), "complex128"),
        (["1"] * 8, "<U1"),
        (np.ones(8, dtype=bool), "bool"),
        ([object()] * 8, "object"),
    ],
)
def test_actions_that_are_not_real_numbers_are_refused_not_converted(bad, named):
    env = sumo_ant_v0.parallel_env()
    env.reset(seed=0)
    with pytest.raises(ValueError, match=f"the action of ant_1 must be real numbers, got {named}"):
        env.step({"ant_0": np.zeros(8), "ant_1": bad})
    assert env.num_steps == 0
    with pytest.raises(ValueError, match="actions must be real numbers, got complex128"):
        env._games.step(np.full((1, 2, 8), 1j))
    env.step({"ant_0": np.zeros(8, dtype=np.float32), "ant_1": np.zeros(8, dtype=np.int64)})  # any real numbers


def test_non_physical_action_magnitudes_are_refused_before_anything_moves():
    env = sumo_ant_v0.parallel_env()
    env.reset(seed=0)
    before = env.data.qpos.copy(), env.num_steps
    action = np.zeros(8)
    action[5] = 1e200  # its control cost would be -inf
    with pytest.raises(ValueError, match=r"agent 1 in game 0 is not physical: motor 5 = 1e\+200"):
        env.step({"ant_0": np.zeros(8), "ant_1": action})
    assert np.array_equal(env.data.qpos, before[0]) and env.num_steps == before[1]
    *_, infos = env.step({"ant_0": np.full(8, 1000.0), "ant_1": np.zeros(8)})  # the bound itself is allowed
    assert np.isfinite(infos["ant_0"]["ctrl_reward"])


def test_out_of_range_actions_are_clamped_but_cost_as_given():
    clamped, raw = sumo_ant_v0.parallel_env(), sumo_ant_v0.parallel_env()
    clamped.reset(seed=5)
    raw.reset(seed=5)
    big = np.array([5.0, -3.0, 1.0, 2.0, -1.0, 0.5, 9.0, -9.0])
    o1, *_, i1 = clamped.step({"ant_0": np.clip(big, -1, 1), "ant_1": np.zeros(8)})
    o2, *_, i2 = raw.step({"ant_0": big, "ant_1": np.zeros(8)})
    assert np.array_equal(o1["ant_0"], o2["ant_0"])  # same physics: MuJoCo clamped
    assert i2["ant_0"]["ctrl_reward"] == pytest.approx(-0.1 * np.sum(big**2))
    assert i1["ant_0"]["ctrl_reward"] == pytest.approx(-0.1 * np.sum(np.clip(big, -1, 1) ** 2))


def test_render_gives_frames_that_show_the_scene():
    env = sumo_ant_v0.parallel_env(render_mode="rgb_array", render_width=160, render_height=120)
    env.reset(seed=0)
    first = env.render()
    assert first.shape == (120, 160, 3) and first.dtype == np.uint8
    assert first.std() > 10  # not a blank frame
    for _ in range(10):
        env.step({agent: np.ones(8) for agent in env.agents})
    assert not np.array_equal(env.render(), first)  # the ants moved
    env.close()


def test_render_without_mode_returns_none():
    env = sumo_ant_v0.parallel_env()
    env.reset(seed=0)
    with pytest.warns(UserWarning):
        assert env.render() is None
