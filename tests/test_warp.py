"""The MuJoCo Warp form of the batched games (envs/warp_vector.py) on Warp's CPU device.

Warp's float32 physics cannot follow C's trajectories for long (the game is chaotic), so the
physics is compared one control step from recorded C states; the rules run the same code as
C's (tests/test_rules.py) and are checked here on what the two backends compute from the same
states. The first test to build an env compiles Warp's kernels (about a minute of CPU time, cached in
~/.cache/warp after).
"""

import sys

import numpy as np
import pytest
import torch

if sys.version_info < (3, 11):  # the gpu extra installs nothing there
    pytest.skip("MuJoCo Warp needs Python >= 3.11", allow_module_level=True)

from envs import game, scene  # noqa: E402
from envs.game import MAX_ACTION, GameConfig, Outcome, SumoAntGames  # noqa: E402
from envs.vector import SumoAntVectorEnv  # noqa: E402
from envs.warp_vector import SOLVER_ITERATIONS, WarpSumoAntVectorEnv  # noqa: E402

pytestmark = pytest.mark.warp

RECORD_AT = (10, 40, 80, 120, 160, 200, 240, 280)
"""Control steps of the recorded C games at which their state is taken (the ants close in from 0.6)."""
C_GAMES = 16
# One control step from a shared state, Warp against C (measured: see docs/gpu.md).
QPOS_TOL = 1e-2
"""Largest difference of any qpos entry (measured on these 128 states: 5.0e-3, with an ant on the floor)."""
ON_MAT_QPOS_TOL = 1e-4
"""The same in the games where both ants are on the mat (measured 2.5e-7: float32 rounding)."""
QVEL_P99_TOL = 5e-2
"""99th percentile of the qvel differences (measured 2.0e-3; the largest 0.24)."""
QVEL_MAX_TOL = 1.0
FORCE_P99_TOL = 1.0
"""99th percentile of the observed contact-force differences (clipped to 100; measured 7e-5, with rare
outliers (measured: largest 6.1, 0.04 % above 1) where MuJoCo Warp orients the friction pyramid of a
steep leg's plane-capsule contact differently from C)."""


def _actions(rng: np.random.Generator, games: int) -> np.ndarray:
    return rng.uniform(-1.0, 1.0, size=(games, 2, 8))


@pytest.fixture(scope="module")
def recorded():
    """C games (start radius 0.6, so the ants meet) stepped under random actions, and played on
    after they end (no reset: the ants that left the mat fall to the floor, where the backends
    differ most); at each of RECORD_AT the state of every game before a step, the actions, and
    what C's step returned."""
    games = SumoAntGames(C_GAMES, GameConfig(max_cycles=1000, start_radius=0.6))
    reset_rng = np.random.default_rng(0)
    for m in range(C_GAMES):
        games.reset_game(m, reset_rng)
    rng = np.random.default_rng(1)
    rows = {
        key: []
        for key in (
            "qpos",
            "qvel",
            "qacc_warmstart",
            "xy",
            "steps",
            "actions",
            "final_obs",
            "outcome",
            "reward",
            "terminated",
            "ncon",
        )
    }
    for t in range(1, max(RECORD_AT) + 1):
        actions = _actions(rng, C_GAMES)
        if t in RECORD_AT:
            rows["qpos"].append(np.stack([d.qpos.copy() for d in games.datas]))
            rows["qvel"].append(np.stack([d.qvel.copy() for d in games.datas]))
            rows["qacc_warmstart"].append(np.stack([d.qacc_warmstart.copy() for d in games.datas]))
            rows["xy"].append(games._xy.copy())
            rows["steps"].append(games.steps.copy())
            rows["actions"].append(actions)
        result = games.step(actions)
        if t in RECORD_AT:
            rows["ncon"].append(np.array([d.ncon for d in games.datas]))
            rows["final_obs"].append(result.obs)
            for key in ("outcome", "reward", "terminated"):
                rows[key].append(getattr(result, key))
    return {key: np.concatenate(value) for key, value in rows.items()}


def _warp_from(recorded: dict, **kwargs) -> WarpSumoAntVectorEnv:
    """A Warp env whose worlds hold the recorded C states."""
    env = WarpSumoAntVectorEnv(len(recorded["qpos"]), "cpu", max_cycles=1000, start_radius=0.6, **kwargs)
    env.reset(seed=0)
    state = env.get_state()
    for key in ("qpos", "qvel", "qacc_warmstart", "xy"):
        state[key] = torch.as_tensor(recorded[key], dtype=torch.float32)
    state["steps"] = torch.as_tensor(recorded["steps"])
    env.set_state(state)
    return env


@pytest.fixture(scope="module")
def one_step(recorded):
    env = _warp_from(recorded)
    before = env.get_state()
    result = env.step(torch.as_tensor(recorded["actions"], dtype=torch.float32))
    return env, before, result


def test_one_control_step_from_recorded_c_states_is_within_tolerance(recorded, one_step):
    _, _, result = one_step
    warp_obs, c_obs = result.final_obs.numpy().astype(np.float64), recorded["final_obs"]
    diff = np.abs(warp_obs - c_obs)
    off_mat = np.abs(c_obs[:, :, 0:2]).max(axis=(1, 2)) > scene.MAT_HALF_SIZE
    assert off_mat.sum() >= 8 and (~off_mat).sum() >= 8, off_mat.sum()  # both kinds of state were recorded
    assert recorded["ncon"].max() >= 4 and len(c_obs) == C_GAMES * len(RECORD_AT)
    # On the mat (box contacts) the two agree to float32 rounding; the floor's plane-capsule contacts differ more.
    assert diff[~off_mat][:, :, 0:15].max() < ON_MAT_QPOS_TOL, diff[~off_mat][:, :, 0:15].max()
    qpos, qvel, forces, opponent = diff[:, :, 0:15], diff[:, :, 15:29], diff[:, :, 29:107], diff[:, :, 107:120]
    assert qpos.max() < QPOS_TOL, qpos.max()
    assert np.quantile(qvel, 0.99) < QVEL_P99_TOL, np.quantile(qvel, 0.99)
    assert qvel.max() < QVEL_MAX_TOL, qvel.max()
    assert np.quantile(forces, 0.99) < FORCE_P99_TOL, np.quantile(forces, 0.99)
    assert opponent[:, :, :7].max() < QPOS_TOL and np.quantile(opponent[:, :, 7:], 0.99) < FORCE_P99_TOL
    # the same ends of games, and rewards as close as the positions they come from
    np.testing.assert_array_equal(result.outcome.numpy(), recorded["outcome"])
    np.testing.assert_array_equal(result.terminated.numpy(), recorded["terminated"])
    np.testing.assert_allclose(result.reward.numpy(), recorded["reward"], rtol=0, atol=0.05)


def test_warp_rewards_are_the_c_rules_on_warp_states(recorded, one_step):
    """The env's wiring (positions before and after, torso z, step counts) against the NumPy rules
    applied in float64 to the states Warp produced."""
    env, before, result = one_step
    obs = result.final_obs.numpy().astype(np.float64)
    xy = np.stack([obs[:, 0, 0:2], obs[:, 1, 0:2]], axis=1)
    torso_z = np.stack([obs[:, 0, 2], obs[:, 1, 2]], axis=1)
    unstable = np.zeros(len(obs), dtype=bool)
    judged = game.judge(
        env.config,
        recorded["actions"],
        before["xy"].numpy().astype(np.float64),
        xy,
        torso_z,
        recorded["steps"] + 1,
        unstable,
    )
    np.testing.assert_array_equal(result.outcome.numpy(), judged.outcome)
    np.testing.assert_allclose(result.reward.numpy(), judged.main + judged.shaping, rtol=1e-5, atol=1e-4)
    for name in game.SHAPING_TERMS:
        np.testing.assert_allclose(result.shaping_terms[name].numpy(), judged.shaping_terms[name], rtol=1e-5, atol=1e-4)
    np.testing.assert_array_equal(result.episode_length.numpy(), recorded["steps"] + 1)


def test_warp_finds_the_ants_touching_where_c_does():
    """``win_needs_contact``'s flag, one control step from C states in which the ants meet (48 games started 0.6
    from the centre, their first four steps): the same worlds touching after the step as in C (measured: all 192
    alike, 38 touching)."""
    games = SumoAntGames(48, GameConfig(max_cycles=1000, start_radius=0.6))
    reset_rng, rng = np.random.default_rng(0), np.random.default_rng(1)
    for m in range(48):
        games.reset_game(m, reset_rng)
    bits = game.geom_agent_bits(games.model)
    rows = {"qpos": [], "qvel": [], "qacc_warmstart": [], "xy": [], "steps": [], "actions": [], "touching": []}
    for _ in range(4):
        rows["qpos"].append(np.stack([d.qpos.copy() for d in games.datas]))
        rows["qvel"].append(np.stack([d.qvel.copy() for d in games.datas]))
        rows["qacc_warmstart"].append(np.stack([d.qacc_warmstart.copy() for d in games.datas]))
        rows["xy"].append(games._xy.copy())
        rows["steps"].append(games.steps.copy())
        rows["actions"].append(_actions(rng, 48))
        games.step(rows["actions"][-1])
        rows["touching"].append(np.array([game.ants_touching(d, bits) for d in games.datas]))
    states = {key: np.concatenate(value) for key, value in rows.items()}
    env = _warp_from(states, win_needs_contact=True)
    assert not env.touched.any()
    result = env.step(torch.as_tensor(states["actions"], dtype=torch.float32))
    expected = states["touching"]
    assert 10 < expected.sum() < len(expected) - 10
    mismatches = int((result.touched.numpy() != expected).sum())
    assert mismatches <= 3, f"{mismatches} of {len(expected)} worlds disagree with C on the ants' contact"
    np.testing.assert_array_equal(env.get_state()["touched"].numpy(), result.touched.numpy())
    env.reset(seed=1)
    assert not env.touched.any()  # a new game has not touched yet
    assert _warp_from(states).step(torch.as_tensor(states["actions"], dtype=torch.float32)).touched is None


@pytest.mark.parametrize("case", ["ant0_out", "ant1_out", "both_out", "step_limit"])
def test_the_ends_of_games_are_those_of_the_c_backend(case):
    """The same prepared state played one step on each backend ends the same way."""
    c_env = SumoAntVectorEnv(1, max_cycles=50)
    c_env.reset(seed=4)
    for _ in range(20):
        c_env.step(np.zeros((1, 2, 8)))
    data = c_env.games.datas[0]
    torso = game.torso_columns(c_env.model)
    if case in ("ant0_out", "both_out"):
        data.qpos[torso[0]] = 2.6
    if case in ("ant1_out", "both_out"):
        data.qpos[torso[1] + 1] = -2.6
    if case == "step_limit":
        c_env.games.steps[:] = 49
    warp_env = WarpSumoAntVectorEnv(1, "cpu", max_cycles=50)
    warp_env.reset(seed=0)
    state = warp_env.get_state()
    for key, value in (("qpos", data.qpos), ("qvel", data.qvel), ("qacc_warmstart", data.qacc_warmstart)):
        state[key] = torch.as_tensor(value[None], dtype=torch.float32)
    state["xy"] = torch.as_tensor(data.qpos[torso[:, None] + np.arange(2)][None], dtype=torch.float32)
    state["steps"] = torch.as_tensor(c_env.games.steps)
    c_env.games._xy[0] = data.qpos[torso[:, None] + np.arange(2)]
    warp_env.set_state(state)
    c_result = c_env.step(np.zeros((1, 2, 8)))
    warp_result = warp_env.step(torch.zeros((1, 2, 8)))
    expected = {
        "ant0_out": [Outcome.LOSS, Outcome.WIN],
        "ant1_out": [Outcome.WIN, Outcome.LOSS],
        "both_out": [Outcome.DRAW, Outcome.DRAW],
        "step_limit": [Outcome.DRAW, Outcome.DRAW],
    }[case]
    assert c_result.outcome[0].tolist() == expected
    assert warp_result.outcome[0].tolist() == expected
    np.testing.assert_array_equal(warp_result.main_reward.numpy(), c_result.main_reward)
    assert warp_result.terminated.tolist() == [True]
    assert warp_result.episode_length.tolist() == c_result.episode_length.tolist()


def _play(env: WarpSumoAntVectorEnv, steps: int, seed: int) -> list:
    generator = torch.Generator().manual_seed(seed)
    out = []
    for _ in range(steps):
        result = env.step(2.0 * torch.rand((env.num_games, 2, 8), generator=generator) - 1.0)
        out.append((result.obs, result.final_obs, result.reward, result.outcome, result.episode_length))
    return out


def _assert_identical(a: list, b: list) -> None:
    assert len(a) == len(b)
    for step_a, step_b in zip(a, b):
        for x, y in zip(step_a, step_b):
            assert torch.equal(x, y)


def test_two_seeded_runs_are_bit_identical():
    runs = []
    for _ in range(2):
        env = WarpSumoAntVectorEnv(3, "cpu", max_cycles=4)
        first = env.reset(seed=11)
        runs.append([(first,)] + _play(env, 9, seed=5))  # two resets of every game on the way
    _assert_identical(runs[0], runs[1])
    other = WarpSumoAntVectorEnv(3, "cpu", max_cycles=4)
    assert not torch.equal(other.reset(seed=12), runs[0][0][0])
    # the device's solver limits (the C backend keeps MuJoCo's 100 / 50)
    assert (other._m.opt.iterations, other._m.opt.ls_iterations) == SOLVER_ITERATIONS
    assert (other.model.opt.iterations, other.model.opt.ls_iterations) == SOLVER_ITERATIONS != (100, 50)


def test_recorded_graphs_play_as_kernel_by_kernel_launches():
    results = []
    for graphs in (True, False):
        env = WarpSumoAntVectorEnv(2, "cpu", max_cycles=3, graphs=graphs)
        results.append([(env.reset(seed=6),)] + _play(env, 4, seed=3))  # a reset on the way
    _assert_identical(results[0], results[1])


def test_a_graph_that_cannot_be_recorded_stops_the_env_naming_why(monkeypatch):
    """Kernel by kernel, MuJoCo Warp's solver syncs with the host at every iteration: no silent fallback."""
    import warp as wp

    class FailingCapture:
        def __enter__(self):
            raise RuntimeError("capture refused by the driver")

        def __exit__(self, *exc):
            return False

    monkeypatch.setattr(wp, "ScopedCapture", FailingCapture)
    with pytest.raises(RuntimeError, match="physics could not be recorded as a graph on cpu .*capture refused"):
        WarpSumoAntVectorEnv(1, "cpu")
    WarpSumoAntVectorEnv(1, "cpu", graphs=False)  # asked for explicitly: no capture, no error


def test_cuda_without_an_index_is_torchs_current_gpu(monkeypatch):
    """torch.device("cuda") has no index; Warp's device needs one (it raised TypeError for every "cuda")."""
    import warp as wp

    from envs import warp_vector

    asked = []
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "current_device", lambda: 3)
    monkeypatch.setattr(wp, "device_from_torch", lambda device: asked.append(device) or "warp-device")
    assert warp_vector.warp_device(torch.device("cuda")) == "warp-device"
    assert warp_vector.warp_device(torch.device("cuda", 1)) == "warp-device"
    assert asked == [torch.device("cuda", 3), torch.device("cuda", 1)]


def test_a_world_alone_equals_the_same_world_in_a_batch():
    batch = WarpSumoAntVectorEnv(3, "cpu", max_cycles=1000, start_radius=0.6)
    batch.reset(seed=2)
    _play(batch, 3, seed=0)
    state = batch.get_state()
    alone = WarpSumoAntVectorEnv(1, "cpu", max_cycles=1000, start_radius=0.6)
    alone.reset(seed=0)
    alone_state = {key: (value if key == "generator" else value[1:2].clone()) for key, value in state.items()}
    alone.set_state(alone_state)
    generator = torch.Generator().manual_seed(9)
    for _ in range(6):
        actions = 2.0 * torch.rand((3, 2, 8), generator=generator) - 1.0
        in_batch = batch.step(actions)
        by_itself = alone.step(actions[1:2].clone())
        assert torch.equal(in_batch.final_obs[1:2], by_itself.final_obs)
        assert torch.equal(in_batch.reward[1:2], by_itself.reward)


def test_resets_on_the_device_follow_the_rules():
    env = WarpSumoAntVectorEnv(8, "cpu", max_cycles=1000)
    obs = env.reset(seed=3).numpy().astype(np.float64)
    own = obs[:, :, 0:7]
    radius = np.linalg.norm(own[:, :, 0:2], axis=-1)
    assert (np.abs(radius - game.START_RADIUS) < 0.15).all()
    assert (np.abs(own[:, :, 2] - game.START_HEIGHT) <= game.QPOS_NOISE + 1e-6).all()
    np.testing.assert_allclose(np.linalg.norm(own[:, :, 3:7], axis=-1), 1.0, atol=1e-6)
    angle = np.arctan2(own[:, :, 1], own[:, :, 0])
    gap = np.abs(np.angle(np.exp(1j * (angle[:, 0] - angle[:, 1]))))
    assert (gap > np.pi - 0.2).all()  # opposite sides
    np.testing.assert_array_equal(obs[:, 0, 107:114], own[:, 1])  # each sees the other's torso
    assert len(np.unique(np.round(angle[:, 0], 4))) == 8  # each game its own draw
    assert env.steps.tolist() == [0] * 8

    # A game that ends is reset in the same step; the others go on.
    state = env.get_state()
    torso = game.torso_columns(env.model)
    state["qpos"][2, torso[0]] = 2.6
    env.set_state(state)
    result = env.step(torch.zeros((8, 2, 8)))
    assert result.terminated.tolist() == [False, False, True] + [False] * 5
    assert result.outcome[2].tolist() == [Outcome.LOSS, Outcome.WIN]
    assert result.final_obs[2, 0, 0] > scene.OUT_OF_BOUNDS
    restarted = result.obs[2].numpy().astype(np.float64)
    assert abs(np.linalg.norm(restarted[0, 0:2]) - game.START_RADIUS) < 0.15
    assert abs(restarted[0, 2] - game.START_HEIGHT) <= game.QPOS_NOISE + 1e-6
    assert env.steps.tolist() == [1, 1, 0, 1, 1, 1, 1, 1]
    assert torch.equal(result.obs[[0, 1, 3]], result.final_obs[[0, 1, 3]])
    assert result.episode_length.tolist() == [1] * 8


def test_saved_state_continues_bit_for_bit():
    env = WarpSumoAntVectorEnv(2, "cpu", max_cycles=3)
    env.reset(seed=8)
    _play(env, 2, seed=1)
    saved = env.get_state()
    ahead = _play(env, 5, seed=2)  # the games end and restart on the way
    again = WarpSumoAntVectorEnv(2, "cpu", max_cycles=3)
    again.set_state(saved)
    _assert_identical(_play(again, 5, seed=2), ahead)


def test_bad_input_is_refused_before_any_work():
    with pytest.raises(ValueError, match="num_games"):
        WarpSumoAntVectorEnv(0, "cpu")
    with pytest.raises(ValueError, match="device must be cpu or cuda"):
        WarpSumoAntVectorEnv(1, "meta")
    with pytest.raises(ValueError, match="njmax"):
        WarpSumoAntVectorEnv(1, "cpu", njmax=0)
    with pytest.raises(ValueError, match="max_cycles"):
        WarpSumoAntVectorEnv(1, "cpu", max_cycles=0)
    env = WarpSumoAntVectorEnv(2, "cpu")
    with pytest.raises(RuntimeError, match="reset"):
        env.step(torch.zeros((2, 2, 8)))
    env.reset(seed=0)
    before = env.get_state()
    with pytest.raises(ValueError, match=r"shape \(2, 2, 8\)"):
        env.step(torch.zeros((2, 8)))
    with pytest.raises(TypeError, match="torch tensor"):
        env.step(np.zeros((2, 2, 8)))
    bad = torch.zeros((2, 2, 8))
    bad[1, 0, 3] = float("nan")
    with pytest.raises(ValueError, match="agent 0 in game 1 is not finite: motor 3"):
        env.step(bad)
    bad[1, 0, 3] = 2 * MAX_ACTION
    with pytest.raises(ValueError, match="not physical: motor 3"):
        env.step(bad)
    after = env.get_state()
    for key in ("qpos", "qvel", "steps"):
        assert torch.equal(before[key], after[key])  # nothing was stepped
    state = env.get_state()
    state["qpos"] = state["qpos"][:1]
    with pytest.raises(ValueError, match=r"state\['qpos'\] must have shape"):
        env.set_state(state)
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="no CUDA"):
            WarpSumoAntVectorEnv(1, "cuda")


def test_an_unstable_world_ends_its_game_with_no_result_and_restarts():
    env = WarpSumoAntVectorEnv(2, "cpu", max_cycles=1000)
    env.reset(seed=5)
    state = env.get_state()
    state["qvel"][1, 3] = 1e12  # beyond MuJoCo's mjMAXVAL: what MuJoCo calls a bad qvel
    env.set_state(state)
    result = env.step(torch.zeros((2, 2, 8)))
    assert result.outcome.tolist() == [[Outcome.NONE] * 2, [Outcome.UNSTABLE] * 2]
    assert result.terminated.tolist() == [False, True]
    assert result.reward[1].tolist() == [0.0, 0.0]  # no result, no shaping
    assert torch.equal(result.final_obs[1], torch.zeros_like(result.final_obs[1]))
    assert torch.isfinite(result.obs).all() and env.steps.tolist() == [1, 0]
    assert abs(float(result.obs[1, 0, 2]) - game.START_HEIGHT) <= game.QPOS_NOISE + 1e-6  # a fresh start


def test_a_world_out_of_constraint_room_ends_its_game_as_unstable(capfd):
    env = WarpSumoAntVectorEnv(2, "cpu", max_cycles=1000, njmax=4)  # landing needs more rows than 4
    env.reset(seed=0)
    outcomes = [env.step(torch.zeros((2, 2, 8))).outcome for _ in range(25)]
    assert any((o == int(Outcome.UNSTABLE)).any() for o in outcomes)
    # the overflow is counted, not printed by every world that hits it (thousands on a GPU)
    assert "overflow" not in capfd.readouterr().out


def test_the_gpu_check_runs_on_warps_cpu_device_and_writes_each_section(tmp_path):
    import json
    import os
    import subprocess

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    done = subprocess.run(
        [
            sys.executable,
            os.path.join(root, "bench", "gpu_check.py"),
            "--device",
            "cpu",
            "--out",
            str(tmp_path),
            "--steps",
            "2",
        ],
        capture_output=True,
        text=True,
        timeout=900,
        cwd=root,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    report = json.loads((tmp_path / "gpu_check.json").read_text())
    assert set(report) == {"versions", "sizes", "determinism", "parity", "training", "learner", "host_syncs", "seconds"}
    assert report["determinism"]["steps_per_s"]["on"]["physics"] > 0 and report["determinism"]["off_over_on"] > 0
    assert [s["games"] for s in report["sizes"]] == [8, 32]
    for size in report["sizes"]:
        assert size["graphs"] == ["forward", "physics", "reset"] and size["physics_steps_per_s"] > 0
        assert size["solver_iterations_max"] >= 1 and size["worlds_overflowed"] == 0
    assert report["parity"]["largest_gap_standard_errors"] < 3  # 16 games: the same rules on both backends
    assert report["training"]["steps_per_s"] > 0 and report["host_syncs"] is None  # no CUDA here
    assert set(report["learner"]["update_seconds"]) == {"eager", "compiled", "reduce_overhead"}
    assert all(seconds > 0 for seconds in report["learner"]["update_seconds"].values())


def test_the_device_solver_limits_change_no_c_game_under_random_actions():
    """``SOLVER_ITERATIONS`` against MuJoCo's defaults on the C backend (bench/solver_accuracy.py's measure, small)."""
    import os

    sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "bench"))
    from solver_accuracy import play

    iterations, ls_iterations = SOLVER_ITERATIONS
    reference = play({}, games=8, steps=120, seed=3)
    limited = play(dict(iterations=iterations, ls_iterations=ls_iterations), games=8, steps=120, seed=3)
    np.testing.assert_array_equal(limited[0], reference[0])  # outcomes
    np.testing.assert_array_equal(limited[1], reference[1])  # lengths
    np.testing.assert_array_equal(limited[2], reference[2])  # every torso position, bit for bit
    assert reference[3] < iterations  # the solver never reached the device's limit
    cut = play(dict(iterations=2, ls_iterations=1), games=8, steps=120, seed=3)
    assert not np.array_equal(cut[2], reference[2], equal_nan=True)  # a limit that binds does change games
