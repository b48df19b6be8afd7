"""The compiled scene and the game's rules against every figure of the spec (sumo-ant-spec.md)."""

import math

import mujoco
import numpy as np
import pytest

from envs import scene, sumo_ant_v0
from envs.game import SHAPING_TERMS

ZERO = {"ant_0": np.zeros(8), "ant_1": np.zeros(8)}


@pytest.fixture(scope="module")
def model():
    return scene.compile_scene()


def geom(model, name):
    return model.geom(name)


def test_sizes(model):
    assert (model.nq, model.nv, model.nu) == (30, 28, 16)
    assert model.nbody == 1 + 2 * 13
    for prefix in scene.ANT_PREFIXES:
        bodies = [i for i in range(model.nbody) if model.body(i).name.startswith(prefix)]
        assert len(bodies) == 13
        assert bodies == list(range(bodies[0], bodies[0] + 13))  # contiguous, torso first
        assert model.body(bodies[0]).name == prefix + "torso"


def test_physics_options(model):
    assert model.opt.timestep == 0.01
    assert model.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4
    assert scene.FRAME_SKIP == 5
    assert scene.CONTROL_DT == pytest.approx(0.05)


def test_floor_mat_and_borders(model):
    floor = geom(model, "floor")
    assert floor.type == mujoco.mjtGeom.mjGEOM_PLANE and floor.pos[2] == pytest.approx(-0.025)
    mat = geom(model, "tatami")
    assert mat.type == mujoco.mjtGeom.mjGEOM_BOX
    np.testing.assert_allclose(mat.size, [2.3, 2.3, 0.25])
    np.testing.assert_allclose(mat.pos, [0, 0, 0.25])
    assert mat.pos[2] + mat.size[2] == pytest.approx(0.5)  # mat top
    centres = {}
    for name in ("topborder", "rightborder", "bottomborder", "leftborder"):
        border = geom(model, name)
        assert border.type == mujoco.mjtGeom.mjGEOM_CYLINDER
        assert border.size[0] == pytest.approx(0.03)
        assert border.size[1] == pytest.approx(2.0)  # half-length: spans -2 .. 2
        assert border.contype == 1 and border.conaffinity == 1  # collides like any geom
        centres[name] = np.round(border.pos, 6)
    np.testing.assert_allclose(centres["topborder"], [0, 2.0, 0.5])
    np.testing.assert_allclose(centres["rightborder"], [2.0, 0, 0.5])
    np.testing.assert_allclose(centres["bottomborder"], [0, -2.0, 0.5])
    np.testing.assert_allclose(centres["leftborder"], [-2.0, 0, 0.5])
    assert scene.OUT_OF_BOUNDS == pytest.approx(2.1)


@pytest.mark.parametrize("prefix", scene.ANT_PREFIXES)
def test_each_ant(model, prefix):
    torso = model.body(prefix + "torso")
    torso_geom = geom(model, prefix + "torso_geom")
    assert torso_geom.type == mujoco.mjtGeom.mjGEOM_SPHERE and torso_geom.size[0] == pytest.approx(0.25)
    assert torso.mass[0] == pytest.approx(13 * 4 / 3 * math.pi * 0.25**3)
    assert torso.mass[0] == pytest.approx(0.85, abs=0.005)
    assert model.body_subtreemass[torso.id] == pytest.approx(2.37, abs=0.005)
    root = model.joint(prefix + "root")
    assert root.type == mujoco.mjtJoint.mjJNT_FREE
    assert model.dof_armature[root.dofadr[0]] == 0 and model.dof_damping[root.dofadr[0]] == 0
    assert not model.jnt_limited[root.id]
    # Geoms: density 13 (checked through the masses), friction, margin, condim, capsule sizes.
    ant_geoms = [i for i in range(model.ngeom) if model.geom(i).name.startswith(prefix)]
    assert len(ant_geoms) == 13
    for g in ant_geoms:
        np.testing.assert_allclose(model.geom_friction[g], [1, 0.5, 0.5])
        assert model.geom_margin[g] == pytest.approx(0.01) and model.geom_condim[g] == 3
        if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE:
            assert model.geom_size[g][0] == pytest.approx(0.08)
    lengths = {}
    for leg, name in enumerate(("front_left", "front_right", "back_left", "back_right"), start=1):
        for part, expected in ((f"aux_{leg}_geom", 0.2), (f"{name}_leg_geom", 0.2), (f"{name}_ankle_geom", 0.4)):
            half_length = model.geom(prefix + part).size[1]
            lengths[part] = half_length
            assert 2 * half_length == pytest.approx(expected * math.sqrt(2))
    # Joints: hips +-30 deg about z, ankles [-70, -30] on legs 1, 3 and [30, 70] on legs 2, 4.
    for leg in range(1, 5):
        hip, ankle = model.joint(f"{prefix}hip_{leg}"), model.joint(f"{prefix}ankle_{leg}")
        np.testing.assert_allclose(np.rad2deg(hip.range), [-30, 30])
        np.testing.assert_allclose(model.jnt_axis[hip.id], [0, 0, 1])
        expected = [-70, -30] if leg in (1, 3) else [30, 70]
        np.testing.assert_allclose(np.rad2deg(ankle.range), expected)
        for joint in (hip, ankle):
            assert model.jnt_limited[joint.id]
            assert model.dof_armature[joint.dofadr[0]] == 1 and model.dof_damping[joint.dofadr[0]] == 1


def test_motors(model):
    names = [model.actuator(i).name for i in range(model.nu)]
    order = [f"{kind}_{leg}" for leg in range(1, 5) for kind in ("hip", "ankle")]
    assert names == [p + n for p in scene.ANT_PREFIXES for n in order]
    for i in range(model.nu):
        assert model.actuator_gear[i][0] == 150
        np.testing.assert_allclose(model.actuator_ctrlrange[i], [-1, 1])
        assert model.actuator_ctrllimited[i]
        assert model.joint(model.actuator_trnid[i][0]).name == names[i]


def test_reset_layout():
    env = sumo_ant_v0.parallel_env()
    angles = []
    for seed in range(40):
        observations, _ = env.reset(seed=seed)
        q = env.data.qpos
        p0, p1 = q[0:3], q[15:18]
        noise = 0.1 * math.sqrt(2)
        for p in (p0, p1):
            assert abs(np.hypot(p[0], p[1]) - 1.15) <= noise + 1e-9
            assert abs(p[2] - 1.25) <= 0.1
        # Opposite sides: the two angles differ by pi, up to the noise.
        a0, a1 = math.atan2(p0[1], p0[0]), math.atan2(p1[1], p1[0])
        gap = (a1 - a0) % (2 * math.pi)
        assert abs(gap - math.pi) < 0.2
        angles.append(a0)
        for adr in (3, 18):  # quaternions: near identity, normalised
            assert np.linalg.norm(q[adr : adr + 4]) == pytest.approx(1.0, abs=1e-12)
            assert q[adr] > 0.98
        for hinge in list(range(7, 15)) + list(range(22, 30)):
            assert abs(q[hinge]) <= 0.1  # joint angles: qpos0 = 0 plus U(-0.1, 0.1)
        assert np.all(np.abs(env.data.qvel) < 0.6)  # 0.1 * N(0, 1), 28 draws
        assert np.array_equal(observations["ant_0"][0:15], q[0:15])
        assert np.array_equal(observations["ant_1"][0:15], q[15:30])
    assert np.ptp(angles) > 4.0  # phi ~ U(0, 2 pi) spreads the start


def settle(env, steps=30):
    for _ in range(steps):
        observations, *_ = env.step(ZERO)
    return observations


def test_observation_layout_and_contact_forces():
    env = sumo_ant_v0.parallel_env()
    env.reset(seed=1)
    observations = settle(env)
    d, m = env.data, env.model
    forces = np.abs(np.clip(d.cfrc_ext, -100, 100))
    for me, obs in enumerate((observations["ant_0"], observations["ant_1"])):
        opp = 1 - me
        own_torso = m.body(scene.ANT_PREFIXES[me] + "torso").id
        opp_torso = m.body(scene.ANT_PREFIXES[opp] + "torso").id
        assert np.array_equal(obs[0:15], d.qpos[15 * me : 15 * me + 15])
        assert np.array_equal(obs[15:29], d.qvel[14 * me : 14 * me + 14])
        assert np.array_equal(obs[29:107], forces[own_torso : own_torso + 13].ravel())
        assert np.array_equal(obs[107:114], d.qpos[15 * opp : 15 * opp + 7])
        assert np.array_equal(obs[114:120], forces[opp_torso])
        # Standing on the mat: the feet carry the ant's weight, so the force block is not empty.
        assert obs[29:107].sum() > 1.0


def test_contact_forces_while_the_ants_touch_each_other():
    env = sumo_ant_v0.parallel_env()
    env.reset(seed=2)
    settle(env, 20)
    # Stand ant 1 a little more than a leg span from ant 0 and slide it into ant 0.
    q, v = env.data.qpos, env.data.qvel
    q[15:17] = q[0:2] + np.array([1.3, 0.0])
    q[17:22] = q[2:7]
    q[22:30] = q[7:15]
    v[:] = 0.0
    v[14] = -1.5
    mujoco.mj_forward(env.model, env.data)
    m = env.model
    ant_of_body = {
        b: (0 if m.body(b).name.startswith("ant0/") else 1 if m.body(b).name.startswith("ant1/") else None)
        for b in range(m.nbody)
    }
    touching = 0
    for _ in range(20):
        observations, *_ = env.step(ZERO)
        d = env.data
        for i, c in enumerate(d.contact[: d.ncon]):
            b1, b2 = m.geom_bodyid[c.geom1], m.geom_bodyid[c.geom2]
            force = np.zeros(6)
            mujoco.mj_contactForce(m, d, i, force)
            if {ant_of_body[b1], ant_of_body[b2]} != {0, 1} or abs(force[0]) < 1e-6:
                continue  # not between the ants, or within the margin without pushing
            touching += 1
            for body in (b1, b2):
                me = ant_of_body[body]
                local = body - m.body(scene.ANT_PREFIXES[me] + "torso").id
                own = observations[f"ant_{me}"][29:107].reshape(13, 6)
                assert own[local].sum() > 0, f"body {m.body(body).name} touches the opponent but feels nothing"
    assert touching > 0


def place(env, ant, xy=None, quat=None):
    """Move ant ``ant``'s torso, at rest (its velocities zeroed)."""
    adr = 15 * ant
    env.data.qvel[14 * ant : 14 * ant + 14] = 0.0
    if xy is not None:
        env.data.qpos[adr : adr + 2] = xy
    if quat is not None:
        env.data.qpos[adr + 3 : adr + 7] = quat
    mujoco.mj_forward(env.model, env.data)


def test_torso_past_the_limit_loses_and_the_other_wins():
    env = sumo_ant_v0.parallel_env()
    env.reset(seed=0)
    settle(env, 5)
    place(env, 0, xy=(2.15, 0.0))  # still on the mat (it spans 2.3), but past 2.1
    observations, rewards, terminations, truncations, infos = env.step(ZERO)
    assert terminations == {"ant_0": True, "ant_1": True}
    assert truncations == {"ant_0": False, "ant_1": False}
    assert infos["ant_0"]["outcome"] == "loss" and infos["ant_1"]["outcome"] == "win"
    assert infos["ant_0"]["main_reward"] == -2000.0 and infos["ant_1"]["main_reward"] == 2000.0
    for agent in ("ant_0", "ant_1"):
        assert rewards[agent] == infos[agent]["main_reward"] + infos[agent]["shaping_reward"]
    assert env.agents == []


@pytest.mark.parametrize("axis, sign", [(0, 1), (0, -1), (1, 1), (1, -1)])
def test_out_of_bounds_is_a_square_at_2_1(axis, sign):
    for coordinate, lost in ((2.08, False), (2.12, True)):
        env = sumo_ant_v0.parallel_env()
        env.reset(seed=0)
        settle(env, 30)
        xy = np.zeros(2)
        xy[axis] = sign * coordinate
        xy[1 - axis] = 1.9  # Chebyshev: the other coordinate, though large, does not count
        place(env, 1, xy=xy)
        place(env, 0, xy=(-0.5, -0.5))
        *_, infos = env.step(ZERO)
        reached = abs(env.data.qpos[15 + axis])
        assert (reached >= 2.1) == lost  # the torso ended the step on the intended side
        assert ("outcome" in infos["ant_1"]) == lost
        if lost:
            assert infos["ant_1"]["outcome"] == "loss" and infos["ant_0"]["outcome"] == "win"


def test_custom_rewards_are_paid():
    env = sumo_ant_v0.parallel_env(win_reward=7.0, lose_reward=-3.0)
    env.reset(seed=0)
    place(env, 1, xy=(0.0, -2.2))
    *_, infos = env.step(ZERO)
    assert infos["ant_0"]["main_reward"] == 7.0 and infos["ant_1"]["main_reward"] == -3.0


def test_flipped_ant_loses_with_fall_offset():
    flipped = (0.0, 1.0, 0.0, 0.0)  # upside down about x
    for offset, loses in ((-0.5, True), (0.0, False)):
        env = sumo_ant_v0.parallel_env(fall_z_offset=offset)
        env.reset(seed=4)
        place(env, 0, quat=flipped)
        outcome = None
        for _ in range(40):
            observations, rewards, terminations, truncations, infos = env.step(ZERO)
            assert observations["ant_0"][2] == env.data.qpos[2] + offset  # observed z carries the offset
            assert observations["ant_1"][109] == env.data.qpos[2] + offset
            if terminations["ant_0"]:
                outcome = infos["ant_0"]["outcome"], infos["ant_1"]["outcome"]
                break
        assert (outcome == ("loss", "win")) == loses
        if not loses:
            assert outcome is None


def test_upright_ant_survives_fall_offset():
    env = sumo_ant_v0.parallel_env(fall_z_offset=-0.5)
    env.reset(seed=4)
    for _ in range(60):
        _, _, terminations, _, _ = env.step(ZERO)
        assert not terminations["ant_0"]


def test_draw_at_the_step_limit():
    env = sumo_ant_v0.parallel_env(max_cycles=7, draw_reward=-2000.0)
    env.reset(seed=0)
    for step in range(1, 8):
        _, rewards, terminations, truncations, infos = env.step(ZERO)
        assert infos["ant_0"]["step"] == step
        assert terminations["ant_0"] == (step == 7) and not truncations["ant_0"]
    assert infos["ant_0"]["outcome"] == infos["ant_1"]["outcome"] == "draw"
    assert infos["ant_0"]["main_reward"] == infos["ant_1"]["main_reward"] == -2000.0
    assert env.agents == []


def test_a_simulation_mujoco_resets_as_unstable_ends_with_no_result(caplog, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # where MuJoCo's default handler would write MUJOCO_LOG.TXT
    env = sumo_ant_v0.parallel_env()
    env.reset(seed=0)
    env.data.qvel[:] = 1e12  # MuJoCo finds the velocities bad, warns and resets the whole scene
    *_, infos = env.step(ZERO)
    assert env.data.warning[mujoco.mjtWarning.mjWARN_BADQVEL].number == 1
    assert infos["ant_0"]["outcome"] == infos["ant_1"]["outcome"] == "unstable"  # not the draw it looked like
    assert infos["ant_0"]["main_reward"] == infos["ant_1"]["main_reward"] == 0.0
    assert infos["ant_0"]["shaping_reward"] == 0.0 and env.agents == []
    assert "unstable" in caplog.text
    # MuJoCo's own warning reaches the log, not a file in the working folder
    assert any(r.name == "mujoco" and "Nan, Inf or huge value in QVEL" in r.getMessage() for r in caplog.records)
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()
    from league.match import MatchResult, PlayerSpec

    result = MatchResult(
        PlayerSpec("a", 1),
        PlayerSpec("b", 1),
        games=4,
        wins=1,
        draws=1,
        losses=1,
        steps=0,
        seed=0,
        max_steps=10,
        unstable=1,
    )
    assert result.score == pytest.approx(0.5)  # over the three games with a result


def test_simultaneous_fall_is_a_draw():
    env = sumo_ant_v0.parallel_env()
    env.reset(seed=0)
    place(env, 0, xy=(2.2, 0.0))
    place(env, 1, xy=(-2.2, 0.5))
    *_, infos = env.step(ZERO)
    assert infos["ant_0"]["outcome"] == infos["ant_1"]["outcome"] == "draw"
    assert infos["ant_0"]["main_reward"] == infos["ant_1"]["main_reward"] == -1000.0


def test_shaping_terms_equal_their_formulas_on_recorded_states():
    env = sumo_ant_v0.parallel_env()
    env.reset(seed=11)
    rng = np.random.default_rng(0)
    for _ in range(60):
        before = env.data.qpos.copy()
        actions = {agent: rng.uniform(-1.5, 1.5, 8) for agent in env.agents}
        _, rewards, terminations, _, infos = env.step(actions)
        after = env.data.qpos.copy()
        for me, agent in enumerate(("ant_0", "ant_1")):
            opp = 1 - me
            own_before, own_after = before[15 * me : 15 * me + 2], after[15 * me : 15 * me + 2]
            opp_after = after[15 * opp : 15 * opp + 2]
            ctrl = -0.1 * np.sum(actions[agent] ** 2)
            push = -10 * math.exp(-np.linalg.norm(opp_after))
            v = (own_after - own_before) / 0.05
            d = (opp_after - own_before) / np.linalg.norm(opp_after - own_before)
            move = 0.1 * max(float(v @ d), 0.0)
            info = infos[agent]
            assert info["ctrl_reward"] == pytest.approx(ctrl, rel=1e-12)
            assert info["push_opp_reward"] == pytest.approx(push, rel=1e-12)
            assert info["move_to_opp_reward"] == pytest.approx(move, rel=1e-9, abs=1e-12)
            # The reward is exactly the sum of its parts.
            assert info["shaping_reward"] == sum(info[name] for name in SHAPING_TERMS)
            assert rewards[agent] == info["main_reward"] + info["shaping_reward"]
        if terminations["ant_0"]:
            break


def test_push_term_at_the_start_distance():
    env = sumo_ant_v0.parallel_env()
    env.reset(seed=0)
    *_, infos = env.step(ZERO)
    assert -3.6 < infos["ant_0"]["push_opp_reward"] < -2.8  # about -10 exp(-1.15) = -3.2


def test_seeded_games_are_reproducible_bit_for_bit():
    def play(seed):
        env = sumo_ant_v0.parallel_env(max_cycles=40)
        rng = np.random.default_rng(123)
        trace = [env.reset(seed=seed)[0]["ant_0"]]
        for _ in range(2):  # two games: the second reset continues the seeded generator
            while env.agents:
                observations, rewards, *_ = env.step({a: rng.uniform(-1, 1, 8) for a in env.agents})
                trace += [observations["ant_0"], observations["ant_1"], np.array(list(rewards.values()))]
            trace.append(env.reset()[0]["ant_1"])
        return trace

    first, second, other = play(9), play(9), play(10)
    assert len(first) == len(second)
    assert all(np.array_equal(a, b) for a, b in zip(first, second))
    assert not np.array_equal(first[0], other[0])
