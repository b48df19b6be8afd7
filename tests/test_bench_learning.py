"""bench/learning.py picks a long bench up again: a run stopped by a signal, or asked for more steps, continues."""

import importlib.util
import json
import os
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pyarrow.parquet as pq
import pytest

from league.arrays import flatten_state
from league.store import LeagueStore, run_config_value

pytestmark = pytest.mark.multiprocess

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = [
    "--set",
    "num_envs=4",
    "--set",
    "horizon=16",
    "--set",
    "minibatches=4",
    "--set",
    "epochs=1",
    "--set",
    "torch_threads=1",
    "--set",
    "max_cycles=30",
]
SAVE_EVERY_2 = ["--set", "save_every=2"]


def bench(out, total_steps, tiny=TINY + SAVE_EVERY_2, **popen):
    command = [
        sys.executable,
        os.path.join(ROOT, "bench", "learning.py"),
        "--algos",
        "clip",
        "--local",
        "--total-steps",
        str(total_steps),
        "--games",
        "2",
        "--max-steps",
        "20",
        "--history-max-steps",
        "0",
        "--eval-actions",
        "deterministic",
        "--out",
        str(out),
        *tiny,
    ]
    return subprocess.Popen(command, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, **popen)


def load_bench():
    spec = importlib.util.spec_from_file_location("bench_learning", os.path.join(ROOT, "bench", "learning.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_self_play_draw_rate_is_that_of_the_games_against_latest_even_if_the_last_update_had_none():
    self_play_draw_rate = load_bench().self_play_draw_rate

    points = [{"draw_rate": 0.5, "vs_latest_draw_rate": 0.1}] * 19 + [{"draw_rate": 0.5}]  # the last tenth: 2
    assert self_play_draw_rate(points) == pytest.approx(0.1)
    assert self_play_draw_rate([{"draw_rate": 0.25}] * 3) == pytest.approx(0.25)  # no latest kind: every game


def test_each_ablation_knob_but_lr_reverts_something_the_fast_settings_change_and_lr_is_refused(tmp_path):
    from selfplay.presets import preset, settings_changes

    bench_module = load_bench()
    fast = preset("pc", "fast").flat()
    changed = {
        knob
        for knob, fields in bench_module.ABLATION_KNOBS.items()
        if any(fast[f] != bench_module.paper_value("pc", f) for f in fields)
    }
    assert changed == set(bench_module.ABLATION_KNOBS) - {"lr"}  # fast keeps the paper's step size
    assert (
        "action_bound_coef" in settings_changes("fast") and bench_module.paper_value("pc", "action_bound_coef") == 0.0
    )
    command = [
        sys.executable,
        os.path.join(ROOT, "bench", "learning.py"),
        "--algos",
        "pc",
        "--settings",
        "fast",
        "--ablate",
        "opponents,lr",
        "--out",
        str(tmp_path / "out"),
    ]
    done = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "--ablate lr: the settings already use the paper's value (lr=0.0001)" in done.stderr
    assert not (tmp_path / "out").exists()  # refused before anything was written


def test_the_reports_settings_line_shows_the_budget_trained_not_the_settings_default():
    import argparse

    note = load_bench().settings_note(
        argparse.Namespace(settings="fast", total_steps=3_000_000, overrides={"total_steps": 10_000_000, "lr": 1e-4})
    )
    assert "`total_steps=3000000`" in note and "10000000" not in note and "`lr=0.0001`" in note


def final_weights(out):
    return flatten_state(LeagueStore(os.path.join(str(out), "league")).load_snapshot("clip-seed0")[0])


def test_a_stopped_bench_continues_exactly_and_a_longer_one_trains_on(tmp_path):
    whole = bench(tmp_path / "whole", 64 * 30)
    split = bench(tmp_path / "split", 64 * 30)
    curves = tmp_path / "split" / "clip-seed0-curves.json"
    deadline = time.monotonic() + 120
    while not curves.exists() and time.monotonic() < deadline:  # the first snapshot is saved
        time.sleep(0.05)
    split.send_signal(signal.SIGINT)
    output = split.communicate(timeout=120)[0]
    assert split.returncode != 0 and "stopped at step" in output, output
    stopped = json.load(open(curves))
    assert 0 < stopped["steps"] < 64 * 30 and [p["steps"] for p in stopped["points"]][-1] == stopped["steps"]
    again = bench(tmp_path / "split", 64 * 30)
    output = again.communicate(timeout=300)[0]
    assert again.returncode == 0 and f"continuing from step {stopped['steps']:,}" in output, output
    output = whole.communicate(timeout=300)[0]
    assert whole.returncode == 0, output
    # a line per update: the sampling rate, alpha, and the KL of each cascade level (clip: the one policy)
    assert re.search(
        r"^clip-seed0: update 1/30 steps 64 [\d,]+ steps/s alpha [\d.]+ len .* KL self \[[^ \]]+\] \(",
        output,
        re.MULTILINE,
    ), output
    report = (tmp_path / "whole" / "report.md").read_text()
    assert "| still: fell " in report and " draws frozen |" in report  # how the final snapshot's games ended
    a, b = final_weights(tmp_path / "whole"), final_weights(tmp_path / "split")
    assert a and a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)
    points = json.load(open(curves))["points"]
    assert [p["steps"] for p in points] == [64 * u for u in range(1, 31)]  # every update once
    # without --set save_every: the bench's own interval (a tenth of the updates) would now differ
    # from the stored run's, which the longer run keeps
    longer = bench(tmp_path / "split", 64 * 34, tiny=TINY)
    output = longer.communicate(timeout=300)[0]
    assert longer.returncode == 0 and "continuing from step 1,920" in output, output
    assert json.load(open(curves))["steps"] == 64 * 34


def test_a_complete_runs_evaluation_is_reused_while_its_settings_hold_and_measured_again_when_they_change(tmp_path):
    history = TINY + SAVE_EVERY_2 + ["--history-max-steps", "20", "--history-sample", "2"]
    first = bench(tmp_path, 64 * 4, tiny=history)
    output = first.communicate(timeout=300)[0]
    assert first.returncode == 0 and "reusing its evaluation" not in output, output
    path = tmp_path / "clip-seed0-evaluation.json"
    stored = json.load(open(path))
    assert stored["settings"]["snapshots"] == [128, 256] and stored["evaluation"]["history"]
    for pair in stored["evaluation"]["final"]:  # [[opponent, mode], score]
        if pair[0][0] == "random":
            pair[1] = 0.123  # a figure no tiny bench measures: seen again only if reused
    path.write_text(json.dumps(stored))
    again = bench(tmp_path, 64 * 4, tiny=history)
    output = again.communicate(timeout=300)[0]
    assert again.returncode == 0 and "reusing its evaluation" in output and "vs_random=0.12 " in output, output
    assert "vs_history=" in output and "vs_history=nan" not in output
    stored["settings"]["snapshots_sha256"] = "0" * 64  # as if the run had been deleted and trained again
    path.write_text(json.dumps(stored))
    retrained = bench(tmp_path, 64 * 4, tiny=history)
    output = retrained.communicate(timeout=300)[0]
    assert retrained.returncode == 0 and "reusing its evaluation" not in output and "vs_random=0.12 " not in output
    assert json.load(open(path))["settings"]["snapshots_sha256"] != "0" * 64
    more_games = bench(tmp_path, 64 * 4, tiny=history + ["--games", "3"])
    output = more_games.communicate(timeout=300)[0]
    assert more_games.returncode == 0 and "reusing its evaluation" not in output, output
    assert json.load(open(path))["settings"]["games"] == 3


def test_a_run_of_the_ablation_plays_the_settings_final_snapshot_and_the_report_shows_the_score(tmp_path):
    tiny = TINY + SAVE_EVERY_2 + ["--set", "init_log_std=-1.0", "--ablate", "init_log_std"]
    done = bench(tmp_path, 64 * 4, tiny=tiny)
    output = done.communicate(timeout=300)[0]
    assert done.returncode == 0 and " vs_settings=" in output, output
    stored = json.load(open(tmp_path / "clip-seed0-no-init-log-std-evaluation.json"))
    assert stored["settings"]["against"] == "clip-seed0" and len(stored["settings"]["against_sha256"]) == 64
    assert "vs_settings" not in json.load(open(tmp_path / "clip-seed0-evaluation.json"))["evaluation"]
    [finals] = (tmp_path / "league" / "tournaments").glob("finals_*.parquet")
    table = pq.read_table(finals).to_pylist()
    assert [(r["player_run"], r["player_step"], r["opponent_run"], r["opponent_step"]) for r in table] == [
        ("clip-seed0-no-init-log-std", 256, "clip-seed0", 256)
    ]
    assert stored["evaluation"]["vs_settings"] == table[0]["score"]
    report = (tmp_path / "report.md").read_text()
    ablation = report.split("## Ablation")[1]
    assert (
        "| final vs the settings' final |" in ablation
        and "| final vs the settings' final |" not in report.split("## Ablation")[0]
    )
    row = next(line for line in ablation.splitlines() if line.startswith("| clip-seed0-no-init-log-std |"))
    header = next(line for line in ablation.splitlines() if line.startswith("| run |"))
    assert row.count("|") == header.count("|")
    assert f"| {table[0]['score']:.2f} |" in row and "settings' run: fell " in row


def test_the_fall_rule_knobs_run_plays_the_settings_final_under_the_settings_fall_rule(tmp_path):
    """The `fall_rule` row trained under another fall rule than the settings' run: its final-against-final
    match is played under the settings' (a tournament of runs of two rules is otherwise refused)."""
    tiny = TINY + SAVE_EVERY_2 + ["--set", "fall_z_offset=-0.5", "--ablate", "fall_rule"]
    done = bench(tmp_path, 32 * 4, tiny=tiny)
    output = done.communicate(timeout=300)[0]
    assert done.returncode == 0 and " vs_settings=" in output, output
    store = LeagueStore(str(tmp_path / "league"))
    assert run_config_value(store.read_run_config("clip-seed0-no-fall-rule"), "fall_z_offset") == 0.0
    tournaments = tmp_path / "league" / "tournaments"
    [finals] = tournaments.glob("finals_*.parquet")
    [row] = pq.read_table(finals).to_pylist()
    assert (row["player_run"], row["opponent_run"], row["fall_z_offset"]) == (
        "clip-seed0-no-fall-rule",
        "clip-seed0",
        -0.5,
    )
    # its matches against the references keep the rule it trained with
    still = [pq.read_table(p).to_pylist() for p in tournaments.glob("vs-still_clip-seed0-no-fall-rule_*.parquet")]
    assert still and all(r["fall_z_offset"] == 0.0 for table in still for r in table)
    assert "under clip-seed0's fall rule" in (tmp_path / "report.md").read_text()


def test_a_row_another_process_is_training_is_skipped_and_named_and_the_rows_after_it_go_on(tmp_path):
    """Two benches with one --out share the ablation's rows: a row whose lease is held is left to its holder."""
    held = LeagueStore(str(tmp_path / "league")).lease_run("clip-seed0-no-init-log-std")
    try:
        tiny = (
            TINY
            + SAVE_EVERY_2
            + ["--set", "init_log_std=-1.0", "--set", "fall_z_offset=-0.5", "--ablate", "init_log_std,fall_rule"]
        )
        done = bench(tmp_path, 32 * 4, tiny=tiny)
        output = done.communicate(timeout=300)[0]
    finally:
        held.release()
    assert done.returncode == 0, output
    assert "skipped: run 'clip-seed0-no-init-log-std' is being trained by another trainer" in output
    assert output.rstrip().endswith(
        "skipped, being trained by another process: clip-seed0-no-init-log-std; the "
        "report lacks them until the same command runs again once they are done"
    )
    store = LeagueStore(str(tmp_path / "league"))
    assert not store.has_run("clip-seed0-no-init-log-std") and store.has_run("clip-seed0-no-fall-rule")
    ablation = (tmp_path / "report.md").read_text().split("## Ablation")[1]
    assert "| clip-seed0-no-fall-rule |" in ablation and "clip-seed0-no-init-log-std" not in ablation


def test_a_bench_whose_settings_run_another_process_is_training_stops_before_the_ablation(tmp_path):
    held = LeagueStore(str(tmp_path / "league")).lease_run("clip-seed0")
    try:
        done = bench(tmp_path, 32 * 4, tiny=TINY + ["--set", "init_log_std=-1.0", "--ablate", "init_log_std"])
        output = done.communicate(timeout=300)[0]
    finally:
        held.release()
    assert done.returncode == 1, output
    assert "run 'clip-seed0' is being trained by another trainer" in output and "needs it complete" in output
    assert not LeagueStore(str(tmp_path / "league")).has_run("clip-seed0-no-init-log-std")


def test_the_recent_score_averages_the_last_snapshots_and_the_row_has_a_cell_for_each_column():
    bench_module = load_bench()
    still = [(step, 0.5) for step in range(1, 6)] + [(6, 0.6), (7, 0.7), (8, 0.8), (9, 0.9), (10, 1.0)]
    assert bench_module.recent_score(list(reversed(still))) == pytest.approx(0.8)  # steps 6-10, whatever the order
    assert bench_module.recent_score(still[:2]) == pytest.approx(0.5)  # fewer snapshots than five: all of them
    keyed = {(o, m): 0.5 for o in ("random", "still") for m in ("deterministic",)}
    row = {
        "label": "pc-seed0",
        "steps": 10,
        "seconds": 60.0,
        "points": [{"episode_length": 300, "draw_rate": 0.2}],
        "eval": {
            "final": keyed,
            "approach": keyed,
            "faults": {},
            "history": [(1, 0.6)],
            "curves": {"random": still, "still": still},
        },
    }
    line, [header, _] = bench_module.row_line(row, ["deterministic"]), bench_module.table_header(["deterministic"])
    assert "| 0.50 | 0.80 |" in line and "| vs still (deterministic) | vs still, last 5 snapshots" in header
    assert line.count("|") == header.count("|")
    assert " vs_still_last5=0.80 " in bench_module.headline(row, ["deterministic"])


def test_an_ablation_row_of_another_batch_saves_its_snapshots_as_far_apart_in_steps_as_the_settings():
    from selfplay.presets import preset

    module = load_bench()
    fast = preset("pc", "fast").replace(total_steps=3_000_000)
    paper_batch = fast.replace(horizon=8192)
    every = module.ablation_save_every(paper_batch, fast)
    assert (fast.run.save_every, fast.recipe.batch_steps, paper_batch.recipe.batch_steps, every) == (
        80,
        2048,
        131072,
        1,
    )
    assert paper_batch.num_updates // every >= 10  # a curve and a history to play, not the final snapshot only
    assert module.ablation_save_every(fast, fast) == fast.run.save_every  # a row of the same batch: unchanged
    half = fast.replace(horizon=64)
    assert module.ablation_save_every(half, fast) == 160


def test_a_bench_run_keeps_its_save_interval_when_it_continues():
    from selfplay.presets import preset

    module = load_bench()
    fast = preset("pc", "fast").replace(total_steps=3_000_000)
    paper_batch = fast.replace(horizon=8192)
    # a row of the ablation: the settings' spacing when it begins, its stored interval when it continues
    # (a resumed run refuses another interval: the batch row stopped midway once could not continue)
    assert module.save_interval(paper_batch, fast, None) == 1
    assert module.save_interval(paper_batch, fast, {"save_every": 1}) == 1
    assert module.save_interval(fast, fast, {"save_every": 80}) == 80
    # the preset's interval: about ten snapshots, as the stored run began when it continues with more steps
    plain = preset("pc").replace(total_steps=131072 * 30)  # the paper's batch: 30 updates
    assert plain.run.save_every == 10 and module.save_interval(plain, None, None) == 3
    assert module.save_interval(plain, None, {"save_every": 2}) == 2
    # a row of the ablation of settings at the preset's interval keeps the settings' run's ten snapshots
    assert module.save_interval(plain.replace(horizon=plain.recipe.horizon * 3), plain, None) == 1
    assert module.save_interval(fast.replace(save_every=7), None, None) == 7  # asked
