"""The repository's league, ``league/pretrained`` (the self-play study's runs, docs/learning.md): every snapshot in
it loads and plays a game under its run's rules, each run's training state reads back, so that ``make study``
continues it and ``--league league/pretrained`` plays it from a fresh clone, and its results tables give the
study's report in docs/figures/study (the README's Learning figures)."""

import math
import pathlib

import pytest

from league import study
from league.match import PlayerSpec, load_player, load_policy, play_match
from league.store import LeagueStore, run_config_value
from league.study_report import report_lines

ROOT = pathlib.Path(__file__).resolve().parent.parent
PRETRAINED = LeagueStore(str(ROOT / "league" / "pretrained"))
PROBLEMS: list[str] = []
RUNS = PRETRAINED.runs(PROBLEMS)


def test_the_repository_league_holds_the_study_runs_and_nothing_else():
    assert RUNS and not PROBLEMS, (RUNS, PROBLEMS)
    for run in RUNS:
        config = PRETRAINED.read_run_config(run)
        algo, seed = run_config_value(config, "algo"), run_config_value(config, "seed")
        assert run == f"{algo}-seed{seed}"  # the study's names (Makefile: STUDY_RUNS)


@pytest.mark.parametrize("run", RUNS)
def test_every_snapshot_of_a_shipped_run_loads_and_plays(run):
    config = PRETRAINED.read_run_config(run)
    still = load_player(None, PlayerSpec("still"))
    steps = [snapshot.step for snapshot in PRETRAINED.snapshots(run)]
    assert steps, f"{run} has no snapshot"
    for step in steps:
        policy = load_policy(PRETRAINED, run, step)
        assert (policy.step, policy.algo) == (step, run_config_value(config, "algo"))
        result = play_match(
            policy,
            still,
            games=2,
            max_steps=6,
            player_spec=PlayerSpec(run, step),
            opponent_spec=PlayerSpec("still"),
            fall_z_offset=run_config_value(config, "fall_z_offset"),
        )
        assert result.games == 2 and 0 < result.steps <= 12 and math.isfinite(result.closest_approach)
    if PRETRAINED.exists(PRETRAINED.training_state_path(run)):  # a run in progress: it continues from here
        _, metadata = PRETRAINED.load_training_state(run)
        assert metadata["step"] >= steps[-1]  # a run stopped between saves keeps its state at the stop


def test_the_study_report_in_the_docs_is_what_the_shipped_tables_give():
    measures = study.measure(study.Study.of(PRETRAINED, RUNS))
    assert sorted(measures["runs"]) == ["clip", "pc"] and all(len(r) == 3 for r in measures["runs"].values())
    report = (ROOT / "docs" / "figures" / "study" / "report.md").read_text().splitlines()
    assert report_lines(measures) == report
