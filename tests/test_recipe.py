"""The learning recipe's options: opponent sampling, dense shaping, egocentric features, the fall rule.

Each option changes what the learner is paid, whom it meets or what it sees; the defaults stay
the paper's, and a run with the options resumes exactly.
"""

import dataclasses
import math
import os
import subprocess
import sys

import mujoco
import numpy as np
import pytest
import torch
from test_train import cascade_arrays

from agent.features import egocentric, input_size, policy_input, time_left, to_body_frame
from agent.opponents import Still
from envs.game import OPPONENT_XY, OWN_XY, Outcome
from envs.scene import OUT_OF_BOUNDS
from envs.vector import SumoAntVectorEnv
from league.match import PlayerSpec, load_policy, play_match
from league.results import results_table
from league.store import LeagueStore
from league.study import keep
from league.tournament import TournamentError, plan_vs_history, plan_vs_reference
from selfplay.config import OPPONENT_KINDS, TrainConfig, opponent_mixture, parse_args, parse_opponents
from selfplay.opponent_draw import HISTORY_SCORE_RATE, OpponentDraw
from selfplay.presets import SETTINGS, preset
from selfplay.rollout import EpisodeStats, RolloutWorker, shaping_alpha
from selfplay.shaping import DENSE_TERMS, DenseWeights, approach_potential_term, dense_terms
from selfplay.trainer import Trainer

RECIPE = dict(
    shaping="dense", features="egocentric", fall_z_offset=-0.5, opponents="latest=0.4,history=0.2,still=0.2,random=0.2"
)


def small_config(tmp_path, **overrides) -> TrainConfig:
    values = dict(
        num_envs=4,
        horizon=64,
        minibatches=4,
        epochs=1,
        save_every=1,
        quiet=True,
        total_steps=4 * 256,
        max_cycles=40,
        league=str(tmp_path),
        seed=5,
        **RECIPE,
    )
    values.update(overrides)
    return preset("pc").replace(**values).validate()


# --- configuration ------------------------------------------------------------------------------
def test_opponent_mixtures_are_parsed_and_normalised():
    assert parse_opponents("latest=1") == {"latest": 1.0}
    assert parse_opponents("latest=3, still=1,random=0") == {"latest": 0.75, "still": 0.25}
    for bad in ("latest", "best=1", "latest=1,latest=2", "still=-1", "still=0", "random=x", "still=inf"):
        with pytest.raises(ValueError):
            parse_opponents(bad)


@pytest.mark.parametrize(
    "argv, named",
    [
        (["--opponents", "champion=1"], "--opponents"),
        (["--shaping", "sparse"], "--shaping"),
        (["--features", "pixels"], "--features"),
        (["--opponents", "still=1", "--learn-from", "both"], "--learn-from"),
        (["--approach-coef", "inf"], "--approach-coef"),
        (["--fall-z-offset", "nan"], "--fall-z-offset"),
        (["--loss-penalty", "-1"], "--loss-penalty"),
        (["--loss-penalty", "inf"], "--loss-penalty"),
        (["--approach-potential", "-5"], "--approach-potential"),
        (["--approach-potential", "nan"], "--approach-potential"),
        (["--settings", "fastest"], "--settings"),
        (["--opponents-late", "best=1", "--opponents-late-steps", "10"], "--opponents-late"),
        (["--opponents-late", "still=1"], "--opponents-late-steps"),
        (["--opponents-late-steps", "100"], "--opponents-late-steps"),
        (["--history-weighting", "pfsp"], "--history-weighting"),
        (
            ["--zero-sum-shaping"],
            "--zero-sum-shaping",
        ),  # the paper's robosumo shaping has no opponent's terms  # the paper's latest=1 draws no history
        (["--opponents", "still=1,history=1", "--history-weighting", "hardest"], "--history-weighting"),
        (["--opponents-late", "still=1", "--opponents-late-steps", "9", "--learn-from", "both"], "--learn-from"),
    ],
)
def test_bad_recipe_flags_are_refused_with_a_message_naming_them(argv, named, capsys):
    with pytest.raises(SystemExit) as exit_info:
        parse_args(["--local"] + argv)
    assert exit_info.value.code == 2
    assert named in capsys.readouterr().err


def test_defaults_are_the_papers_and_the_fast_preset_applies_under_flags():
    paper, _ = parse_args(["--local"])
    recipe = paper.recipe
    assert (recipe.shaping, recipe.opponents, recipe.features, recipe.fall_z_offset) == (
        "robosumo",
        {"latest": 1.0},
        "raw",
        0.0,
    )
    fast, _ = parse_args(["--local", "--settings", "fast", "--algo", "clip", "--horizon", "256"])
    assert fast.algo.algo == "clip" and fast.algo.num_policies == 1 and fast.recipe.horizon == 256  # the flag wins
    assert fast.replace(horizon=128) == preset("clip", "fast")  # every other field: the preset's
    assert set(SETTINGS) == {"paper", "small-budget", "fast", "selfplay"}


def test_the_selfplay_preset_meets_no_scripted_opponent_and_ends_on_the_main_reward():
    config, _ = parse_args(["--local", "--settings", "selfplay"])
    assert config.recipe.drawn_opponents() == {"latest", "history"}
    assert (
        config.recipe.value_streams == "split"
        and config.recipe.features == "egocentric"
        and config.recipe.dense.zero_sum_shaping
    )
    assert (
        shaping_alpha(int(0.8 * config.run.total_steps), config.run.total_steps, config.recipe.shaping_fraction) == 0.0
    )


# --- opponents ----------------------------------------------------------------------------------
def test_opponents_are_drawn_by_their_weights_and_history_needs_a_pool():
    mixture = {"latest": 0.4, "history": 0.3, "still": 0.2, "random": 0.1}
    draw = OpponentDraw(mixture, 8000, seed=1)
    draw.draw(range(8000), pool_size=3)
    counts = np.bincount(draw.kind, minlength=4) / 8000
    for kind, p in mixture.items():
        assert abs(counts[OPPONENT_KINDS.index(kind)] - p) < 0.02, kind
    history = draw.kind == OPPONENT_KINDS.index("history")
    assert set(np.unique(draw.index[history])) == {0, 1, 2} and np.all(draw.index[~history] == -1)
    empty = OpponentDraw({"history": 1.0}, 10, seed=1)
    empty.draw(range(10), pool_size=0)
    assert np.all(empty.kind == OPPONENT_KINDS.index("latest"))  # nothing stored yet: the current policy
    only_latest = OpponentDraw({"latest": 1.0}, 4, seed=1)
    state = only_latest.rng.bit_generator.state
    only_latest.draw(range(4), pool_size=5)
    assert only_latest.rng.bit_generator.state == state  # the paper's setting consumes no randomness


def test_pfsp_sends_the_history_games_to_the_snapshots_not_yet_beaten():
    draw = OpponentDraw({"history": 1.0}, 8000, seed=2, history_weighting="pfsp")
    draw.record(0, 1.0)
    assert draw.history_score.tolist() == [pytest.approx(0.5 + HISTORY_SCORE_RATE * 0.5)]  # the running score
    for _ in range(200):
        draw.record(0, 1.0)  # always beaten
        draw.record(1, 0.0)  # never beaten
    probabilities = draw.history_probabilities(3)  # snapshot 2: new to the pool, at the prior
    assert probabilities.sum() == pytest.approx(1.0)
    assert probabilities[1] > probabilities[2] > probabilities[0] > 0  # unbeaten, untried, beaten (still drawn)
    draw.draw(range(8000), pool_size=3)
    counts = np.bincount(draw.index, minlength=3) / 8000
    np.testing.assert_allclose(counts, probabilities, atol=0.02)
    assert counts[1] > counts[2] > counts[0] > 0  # the unbeaten most, the beaten still now and then
    uniform = OpponentDraw({"history": 1.0}, 8000, seed=2)
    uniform.record(0, 1.0)  # scores kept, draws unchanged by them
    np.testing.assert_allclose(uniform.history_probabilities(3), 1 / 3)
    uniform.draw(range(8000), pool_size=3)
    np.testing.assert_allclose(np.bincount(uniform.index, minlength=3) / 8000, 1 / 3, atol=0.02)


def test_a_collection_keeps_a_running_score_against_each_snapshot_it_meets(tmp_path):
    config = small_config(tmp_path, max_cycles=10, opponents="history=1", history_weighting="pfsp")
    worker = RolloutWorker(config, 0, 0, 4)
    for _ in range(3):
        worker.add_opponent(worker.policy.state_dict())
    opponents = worker.collector.opponents
    opponents.history_score = np.ones(3)  # as if every snapshot had been beaten each time
    _, stats = worker.collect(None, 0)
    history = stats.by_opponent["history"]
    assert history[0] > 0 and history[1] < history[0]  # games ended against the pool, not all won
    scores = opponents.history_score
    assert len(scores) == 3 and np.any(scores < 1.0) and np.all((0 <= scores) & (scores <= 1))
    assert stats.summary()["vs_history_hardest_score"] == scores.min()  # TensorBoard's opponents/history_hardest_score
    other = EpisodeStats(history_hardest=0.125)
    assert stats.merge(other).history_hardest == 0.125 and other.merge(stats).history_hardest == 0.125
    assert EpisodeStats().merge(stats).history_hardest == scores.min()  # a worker without a pool: NaN, ignored
    assert "vs_history_hardest_score" not in EpisodeStats().summary()


def test_the_progress_line_and_tensorboard_show_the_hardest_past_self(tmp_path):
    from selfplay.train import progress_line
    from selfplay.trainer import report_scalars

    config = small_config(tmp_path, opponents="history=0.5,latest=0.5", history_weighting="pfsp")
    trainer, reports = Trainer(config), []
    trainer.run(stop_after=2, on_update=lambda report, path: reports.append(report))
    trainer.close()
    assert "hardest past self" not in progress_line(reports[0], config)  # no snapshot in the pool yet
    hardest = trainer.sampler.worker.collector.opponents.scores(1).min()
    assert f"hardest past self {hardest:.2f}" in progress_line(reports[1], config)
    assert report_scalars(reports[1], config.recipe.batch_steps)["opponents/history_hardest_score"] == hardest


def test_the_opponent_mixture_moves_linearly_to_the_late_one_and_stays():
    early, late = {"still": 1.0}, {"history": 0.5, "latest": 0.5}
    assert opponent_mixture(early, late, 1000, 0) == {"still": 1.0, "history": 0.0, "latest": 0.0}
    assert opponent_mixture(early, late, 1000, 250) == pytest.approx({"still": 0.75, "history": 0.125, "latest": 0.125})
    assert opponent_mixture(early, late, 1000, 5000) == {"still": 0.0, "history": 0.5, "latest": 0.5}
    assert opponent_mixture(early, {}, 0, 5000) == early
    draw = OpponentDraw(early, 8000, seed=1, late=late, late_steps=1000)
    for step, expected in ((0, early), (500, {"still": 0.5, "history": 0.25, "latest": 0.25}), (1000, late)):
        draw.draw(range(8000), pool_size=3, step=step)
        counts = np.bincount(draw.kind, minlength=len(OPPONENT_KINDS)) / 8000
        for kind in OPPONENT_KINDS:
            assert abs(counts[OPPONENT_KINDS.index(kind)] - expected.get(kind, 0.0)) < 0.02, (step, kind)
    mixture = {"latest": 0.4, "still": 0.6}  # without a late mixture: the same draws as before it existed
    plain, scheduled = OpponentDraw(mixture, 50, seed=3), OpponentDraw(mixture, 50, seed=3, late={}, late_steps=0)
    plain.draw(range(50), 2)
    scheduled.draw(range(50), 2, step=10**6)
    assert np.array_equal(plain.kind, scheduled.kind)


def test_games_started_later_draw_from_the_late_mixture(tmp_path):
    config = small_config(
        tmp_path, opponents="still=1", opponents_late="random=1", opponents_late_steps=1000, max_cycles=5
    )
    worker = RolloutWorker(config, 0, 0, 4)
    opponents = worker.collector.opponents
    assert np.all(opponents.kind == OPPONENT_KINDS.index("still"))  # drawn at step 0
    _, stats = worker.collect(None, 1000)  # every game ends within 5 steps and draws again, past step 1000
    assert stats.by_opponent["still"][0] > 0 and np.all(opponents.kind == OPPONENT_KINDS.index("random"))
    assert config.replace(opponents_late="history=1").recipe.drawn_opponents() == {
        "still",
        "history",
    }


def test_each_kind_of_opponent_plays_seat_1(tmp_path):
    config = small_config(tmp_path)
    worker = RolloutWorker(config, 0, 0, 5)
    other = RolloutWorker(small_config(tmp_path, seed=9), 0, 0, 4)
    worker.add_opponent(other.policy.state_dict())
    collector = worker.collector
    collector.opponents.kind[:] = [OPPONENT_KINDS.index(k) for k in OPPONENT_KINDS]
    collector.opponents.index[:] = [-1, 0, -1, -1, 0]
    inputs = policy_input(collector.obs, config.recipe.features)
    latest = np.full((5, 2, 8), 0.3)
    action = latest.copy()
    generator = torch.Generator().manual_seed(0)
    collector.opponent_actions(action, inputs, generator)
    np.testing.assert_array_equal(action[:, 0], latest[:, 0])  # seat 0 is always the learner
    np.testing.assert_array_equal(action[0, 1], latest[0, 1])  # latest: the current policy's action
    # the pool draws the noise of both of its games at once, the mean-playing one's too (unused)
    expected = other.policy.sample(inputs[[1, 4], 1], torch.Generator().manual_seed(0))[0].numpy()[0]
    np.testing.assert_allclose(action[1, 1], expected, rtol=1e-5, atol=1e-6)  # history: the stored policy, sampled
    assert np.all(action[2, 1] == 0.0)  # still
    assert np.all(np.abs(action[3, 1]) <= 1.0) and not np.allclose(action[3, 1], 0.3)  # random
    mean = other.policy.act(collector.obs[[4], 1], deterministic=True)[0]
    np.testing.assert_allclose(action[4, 1], mean, rtol=1e-5, atol=1e-6)  # history-mean: the stored policy's mean


def test_a_collection_meets_every_kind_and_reports_scores_per_kind(tmp_path):
    config = small_config(tmp_path, max_cycles=10, opponents="latest=1,history=1,still=1,random=1,history-mean=1")
    worker = RolloutWorker(config, 0, 0, 4)
    worker.add_opponent(worker.policy.state_dict())
    batch, stats = worker.collect(None, 0)
    assert set(stats.by_opponent) == set(OPPONENT_KINDS)
    assert sum(c[0] for c in stats.by_opponent.values()) == stats.games
    for games, wins, draws, losses in stats.by_opponent.values():
        assert games >= wins + draws + losses  # the rest: games MuJoCo reset as unstable
    summary = stats.summary()
    for kind in OPPONENT_KINDS:
        assert 0 <= summary[f"vs_{kind}_score"] <= 1 and summary[f"vs_{kind}_games"] > 0
    for name in DENSE_TERMS:
        assert f"shaping_{name}" in summary
    assert batch.obs.shape == (64, 4, input_size("egocentric"))


# --- dense shaping ------------------------------------------------------------------------------
def test_dense_terms_match_their_formulas_on_a_constructed_step():
    w = DenseWeights(approach=20.0, push=10.0, alive=1.0, ctrl=0.1, centre=2.0, loss=50.0)
    before = np.zeros((1, 2, 120))
    after = np.zeros((1, 2, 120))
    before[0, 0, OWN_XY], before[0, 0, OPPONENT_XY] = (0.0, 0.0), (1.0, 0.0)
    after[0, 0, OWN_XY], after[0, 0, OPPONENT_XY] = (0.1, 0.05), (1.2, 0.0)
    before[0, 1, OWN_XY], before[0, 1, OPPONENT_XY] = (1.0, 0.0), (0.0, 0.0)
    after[0, 1, OWN_XY], after[0, 1, OPPONENT_XY] = (1.2, 0.0), (0.1, 0.05)
    actions = np.zeros((1, 2, 8))
    actions[0, 0, 0], actions[0, 0, 1] = 2.0, -0.5  # clamped to 1 before the cost
    outcome = np.array([[Outcome.WIN, Outcome.LOSS]])
    terms = dense_terms(w, before, after, actions, outcome, np.array([100]), 500)
    assert terms["approach"][0, 0] == pytest.approx(20.0 * 0.1)
    assert terms["approach"][0, 1] == pytest.approx(20.0 * -0.2)  # seat 1 was pushed away from seat 0
    assert terms["push"][0, 0] == pytest.approx(10.0 * 0.2)
    assert terms["push"][0, 1] == pytest.approx(10.0 * 0.1)  # its opponent moved from the centre to 0.1
    assert terms["alive"][0, 0] == pytest.approx(1.0 + 400.0) and terms["alive"][0, 1] == 0.0
    assert terms["ctrl"][0, 0] == pytest.approx(-0.1 * (1.0 + 0.25)) and terms["ctrl"][0, 1] == 0.0
    assert terms["centre"][0, 0] == pytest.approx(-2.0 * 0.1) and terms["centre"][0, 1] == pytest.approx(-2.0 * 1.2)
    assert terms["loss"][0, 0] == 0.0 and terms["loss"][0, 1] == -50.0  # paid by the loser only
    zero_sum = dense_terms(dataclasses.replace(w, zero_sum=True), before, after, actions, outcome, np.array([100]), 500)
    assert zero_sum["approach"][0, 0] == pytest.approx(20.0 * (0.1 + 0.2))  # own minus the opponent's
    assert zero_sum["push"][0, 1] == pytest.approx(10.0 * (0.1 - 0.2))
    assert zero_sum["alive"][0, 0] == pytest.approx(401.0) and zero_sum["loss"][0, 0] == pytest.approx(50.0)
    for name in ("approach", "push", "alive", "loss"):
        assert zero_sum[name].sum() == pytest.approx(0.0)  # what one seat gains the other loses
    for name in ("ctrl", "centre"):
        np.testing.assert_array_equal(zero_sum[name], terms[name])  # still the agent's own
    torch_terms = dense_terms(
        dataclasses.replace(w, zero_sum=True),
        *(torch.from_numpy(a) for a in (before, after, actions, outcome, np.array([100]))),
        500,
    )
    for name, value in zero_sum.items():
        np.testing.assert_allclose(torch_terms[name].numpy(), value)  # the same on a device


def test_dense_terms_match_their_formulas_on_recorded_states():
    """Recorded random games, each term recomputed game by game with scalar arithmetic."""
    w = DenseWeights(approach=3.0, push=5.0, alive=0.5, ctrl=0.2, centre=0.7, loss=4.0)
    env = SumoAntVectorEnv(3, max_cycles=30, fall_z_offset=-0.5)
    obs = env.reset(seed=11)
    rng = np.random.default_rng(0)
    losses = 0
    for _ in range(60):
        actions = rng.normal(0, 1.5, (3, 2, 8))
        step = env.step(actions)
        terms = dense_terms(w, obs, step.final_obs, actions, step.outcome, step.episode_length, 30)
        for m in range(3):
            for seat in range(2):
                b, a = obs[m, seat], step.final_obs[m, seat]
                dx, dy = b[107] - b[0], b[108] - b[1]
                norm = math.hypot(dx, dy)
                approach = w.approach * ((a[0] - b[0]) * dx + (a[1] - b[1]) * dy) / norm
                push = w.push * (max(abs(a[107]), abs(a[108])) - max(abs(b[107]), abs(b[108])))
                outcome = step.outcome[m, seat]
                alive = (
                    0.0
                    if outcome == Outcome.LOSS
                    else w.alive * (1 + (30 - step.episode_length[m] if outcome == Outcome.WIN else 0))
                )
                ctrl = -w.ctrl * sum(min(1.0, max(-1.0, x)) ** 2 for x in actions[m, seat])
                centre = -w.centre * max(abs(a[0]), abs(a[1]))
                loss = -w.loss if outcome == Outcome.LOSS else 0.0
                losses += outcome == Outcome.LOSS
                for name, value in dict(
                    approach=approach, push=push, alive=alive, ctrl=ctrl, centre=centre, loss=loss
                ).items():
                    assert terms[name][m, seat] == pytest.approx(value, abs=1e-9), name
        obs = step.obs
    assert losses > 0  # the loss term was met, not only its zeros


def test_a_dense_batch_pays_the_sum_of_the_dense_terms(tmp_path):
    config = small_config(tmp_path, opponents="latest=1", shaping_fraction=1.0, total_steps=100_000)
    batch, stats = RolloutWorker(config, 0, 0, 4).collect(None, 0)
    total = sum(stats.term_sums[name] for name in DENSE_TERMS)
    assert batch.shaping_rewards.sum() == pytest.approx(total)
    robosumo = small_config(tmp_path, opponents="latest=1", shaping="robosumo", run_id="r")
    _, plain = RolloutWorker(robosumo, 0, 0, 4).collect(None, 0)
    assert set(plain.term_sums) == {"ctrl_reward", "push_opp_reward", "move_to_opp_reward"}


def test_the_closing_term_sums_over_a_game_to_its_start_distance_whatever_is_played():
    """Potential-based: each game's discounted sum of coef * (d - gamma * d') is coef * (its start distance), for
    every seat and every way the game went (played to its end with random actions, some games decided early)."""
    coef, gamma, games = 30.0, 0.97, 6
    env = SumoAntVectorEnv(games, max_cycles=40, fall_z_offset=-0.5, start_radius=0.8)
    obs = env.reset(seed=2)
    rng = np.random.default_rng(4)
    start = np.linalg.norm(obs[:, 0, OPPONENT_XY] - obs[:, 0, OWN_XY], axis=-1)
    total, discount, finished = np.zeros((games, 2)), np.ones(games), {}
    lengths = []
    while len(finished) < games:
        step = env.step(rng.uniform(-1, 1, size=(games, 2, 8)))
        term = approach_potential_term(coef, gamma, obs, step.final_obs, step.terminated)
        torch_term = approach_potential_term(
            coef, gamma, torch.as_tensor(obs), torch.as_tensor(step.final_obs), torch.as_tensor(step.terminated)
        )
        np.testing.assert_allclose(torch_term.numpy(), term, rtol=1e-12)
        np.testing.assert_array_equal(term[:, 0], term[:, 1])  # the distance is shared: both seats alike
        total += discount[:, None] * term
        discount *= gamma
        for m in np.flatnonzero(step.terminated):
            if m not in finished:
                finished[m] = total[m].copy()
                lengths.append(int(step.episode_length[m]))
        obs = step.obs
    for m, paid in finished.items():
        np.testing.assert_allclose(paid, coef * start[m], rtol=1e-9)
    assert min(lengths) < 40 <= max(lengths)  # decided games and games to the limit alike


def test_the_closing_term_is_paid_with_the_main_reward_and_logged(tmp_path):
    config = small_config(tmp_path, opponents="latest=1", approach_potential=40.0, gamma=0.99)
    plain = small_config(tmp_path, opponents="latest=1", run_id="plain")
    torch.manual_seed(0)  # both workers' initial policies alike
    batch, stats = RolloutWorker(config, 0, 0, 4).collect(None, 0)
    torch.manual_seed(0)
    without, plain_stats = RolloutWorker(plain, 0, 0, 4).collect(None, 0)
    assert "potential" in stats.term_sums and "potential" not in plain_stats.term_sums
    np.testing.assert_array_equal(batch.shaping_rewards, without.shaping_rewards)  # the same games, same shaping
    added = batch.main_rewards - without.main_rewards
    assert added.sum() == pytest.approx(stats.term_sums["potential"])
    assert stats.total_main_return == plain_stats.total_main_return  # the games' own results, as logged


# --- features -----------------------------------------------------------------------------------
def test_body_frame_rotation_agrees_with_mujoco():
    rng = np.random.default_rng(0)
    for _ in range(20):
        quat = rng.normal(size=4)
        quat /= np.linalg.norm(quat)
        vector = rng.normal(size=3)
        inverse, expected = np.zeros(4), np.zeros(3)
        mujoco.mju_negQuat(inverse, quat)
        mujoco.mju_rotVecQuat(expected, vector, inverse)
        np.testing.assert_allclose(to_body_frame(quat, vector), expected, atol=1e-12)


def test_egocentric_features_of_a_turned_ant():
    obs = np.zeros(120)
    obs[0:3] = (1.0, 0.5, 0.9)  # own torso
    yaw = math.pi / 2  # facing +y: the world's +x is on its right (body -y)
    obs[3:7] = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
    obs[15:18] = (0.0, 2.0, 0.0)  # moving along +y: forwards
    obs[107:110] = (2.0, 0.5, 0.9)  # opponent 1 m along world +x
    features = egocentric(obs)
    np.testing.assert_allclose(features[0:3], (0.0, -1.0, 0.0), atol=1e-12)
    np.testing.assert_allclose(features[3:6], (-0.5, 1.0, 0.0), atol=1e-12)
    np.testing.assert_allclose(features[6:9], (2.0, 0.0, 0.0), atol=1e-12)
    np.testing.assert_allclose(features[9:], (1.0, OUT_OF_BOUNDS - 1.0, OUT_OF_BOUNDS - 2.0), atol=1e-12)
    assert policy_input(np.zeros((3, 2, 120)), "egocentric").shape == (3, 2, 132)
    with pytest.raises(ValueError, match="120"):
        policy_input(np.zeros((3, 100)), "raw")


def test_the_timed_features_add_the_time_left_and_need_it():
    obs = np.random.default_rng(0).normal(size=(3, 2, 120))
    left = time_left(np.array([0, 250, 600]), 500)[:, None]  # (games, 1): one number a game, both seats
    np.testing.assert_allclose(left[:, 0], (1.0, 0.5, 0.0))  # clipped past the limit
    timed = policy_input(obs, "egocentric-timed", left)
    assert timed.shape == (3, 2, input_size("egocentric-timed")) == (3, 2, 133)
    np.testing.assert_array_equal(timed[..., :132], policy_input(obs, "egocentric"))
    np.testing.assert_allclose(timed[..., 132], [[1.0, 1.0], [0.5, 0.5], [0.0, 0.0]])
    on_torch = policy_input(
        torch.as_tensor(obs), "egocentric-timed", time_left(torch.tensor([0, 250, 600]), 500)[:, None]
    )
    np.testing.assert_allclose(on_torch.numpy(), timed, rtol=1e-6, atol=1e-6)
    with pytest.raises(ValueError, match="egocentric-timed"):
        policy_input(obs, "egocentric-timed")


def test_a_timed_run_sees_each_games_time_left_and_its_snapshots_play_with_it(tmp_path):
    config = small_config(tmp_path, features="egocentric-timed", max_cycles=10, total_steps=2 * 256)
    worker = RolloutWorker(config, 0, 0, 4)
    batch, _ = worker.collect(None, 0)
    time = np.asarray(batch.obs)[..., 132]  # (T, learnt-from seats)
    assert np.all(time[0] == 1.0)  # every game starts at step 0
    step = np.diff(time, axis=0)
    # a step later the time is a tenth less (a tenth of max_cycles 10), or the game ended and one began afresh
    assert np.all(np.isclose(step, -0.1, atol=1e-6) | np.isclose(time[1:], 1.0))
    assert np.isclose(time[1:], 1.0).any() and np.isclose(step, -0.1, atol=1e-6).any()
    np.testing.assert_allclose(  # where the collection stopped: the env's own step counts
        policy_input(worker.collector.obs, "egocentric-timed", worker.collector.games_time_left())[..., 132],
        np.repeat(1.0 - worker.collector.env.steps[:, None] / 10, 2, axis=1),
        atol=1e-6,
    )
    trainer = Trainer(config)
    trainer.run()
    trainer.close()
    policy = load_policy(LeagueStore(str(tmp_path)), config.run.run_id)
    assert policy.features == "egocentric-timed" and policy.cascade.obs_size == 133
    with pytest.raises(ValueError, match="time_left"):
        policy.act(np.zeros((5, 120)))
    late = policy.act(np.zeros((5, 120)), time_left=0.1)
    assert late.shape == (5, 8) and not np.allclose(late, policy.act(np.zeros((5, 120)), time_left=1.0))
    result = play_match(policy, Still(), games=2, max_steps=20)  # the match tells it the time
    assert result.wins + result.draws + result.losses + result.unstable == 2


# --- runs, resume, evaluation under the run's rules ----------------------------------------------
@pytest.mark.parametrize(
    "late",
    [
        {},
        dict(opponents="still=1", opponents_late="history=0.6,latest=0.2,random=0.2", opponents_late_steps=512),
        dict(opponents="history=0.8,latest=0.2", history_weighting="pfsp", max_cycles=12),
        dict(win_needs_contact=True, close_start_radius=0.6),
        dict(features="egocentric-timed", max_cycles=12),
    ],
    ids=["fixed", "late-mixture", "pfsp", "contact-wins", "timed"],
)
def test_resume_continues_exactly_with_opponents_and_dense_shaping(tmp_path, late):
    straight = Trainer(small_config(tmp_path / "straight", **late))
    straight.run()
    split = Trainer(small_config(tmp_path / "split", **late))
    split.run(stop_after=2)
    assert len(split.sampler.worker.collector.pool) == 2
    split.close()
    resumed = Trainer(small_config(tmp_path / "split", resume=True, **late))
    assert len(resumed.sampler.worker.collector.pool) == 2  # the pool rebuilt from the stored snapshots
    resumed.run()
    ws, wr = cascade_arrays(straight), cascade_arrays(resumed)
    assert all(torch.equal(ws[k], wr[k]) for k in ws)
    a = straight.sampler.worker.collector.opponents
    b = resumed.sampler.worker.collector.opponents
    assert np.array_equal(a.kind, b.kind) and a.rng.bit_generator.state == b.rng.bit_generator.state
    assert len(a.history_score) and np.array_equal(a.history_score, b.history_score)  # the running scores too
    assert len(resumed.sampler.worker.collector.pool) == 4


def test_a_run_kept_in_another_league_continues_there_exactly(tmp_path):
    """league.study --keep: a run copied with its earlier snapshots reduced to their visible policy (as the
    repository keeps the study in progress) resumes in the copy as it would have gone on where it was."""
    history = dict(opponents="history=0.7,latest=0.3", total_steps=5 * 256)
    straight = Trainer(small_config(tmp_path / "straight", **history))
    straight.run()
    split = Trainer(small_config(tmp_path / "split", **history))
    split.run(stop_after=3)
    split.close()
    run = split.config.run.run_id
    source, kept = LeagueStore(str(tmp_path / "split")), LeagueStore(str(tmp_path / "kept"))
    (tmp_path / "split" / f"{run}.log").write_text("the run's log\n")
    written = keep(source, kept, run)
    assert len(written) == 1 + 1 + 3 + 1  # run.json, training state, three snapshots, the log
    steps = [s.step for s in kept.snapshots(run)]
    assert [kept.load_snapshot(run, step)[1]["num_policies"] for step in steps] == [1, 1, 8]  # the latest whole
    assert os.path.getsize(kept.snapshot_path(run, steps[0])) * 4 < os.path.getsize(source.snapshot_path(run, steps[0]))
    assert (tmp_path / "kept" / f"{run}.log").read_text() == "the run's log\n"
    assert keep(source, kept, run)[2:] == [str(tmp_path / "kept" / f"{run}.log")]  # snapshots it has: left alone
    resumed = Trainer(small_config(tmp_path / "kept", resume=True, **history))
    assert len(resumed.sampler.worker.collector.pool) == 3
    resumed.run()
    ws, wr = cascade_arrays(straight), cascade_arrays(resumed)
    assert all(torch.equal(ws[k], wr[k]) for k in ws)
    with pytest.raises(TournamentError, match="nobody"):
        keep(source, kept, "nobody")


def test_snapshots_play_under_the_fall_rule_they_trained_with(tmp_path):
    config = small_config(tmp_path, total_steps=2 * 256)
    trainer = Trainer(config)
    trainer.run()
    trainer.close()
    store = LeagueStore(str(tmp_path))
    policy = load_policy(store, config.run.run_id)
    assert policy.features == "egocentric" and policy.cascade.obs_size == 132
    assert policy.act(np.zeros((5, 120))).shape == (5, 8)  # acts on raw observations
    plan = plan_vs_reference(store, config.run.run_id, "still", games=2, max_steps=20)
    assert plan.fall_z_offset == -0.5
    assert plan_vs_history(store, config.run.run_id, games=2, max_steps=20).fall_z_offset == -0.5
    assert (
        plan_vs_reference(store, config.run.run_id, "still", games=2, max_steps=20, fall_z_offset=0.0).fall_z_offset
        == 0.0
    )
    table = results_table(
        plan,
        [
            play_match(
                policy,
                policy,
                games=2,
                max_steps=20,
                player_spec=PlayerSpec("a", 1),
                opponent_spec=PlayerSpec("b", 1),
                fall_z_offset=plan.fall_z_offset,
            )
        ],
    )
    assert table.column("fall_z_offset").to_pylist() == [-0.5]


@pytest.mark.multiprocess
def test_train_command_ends_with_the_final_scores_and_a_replay(tmp_path):
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    command = [
        sys.executable,
        os.path.join(root, "selfplay", "train.py"),
        "--local",
        "--settings",
        "fast",
        "--num-envs",
        "2",
        "--horizon",
        "64",
        "--minibatches",
        "2",
        "--epochs",
        "1",
        "--total-steps",
        "128",
        "--league",
        str(tmp_path),
        "--run-id",
        "fast-cli",
        "--final-eval",
        "--final-eval-games",
        "3",
        "--final-eval-max-steps",
        "60",
        "--quiet",
    ]
    done = subprocess.run(command, capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert "fast-cli@128 vs still: score" in done.stdout and "fast-cli@128 vs random: score" in done.stdout
    assert "losses of 3; closest approach" in done.stdout
    gif = tmp_path / "fast-cli" / "final-vs-still.gif"
    assert "replay of the final policy against still" in done.stdout and gif.stat().st_size > 1000


@pytest.mark.parametrize("flag", ["--final-eval-games", "--final-eval-max-steps"])
def test_a_final_evaluation_of_no_games_is_refused_before_training(flag, capsys):
    with pytest.raises(SystemExit) as stopped:
        parse_args(["--local", "--final-eval", flag, "0"])
    assert stopped.value.code == 2 and f"{flag} must be at least 1, got 0" in capsys.readouterr().err


def test_close_starts_move_out_to_the_rules_start_as_alpha_falls(tmp_path):
    from envs.game import GameConfig

    config = small_config(tmp_path, close_start_radius=0.7, max_cycles=5, opponents="latest=1")
    worker = RolloutWorker(config, 0, 0, 4)
    distance = lambda obs: np.linalg.norm(obs[:, 0, OWN_XY] - obs[:, 0, OPPONENT_XY], axis=-1)  # noqa: E731
    assert np.all(np.abs(distance(worker.collector.obs) - 1.4) < 0.3)  # alpha 1 at the start: 0.7 each
    collector = worker.collector
    assert collector.settings.start_radius(1.0) == pytest.approx(0.7)
    assert collector.settings.start_radius(0.0) == pytest.approx(1.15)
    collector.reset(seed=0, alpha=0.0)
    assert np.all(np.abs(distance(collector.obs) - 2.3) < 0.3)
    with pytest.raises(ValueError, match="start_radius"):
        GameConfig(start_radius=0.2)
    with pytest.raises(SystemExit):
        parse_args(["--local", "--close-start-radius", "0.3"])


def test_a_log_std_floor_bounds_exploration_in_acting_learning_and_snapshots(tmp_path):
    config = small_config(tmp_path, log_std_floor=-1.0, init_log_std=-0.5, total_steps=256)
    trainer = Trainer(config)
    trainer.learner.cascade.log_std.data.fill_(-3.0)  # as if training had driven every level's std far down
    mean, log_std, _ = trainer.learner.cascade(torch.zeros(5, 132))
    assert torch.all(log_std == -1.0)
    assert torch.all(trainer.learner.cascade.visible(torch.zeros(5, 132))[1] == -1.0)
    batch, _ = trainer.sampler.worker.collect(trainer.learner.weights(), 0)
    assert np.all(batch.old_log_std == -1.0)  # the behaviour distribution is the floored one
    trainer.save()
    trainer.close()
    policy = load_policy(LeagueStore(str(tmp_path)), config.run.run_id)
    assert policy.metadata["log_std_floor"] == -1.0 and policy.cascade.log_std_floor == -1.0
    with pytest.raises(SystemExit):
        parse_args(["--local", "--log-std-floor", "0.5"])  # above the initial log-std


def test_a_resumed_run_may_lower_its_floor_and_its_past_selves_play_with_theirs(tmp_path):
    """--log-std-floor is resumable: the run acts and learns with the new floor from then on, while each earlier
    snapshot keeps the floor it was saved with, in its metadata and as a history opponent (rebuilt on resume)."""
    history = dict(opponents="history=0.7,latest=0.3", init_log_std=-0.5, total_steps=4 * 256)
    first = Trainer(small_config(tmp_path, log_std_floor=-1.0, **history))
    first.learner.cascade.log_std.data.fill_(-3.0)  # below both floors: the floor is what acts
    first.run(stop_after=2)
    first.close()
    resumed = Trainer(small_config(tmp_path, log_std_floor=-2.5, resume=True, **history))
    pool = resumed.sampler.worker.collector.pool
    assert len(pool) == 2 and torch.all(pool.log_std == -1.0)  # the past selves as they played
    assert resumed.learner.cascade.log_std_floor == -2.5
    batch, _ = resumed.sampler.worker.collect(resumed.learner.weights(), resumed.steps)
    assert np.all(batch.old_log_std == -2.5)  # the run itself now acts with the lower floor
    resumed.run()
    run = resumed.config.run.run_id
    store = LeagueStore(str(tmp_path))
    floors = [store.load_snapshot(run, s.step)[1]["log_std_floor"] for s in store.snapshots(run)]
    assert floors == [-1.0, -1.0, -2.5, -2.5]
    assert torch.all(pool.log_std[:2] == -1.0) and torch.all(pool.log_std[2:] < -1.0)
    assert load_policy(store, run, store.snapshots(run)[0].step).cascade.log_std_floor == -1.0


def test_a_resumed_run_may_change_its_opponents_and_the_next_games_draw_from_the_new_mixture(tmp_path):
    first = Trainer(small_config(tmp_path, opponents="latest=1", max_cycles=10))
    first.run(stop_after=2)
    first.close()
    resumed = Trainer(small_config(tmp_path, opponents="history-mean=1", max_cycles=10, resume=True))
    collector = resumed.sampler.worker.collector
    assert len(collector.pool) == 2  # its snapshots join the pool it now plays against
    _, stats = resumed.sampler.worker.collect(resumed.learner.weights(), resumed.steps)
    assert set(stats.by_opponent) == {"latest", "history-mean"}  # the games under way, then the new kind only
    assert np.all(collector.kind == OPPONENT_KINDS.index("history-mean"))
