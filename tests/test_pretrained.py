"""The repository's leagues, ``league/pretrained`` and ``league/study2`` (the two self-play studies' runs,
docs/learning.md), and the lab's (``league/screens``: screens in progress; ``league/probes/*``: the finals of the
probes after the second study): every snapshot in them loads and plays a game under its run's rules, each run's
training state reads back, so that ``make study`` (or ``--resume``) continues it and ``--league league/pretrained``
plays it from a fresh clone, and each study league's results tables give its study's report (docs/figures/study,
the README's Learning figures, and docs/figures/study2)."""

import math
import pathlib

import pytest

from league import study
from league.match import PlayerSpec, load_player, load_policy, play_match
from league.store import LeagueStore, run_config_value
from league.study_report import report_lines

ROOT = pathlib.Path(__file__).resolve().parent.parent
# Each shipped league and the folder of its study's report.
REPORTS = {"pretrained": "study", "study2": "study2"}
LAB = ["screens", *sorted(f"probes/{p.name}" for p in (ROOT / "league" / "probes").iterdir() if p.is_dir())]
"""The lab's leagues: runs kept for the lab notes of docs/learning.md, not a study's."""
LEAGUES = {name: LeagueStore(str(ROOT / "league" / name)) for name in [*REPORTS, *LAB]}
PROBLEMS: dict[str, list[str]] = {name: [] for name in LEAGUES}
RUNS = {name: league.runs(PROBLEMS[name]) for name, league in LEAGUES.items()}


@pytest.mark.parametrize("name", LEAGUES)
def test_a_repository_league_holds_its_study_runs_and_nothing_else(name):
    assert RUNS[name] and not PROBLEMS[name], (RUNS[name], PROBLEMS[name])
    if name in LAB:  # named as their lab notes name them
        return
    for run in RUNS[name]:
        config = LEAGUES[name].read_run_config(run)
        algo, seed = run_config_value(config, "algo"), run_config_value(config, "seed")
        assert run == f"{algo}-seed{seed}"  # the study's names (Makefile: STUDY_RUNS)


@pytest.mark.parametrize(("name", "run"), [(name, run) for name, runs in RUNS.items() for run in runs])
def test_every_snapshot_of_a_shipped_run_loads_and_plays(name, run):
    league = LEAGUES[name]
    config = league.read_run_config(run)
    still = load_player(None, PlayerSpec("still"))
    steps = [snapshot.step for snapshot in league.snapshots(run)]
    assert steps, f"{run} has no snapshot"
    for step in steps:
        policy = load_policy(league, run, step)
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
    if league.exists(league.training_state_path(run)):  # a run in progress: it continues from here
        _, metadata = league.load_training_state(run)
        assert metadata["step"] >= steps[-1]  # a run stopped between saves keeps its state at the stop


@pytest.mark.parametrize("name", REPORTS)
def test_the_study_report_in_the_docs_is_what_the_shipped_tables_give(name):
    measures = study.measure(study.Study.of(LEAGUES[name], RUNS[name]))
    assert sorted(measures["runs"]) == ["clip", "pc"] and all(len(r) == 3 for r in measures["runs"].values())
    report = (ROOT / "docs" / "figures" / REPORTS[name] / "report.md").read_text().splitlines()
    assert report_lines(measures) == report
