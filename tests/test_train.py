"""Local self-play training end to end: presets, refusals, snapshots that act, exact resume."""

import dataclasses
import glob
import math
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from envs import sumo_ant_v0
from envs.vector import SumoAntVectorEnv
from league.arrays import flatten_state
from league.match import load_policy
from league.store import LeagueStore
from selfplay.config import TrainConfig, parse_args
from selfplay.learner import Learner
from selfplay.presets import preset
from selfplay.rollout import CollectorSettings, RolloutCollector, shaping_alpha
from selfplay.trainer import Trainer, TrainingDiverged

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = dict(num_envs=2, horizon=256, minibatches=4, epochs=2, save_every=2, quiet=True)


def tiny_config(tmp_path, algo="pc", **overrides) -> TrainConfig:
    values = dict(TINY, total_steps=4 * 512, league=str(tmp_path), seed=3)
    values.update(overrides)
    return preset(algo).replace(**values).validate()


def cascade_arrays(trainer):
    return {k: v.detach().clone() for k, v in trainer.learner.cascade.state_dict().items()}


def test_presets_reproduce_the_papers_self_play_column():
    for algo in ("pc", "fixed_kl", "adaptive_kl", "clip"):
        config, _ = parse_args(["--local", "--algo", algo])
        assert (config.recipe.num_envs, config.recipe.horizon, config.recipe.epochs, config.recipe.minibatches) == (
            16,
            8192,
            6,
            32,
        )
        assert (config.recipe.gamma, config.recipe.gae_lambda, config.recipe.lr, config.recipe.vf_coef) == (
            0.995,
            0.95,
            1e-4,
            0.5,
        )
        assert (
            config.recipe.max_grad_norm == 0.5 and config.recipe.hidden == 64 and config.recipe.draw_reward == -2000.0
        )
        assert (
            config.recipe.shaping_fraction == 0.15
            and config.run.save_every == 10
            and config.recipe.learn_from == "seat0"
        )
        assert config.algo.algo == algo and config.run.run_id == f"{algo}-seed0"
    pc, _ = parse_args(["--local"])
    assert (pc.algo.num_policies, pc.algo.beta, pc.algo.omega_12, pc.algo.omega) == (8, 0.1, 0.25, 4.0)
    clip, _ = parse_args(["--local", "--algo", "clip", "--clip-coef", "0.3"])
    assert clip.algo.num_policies == 1 and clip.algo.clip_coef == 0.3
    adaptive, _ = parse_args(["--local", "--algo", "adaptive_kl"])
    assert adaptive.algo.d_targ == 0.01


@pytest.mark.parametrize(
    "argv, named",
    [
        (["--gamma", "1.5"], "--gamma"),
        (["--algo", "ppo"], "--algo"),
        (["--num-envs", "0"], "--num-envs"),
        (["--algo", "clip", "--num-policies", "4"], "--num-policies"),
        (["--minibatches", "7"], "--minibatches"),
        (["--learn-from", "seat1"], "--learn-from"),
        (["--kl-direction", "sideways"], "--kl-direction"),
        (["--run-id", "a/b"], "--run-id"),
        (["--total-steps", "100"], "--total-steps"),
        (["--lr", "-1"], "--lr"),
        (["--horizon", "many"], "--horizon"),
        (["--init-log-std", "nan"], "--init-log-std"),
        (["--torch-threads", "100000"], "--torch-threads"),
        (["--omega-12", "1e308"], "--omega-12"),
        (["--omega", "1e40"], "--omega"),
        (["--run-id", "a" * 300], "--run-id"),
        (["--seed", "-1"], "--seed"),
        (["--hidden", "5000"], "--hidden"),
    ],
)
def test_bad_flags_are_refused_with_a_message_naming_them(argv, named, capsys):
    with pytest.raises(SystemExit) as exit_info:
        parse_args(["--local"] + argv)
    assert exit_info.value.code == 2
    assert named in capsys.readouterr().err


def test_initial_log_std_and_reward_scaling_are_set_from_the_flags():
    config, _ = parse_args(["--local", "--init-log-std", "-0.5", "--normalise-rewards"])
    learner = Learner(config)
    assert learner.cascade.log_std.shape == (8, 8) and torch.all(learner.cascade.log_std == -0.5)
    assert learner.reward_normaliser is not None and learner.reward_normaliser.returns.shape == (16,)
    plain, _ = parse_args(["--local"])
    assert Learner(plain).reward_normaliser is None


def test_rewards_are_mixed_by_alpha_and_both_seats_can_be_learnt():
    config = (
        preset("clip").replace(num_envs=2, horizon=64, total_steps=500, minibatches=4, learn_from="both").validate()
    )
    learner = Learner(config)
    collector = RolloutCollector(
        SumoAntVectorEnv(2),
        CollectorSettings(horizon=64, learn_from="both", total_steps=500, shaping_fraction=0.15, run_games=2),
    )
    collector.reset(seed=0)
    batch, stats = collector.collect(learner.policy, 0, torch.Generator().manual_seed(0))
    assert batch.obs.shape == (64, 4, 120) and batch.old_mean.shape == (1, 64, 4, 8)
    alpha = np.array([shaping_alpha(t * 2, 500, 0.15) for t in range(64)])[:, None]
    np.testing.assert_allclose(batch.rewards, alpha * batch.shaping_rewards + (1 - alpha) * batch.main_rewards)
    assert alpha[0, 0] == 1.0 and alpha[-1, 0] == 0.0
    # the seats of one game are two streams, and they see each other's side of the same game
    assert not np.array_equal(batch.obs[:, 0], batch.obs[:, 1])
    np.testing.assert_array_equal(batch.obs[:, 0, 107:114], batch.obs[:, 1, 0:7])


def test_short_seeded_run_saves_snapshots_that_load_and_act(tmp_path):
    config = tiny_config(tmp_path)
    trainer = Trainer(config)
    trainer.run()
    trainer.close()
    store = LeagueStore(str(tmp_path))
    assert store.runs() == [config.run.run_id]
    assert [s.step for s in store.snapshots(config.run.run_id)] == [1024, 2048]
    policy = load_policy(store, config.run.run_id)
    assert policy.step == 2048 and policy.algo == "pc" and policy.metadata["config"]["run"]["seed"] == 3
    assert policy.cascade.num_policies == 8
    for k, (a, b) in enumerate(
        zip(policy.cascade.state_dict().values(), trainer.learner.cascade.state_dict().values())
    ):
        assert torch.equal(a, b)
    env = sumo_ant_v0.parallel_env(max_cycles=50)
    observations, _ = env.reset(seed=0)
    generator = torch.Generator().manual_seed(0)
    while env.agents:
        actions = {
            "ant_0": policy.act(observations["ant_0"]),
            "ant_1": policy.act(observations["ant_1"], deterministic=False, policy_index=7, generator=generator),
        }
        assert actions["ant_0"].shape == (8,) and np.all(np.isfinite(actions["ant_0"]))
        observations, *_ = env.step(actions)
    batch_actions = policy.act(np.zeros((5, 120)))
    assert batch_actions.shape == (5, 8)
    with pytest.raises(ValueError, match="policy_index"):
        policy.act(np.zeros(120), policy_index=8)


def test_seeded_runs_are_reproducible(tmp_path):
    a = Trainer(tiny_config(tmp_path / "a", total_steps=2 * 512))
    a.run()
    b = Trainer(tiny_config(tmp_path / "b", total_steps=2 * 512))
    b.run()
    c = Trainer(tiny_config(tmp_path / "c", total_steps=2 * 512, seed=4))
    c.run()
    wa, wb, wc = cascade_arrays(a), cascade_arrays(b), cascade_arrays(c)
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    assert not all(torch.equal(wa[k], wc[k]) for k in wa)


@pytest.mark.parametrize(
    "algo, first, options",
    [
        ("pc", 2, {}),
        ("adaptive_kl", 1, {}),
        ("clip", 1, dict(normalise_rewards=True, init_log_std=-0.5)),
        ("pc", 1, dict(value_net="separate")),
        ("pc", 2, dict(value_streams="split", normalise_rewards=True, opponents="latest=0.5,history=0.5")),
    ],
)
def test_resume_continues_exactly(tmp_path, algo, first, options):
    overrides = dict(algo=algo, **options)
    straight = Trainer(tiny_config(tmp_path / "straight", **overrides))
    straight.run()
    split = Trainer(tiny_config(tmp_path / "split", **overrides))
    split.run(stop_after=first)
    split.close()
    resumed = Trainer(tiny_config(tmp_path / "split", resume=True, **overrides))
    assert resumed.updates == first
    resumed.run()
    assert resumed.steps == straight.steps == 4 * 512
    ws, wr = cascade_arrays(straight), cascade_arrays(resumed)
    assert all(torch.equal(ws[k], wr[k]) for k in ws)
    assert np.array_equal(straight.learner.normaliser.mean, resumed.learner.normaliser.mean)
    assert straight.learner.beta == resumed.learner.beta
    if options.get("normalise_rewards"):
        assert straight.learner.reward_normaliser.scale == resumed.learner.reward_normaliser.scale
        assert np.array_equal(straight.learner.reward_normaliser.returns, resumed.learner.reward_normaliser.returns)
    if options.get("value_streams") == "split":
        assert straight.learner.shaping_normaliser.scale == resumed.learner.shaping_normaliser.scale
    a, b = LeagueStore(str(tmp_path / "straight")), LeagueStore(str(tmp_path / "split"))
    arrays_a = flatten_state(a.load_snapshot(straight.config.run.run_id)[0])
    arrays_b = flatten_state(b.load_snapshot(straight.config.run.run_id)[0])
    assert all(np.array_equal(arrays_a[k], arrays_b[k]) for k in arrays_a)


def test_runs_are_never_overwritten_and_resume_checks_settings(tmp_path):
    first = Trainer(tiny_config(tmp_path, total_steps=512))
    first.run()
    first.close()
    with pytest.raises(FileExistsError, match="--resume"):
        Trainer(tiny_config(tmp_path, total_steps=512))
    with pytest.raises(ValueError, match="gamma"):
        Trainer(tiny_config(tmp_path, total_steps=1024, resume=True, gamma=0.9))
    with pytest.raises(FileNotFoundError, match="other-run"):
        Trainer(tiny_config(tmp_path, run_id="other-run", resume=True))
    more = Trainer(tiny_config(tmp_path, total_steps=1024, resume=True))  # a longer budget is fine
    more.run()
    more.close()
    assert more.steps == 1024


def test_a_resumed_run_asked_for_more_steps_keeps_alphas_schedule_with_the_fraction_that_keeps_it(tmp_path):
    """Budget and fraction changed together (same span): the run continues exactly as the longer one would have."""
    straight = Trainer(tiny_config(tmp_path / "straight", total_steps=4 * 512, shaping_fraction=2.0))
    alphas_straight = []
    straight.run(on_update=lambda report, path: alphas_straight.append(report.games["alpha"]))
    first = Trainer(tiny_config(tmp_path / "split", total_steps=2 * 512, shaping_fraction=4.0))
    alphas_split = []
    first.run(on_update=lambda report, path: alphas_split.append(report.games["alpha"]))
    first.close()
    with pytest.raises(ValueError, match="shaping_fraction: stored 4.0, asked 3.0"):  # the schedule would move
        Trainer(tiny_config(tmp_path / "split", total_steps=4 * 512, shaping_fraction=3.0, resume=True))
    moved = Trainer(tiny_config(tmp_path / "split", total_steps=4 * 512, shaping_fraction=4.0, resume=True))
    assert "reaches 0 at step 8,192 instead of 4,096; shaping_fraction=2 keeps it" in moved.resume_warning
    moved.close()
    kept = Trainer(tiny_config(tmp_path / "split", total_steps=4 * 512, shaping_fraction=2.0, resume=True))
    assert kept.resume_warning == ""
    kept.run(on_update=lambda report, path: alphas_split.append(report.games["alpha"]))
    assert alphas_split == alphas_straight and len(set(alphas_straight)) == 4
    ws, wk = cascade_arrays(straight), cascade_arrays(kept)
    assert all(torch.equal(ws[k], wk[k]) for k in ws)


def test_a_run_that_died_before_its_first_save_resumes_from_the_beginning(tmp_path):
    dead = Trainer(tiny_config(tmp_path, total_steps=1024))  # wrote run.json, then stopped before saving
    dead.close()
    with pytest.raises(FileExistsError, match="stopped before its first save: --resume starts it"):
        Trainer(tiny_config(tmp_path, total_steps=1024))
    resumed = Trainer(tiny_config(tmp_path, total_steps=1024, resume=True))
    assert resumed.steps == 0
    resumed.run()
    resumed.close()
    assert [s.step for s in LeagueStore(str(tmp_path)).snapshots(resumed.config.run.run_id)] == [1024]


def test_a_non_finite_loss_stops_training_and_keeps_the_last_good_snapshot(tmp_path):
    trainer = Trainer(tiny_config(tmp_path, save_every=1))
    real_update, calls = trainer.learner.update, []

    def update(batch):
        metrics = real_update(batch)
        calls.append(1)
        return dataclasses.replace(metrics, value_loss=float("nan")) if len(calls) == 2 else metrics

    trainer.learner.update = update
    with pytest.raises(TrainingDiverged, match=r"update 2 .*non-finite loss \(value_loss nan\).*step-000000000512"):
        trainer.run()
    trainer.close()
    store = LeagueStore(str(tmp_path))
    assert [s.step for s in store.snapshots(trainer.config.run.run_id)] == [512]
    assert store.load_training_state(trainer.config.run.run_id)[1]["step"] == 512


@pytest.mark.multiprocess
def test_non_finite_rewards_stop_the_command_with_nothing_saved(tmp_path):
    league = tmp_path / "league"
    command = [
        sys.executable,
        os.path.join(ROOT, "selfplay", "train.py"),
        "--local",
        "--algo",
        "clip",
        "--num-envs",
        "2",
        "--horizon",
        "64",
        "--minibatches",
        "2",
        "--epochs",
        "1",
        "--total-steps",
        "256",
        "--save-every",
        "1",
        "--max-cycles",
        "5",
        "--shaping-fraction",
        "0",
        "--draw-reward",
        "1e308",
        "--league",
        str(league),
        "--run-id",
        "huge",
        "--quiet",
    ]
    done = subprocess.run(command, capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert done.returncode == 1, done.stdout + done.stderr
    assert "non-finite loss" in done.stderr and "none (none was saved yet)" in done.stderr
    assert LeagueStore(str(league)).snapshots("huge") == []


def test_a_bad_league_is_refused_before_anything_starts(tmp_path, capsys):
    from selfplay import train as command

    assert command.main(["--local", "--league", "/etc/passwd", "--run-id", "x"]) == 2
    assert "is a file, not a folder" in capsys.readouterr().err


@pytest.mark.multiprocess
def test_a_second_trainer_of_a_run_is_refused_and_a_stopped_run_exits_non_zero(tmp_path):
    """Two processes with the same --run-id: the second is refused while the first trains; SIGTERM exits 143.

    (Without the lease, the second, resuming, trained the same run at the same time and both exited 0.)
    """
    league = tmp_path / "league"

    def trainer(*flags):
        command = [
            sys.executable,
            os.path.join(ROOT, "selfplay", "train.py"),
            "--local",
            "--algo",
            "clip",
            "--num-envs",
            "2",
            "--horizon",
            "128",
            "--minibatches",
            "2",
            "--epochs",
            "1",
            "--total-steps",
            str(200 * 256),
            "--save-every",
            "1",
            "--league",
            str(league),
            "--run-id",
            "shared",
            "--seed",
            "1",
            "--quiet",
            *flags,
        ]
        return subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path)

    first = trainer()
    deadline = time.monotonic() + 180
    while not (league / "shared" / "snapshots").exists():  # it holds the lease and has saved
        assert first.poll() is None and time.monotonic() < deadline, first.communicate()
        time.sleep(0.2)
    second = trainer("--resume")
    out, err = second.communicate(timeout=300)
    assert second.returncode == 2 and "being trained by another trainer" in err, out + err
    first.send_signal(signal.SIGTERM)
    out, err = first.communicate(timeout=300)
    assert first.returncode == 128 + signal.SIGTERM, out + err
    assert "training state saved" in out
    store = LeagueStore(str(league))
    steps = [s.step for s in store.snapshots("shared")]
    assert steps == list(range(256, steps[-1] + 1, 256))  # one writer: every update once, in order
    assert store.load_training_state("shared")[1]["step"] == steps[-1]
    assert not (league / "shared" / "owner.json").exists()  # the first gave its lease back


SECOND_SIGNAL = """
import os, signal, sys
from league.store import LeagueStore
from selfplay.train import StopRequest
store = LeagueStore(sys.argv[1])
path = store.root + "/run/state.arrow"
store.write_bytes(path, b"old")
StopRequest().install()
real_fsync = os.fsync

def interrupted(fd):
    os.kill(os.getpid(), signal.SIGTERM)  # the first: save after this update, then stop
    os.kill(os.getpid(), signal.SIGTERM)  # the second, in the middle of the save: stop at once
    real_fsync(fd)

os.fsync = interrupted
store.write_bytes(path, b"new" * 1000)
print("the write went on")
"""


@pytest.mark.multiprocess
def test_a_second_signal_during_a_save_leaves_no_debris(tmp_path):
    done = subprocess.run(
        [sys.executable, "-c", SECOND_SIGNAL, str(tmp_path)], capture_output=True, text=True, timeout=120, cwd=ROOT
    )
    assert done.returncode == 128 + signal.SIGTERM, done.stdout + done.stderr
    assert "the write went on" not in done.stdout
    assert os.listdir(tmp_path / "run") == ["state.arrow"]  # no .tmp-* file
    assert (tmp_path / "run" / "state.arrow").read_bytes() == b"old"


@pytest.mark.multiprocess
def test_command_line_trains_and_writes_tensorboard(tmp_path):
    league = tmp_path / "league"
    command = [
        sys.executable,
        os.path.join(ROOT, "selfplay", "train.py"),
        "--local",
        "--algo",
        "clip",
        "--num-envs",
        "2",
        "--horizon",
        "128",
        "--minibatches",
        "2",
        "--epochs",
        "1",
        "--total-steps",
        "512",
        "--save-every",
        "1",
        "--league",
        str(league),
        "--run-id",
        "cli-run",
    ]
    done = subprocess.run(command, capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert "snapshot" in done.stdout and "steps/s" in done.stdout and "win" in done.stdout
    assert [s.step for s in LeagueStore(str(league)).snapshots("cli-run")] == [256, 512]
    assert glob.glob(str(league / "cli-run" / "tensorboard" / "events.out.tfevents.*"))
    again = subprocess.run(command, capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert again.returncode == 2 and "already exists" in again.stderr
    refused = subprocess.run(command[:3] + ["--gamma", "3"], capture_output=True, text=True, timeout=300)
    assert refused.returncode == 2 and "--gamma" in refused.stderr


def test_overlap_needs_ray(tmp_path):
    with pytest.raises(ValueError, match="--overlap needs Ray"):
        Trainer(tiny_config(tmp_path, overlap=True))
    assert not LeagueStore(str(tmp_path)).runs()  # refused before anything was written


def test_the_sampling_rate_is_the_workers_own_when_the_learner_barely_waited_for_an_overlapped_batch(tmp_path):
    from selfplay.train import progress_line
    from selfplay.trainer import report_scalars

    config = tiny_config(tmp_path)
    trainer = Trainer(config)
    report = trainer.train_one_update()
    trainer.close()
    assert report.worker_seconds > 0 and report.sampling_seconds == report.worker_seconds
    overlapped = dataclasses.replace(report, collect_seconds=1e-6, worker_seconds=2.0)  # the batch was waiting
    assert (
        report_scalars(overlapped, config.recipe.batch_steps)["charts/sampling_steps_per_second"]
        == config.recipe.batch_steps / 2
    )
    assert f"(sampling {config.recipe.batch_steps / 2:,.0f}, " in progress_line(overlapped, config)
    unmeasured = dataclasses.replace(report, collect_seconds=4.0, worker_seconds=0.0)
    assert f"(sampling {config.recipe.batch_steps / 4:,.0f}, " in progress_line(unmeasured, config)


def test_a_shaping_fraction_above_one_leaves_alpha_above_zero_at_the_end():
    config = TrainConfig().replace(shaping_fraction=5.0, total_steps=1_000_000).validate()
    assert shaping_alpha(0, config.run.total_steps, 5.0) == 1.0
    assert shaping_alpha(config.run.total_steps, config.run.total_steps, 5.0) == pytest.approx(0.8)
    assert shaping_alpha(config.run.total_steps // 2, config.run.total_steps, 5.0) == pytest.approx(0.9)
    for bad_value in (-0.1, math.inf, math.nan):
        with pytest.raises(ValueError, match="shaping_fraction|shaping-fraction"):
            TrainConfig().replace(shaping_fraction=bad_value).validate()


@pytest.mark.multiprocess
def test_the_command_starts_a_ray_of_its_own_without_the_dashboard(tmp_path):
    """Without RAY_ADDRESS the command starts Ray on this machine, and a laptop run pays for none of the
    dashboard's processes unless --dashboard asks for them."""
    sys.path.insert(0, os.path.join(ROOT, "bench"))
    from train_throughput import descendants

    command = [
        sys.executable,
        os.path.join(ROOT, "selfplay", "train.py"),
        "--algo",
        "clip",
        "--num-workers",
        "1",
        "--num-envs",
        "2",
        "--horizon",
        "64",
        "--minibatches",
        "2",
        "--epochs",
        "1",
        "--total-steps",
        "256",
        "--league",
        str(tmp_path),
        "--run-id",
        "own-ray",
        "--quiet",
        "--no-compile",
    ]
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    process = subprocess.Popen(
        command, cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    seen = set()
    while process.poll() is None:
        for pid in descendants(process.pid):
            try:
                with open(f"/proc/{pid}/cmdline") as f:
                    seen.add(f.read().replace("\0", " ")[:80])
            except OSError:
                pass
        time.sleep(0.2)
    assert process.returncode == 0, process.stderr.read()
    assert any(name.startswith("ray::RolloutWorkerActor") for name in seen), seen  # it did run on Ray
    assert not [name for name in seen if name.startswith("ray-dashboard-")], seen
    assert [s.step for s in LeagueStore(str(tmp_path)).snapshots("own-ray")] == [256]
