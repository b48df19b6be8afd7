"""Matches, tournaments, stored results, plots and ratings."""

import dataclasses
import io
import math

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

from agent.opponents import Random, Still
from envs.game import GameConfig, SumoAntGames
from league import results as result_tables
from league import tournament
from league.match import MatchCancelled, MatchResult, PlayerSpec, load_player, match_game_seed, play_match
from league.ratings import fit_ratings
from league.store import LeagueStore
from selfplay.learner import Learner
from selfplay.presets import preset

RULES = dict(games=4, max_steps=40, seed=3)


def make_run(store: LeagueStore, run: str, steps, seed: int, algo: str = "pc"):
    """A run of snapshots with random networks (one per step), as the trainer would store them."""
    config = preset(algo).replace(run_id=run, seed=seed)
    store.write_run_config(run, config.to_dict())
    for i, step in enumerate(steps):
        torch.manual_seed(seed * 100 + i)
        learner = Learner(config)
        for p in learner.cascade.parameters():  # bolder policies than the near-zero initial means
            p.data.add_(0.3 * torch.randn_like(p))
        store.save_snapshot(
            run, step, learner.weights(), dict(learner.model_metadata(), algo=algo, config=config.to_dict(), step=step)
        )


@pytest.fixture
def league(tmp_path):
    store = LeagueStore(str(tmp_path / "league"))
    make_run(store, "pc-a", [100, 200, 300, 400], seed=1)
    make_run(store, "clip-b", [100, 200, 400], seed=2, algo="clip")
    return store


def test_score_counts_wins_and_half_draws():
    result = MatchResult(
        PlayerSpec("a", 1), PlayerSpec("b", 1), games=10, wins=3, draws=2, losses=5, steps=0, seed=0, max_steps=10
    )
    assert result.score == pytest.approx(0.4)


def test_seats_alternate_and_every_game_is_counted():
    seen = []

    class Recorder(Still):
        def act(self, obs, generator, time_left=None):
            if not seen:
                seen.append(obs.copy())
            times.append(time_left)
            return super().act(obs, generator)

    times = []

    result = play_match(Recorder(), Random(), games=4, max_steps=20, seed=9)
    core = SumoAntGames(4, GameConfig(max_cycles=20))
    starts = [core.reset_game(g, np.random.default_rng(match_game_seed(9, g))) for g in range(4)]
    expected = np.stack([starts[g][g % 2] for g in range(4)])  # seat 0 in even games, seat 1 in odd ones
    assert np.array_equal(seen[0], expected)
    assert result.wins + result.draws + result.losses == 4
    assert result.steps <= 4 * 20
    assert times[:3] == pytest.approx([1.0, 0.95, 0.9])  # the time left, for policies that see it


def test_a_match_plays_on_one_torch_thread_and_gives_the_callers_back():
    threads = []

    class Counter(Still):
        def act(self, obs, generator, time_left=None):
            threads.append(torch.get_num_threads())
            return super().act(obs, generator)

    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        play_match(Counter(), Random(), games=2, max_steps=5, seed=1)
        assert set(threads) == {1} and torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


def test_a_match_is_reproducible_and_the_draw_fires_at_max_steps():
    a = play_match(Still(), Still(), games=3, max_steps=15, seed=1)
    assert (a.wins, a.draws, a.losses, a.steps) == (0, 3, 0, 45)  # nobody moves: three draws at the limit
    assert a.frozen_draws == 3 and a.falls == a.outs == 0
    assert abs(a.closest_approach - 2 * 1.15) < 0.25  # they start 2.3 apart and stay there
    r1 = play_match(Random(), Still(), games=6, max_steps=200, seed=4)
    r2 = play_match(Random(), Still(), games=6, max_steps=200, seed=4)
    assert (r1.wins, r1.draws, r1.losses, r1.steps) == (r2.wins, r2.draws, r2.losses, r2.steps)
    assert r1.losses > 0  # a random ant walks off the mat, the still one stays


def test_losses_are_told_apart_as_falls_and_steps_out():
    # Under the lowest fall rule a random ant falls inside the ring in one game of these and walks out in others.
    r = play_match(Random(), Still(), games=6, max_steps=200, seed=0, fall_z_offset=-0.5)
    assert r.losses == 6 and r.falls >= 1 and r.outs >= 1 and r.falls + r.outs == r.losses
    assert r.frozen_draws == 0
    assert r.opponent_falls == r.opponent_outs == 0  # no wins, so no opponent's losses
    still = play_match(Still(), Random(), games=6, max_steps=200, seed=1)
    assert still.losses == still.falls == still.outs == 0 and still.wins > 0
    assert still.opponent_falls + still.opponent_outs == still.wins  # each win told apart by how the opponent lost
    toppled = play_match(Still(), Random(), games=6, max_steps=200, seed=0, fall_z_offset=-0.5)
    assert toppled.wins == 6 and toppled.opponent_falls >= 1 and toppled.opponent_outs >= 1
    assert 0 < still.frozen_draws <= still.draws  # a bumped still ant moved in some of its draws, not all


def test_a_match_can_count_the_decided_games_without_contact():
    # A random ant falls inside the ring or walks out in all six games; in some it first bumped the still one.
    untracked = play_match(Random(), Still(), games=6, max_steps=200, seed=0, fall_z_offset=-0.5)
    tracked = play_match(Random(), Still(), games=6, max_steps=200, seed=0, fall_z_offset=-0.5, track_contact=True)
    assert untracked.decided_without_contact == -1
    assert dataclasses.replace(tracked, decided_without_contact=-1) == untracked  # tracking changes no game
    assert tracked.losses == 6 and 0 < tracked.decided_without_contact < tracked.losses
    nobody_moves = play_match(Still(), Still(), games=2, max_steps=15, seed=1, track_contact=True)
    assert nobody_moves.draws == 2 and nobody_moves.decided_without_contact == 0  # draws are not counted


def test_tables_stored_before_game_ends_were_counted_load_with_them_unknown(league):
    plan = tournament.plan_vs_reference(league, "clip-b", "still", **RULES)
    results, table_path, _ = tournament.run_tournament(league, plan, progress=False)
    table = pq.read_table(io.BytesIO(league.read_bytes(table_path)))
    assert table.column("frozen_draws").to_pylist() == [r.frozen_draws for r in results]
    assert table.column("opponent_outs").to_pylist() == [r.opponent_outs for r in results]
    older = table.drop_columns(["falls", "outs", "frozen_draws", "opponent_falls", "opponent_outs"])
    loaded = result_tables.checked_results(older)
    assert loaded.column_names == list(result_tables.RESULT_COLUMNS)
    assert set(loaded.column("falls").to_pylist()) == set(loaded.column("opponent_falls").to_pylist()) == {-1}


def test_vs_history_tournament_stores_results_and_plot(league):
    plan = tournament.plan_vs_history(league, "pc-a", **RULES)
    assert [(a.step, b.step) for a, b in plan.pairings] == [(400, 100), (400, 200), (400, 300)]
    results, table_path, plot_path = tournament.run_tournament(league, plan, progress=False)
    table = pq.read_table(io.BytesIO(league.read_bytes(table_path)))
    assert table.column_names == list(result_tables.RESULT_COLUMNS)
    assert table.column("opponent_step").to_pylist() == [100, 200, 300]
    for row, r in zip(table.to_pylist(), results):
        assert row["wins"] + row["draws"] + row["losses"] == row["games"] == 4
        assert row["score"] == pytest.approx((row["wins"] + 0.5 * row["draws"]) / 4)
        assert row["seed"] == 3 and row["max_steps"] == 40 and row["player_step"] == 400
    assert league.read_bytes(plot_path).startswith(b"\x89PNG")
    again, _, _ = tournament.run_tournament(league, plan, progress=False)
    assert [(r.wins, r.draws, r.losses) for r in again] == [(r.wins, r.draws, r.losses) for r in results]


def test_a_stopped_tournament_keeps_its_matches_and_plays_only_the_rest(league, monkeypatch):
    plan = tournament.plan_vs_history(league, "pc-a", **RULES)
    straight, _, _ = tournament.run_tournament(league, plan, progress=False)
    league.fs.delete_file(result_tables.tournament_path(league, plan.tournament_id, "parquet"))
    played = []
    real = tournament.run_match

    def counted(store, a, b, plan, **kwargs):
        played.append((a.step, b.step))
        return real(store, a, b, plan, **kwargs)

    monkeypatch.setattr(tournament, "run_match", counted)
    with pytest.raises(MatchCancelled):  # stopped in its second match (the machine gone, say)
        tournament.run_tournament(league, plan, progress=False, should_stop=lambda: len(played) > 1)
    assert tournament.played_so_far(league, plan).keys() == {plan.pairings[0]}
    stored = result_tables.load_all_results(league)
    assert stored is None or plan.tournament_id not in set(stored.column("tournament").to_pylist())
    # (the kept matches are no table: nothing reads the tournament as played)
    played.clear()
    results, table_path, _ = tournament.run_tournament(league, plan, progress=False)
    assert played == [(400, 200), (400, 300)]  # the first match is not played again
    assert [dataclasses.asdict(r) for r in results] == [dataclasses.asdict(r) for r in straight]
    assert not league.exists(tournament.progress_path(league, plan.tournament_id))
    table = pq.read_table(io.BytesIO(league.read_bytes(table_path)))
    assert table.column("opponent_step").to_pylist() == [100, 200, 300]
    # a progress file that is not one is said and ignored: every match is played again, nothing is lost
    league.fs.delete_file(table_path)
    league.write_bytes(tournament.progress_path(league, plan.tournament_id), b'{"player": 7}\n')
    problems = []
    assert tournament.played_so_far(league, plan, problems) == {} and "ignored" in problems[0]
    played.clear()
    again, _, _ = tournament.run_tournament(league, plan, progress=False)
    assert len(played) == 3 and [r.wins for r in again] == [r.wins for r in straight]


def test_cross_and_hidden_policy_and_reference_tournaments(league):
    cross = tournament.plan_cross(league, "pc-a", "clip-b", **RULES)
    assert [(a.step, b.step) for a, b in cross.pairings] == [(100, 100), (200, 200), (400, 400)]
    hidden = tournament.plan_vs_history(league, "pc-a", at=300, policy_index=7, **RULES)
    assert hidden.pairings[0][0].policy_index == 7 and len(hidden.pairings) == 2
    results = tournament.play_tournament(league, hidden, progress=False)
    assert len(results) == 2
    still = tournament.plan_vs_reference(league, "clip-b", "still", **RULES)
    assert [b.run for _, b in still.pairings] == ["still"] * 3
    tournament.run_tournament(league, still, progress=False)


def test_a_tournament_played_under_other_rules_is_stored_beside_the_first_not_over_it(league):
    """Sampled actions, another step limit, another number of games or an asked-for fall rule is another
    tournament: its Parquet table and plot must not replace the deterministic one's."""
    plan = tournament.plan_vs_reference(league, "pc-a", "still", at=300, **RULES)
    assert tournament.plan_vs_reference(league, "pc-a", "still", at=300, **RULES).tournament_id == plan.tournament_id
    variants = [
        dict(RULES, stochastic=True),
        dict(RULES, max_steps=RULES["max_steps"] + 1),
        dict(RULES, games=RULES["games"] + 1),
        dict(RULES, fall_z_offset=-0.5),
        dict(RULES, seed=9),
    ]
    ids = {tournament.plan_vs_reference(league, "pc-a", "still", at=300, **v).tournament_id for v in variants}
    assert len(ids) == len(variants) and plan.tournament_id not in ids
    for plan_of in (
        lambda **r: tournament.plan_vs_history(league, "pc-a", **r),
        lambda **r: tournament.plan_cross(league, "pc-a", "clip-b", **r),
        lambda **r: tournament.plan_finals(league, "pc-a", "clip-b", **r),
    ):
        assert plan_of(**RULES).tournament_id != plan_of(**dict(RULES, stochastic=True)).tournament_id
    deterministic, _, _ = tournament.run_tournament(league, plan, progress=False)
    stochastic = tournament.plan_vs_reference(league, "pc-a", "still", at=300, **dict(RULES, stochastic=True))
    tournament.run_tournament(league, stochastic, progress=False)
    for name in (plan.tournament_id, stochastic.tournament_id):
        assert league.exists(result_tables.tournament_path(league, name, "parquet"))


def test_one_snapshot_against_a_reference_and_a_sampled_history_from_the_command_line(league, capsys):
    one = tournament.plan_vs_reference(league, "pc-a", "still", at=300, **RULES)
    assert [(a.step, b.run) for a, b in one.pairings] == [(300, "still")]
    assert one.tournament_id != tournament.plan_vs_reference(league, "pc-a", "still", **RULES).tournament_id
    sampled = tournament.plan_vs_history(league, "pc-a", history_sample=2, **RULES)
    assert [b.step for _, b in sampled.pairings] == [100, 300]  # spread evenly, keeping the latest
    assert (
        tournament.main(
            [
                "--opponent",
                "still",
                "--run",
                "pc-a",
                "--at",
                "200",
                "--league",
                league.uri,
                "--games",
                "2",
                "--max-steps",
                "20",
                "--quiet",
            ]
        )
        == 0
    )
    assert "pc-a@200" in capsys.readouterr().out
    assert (
        tournament.main(
            [
                "--vs-history",
                "--run",
                "pc-a",
                "--history-sample",
                "1",
                "--league",
                league.uri,
                "--games",
                "2",
                "--max-steps",
                "20",
                "--quiet",
            ]
        )
        == 0
    )
    out = capsys.readouterr().out
    assert "pc-a@300" in out and "pc-a@100" not in out and "pc-a@200" not in out
    assert all(header in out for header in ("won", "drawn", "frozen", "lost", "fell", "out", "score"))  # 80 columns
    assert (
        tournament.main(["--opponent", "still", "--run", "pc-a", "--at", "250", "--league", league.uri, "--quiet"]) == 2
    )
    assert "no snapshot at step 250" in capsys.readouterr().err
    for flags, named in [
        (["--vs-history", "--run", "pc-a", "--history-sample", "0"], "--history-sample must be >= 1"),
        (["--opponent", "still", "--run", "pc-a", "--history-sample", "2"], "--vs-history only"),
        (["--cross", "pc-a", "clip-b", "--at", "100"], "not --cross"),
        (["--finals", "pc-a", "clip-b", "--at", "100"], "--finals (it plays the last ones)"),
    ]:
        with pytest.raises(SystemExit):
            tournament.main([*flags, "--league", league.uri])
        assert named in capsys.readouterr().err


def test_the_finals_of_two_runs_ending_at_different_steps_play_one_match(league, capsys):
    make_run(league, "late", [500, 999], seed=3)
    plan = tournament.plan_finals(league, "late", "pc-a", **RULES)
    assert plan.kind == "finals" and [(a.run, a.step, b.run, b.step) for a, b in plan.pairings] == [
        ("late", 999, "pc-a", 400)
    ]
    assert plan.tournament_id != tournament.plan_finals(league, "pc-a", "late", **RULES).tournament_id
    assert (
        tournament.main(
            ["--finals", "late", "pc-a", "--league", league.uri, "--games", "2", "--max-steps", "20", "--quiet"]
        )
        == 0
    )
    out = capsys.readouterr().out
    assert "late@999" in out and "pc-a@400" in out and "finals_late_at999_vs_pc-a_at400" in out
    with pytest.raises(tournament.TournamentError, match="unknown run 'nope'"):
        tournament.plan_finals(league, "pc-a", "nope", **RULES)


def test_refusals(league):
    with pytest.raises(tournament.TournamentError, match="unknown run 'nope'"):
        tournament.plan_vs_history(league, "nope", **RULES)
    with pytest.raises(tournament.TournamentError, match="history is empty"):
        tournament.plan_vs_history(league, "pc-a", at=100, **RULES)
    with pytest.raises(tournament.TournamentError, match="no snapshot at step 250"):
        tournament.plan_vs_history(league, "pc-a", at=250, **RULES)
    make_run(league, "late", [999], seed=3)
    with pytest.raises(tournament.TournamentError, match="same step"):
        tournament.plan_cross(league, "pc-a", "late", **RULES)
    with pytest.raises(ValueError, match="--policy-index 1"):
        load_player(league, PlayerSpec("clip-b", 100, 1))
    assert tournament.main(["--vs-history", "--run", "nope", "--league", league.uri, "--quiet"]) == 2
    assert (
        tournament.main(["--vs-history", "--run", "clip-b", "--league", league.uri, "--policy-index", "3", "--quiet"])
        == 2
    )
    with pytest.raises(SystemExit):
        tournament.main(["--vs-history", "--league", league.uri])  # no --run
    with pytest.raises(SystemExit):
        tournament.main(["--vs-history", "--run", "pc-a", "--games", "0"])


def test_command_line_prints_and_stores(league, capsys):
    code = tournament.main(
        ["--cross", "pc-a", "clip-b", "--league", league.uri, "--games", "2", "--max-steps", "30", "--quiet"]
    )
    assert code == 0
    out = capsys.readouterr().out
    assert "pc-a@100" in out and "clip-b@400" in out and "results:" in out and "plot:" in out
    assert result_tables.load_all_results(league).num_rows == 3
    from league import ratings

    assert ratings.main(["--league", league.uri]) == 0
    out = capsys.readouterr().out
    assert "pc-a" in out and "clip-b" in out and "rating" in out
    assert league.read_bytes(f"{league.root}/ratings.png").startswith(b"\x89PNG")
    empty = LeagueStore(league.root + "-empty")
    assert ratings.main(["--league", empty.uri]) == 2


@pytest.mark.ray
@pytest.mark.parametrize("kind", ["vs_history", "cross"])
def test_local_and_ray_give_the_same_results(league, connected, kind):
    if kind == "vs_history":
        plan = tournament.plan_vs_history(league, "pc-a", **RULES)
    else:
        plan = tournament.plan_cross(league, "pc-a", "clip-b", **RULES)
    local = tournament.play_tournament(league, plan, progress=False)
    distributed = tournament.play_tournament(league, plan, use_ray=True, progress=False)
    assert [(r.wins, r.draws, r.losses, r.steps) for r in local] == [
        (r.wins, r.draws, r.losses, r.steps) for r in distributed
    ]
    assert [(r.player.label, r.opponent.label) for r in distributed] == [(a.label, b.label) for a, b in plan.pairings]


def test_ratings_order_players_as_their_true_strengths():
    rng = np.random.default_rng(0)
    strengths = {("run", s, 0): 0.6 * i for i, s in enumerate([100, 200, 300, 400, 500])}
    players = list(strengths)
    rows = []
    for i, a in enumerate(players):
        for b in players[i + 1 :]:
            p = 1 / (1 + math.exp(strengths[b] - strengths[a]))
            wins = int(rng.binomial(60, p))
            rows.append(
                dict(
                    player_run=a[0],
                    player_step=a[1],
                    player_policy_index=0,
                    opponent_run=b[0],
                    opponent_step=b[1],
                    opponent_policy_index=0,
                    games=60,
                    wins=wins,
                    draws=0,
                    losses=60 - wins,
                )
            )
    ratings = fit_ratings(pa.Table.from_pylist(rows))
    by_step = sorted(ratings, key=lambda r: r.step)
    assert [r.step for r in sorted(ratings, key=lambda r: r.rating)] == [100, 200, 300, 400, 500]
    gap = by_step[-1].rating - by_step[0].rating  # true gap: 2.4 nats = 417 Elo points
    assert 300 < gap < 550
    assert np.mean([r.rating for r in ratings]) == pytest.approx(1500)


def test_the_counted_fit_is_choixs_fit_of_one_comparison_per_game():
    import choix

    from league.ratings import bradley_terry

    rng = np.random.default_rng(1)
    comparisons = [tuple(rng.choice(6, 2, replace=False)) for _ in range(300)]
    expected = choix.opt_pairwise(6, comparisons, alpha=0.01)
    pairs, counts = np.unique(np.array(comparisons), axis=0, return_counts=True)
    fitted = bradley_terry(6, pairs[:, 0], pairs[:, 1], counts.astype(float), alpha=0.01)
    np.testing.assert_allclose(fitted, expected, atol=1e-4)


def test_huge_counts_are_fitted_without_listing_them():
    rows = [
        dict(
            player_run="a",
            player_step=1,
            player_policy_index=0,
            opponent_run="b",
            opponent_step=1,
            opponent_policy_index=0,
            games=2**41,
            wins=2**40,
            draws=2**39,
            losses=2**39,
        )
    ]
    a, b = fit_ratings(pa.Table.from_pylist(rows))
    assert a.rating > b.rating and a.games == 2**41  # with the draws one won each way: 3 to 2, 70 Elo points
    assert a.rating - b.rating == pytest.approx(400 * math.log10(1.5), rel=0.01)


@pytest.mark.parametrize("extension", ["gif", "mp4"])
def test_replay_renders_a_game_headless(league, tmp_path, extension, capsys):
    from league import replay

    out = tmp_path / f"game.{extension}"
    code = replay.main(
        [
            "--player",
            "pc-a@200",
            "--opponent",
            "still",
            "--out",
            str(out),
            "--league",
            league.uri,
            "--max-steps",
            "12",
            "--width",
            "160",
            "--height",
            "128",
        ]
    )
    assert code == 0, capsys.readouterr().err
    data = out.read_bytes()
    if extension == "gif":
        from PIL import Image

        image = Image.open(out)
        assert image.n_frames == 13 and image.size == (160, 128)
    else:
        assert data[4:8] == b"ftyp"  # an MP4 container
        import imageio.v2 as imageio

        frames = imageio.mimread(str(out))
        assert len(frames) == 13 and frames[0].shape[:2] == (128, 160)
        assert np.std(frames[0]) > 5
    assert "frames" in capsys.readouterr().out
    assert replay.main(["--player", "ghost", "--opponent", "still", "--out", str(out), "--league", league.uri]) == 2
    assert replay.main(["--player", "pc-a@7", "--opponent", "still", "--out", str(out), "--league", league.uri]) == 2
    with pytest.raises(SystemExit):
        replay.main(["--player", "random", "--opponent", "still", "--out", str(tmp_path / "game.avi")])


@pytest.mark.parametrize(
    "flags, named",
    [
        (["--out", "/no/such/folder/game.gif"], "does not exist"),
        (["--out", "game.gif", "--width", "100000"], "--width must be between 1 and 4096"),
        (["--out", "game.gif", "--max-steps", "0"], "--max-steps must be between 1"),
    ],
)
def test_replay_refuses_bad_arguments_before_rendering(tmp_path, monkeypatch, capsys, flags, named):
    from league import replay

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(replay, "record_game", lambda *a, **k: pytest.fail("rendered before refusing"))
    with pytest.raises(SystemExit) as exit_info:
        replay.main(["--player", "random", "--opponent", "still", *flags])
    assert exit_info.value.code == 2 and named in capsys.readouterr().err


def test_junk_results_files_are_skipped_and_reported(league):
    plan = tournament.plan_vs_reference(league, "clip-b", "still", **RULES)
    tournament.run_tournament(league, plan, progress=False)
    league.write_bytes(result_tables.tournament_path(league, "junk", "parquet"), b"not a parquet file")
    old = pa.table({"tournament": ["old"], "wins": [1]})  # a table of something else
    sink = io.BytesIO()
    pq.write_table(old, sink)
    league.write_bytes(result_tables.tournament_path(league, "other", "parquet"), sink.getvalue())
    problems = []
    table = result_tables.load_all_results(league, problems)
    assert table.num_rows == 3 and set(table.column("tournament").to_pylist()) == {plan.tournament_id}
    assert len(problems) == 2 and "junk.parquet" in problems[0] and "no column" in problems[1]


@pytest.mark.parametrize(
    "change, named",
    [
        (dict(wins=None), "column wins has 1 nulls"),
        (dict(created_at=None), "column created_at"),
        (dict(wins=2**40), "wins must be between 0 and the match's games"),
        (dict(games=-4), "games must be between 1"),
        (dict(losses=-1), "losses must be between 0"),
        (dict(falls=-3), "falls must be between -1"),
        (dict(wins=3, draws=1, losses=1), "exceed the games"),
    ],
)
def test_a_results_table_that_cannot_be_true_is_skipped_and_listed(league, change, named):
    plan = tournament.plan_vs_reference(league, "pc-a", "still", **RULES)
    results, path, _ = tournament.run_tournament(league, plan, progress=False)
    good = pq.read_table(io.BytesIO(league.read_bytes(path)))
    rows = good.to_pylist()
    rows[0].update(change)
    sink = pa.BufferOutputStream()
    pq.write_table(pa.Table.from_pylist(rows, schema=good.schema), sink)
    league.write_bytes(f"{league.root}/tournaments/bad.parquet", sink.getvalue().to_pybytes())
    problems = []
    loaded = result_tables.load_all_results(league, problems)
    assert loaded.num_rows == good.num_rows  # the good table stays
    assert len(problems) == 1 and "bad.parquet" in problems[0] and named in problems[0]


def test_a_results_table_of_too_many_rows_is_skipped():
    rows = {name: [0] * (result_tables.MAX_RESULT_ROWS + 1) for name in ("games",)}
    with pytest.raises(ValueError, match="rows, more than"):
        result_tables.checked_results(pa.table(rows))


def test_every_kind_of_player_acts_on_a_batch_with_the_matchs_generator(league):
    for spec in (PlayerSpec("random"), PlayerSpec("still"), PlayerSpec("pc-a", 200)):
        player = load_player(league, spec, stochastic=True)
        first, again = (player.act(np.zeros((3, 120)), torch.Generator().manual_seed(0)) for _ in range(2))
        assert np.asarray(first).shape == (3, 8) and np.array_equal(first, again)  # the same seed, the same actions
