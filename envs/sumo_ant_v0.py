"""Sumo-ant: two MuJoCo ants wrestling on a square mat, a PettingZoo ``ParallelEnv``.

A faithful port of RoboSumo's ``RoboSumo-Ant-vs-Ant-v0`` (Al-Shedivat et al., 2018), the
environment of the policy-consolidation paper's self-play experiments, from mujoco-py to the
``mujoco`` bindings. The facts, and the reasons where we differ, are in
``docs/environment.md``.

Usage::

    from envs import sumo_ant_v0
    env = sumo_ant_v0.parallel_env(max_cycles=500)
    observations, infos = env.reset(seed=0)
    while env.agents:
        actions = {agent: env.action_space(agent).sample() for agent in env.agents}
        observations, rewards, terminations, truncations, infos = env.step(actions)

``sumo_ant_v0.env()`` (the same as ``raw_env()``) is the AEC form, through PettingZoo's
conversion. ``envs.vector.SumoAntVectorEnv`` steps many games at once with the same rules.

## Scene

| part | geometry |
| --- | --- |
| floor | plane at z = -0.025 |
| mat ("tatami") | box, half-sizes 2.3 x 2.3 x 0.25, centred at (0, 0, 0.25): top at z = 0.5 |
| border markers | four cylinders, radius 0.03, along x = +-2.0 and y = +-2.0 at z = 0.5 (they collide) |
| each ant | sphere torso (radius 0.25) on a free joint, four legs of three capsules (radius 0.08): auxiliary (0.2, 0.2), leg (0.2, 0.2), foot (0.4, 0.4); hips +-30 deg about z, ankles [-70, -30] deg (legs 1, 3) or [30, 70] deg (legs 2, 4); density 13 (torso 0.85 kg, ant 2.37 kg); 13 bodies, nq 15, nv 14 |
| motors | 8 per ant, gear 150, control range [-1, 1], order hip_1, ankle_1, ..., hip_4, ankle_4 |
| physics | RK4, timestep 0.01 s, frame skip 5 (a control step is 0.05 s); joints: armature 1, damping 1, limited; geoms: friction (1, 0.5, 0.5), margin 0.01, condim 3 |

The scene is built in code (``envs/scene.py``, ``mujoco.MjSpec``): one ant model attached twice,
under the prefixes ``ant0/`` and ``ant1/``. ``env.model`` and ``env.data`` are public.

## Agents, actions

Agents ``"ant_0"`` (ant ``ant0/``) and ``"ant_1"``. Each action is ``Box(-1, 1, (8,), float32)``,
written to that ant's motors. Out-of-range values are clamped by MuJoCo; the control cost is
taken on the action as given. A NaN or infinite action, or one beyond +-1000 (whose control cost
would overflow), raises ``ValueError`` before anything moves.

## Observation: ``Box(-inf, inf, (120,), float64)`` per agent

| index | content | size |
| --- | --- | --- |
| 0:15 | own qpos: torso x, y, z, quaternion (w, x, y, z), 8 joint angles | 15 |
| 15:29 | own qvel: 6 free-joint velocities, 8 joint velocities | 14 |
| 29:107 | abs(clip(cfrc_ext, -100, 100)) of the 13 own bodies, 6 numbers each | 78 |
| 107:114 | opponent's torso position and quaternion (its qpos[:7]) | 7 |
| 114:120 | abs(clip(cfrc_ext, -100, 100)) of the opponent's torso | 6 |

The observed torso z (own, index 2, and the opponent's, index 109) is the world z plus
``fall_z_offset``. Contact forces are real: ``mj_rnePostConstraint`` runs after every control
step and after reset.

## Reset

Draw phi ~ U(0, 2 pi); ant i is placed at radius 1.15 from the centre, angle phi + i pi, height
1.25, orientation identity (not facing each other). Every qpos entry then gets U(-0.1, 0.1)
noise and every qvel entry 0.1 N(0, 1); each free-joint quaternion is normalised.
``reset(seed=s)`` makes the whole game reproducible bit for bit.

## Rewards

``reward = main_reward + shaping_reward`` per agent, with both parts (and each shaping term) in
the step's infos so that a trainer can mix them (the paper: alpha * shaping + (1 - alpha) * main).

| term | formula |
| --- | --- |
| main_reward | ``win_reward`` on a win, ``lose_reward`` on a loss, ``draw_reward`` on a draw, else 0 |
| ctrl_reward | -0.1 * sum(action ** 2), on the action before clamping |
| push_opp_reward | -10 * exp(-norm(opponent_xy)), the opponent's torso after the step |
| move_to_opp_reward | 0.1 * max(v . d, 0): v = (own_xy after - own_xy before) / 0.05, d the unit vector from own_xy before to opponent_xy after |
| shaping_reward | ctrl_reward + push_opp_reward + move_to_opp_reward |

## End of a game

An ant **loses** when max(abs(x), abs(y)) of its torso >= 2.1, or when its torso z +
``fall_z_offset`` < 0.29; the other **wins**. Both at the same step is a **draw**, and so is a
game nobody has lost after ``max_cycles`` control steps. Every end is a *termination* for both
agents (the step limit is a rule of this game with its own payoff, not an outside time limit;
truncations are always False); ``infos[agent]["outcome"]`` is ``"win"``, ``"loss"`` or ``"draw"``
and ``env.agents`` becomes empty. When MuJoCo finds the simulation unstable (bad positions,
velocities or accelerations: it warns in ``env.data.warning`` and resets the scene), the game ends
at once with the outcome ``"unstable"`` for both, no main or shaping reward, and a logged warning:
no result, rather than the draw the reset scene would look like.

## Infos, every step, per agent

``main_reward``, ``shaping_reward``, ``ctrl_reward``, ``push_opp_reward``, ``move_to_opp_reward``,
``step`` (control steps played), and ``outcome`` at the end of a game.

## Arguments

| argument | default | meaning |
| --- | --- | --- |
| ``max_cycles`` | 500 | control steps before a draw (the paper's tests use 5000) |
| ``win_reward`` | 2000.0 | main reward of the winner |
| ``lose_reward`` | -2000.0 | main reward of the loser |
| ``draw_reward`` | -1000.0 | main reward of both on a draw (the paper's training: -2000) |
| ``fall_z_offset`` | 0.0 | added to torso z in the fall test and the observation (the original's demos: -0.5) |
| ``render_mode`` | None | ``"rgb_array"``: ``render()`` returns an (H, W, 3) uint8 frame, drawn offscreen (``envs.render``: ``MUJOCO_GL`` if set, else EGL, else OSMesa) |
| ``render_width``, ``render_height`` | 640, 480 | frame size |

A bad value raises ``TypeError`` or ``ValueError`` naming it, before any model is built.

## Differences from the original, and why

- Contact forces: the original under modern MuJoCo observes zeros in 84 of 120 numbers
  (``cfrc_ext`` is only filled by ``mj_rnePostConstraint``); ours calls it.
- Reset: the noisy free-joint quaternions are normalised (the original leaves them unnormalised).
- Simultaneous fall: the original gives both 0; ours calls it a draw, with ``draw_reward``.
- Step limit: the original adds -1000 to both at step 501; ours ends the game with a draw at
  step ``max_cycles`` itself, ``draw_reward`` a parameter.
- The stay-in-centre and contact terms, off in the original, are not implemented.

## Version history

- v0: first port (MuJoCo >= 3 bindings, MjSpec scene, PettingZoo >= 1.24).
"""

from __future__ import annotations

import functools

import gymnasium
import mujoco
import numpy as np
from pettingzoo import ParallelEnv
from pettingzoo.utils.conversions import parallel_to_aec

from envs import scene
from envs.game import ACTION_SIZE, NUM_AGENTS, OBS_SIZE, SHAPING_TERMS, GameConfig, Outcome, SumoAntGames, real_numbers
from envs.render import OffscreenRenderer

AGENTS = ("ant_0", "ant_1")
_AGENT_SET = frozenset(AGENTS)


def observation_space() -> gymnasium.spaces.Box:
    """The observation space of either agent."""
    return gymnasium.spaces.Box(-np.inf, np.inf, shape=(OBS_SIZE,), dtype=np.float64)


def action_space() -> gymnasium.spaces.Box:
    """The action space of either agent."""
    return gymnasium.spaces.Box(-1.0, 1.0, shape=(ACTION_SIZE,), dtype=np.float32)


def check_render_args(render_mode, render_width, render_height) -> None:
    if render_mode not in (None, "rgb_array"):
        raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
    for name, value in (("render_width", render_width), ("render_height", render_height)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
            raise ValueError(f"{name} must be a positive integer, got {value!r}")


class SumoAntRenderer:
    """Offscreen frames of a game from a camera that follows the midpoint of the two ants."""

    def __init__(self, model: mujoco.MjModel, width: int, height: int):
        model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), width)
        model.vis.global_.offheight = max(int(model.vis.global_.offheight), height)
        self._renderer = OffscreenRenderer(model, width, height)
        self._torsos = [model.body(prefix + "torso").id for prefix in scene.ANT_PREFIXES]
        self.camera = mujoco.MjvCamera()
        self.camera.type = mujoco.mjtCamera.mjCAMERA_FREE
        self.camera.distance = 6.5
        self.camera.elevation = -25.0
        self.camera.azimuth = 90.0

    def render(self, data: mujoco.MjData) -> np.ndarray:
        lookat = data.xpos[self._torsos].mean(axis=0)
        self.camera.lookat[:] = (lookat[0], lookat[1], scene.MAT_TOP_Z)
        return self._renderer.render(data, self.camera)

    def close(self) -> None:
        self._renderer.close()


class SumoAntParallelEnv(ParallelEnv):
    """Two ants, one game; see the module docstring for the full documentation."""

    metadata = {
        "name": "sumo_ant_v0",
        "render_modes": ["rgb_array"],
        "render_fps": round(1.0 / scene.CONTROL_DT),
        "is_parallelizable": True,
    }

    def __init__(
        self,
        max_cycles: int = 500,
        win_reward: float = 2000.0,
        lose_reward: float = -2000.0,
        draw_reward: float = -1000.0,
        fall_z_offset: float = 0.0,
        render_mode: str | None = None,
        render_width: int = 640,
        render_height: int = 480,
    ):
        config = GameConfig(max_cycles, win_reward, lose_reward, draw_reward, fall_z_offset)
        check_render_args(render_mode, render_width, render_height)
        self.config = config
        self.render_mode = render_mode
        self._render_size = (render_width, render_height)
        self._renderer: SumoAntRenderer | None = None
        self._games = SumoAntGames(1, config)
        self.model: mujoco.MjModel = self._games.model
        self.data: mujoco.MjData = self._games.datas[0]
        self.possible_agents = list(AGENTS)
        self.agents: list[str] = []
        self._observation_space = observation_space()
        self._action_space = action_space()
        self._rng = np.random.default_rng()

    @functools.lru_cache(maxsize=None)
    def observation_space(self, agent: str) -> gymnasium.spaces.Box:
        self._check_agent(agent)
        return self._observation_space

    @functools.lru_cache(maxsize=None)
    def action_space(self, agent: str) -> gymnasium.spaces.Box:
        self._check_agent(agent)
        return self._action_space

    def _check_agent(self, agent) -> None:
        if agent not in AGENTS:
            raise KeyError(f"unknown agent {agent!r}; the agents are {AGENTS}")

    @property
    def num_steps(self) -> int:
        """Control steps played since the last reset."""
        return int(self._games.steps[0])

    def reset(self, seed: int | None = None, options: dict | None = None):
        """Start a new game; ``seed`` makes it and everything after it reproducible.

        ``options`` is accepted, as PettingZoo requires, and unused: the game has no reset options.
        """
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        obs = self._games.reset_game(0, self._rng)
        self.agents = list(AGENTS)
        observations = {agent: obs[i] for i, agent in enumerate(AGENTS)}
        infos = {agent: {} for agent in AGENTS}
        return observations, infos

    def step(self, actions: dict):
        """Advance both ants one control step; ``actions`` holds an action for each agent."""
        if not self.agents:
            raise RuntimeError("the game is over (or was never started): call reset() first")
        if type(actions) is not dict or actions.keys() != _AGENT_SET:  # the usual dict passes in one test
            missing = [agent for agent in AGENTS if agent not in actions]
            unknown = [agent for agent in actions if agent not in AGENTS]
            if missing or unknown:
                raise KeyError(f"step needs one action for each of {AGENTS}; missing {missing}, unknown {unknown}")
        joint = np.empty((1, NUM_AGENTS, ACTION_SIZE))
        for i, agent in enumerate(AGENTS):
            action = real_numbers(actions[agent], f"the action of {agent}")
            if action.shape != (ACTION_SIZE,):
                raise ValueError(f"action of {agent} must have shape ({ACTION_SIZE},), got {action.shape}")
            joint[0, i] = action
        result = self._games.step(joint)
        ended = bool(result.terminated[0])
        # Each of the game's rows to Python numbers at once (one tolist each rather than a float() per number).
        reward, main, shaping = (
            values[0].tolist() for values in (result.reward, result.main_reward, result.shaping_reward)
        )
        terms = {name: values[0].tolist() for name, values in result.shaping_terms.items()}
        step = int(result.episode_length[0])
        outcome = result.outcome[0].tolist() if ended else None
        observations, rewards, terminations, truncations, infos = {}, {}, {}, {}, {}
        for i, agent in enumerate(AGENTS):
            observations[agent] = result.obs[0, i]
            rewards[agent] = reward[i]
            terminations[agent] = ended
            truncations[agent] = False
            info = {"main_reward": main[i], "shaping_reward": shaping[i], "step": step}
            for name in SHAPING_TERMS:
                info[name] = terms[name][i]
            if ended:
                info["outcome"] = Outcome(outcome[i]).label
            infos[agent] = info
        if ended:
            self.agents = []
        return observations, rewards, terminations, truncations, infos

    def state(self) -> np.ndarray:
        """The whole scene's qpos and qvel (58 numbers), for centralised critics."""
        return np.concatenate([self.data.qpos, self.data.qvel])

    def render(self):
        if self.render_mode is None:
            gymnasium.logger.warn("render() called without render_mode; pass render_mode='rgb_array'")
            return None
        if self._renderer is None:
            self._renderer = SumoAntRenderer(self.model, *self._render_size)
        return self._renderer.render(self.data)

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


def parallel_env(**kwargs) -> SumoAntParallelEnv:
    """The native form: a PettingZoo ``ParallelEnv``; keyword arguments as in the module docstring."""
    return SumoAntParallelEnv(**kwargs)


def raw_env(**kwargs):
    """The AEC form, converted from the parallel one by PettingZoo."""
    return parallel_to_aec(parallel_env(**kwargs))


env = raw_env
"""No extra wrappers: MuJoCo clamps out-of-range actions itself (the control cost sees them)."""


def main(argv=None) -> None:
    """Play a few games between uniform random policies and print how each ended."""
    import argparse

    parser = argparse.ArgumentParser(description="Play sumo-ant games between random policies.")
    parser.add_argument("--games", type=int, default=3, help="number of games")
    parser.add_argument("--max-cycles", type=int, default=500, help="control steps before a draw")
    parser.add_argument("--seed", type=int, default=0, help="seed of the first game")
    args = parser.parse_args(argv)
    if args.games < 1:
        parser.error(f"--games must be >= 1, got {args.games}")
    game_env = parallel_env(max_cycles=args.max_cycles)
    for game in range(args.games):
        game_env.reset(seed=args.seed + game)
        game_env.action_space("ant_0").seed(args.seed + game)
        totals = dict.fromkeys(AGENTS, 0.0)
        while game_env.agents:
            actions = {agent: game_env.action_space(agent).sample() for agent in game_env.agents}
            _, rewards, _, _, infos = game_env.step(actions)
            for agent in AGENTS:
                totals[agent] += rewards[agent]
        print(
            f"game {game}: {infos['ant_0']['step']} steps, ant_0 {infos['ant_0']['outcome']} "
            f"(return {totals['ant_0']:.1f}), ant_1 {infos['ant_1']['outcome']} (return {totals['ant_1']:.1f})"
        )


if __name__ == "__main__":
    main()
