"""The self-play study's measures, intervals, shipping and recheck, on small leagues of random networks."""

import math

import numpy as np
import pyarrow as pa
import pytest
from scipy import stats

from agent.policy import Policy, visible_policy
from league import study, study_report
from league.match import PlayerSpec, load_player, load_policy
from league.ratings import fit_ratings
from league.results import load_all_results
from league.store import LeagueStore
from league.tournament import TournamentError, plan_ladder
from tests.test_league import make_run

STEPS = [100, 200, 300, 400, 500]
RULES = study.StudyRules(reference=(4, 40), history=(4, 60), ladder=(2, 40), curve=(2, 40))


@pytest.fixture
def league(tmp_path):
    store = LeagueStore(str(tmp_path / "league"))
    for seed in (1, 2):
        make_run(store, f"pc-s{seed}", STEPS, seed=seed)
        make_run(store, f"clip-s{seed}", STEPS, seed=10 + seed, algo="clip")
    return store


def test_the_interval_is_students_t_over_seeds():
    values = [0.6, 0.7, 0.9]
    interval = study_report.Interval.of(values)
    half = stats.t.ppf(0.975, 2) * np.std(values, ddof=1) / math.sqrt(3)
    assert interval.mean == pytest.approx(0.7333333) and interval.high - interval.mean == pytest.approx(half)
    assert interval.excludes_zero() and not study_report.Interval.of([-0.2, 0.1, 0.4]).excludes_zero()
    one = study_report.Interval.of([0.5, math.nan])  # a missing value is not a seed
    assert one.n == 1 and math.isnan(one.low) and str(one) == "0.50 (n=1)"
    empty = study_report.Interval.of([None, math.nan])  # e.g. a fifth of training no snapshot fell in
    assert empty.n == 0 and str(empty) == "-" and not empty.excludes_zero()


def test_the_ladder_ties_runs_at_equal_stages_and_each_run_along_its_stages(league):
    plan = plan_ladder(league, ["pc-s1", "clip-s1", "pc-s2"], [100, 300, 500])
    pairs = [(a.run, a.step, b.run, b.step) for a, b in plan.pairings]
    assert ("pc-s1", 300, "clip-s1", 300) in pairs and ("clip-s1", 500, "pc-s2", 500) in pairs
    assert ("pc-s2", 300, "pc-s2", 100) in pairs and ("pc-s2", 500, "pc-s2", 300) in pairs
    assert len(pairs) == 3 * 3 + 3 * 2
    with pytest.raises(TournamentError, match="no snapshot at steps \\[250\\]"):
        plan_ladder(league, ["pc-s1", "clip-s1"], [250, 500])


def test_a_study_plays_measures_ships_and_rechecks(league, tmp_path):
    runs = ["clip-s1", "pc-s1", "clip-s2", "pc-s2"]  # in any order: PC's runs come first, each algorithm's in order
    s = study.Study.of(league, runs, stages=3, rules=RULES)
    assert s.runs == {"pc": ["pc-s1", "pc-s2"], "clip": ["clip-s1", "clip-s2"]} and s.stages == [100, 300, 500]
    with pytest.raises(TournamentError, match="not stored: play them first"):
        study.measure(s)
    played = study.play(s, progress=False)
    assert len(played) == 4 * 4 + 1 and study.play(s, progress=False) == []  # stored: not played twice
    m = study.measure(s)
    rows = [r for r in load_all_results(league).to_pylist() if r["kind"] == "ladder"]
    # cross-play: pc against clip at the last third's stages (here only the final), from either seat
    last = [r for r in rows if r["player_step"] == r["opponent_step"] == 500]
    expected = {}
    for a in ("pc-s1", "pc-s2"):
        for b in ("clip-s1", "clip-s2"):
            scores = [r["score"] for r in last if (r["player_run"], r["opponent_run"]) == (a, b)]
            scores += [1 - r["score"] for r in last if (r["player_run"], r["opponent_run"]) == (b, a)]
            expected[f"{a} vs {b}"] = np.mean(scores)
    cross = m["cross"]["pc vs clip"]
    assert cross["stages"] == [500] and cross["pairs"] == pytest.approx(expected)
    assert cross["per_seed"] == pytest.approx(
        [
            np.mean([expected["pc-s1 vs clip-s1"], expected["pc-s1 vs clip-s2"]]),
            np.mean([expected["pc-s2 vs clip-s1"], expected["pc-s2 vs clip-s2"]]),
        ]
    )
    # history: two earlier stages, the slope of score against the opponent's age
    h = m["history"]["pc-s1"]
    assert [step for step, _ in h["curve"]] == [100, 300]
    (s100, v100), (s300, v300) = h["curve"]
    assert h["slope_per_million_steps"] == pytest.approx((v100 - v300) / ((500 - 100) / 1e6 - (500 - 300) / 1e6))
    # ratings: growth from the stage nearest half of the final (300) to the final
    ratings = dict((step, value) for step, value in m["ratings"]["clip-s2"])
    assert m["half"] == 300 and m["rating_growth"]["clip-s2"] == pytest.approx(ratings[500] - ratings[300])
    assert set(m["references"]) == {"still", "random"}
    # how games ended: the counts add up
    for e in m["games_ended"].values():
        assert (
            e["wins"] + e["draws"] + e["losses"] <= e["games"] and e["opponent_falls"] + e["opponent_outs"] == e["wins"]
        )
    assert m["by_algo"]["pc"]["vs_still"]["n"] == 2
    # the curve: every snapshot against still, one in each fifth of the final; its games are not in the ratings
    for run in runs:
        mine = {
            r["player_step"]: r
            for r in load_all_results(league).to_pylist()
            if r["kind"] == study.CURVE_KIND and r["player_run"] == run
        }
        assert sorted(mine) == STEPS and all(r["games"] == 2 and r["opponent_run"] == "still" for r in mine.values())
        spans = m["curve"]["runs"][run]["spans"]
        assert [p["score"] for p in spans] == pytest.approx([mine[s]["score"] for s in STEPS])
        assert [p["wins"] for p in spans] == [mine[s]["wins"] for s in STEPS]
    assert m["by_algo"]["clip"]["curve_spans"][4]["mean"] == pytest.approx(
        np.mean([m["curve"]["runs"][r]["spans"][4]["score"] for r in ("clip-s1", "clip-s2")])
    )
    # the ratings are fitted without the curve's games (with them, still's rating moves)
    rows = study.study_rows(s)
    still = lambda table: next(r.rating for r in fit_ratings(table) if r.run == "still")  # noqa: E731
    without = pa.Table.from_pylist([r for r in rows if r["kind"] != study.CURVE_KIND])
    assert m["references"]["still"] == pytest.approx(still(without))
    assert m["references"]["still"] != pytest.approx(still(pa.Table.from_pylist(rows)), abs=1e-3)
    lines = study_report.write_report(m, str(tmp_path / "out"))
    assert any(line.startswith("| pc | 2 |") for line in lines) and (tmp_path / "out" / "study.png").stat().st_size

    shipped = LeagueStore(str(tmp_path / "shipped"))
    # already there: pc-s1's stage 300 whole (kept so), and at pc-s2's stage 100 another policy (replaced)
    shipped.write_bytes(shipped.snapshot_path("pc-s1", 300), league.read_bytes(league.snapshot_path("pc-s1", 300)))
    shipped.save_snapshot("pc-s2", 100, *league.load_snapshot("pc-s1", 100))
    study.ship(s, shipped)
    assert sorted(shipped.runs()) == sorted(runs)
    assert [i.step for i in shipped.snapshots("pc-s1")] == STEPS  # every step: the curve plays them all
    final, earlier = load_policy(shipped, "pc-s1", 500), load_policy(shipped, "pc-s1", 100)
    assert final.cascade.num_policies == 8 and earlier.cascade.num_policies == 1  # the visible policy alone
    assert load_policy(shipped, "pc-s1", 300).cascade.num_policies == 8
    obs = np.random.default_rng(1).normal(size=(4, 120))
    replaced, original = load_policy(shipped, "pc-s2", 100), load_policy(league, "pc-s2", 100)
    assert replaced.cascade.num_policies == 1 and np.array_equal(replaced.act(obs), original.act(obs))
    # the shipped league alone gives the same measures, and its matches played again give the stored results
    again = study.Study.of(shipped, runs, stages=3, rules=RULES)
    assert study.measure(again) == m
    assert study.recheck(again, progress=False) == []


def test_a_snapshot_reduced_to_its_visible_policy_plays_as_the_full_one(league):
    state, metadata = league.load_snapshot("pc-s1", 300)
    small_state, small_metadata = visible_policy(state, metadata)
    full, small = Policy.from_state(state, metadata), Policy.from_state(small_state, small_metadata)
    obs = np.random.default_rng(0).normal(size=(16, 120))
    assert np.array_equal(full.act(obs), small.act(obs))
    assert small_metadata["visible_of"] == 8 and small.cascade.num_policies == 1
    with pytest.raises(ValueError, match="out of range"):
        small.playing(3)
    league.save_snapshot("small", 300, small_state, small_metadata)
    load_player(league, PlayerSpec("small", 300))


def test_keep_copies_a_run_to_continue_elsewhere_and_agents_tables_it(league, tmp_path, capsys):
    kept = LeagueStore(str(tmp_path / "kept"))
    assert study.main(["--league", league.uri, "--runs", "pc-s1,clip-s2", "--keep", kept.uri]) == 0
    assert "pc-s1: kept 6 files" in capsys.readouterr().out  # run.json and five snapshots (no state, no log here)
    assert kept.runs() == ["clip-s2", "pc-s1"] and [s.step for s in kept.snapshots("pc-s1")] == STEPS
    for step in STEPS:  # each plays as the original does: the earlier ones reduced to their visible policy
        original, copy = load_policy(league, "pc-s1", step), load_policy(kept, "pc-s1", step)
        obs = np.random.default_rng(step).normal(size=(3, 120))
        np.testing.assert_array_equal(original.act(obs), copy.act(obs))
    table = study.agents_table(kept, ["pc-s1", "clip-s2"])
    assert table[2].startswith("| pc-s1 | pc | 1 | 500 |") and table[2].endswith("| 5 | 100, 500 | 500 |")
    assert table[3].endswith("| 5 | 100, 500 | all |")  # clip's one policy is its visible one: kept whole
    assert (
        study.main(["--league", kept.uri, "--agents"]) == 0
        and "| clip-s2 | clip | 12 | 500 |" in capsys.readouterr().out
    )
    assert study.main(["--league", league.uri, "--runs", "nobody", "--keep", kept.uri]) == 2
    assert "unknown run 'nobody'" in capsys.readouterr().err


def test_training_draw_rates_come_from_the_logs_progress_lines(tmp_path, capsys):
    import dataclasses

    from selfplay.train import progress_line
    from selfplay.trainer import Trainer
    from tests.test_train import tiny_config

    config = tiny_config(tmp_path / "train")
    trainer = Trainer(config)
    report = trainer.train_one_update()
    trainer.close()

    def line(steps, games, draw_rate):  # the trainer's own progress line of an update with these games
        games_ = dict(report.games, games=games, draw_rate=draw_rate, win_rate=1 - draw_rate, loss_rate=0.0)
        return progress_line(dataclasses.replace(report, steps=steps, games=games_), config)

    store = LeagueStore(str(tmp_path / "league"))
    for run in ("a", "b", "c"):
        store.write_run_config(run, config.replace(run_id=run, total_steps=2_000_000).to_dict())
    first_session = [line(500_000, 4, 0.5), line(1_000_000, 2, 0.0)]  # stopped; resumed from the state at 0.5M:
    second_session = [line(1_000_000, 5, 0.2), line(1_500_000, 0, math.nan), line(2_000_384, 5, 0.4)]
    log = "\n".join(first_session + ["stopped at step 1,000,000", "resumed"] + second_session)
    store.write_bytes(f"{store.root}/a.log", log.encode())
    store.write_bytes(f"{store.root}/b.log", line(500_000, 3, 1.0).encode())  # c has no log

    rates, last = study.training_draw_rates(log, 500_000, 2_000_000)
    # 0-0.5M: 2 of 4 drawn, 0.5-1M: 1 of 5 (the update run again counts once, as the run went on from it),
    # 1-1.5M no games, the update past the budget counts in its last span
    assert rates == {0: 0.5, 1: 0.2, 3: 0.4} and last == 2_000_384
    assert study.training_draws_table(store, ["a", "b", "c"], 500_000, per_column=2) == [
        "| run | to 1M | 1-2M |",
        "| --- | --- | --- |",
        "| a | 0.50, 0.20 | -, 0.40 |",
        "| b | 1.00 (to 0.50M) |  |",
    ]
    assert study.main(["--league", store.uri, "--agents"]) == 0
    out = capsys.readouterr().out
    assert "draw rate in training" in out and "| a | 0.50, 0.20, -, 0.40 |" in out  # 2M a column


def test_a_runs_curve_against_still_by_span_comes_from_the_stored_results(tmp_path, capsys):
    from league.results import checked_results, save_results
    from selfplay.presets import preset

    store = LeagueStore(str(tmp_path / "league"))
    for run, total in (("a", 2_000_000), ("b", 4_000_000), ("c", 2_000_000)):
        store.write_run_config(run, preset("pc").replace(run_id=run, total_steps=total).to_dict())

    def row(run, step, score, wins, approach, **changes):
        base = dict(tournament="t", kind="vs_still", player_run=run, player_step=step, player_policy_index=0,
                    opponent_run="still", opponent_step=-1, opponent_policy_index=0, games=10, wins=wins,
                    draws=10 - wins, losses=0, score=score, closest_approach=approach, seed=0, max_steps=500,
                    stochastic=False, created_at="2026-01-01T00:00:00+00:00")  # fmt: skip
        return dict(base, **changes)

    rows = [
        row("a", 500_000, 0.5, 0, 2.0),
        row("a", 1_000_000, 0.7, 4, 1.0),
        row("a", 1_000_000, 0.9, 8, 0.5, created_at="2026-01-02T00:00:00+00:00"),  # played again: the latest counts
        row("a", 1_500_000, 0.6, 2, 1.5, kind=study.CURVE_KIND),  # a study's curve counts as well
        row("a", 2_000_384, 1.0, 10, 0.4),  # the update past the budget: its last span
        row("a", 1_200_000, 0.0, 0, 9.0, stochastic=True),  # not under the curve's rules: left out
        row("a", 1_200_000, 0.0, 0, 9.0, games=30),
        row("a", 1_200_000, 0.0, 0, 9.0, max_steps=5000),
        row("a", 1_200_000, 0.0, 0, 9.0, opponent_run="random", kind="vs_random"),
        row("b", 3_200_000, 0.55, 1, 1.1),
    ]
    spans = study.curve_by_span(rows, "a", 1_000_000, 2_000_000)
    assert list(spans) == [0, 1]
    assert spans[0] == {"score": pytest.approx(0.7), "wins": 8, "games": 20, "closest_approach": pytest.approx(1.25)}
    assert spans[1] == {"score": pytest.approx(0.8), "wins": 12, "games": 20, "closest_approach": pytest.approx(0.95)}
    assert list(study.curve_by_span(rows, "a", 1_000_000)) == [0, 1, 2]  # no budget given: 2,000,384 in 2-3M

    save_results(store, checked_results(pa.Table.from_pylist(rows)))
    store.write_bytes(f"{store.root}/tournaments/broken.parquet", b"not parquet")
    problems = []
    assert study.curve_table(store, ["a", "b", "c"], problems=problems) == [
        "| run | 0-1M | 1-2M | 2-3M | 3-4M |",
        "| --- | --- | --- | --- | --- |",
        "| a | 0.70 8/20 1.25 | 0.80 12/20 0.95 | - | - |",
        "| b | - | - | - | 0.55 1/10 1.10 |",
    ]  # c has no snapshot played against still: no row
    assert len(problems) == 1 and "broken.parquet" in problems[0]
    assert study.main(["--league", store.uri, "--agents"]) == 0
    out, err = capsys.readouterr()
    assert "| a | 0.70 8/20 1.25 | 0.80 12/20 0.95 | - | - |" in out and "broken.parquet" in err
