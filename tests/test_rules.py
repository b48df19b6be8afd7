"""The rules of envs/game.py give the same results on NumPy (the C backend) and torch (the Warp backend)."""

import math

import numpy as np
import pytest
import torch

from envs import game, scene
from envs.game import FALL_Z, GameConfig, Outcome


def _inputs(seed: int, games: int = 64):
    """Step inputs that reach every rule: torsos inside, on and past the border, fallen, at the step limit."""
    rng = np.random.default_rng(seed)
    xy_before = rng.uniform(-2.3, 2.3, size=(games, 2, 2))
    xy = xy_before + rng.normal(0.0, 0.05, size=xy_before.shape)
    xy[:8, 0, 0] = scene.OUT_OF_BOUNDS  # exactly on the line: out
    xy[8:16, 1, 1] = -scene.OUT_OF_BOUNDS + 1e-9  # just inside
    xy[16:20] = xy_before[16:20]  # standing still: no move reward
    torso_z = rng.uniform(0.0, 1.0, size=(games, 2))
    torso_z[20:24, 0] = FALL_Z
    actions = rng.uniform(-2.0, 2.0, size=(games, 2, 8))
    steps = rng.integers(1, 12, size=games)
    unstable = rng.random(games) < 0.1
    return actions, xy_before, xy, torso_z, steps, unstable


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_judge_is_the_same_on_numpy_and_torch(seed):
    config = GameConfig(max_cycles=10, draw_reward=-1500.0)
    inputs = _inputs(seed)
    on_numpy = game.judge(config, *inputs)
    on_torch = game.judge(config, *(torch.as_tensor(x) for x in inputs))
    assert isinstance(on_torch.outcome, torch.Tensor) and on_torch.outcome.dtype == torch.int8
    np.testing.assert_array_equal(on_torch.outcome.numpy(), on_numpy.outcome)
    codes = set(np.unique(on_numpy.outcome).tolist())
    assert codes == {int(o) for o in Outcome}, codes  # every outcome was reached
    np.testing.assert_allclose(on_torch.main.numpy(), on_numpy.main, rtol=0, atol=0)
    np.testing.assert_allclose(on_torch.shaping.numpy(), on_numpy.shaping, rtol=1e-12, atol=1e-12)
    for name in game.SHAPING_TERMS:
        np.testing.assert_allclose(
            on_torch.shaping_terms[name].numpy(), on_numpy.shaping_terms[name], rtol=1e-12, atol=1e-12
        )
    # float32, as the Warp backend computes: the same outcomes, rewards to float32 precision
    in_float32 = game.judge(
        config, *(torch.as_tensor(x).to(torch.float32) if x.dtype == np.float64 else torch.as_tensor(x) for x in inputs)
    )
    inside = np.abs(np.abs(inputs[2]).max(axis=-1) - scene.OUT_OF_BOUNDS) > 1e-6  # not on the line
    np.testing.assert_array_equal(in_float32.outcome.numpy()[inside.all(axis=1)], on_numpy.outcome[inside.all(axis=1)])
    np.testing.assert_allclose(in_float32.shaping.numpy(), on_numpy.shaping, rtol=1e-5, atol=1e-4)


def test_judge_follows_the_written_rules():
    config = GameConfig(max_cycles=5)
    actions = np.zeros((3, 2, 8))
    actions[0, 0, 0] = 1.0
    xy_before = np.array([[[1.0, 0.0], [-1.0, 0.0]]] * 3)
    xy = xy_before.copy()
    xy[0, 0, 0] = 0.9  # ant 0 moved 0.1 towards ant 1
    xy[1, 1, 0] = -2.2  # game 1: ant 1 out
    torso_z = np.full((3, 2), 0.75)
    steps = np.array([1, 1, 5])  # game 2: the step limit
    judged = game.judge(config, actions, xy_before, xy, torso_z, steps, np.zeros(3, dtype=bool))
    assert judged.shaping_terms["ctrl_reward"][0, 0] == pytest.approx(-0.1)
    assert judged.shaping_terms["push_opp_reward"][0, 0] == pytest.approx(-10 * math.exp(-1.0))
    assert judged.shaping_terms["move_to_opp_reward"][0, 0] == pytest.approx(0.1 * 0.1 / scene.CONTROL_DT)
    assert judged.outcome.tolist() == [[0, 0], [Outcome.WIN, Outcome.LOSS], [Outcome.DRAW, Outcome.DRAW]]
    assert judged.main.tolist() == [[0, 0], [2000, -2000], [-1000, -1000]]


def test_observe_and_start_positions_are_the_same_on_numpy_and_torch():
    model = scene.compile_scene()
    rng = np.random.default_rng(3)
    state = rng.normal(0.0, 80.0, size=(5, model.nq + model.nv + 6 * model.nbody))
    index, offset = game.observation_index(model), game.observation_offset(GameConfig(fall_z_offset=-0.5))
    on_numpy = game.observe(state, index, offset)
    on_torch = game.observe(torch.as_tensor(state), torch.as_tensor(index), torch.as_tensor(offset))
    np.testing.assert_array_equal(on_torch.numpy(), on_numpy)
    assert on_numpy.shape == (5, 2, game.OBS_SIZE) and (on_numpy[:, :, 29:107] <= game.FORCE_CLIP).all()

    torso = game.torso_columns(model).tolist()
    phi = rng.uniform(0, 2 * np.pi, size=4)
    noise = rng.uniform(-0.1, 0.1, size=(4, model.nq))
    qpos = game.start_qpos(model.qpos0, phi, noise, torso, 1.15)
    qpos_torch = game.start_qpos(
        torch.as_tensor(model.qpos0), torch.as_tensor(phi), torch.as_tensor(noise), torso, 1.15
    )
    np.testing.assert_allclose(qpos_torch.numpy(), qpos, rtol=0, atol=1e-15)
    for i, adr in enumerate(torso):
        expected = 1.15 * np.stack([np.cos(phi + i * np.pi), np.sin(phi + i * np.pi)], axis=1) + noise[:, adr : adr + 2]
        np.testing.assert_allclose(qpos[:, adr : adr + 2], expected, atol=1e-12)
        np.testing.assert_allclose(np.linalg.norm(qpos[:, adr + 3 : adr + 7], axis=1), 1.0, atol=1e-12)


def test_judge_decides_the_corner_cases_as_written():
    """A fall at the step limit still decides the game; a fall on both sides draws; an unstable game has no
    result and no reward even where an ant fell or stepped out."""
    config = GameConfig(max_cycles=5)
    xy = np.array([[[1.0, 0.0], [-1.0, 0.0]]] * 4)
    xy[3, 1, 1] = scene.OUT_OF_BOUNDS  # game 3: ant 1 steps out, but the game is unstable
    torso_z = np.full((4, 2), 0.75)
    torso_z[0, 1] = torso_z[1, :] = torso_z[2, 0] = FALL_Z - 0.01  # 0: ant 1 fell; 1: both; 2: ant 0
    steps = np.array([5, 2, 5, 2])  # games 0 and 2 at the step limit
    unstable = np.array([False, False, False, True])
    judged = game.judge(config, np.zeros((4, 2, 8)), xy, xy, torso_z, steps, unstable)
    W, L, D, U = Outcome.WIN, Outcome.LOSS, Outcome.DRAW, Outcome.UNSTABLE
    assert judged.outcome.tolist() == [[W, L], [D, D], [L, W], [U, U]]
    assert judged.main.tolist() == [[2000, -2000], [-1000, -1000], [-2000, 2000], [0, 0]]
    assert judged.main.dtype == np.float64 and judged.outcome.dtype == np.int8
    assert judged.shaping[3].tolist() == [0.0, 0.0]


def test_a_win_without_contact_pays_the_winner_the_draw_reward():
    """``win_needs_contact`` (Bansal et al.'s rule): the winner is paid only if the ants touched; the outcome and the
    loser's reward are unchanged, and without the rule a win pays whatever happened."""
    xy = np.array([[[1.0, 0.0], [-1.0, 0.0]]] * 4)
    xy[:2, 1, 0] = -scene.OUT_OF_BOUNDS  # games 0 and 1: ant 1 steps out
    xy[2, 0, 0] = scene.OUT_OF_BOUNDS  # game 2: ant 0 steps out
    torso_z, steps, unstable = np.full((4, 2), 0.75), np.array([3, 3, 3, 5]), np.zeros(4, dtype=bool)
    touched = np.array([True, False, False, False])  # game 3 is a draw at the step limit
    rules = GameConfig(max_cycles=5, draw_reward=-1500.0, win_needs_contact=True)
    judged = game.judge(rules, np.zeros((4, 2, 8)), xy, xy, torso_z, steps, unstable, touched)
    W, L, D = Outcome.WIN, Outcome.LOSS, Outcome.DRAW
    assert judged.outcome.tolist() == [[W, L], [W, L], [L, W], [D, D]]
    assert judged.main.tolist() == [[2000, -2000], [-1500, -2000], [-2000, -1500], [-1500, -1500]]
    on_torch = game.judge(
        rules,
        *(torch.as_tensor(x) for x in (np.zeros((4, 2, 8)), xy, xy, torso_z, steps)),
        torch.as_tensor(unstable),
        torch.as_tensor(touched),
    )
    np.testing.assert_array_equal(on_torch.main.numpy(), judged.main)
    plain = game.judge(
        GameConfig(max_cycles=5, draw_reward=-1500.0), np.zeros((4, 2, 8)), xy, xy, torso_z, steps, unstable, touched
    )
    assert plain.main.tolist() == [[2000, -2000], [2000, -2000], [-2000, 2000], [-1500, -1500]]
    with pytest.raises(ValueError, match="touched"):
        game.judge(rules, np.zeros((4, 2, 8)), xy, xy, torso_z, steps, unstable)


def _touching_by_name(model, data) -> bool:
    """Whether two geoms of different ants are in contact, by the bodies' names (not the bit table)."""
    owner = [model.body(model.geom_bodyid[g]).name.split("/")[0] for g in range(model.ngeom)]
    pairs = {tuple(sorted((owner[c.geom1], owner[c.geom2]))) for c in data.contact}
    return ("ant0", "ant1") in pairs


def test_the_games_track_whether_the_ants_have_touched_and_a_saved_state_keeps_it():
    rules = GameConfig(max_cycles=60, win_needs_contact=True, start_radius=0.6)
    games = game.SumoAntGames(8, rules)
    rng = np.random.default_rng(1)
    for m in range(8):
        games.reset_game(m, rng)
    assert not games.touched.any()
    seen = np.zeros(8, dtype=bool)  # touched since the reset, by the names of the contacts' bodies
    saved = None
    for t in range(40):
        result = games.step(rng.uniform(-1, 1, size=(8, 2, 8)))
        seen |= [_touching_by_name(games.model, d) for d in games.datas]
        np.testing.assert_array_equal(result.touched, seen)
        if t == 10:
            saved = games.get_state()
        for m in np.flatnonzero(result.terminated):
            games.reset_game(m, rng)
            seen[m] = False
    assert 0 < seen.sum() and saved["touched"].any()  # close starts touch; the rule saw it
    again = game.SumoAntGames(8, rules)
    again.set_state(saved)
    np.testing.assert_array_equal(again.touched, saved["touched"])
    far = game.SumoAntGames(4, GameConfig(win_needs_contact=True))  # the rules' start, standing: no contact
    for m in range(4):
        far.reset_game(m, rng)
    for _ in range(20):
        result = far.step(np.zeros((4, 2, 8)))
    assert not result.touched.any()
    assert game.SumoAntGames(2).step(np.zeros((2, 2, 8))).touched is None  # not tracked without the rule
