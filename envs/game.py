"""The rules of sumo-ant, computed for a batch of games at once.

``SumoAntGames`` holds M games that share one compiled scene (one ``MjModel``, one ``MjData``
per game). Physics runs game by game; observations, rewards and the end of a game are computed
for the whole batch with NumPy, so the PettingZoo environment (M = 1) and the batched form used
by rollout workers (``envs.vector``) run the very same code. The facts come from
``docs/environment.md``; ``envs/sumo_ant_v0.py`` documents them for users.

The rules themselves (``start_qpos``, ``observe``, ``judge``) are written once in array-API form:
they take NumPy arrays here (float64, the C physics) and torch tensors on any device in
``envs.warp_vector`` (float32, the MuJoCo Warp physics), so both backends play by the same code.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import logging
import math

import array_api_compat
import mujoco
import numpy as np

from envs import scene

OBS_SIZE = 120
OWN_XY = slice(0, 2)
"""Where an observation holds the agent's own torso x, y."""
OPPONENT_XY = slice(107, 109)
"""Where an observation holds the opponent's torso x, y."""
ACTION_SIZE = scene.ANT_NU
NUM_AGENTS = 2

FORCE_CLIP = 100.0
"""Contact forces are observed as abs(clip(cfrc_ext, -FORCE_CLIP, FORCE_CLIP))."""
FALL_Z = 0.29
"""An ant loses when its torso z + fall_z_offset < FALL_Z."""
START_RADIUS = 1.15
MIN_START_RADIUS = 0.6
"""Closest start allowed: torsos 1.2 apart, so the legs at rest do not interpenetrate."""
START_HEIGHT = 1.25
QPOS_NOISE = 0.1
"""Reset noise: qpos += U(-QPOS_NOISE, QPOS_NOISE)."""
QVEL_NOISE = 0.1
"""Reset noise: qvel += QVEL_NOISE * N(0, 1)."""

MAX_ACTION = 1000.0
"""Actions beyond +-MAX_ACTION are refused: the motors clamp to [-1, 1], and the control cost, taken
on the raw action (RoboSumo's rule, kept for in-range values), would otherwise reach -inf."""
_INSTABILITY_WARNINGS = (
    mujoco.mjtWarning.mjWARN_BADQPOS,
    mujoco.mjtWarning.mjWARN_BADQVEL,
    mujoco.mjtWarning.mjWARN_BADQACC,
)
"""MuJoCo's warnings of a simulation it found unstable and reset to the model's initial state."""
_INSTABILITY_SLICE = slice(min(map(int, _INSTABILITY_WARNINGS)), max(map(int, _INSTABILITY_WARNINGS)) + 1)
"""Those warnings' counts in ``MjData.warning.number`` (consecutive in MuJoCo's enum: read as one slice)."""
if _INSTABILITY_SLICE.stop - _INSTABILITY_SLICE.start != len(_INSTABILITY_WARNINGS):
    raise RuntimeError(f"MuJoCo's instability warnings are no longer consecutive: {_INSTABILITY_WARNINGS}")
_log = logging.getLogger(__name__)
_mujoco_log = logging.getLogger("mujoco")
"""Where MuJoCo's own warnings go (``route_mujoco_warnings``)."""


def route_mujoco_warnings() -> None:
    """Send MuJoCo's warnings to Python's ``logging`` (logger ``mujoco``, level WARNING) in this process.

    MuJoCo's default handler prints them and appends them to ``MUJOCO_LOG.TXT`` in whatever folder
    the process runs in (a user's checkout, a Ray worker's folder); with this one they reach the run's
    log and no file is written. The handler is global to the process: every ``SumoAntGames`` installs
    it (installing it again changes nothing).
    """
    mujoco.set_mju_user_warning(_log_mujoco_warning)


def _log_mujoco_warning(message: str) -> None:
    _mujoco_log.warning("%s", message)


CTRL_COST = 0.1
PUSH_COEF = 10.0
MOVE_COEF = 0.1
SHAPING_TERMS = ("ctrl_reward", "push_opp_reward", "move_to_opp_reward")
"""Names of the shaping components, in the order they are summed (RoboSumo's names)."""

# Layout of the per-game state vector from which observations are gathered.
_NQ, _NV, _NBODY = 2 * scene.ANT_NQ, 2 * scene.ANT_NV, 1 + 2 * scene.ANT_NBODY
_QVEL_AT = _NQ
_FORCE_AT = _NQ + _NV
_STATE_SIZE = _FORCE_AT + 6 * _NBODY


class Outcome(enum.IntEnum):
    """How a game ended for one agent; NONE while it runs."""

    NONE = 0
    WIN = 1
    LOSS = 2
    DRAW = 3
    UNSTABLE = 4
    """MuJoCo found the simulation unstable and reset it: the game ends with no result for anyone."""

    @property
    def label(self) -> str:
        return self.name.lower()


@dataclasses.dataclass(frozen=True)
class GameConfig:
    """Rules of a game that a user may change. Validated on construction."""

    max_cycles: int = 500
    """Control steps after which a game nobody has lost ends in a draw (the paper's tests: 5000)."""
    win_reward: float = 2000.0
    """Main reward of the winner."""
    lose_reward: float = -2000.0
    """Main reward of the loser."""
    draw_reward: float = -1000.0
    """Main reward of both agents on a draw (the paper's training counts a draw as a loss: -2000)."""
    fall_z_offset: float = 0.0
    """Added to the torso z before the fall test and in the observation (the original's demos: -0.5)."""
    start_radius: float = START_RADIUS
    """Distance of each torso from the centre at a reset (the rules: 1.15; trainers may start games closer)."""
    win_needs_contact: bool = False
    """A training rule, as Bansal et al. (2018) pay a win: the winner is paid ``win_reward`` only if the two ants
    touched during the game; a win without contact (the opponent fell or stepped out by itself) pays the winner
    ``draw_reward``. The outcome is a win either way, and the loser is paid ``lose_reward``."""

    def __post_init__(self):
        if isinstance(self.max_cycles, bool) or not isinstance(self.max_cycles, (int, np.integer)):
            raise TypeError(f"max_cycles must be an integer, got {self.max_cycles!r}")
        if self.max_cycles < 1:
            raise ValueError(f"max_cycles must be >= 1, got {self.max_cycles}")
        for name in ("win_reward", "lose_reward", "draw_reward", "fall_z_offset", "start_radius"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
                raise TypeError(f"{name} must be a number, got {value!r}")
            if not math.isfinite(value):
                raise ValueError(f"{name} must be finite, got {value}")
        if not isinstance(self.win_needs_contact, (bool, np.bool_)):
            raise TypeError(f"win_needs_contact must be a bool, got {self.win_needs_contact!r}")
        if not MIN_START_RADIUS <= self.start_radius <= START_RADIUS:
            raise ValueError(f"start_radius must be in [{MIN_START_RADIUS}, {START_RADIUS}], got {self.start_radius}")


@dataclasses.dataclass
class StepResult:
    """What one control step of M games produced; every array has the games on axis 0."""

    obs: np.ndarray
    """(M, 2, 120) observation of each agent after the step."""
    reward: np.ndarray
    """(M, 2) main_reward + shaping_reward."""
    main_reward: np.ndarray
    """(M, 2) win, loss or draw reward; 0 while the game runs."""
    shaping_reward: np.ndarray
    """(M, 2) sum of the shaping terms."""
    shaping_terms: dict[str, np.ndarray]
    """Each shaping term by name, (M, 2)."""
    terminated: np.ndarray
    """(M,) bool: the game ended at this step (win, loss, simultaneous fall, or step limit)."""
    outcome: np.ndarray
    """(M, 2) int8 ``Outcome`` codes of each agent."""
    episode_length: np.ndarray
    """(M,) control steps played in each game, this one included."""
    touched: np.ndarray | None = None
    """(M,) bool: the two ants have touched since the game began (tracked with ``win_needs_contact`` only)."""


def _agent_indices(model: mujoco.MjModel):
    """Addresses of each ant's qpos, qvel and bodies in the compiled scene, by name."""
    qpos, qvel, bodies = [], [], []
    for prefix in scene.ANT_PREFIXES:
        root = model.joint(prefix + "root").id
        torso = model.body(prefix + "torso").id
        qpos.append(int(model.jnt_qposadr[root]))
        qvel.append(int(model.jnt_dofadr[root]))
        bodies.append(torso)
    return qpos, qvel, bodies


def real_numbers(values, what: str) -> np.ndarray:
    """``values`` as a float64 array if they are real numbers (integers or floats); refuses strings, complex
    numbers, booleans and objects, which NumPy would otherwise convert (``"1"`` to 1.0, ``1+1j`` to 1.0)."""
    array = np.asarray(values)
    if array.dtype.kind not in "iuf":
        raise ValueError(
            f"{what} must be real numbers, got {array.dtype} values such as {array.reshape(-1)[:1].tolist()}"
        )
    return array.astype(np.float64, copy=False)


def check_actions(actions, num_games: int) -> np.ndarray:
    """Actions as a float64 (M, 2, 8) array; refuses a wrong shape or type, a non-finite value or one beyond
    MAX_ACTION."""
    actions = real_numbers(actions, "actions")
    expected = (num_games, NUM_AGENTS, ACTION_SIZE)
    if actions.shape != expected:
        raise ValueError(f"actions must have shape {expected}, got {actions.shape}")
    if (np.abs(actions) <= MAX_ACTION).all():  # finite and physical: one test for both (NaN <= x is false)
        return actions
    if not np.isfinite(actions).all():
        game, agent, motor = np.argwhere(~np.isfinite(actions))[0]
        raise ValueError(
            f"action of agent {agent} in game {game} is not finite: motor {motor} = "
            f"{actions[game, agent, motor]} (actions must be finite; out-of-range values are clamped)"
        )
    game, agent, motor = np.argwhere(np.abs(actions) > MAX_ACTION)[0]
    raise ValueError(
        f"action of agent {agent} in game {game} is not physical: motor {motor} = "
        f"{actions[game, agent, motor]:.3g} (the control range is [-1, 1]; values beyond +-{MAX_ACTION:g} "
        "are refused, as their control cost would overflow)"
    )


def observation_index(model: mujoco.MjModel) -> np.ndarray:
    """(2, 120) indices into the state vector [qpos, qvel, forces] giving each agent's observation."""
    qpos, qvel, bodies = _agent_indices(model)
    rows = []
    for me, opp in ((0, 1), (1, 0)):
        own_bodies = np.arange(bodies[me], bodies[me] + scene.ANT_NBODY)
        row = np.concatenate(
            [
                qpos[me] + np.arange(scene.ANT_NQ),
                _QVEL_AT + qvel[me] + np.arange(scene.ANT_NV),
                (_FORCE_AT + 6 * own_bodies[:, None] + np.arange(6)).ravel(),
                qpos[opp] + np.arange(7),
                _FORCE_AT + 6 * bodies[opp] + np.arange(6),
            ]
        )
        rows.append(row)
    index = np.stack(rows)
    assert index.shape == (NUM_AGENTS, OBS_SIZE)
    return index


def observation_offset(config: GameConfig) -> np.ndarray:
    """(120,) added to every observation: ``fall_z_offset`` on the own and the opponent's torso z."""
    offset = np.zeros(OBS_SIZE)
    offset[[2, 109]] = config.fall_z_offset
    return offset


def torso_columns(model: mujoco.MjModel) -> np.ndarray:
    """(2,) qpos address of each ant's free joint: its torso x, y, z, then its quaternion."""
    qpos, _, _ = _agent_indices(model)
    return np.array(qpos)


def geom_agent_bits(model: mujoco.MjModel) -> np.ndarray:
    """(ngeom,) int: 1 for a geom of ant 0, 2 for one of ant 1, 0 for the rest (the floor, the mat): a contact
    between the two ants is one whose geoms' bits OR to 3."""
    bits = np.zeros(model.ngeom, dtype=np.int64)
    for bit, prefix in ((1, scene.ANT_PREFIXES[0]), (2, scene.ANT_PREFIXES[1])):
        for geom in range(model.ngeom):
            if model.body(model.geom_bodyid[geom]).name.startswith(prefix):
                bits[geom] = bit
    return bits


def between_ants(geom_bits, geoms):
    """(K,) bool: which of K contacts, their geom pairs ``geoms`` (K, 2), are between a geom of each ant (NumPy or
    torch, ``geom_bits`` from ``geom_agent_bits`` in the same library)."""
    return (geom_bits[geoms[:, 0]] | geom_bits[geoms[:, 1]]) == 3


def ants_touching(data: mujoco.MjData, geom_bits: np.ndarray) -> bool:
    """Whether any of the contacts of ``data`` (its state after a step) is between a geom of each ant."""
    geoms = data.contact.geom  # (ncon, 2)
    return bool(len(geoms)) and bool(np.any(between_ants(geom_bits, geoms)))


def array_namespace(x):
    """NumPy itself for NumPy arrays (NumPy 2 implements the array API; its compat wrapper costs a
    third of a single game's step), else array-api-compat's namespace (torch)."""
    return np if isinstance(x, np.ndarray) else array_api_compat.array_namespace(x)


def start_qpos(qpos0, phi, noise, torso_qpos, start_radius: float):
    """(G, nq) start positions of G games: torsos at ``start_radius`` on opposite sides at angle
    ``phi`` (G,), at START_HEIGHT, plus ``noise`` (G, nq), each torso quaternion normalised
    (the original leaves it unnormalised). ``torso_qpos`` is ``torso_columns`` as Python ints."""
    xp = array_namespace(phi)
    qpos = xp.zeros_like(noise) + qpos0
    for i, adr in enumerate(torso_qpos):
        angle = phi + i * math.pi
        qpos[:, adr] = start_radius * xp.cos(angle)
        qpos[:, adr + 1] = start_radius * xp.sin(angle)
        qpos[:, adr + 2] = START_HEIGHT
    qpos = qpos + noise
    for adr in torso_qpos:
        quat = qpos[:, adr + 3 : adr + 7]
        qpos[:, adr + 3 : adr + 7] = quat / xp.linalg.vector_norm(quat, axis=-1, keepdims=True)
    return qpos


def observe(state, index, offset):
    """(G, 2, 120) observations from G state rows [qpos, qvel, cfrc_ext]: the contact forces
    clipped to +-FORCE_CLIP and taken in absolute value, gathered by ``observation_index``,
    plus ``observation_offset``."""
    xp = array_namespace(state)
    forces = xp.minimum(xp.abs(state[:, _FORCE_AT:]), FORCE_CLIP)  # abs(clip(f, -c, c)), in one ufunc less
    state = xp.concat([state[:, :_FORCE_AT], forces], axis=1)
    return state[:, index] + offset


@dataclasses.dataclass
class Judgement:
    """What the rules make of one control step of G games (arrays of the caller's library)."""

    shaping_terms: dict
    """Each shaping term by name (``SHAPING_TERMS``), (G, 2)."""
    shaping: object
    """(G, 2) sum of the shaping terms."""
    outcome: object
    """(G, 2) int8 ``Outcome`` codes."""
    main: object
    """(G, 2) win, loss or draw reward; 0 while the game runs."""


_SWAP = [1, 0]
"""Indexes each game's pair of agents the other way round (each agent's view of its opponent)."""
_SWAP_NUMPY = np.array(_SWAP)
"""The same as a NumPy index array, which NumPy gathers with in half the time of a list."""


def _outcomes_of_case(case: int) -> tuple[Outcome, Outcome]:
    """How a game ended for each seat, from its case number: 1 if seat 0 lost (fell or stepped out), + 2 if seat 1
    lost, + 4 at the step limit, + 8 if its physics failed."""
    lost_0, lost_1, at_limit, unstable = case & 1, case >> 1 & 1, case >> 2 & 1, case >> 3 & 1
    if unstable:  # no result for anyone
        return Outcome.UNSTABLE, Outcome.UNSTABLE
    if lost_0 and lost_1:  # both at once
        return Outcome.DRAW, Outcome.DRAW
    if lost_0 or lost_1:  # one of the two lost (at the step limit too)
        return (Outcome.LOSS, Outcome.WIN) if lost_0 else (Outcome.WIN, Outcome.LOSS)
    return (Outcome.DRAW, Outcome.DRAW) if at_limit else (Outcome.NONE, Outcome.NONE)


_OUTCOMES_BY_CASE = tuple(_outcomes_of_case(case) for case in range(16))


@functools.lru_cache(maxsize=16)
def _result_tables(xp, dtype, device, win_reward: float, lose_reward: float, draw_reward: float):
    """(16, 2) outcome codes and (16, 2) main rewards by case, as arrays of ``xp`` on ``device``: built once per
    library, device and rewards, so a step on a GPU copies nothing to it."""
    reward = {Outcome.WIN: win_reward, Outcome.LOSS: lose_reward, Outcome.DRAW: draw_reward}
    outcome = xp.asarray([[int(o) for o in row] for row in _OUTCOMES_BY_CASE], dtype=xp.int8, device=device)
    main = xp.asarray([[reward.get(o, 0.0) for o in row] for row in _OUTCOMES_BY_CASE], dtype=dtype, device=device)
    return outcome, main


def judge(config: GameConfig, actions, xy_before, xy, torso_z, steps, unstable, touched=None) -> Judgement:
    """The rewards and the end of G games after a control step.

    ``actions`` (G, 2, 8) as given (before clamping); ``xy_before`` and ``xy`` (G, 2, 2) each
    torso's x, y before and after the step; ``torso_z`` (G, 2) each torso's z plus
    ``fall_z_offset``; ``steps`` (G,) control steps played, this one included; ``unstable`` (G,)
    bool, games whose physics failed (no result, no shaping); ``touched`` (G,) bool, whether the
    ants have touched since each game began (needed with ``config.win_needs_contact``).
    """
    # Few array operations, each a ufunc called directly (np.clip, np.flip and np.astype are Python functions
    # around one: for one game each costs more than its arithmetic), reductions over the short axes as vecdot
    # or a pair of slices, the result of a game read from a table by its case: the PettingZoo form's step is
    # mostly these calls.
    xp = array_namespace(xy)
    stable = ~unstable[:, None]  # (G, 1): a game whose physics failed gets no shaping and no result
    # Shaping: control cost, pushing the opponent away from the centre, moving towards it.
    opp_xy = xy[:, _SWAP_NUMPY if xp is np else _SWAP]
    ctrl = -CTRL_COST * xp.vecdot(actions, actions)
    push = -PUSH_COEF * xp.exp(-xp.sqrt(xp.vecdot(opp_xy, opp_xy)))
    direction = opp_xy - xy_before  # towards the opponent, whose speed along it is paid
    distance = xp.sqrt(xp.vecdot(direction, direction))
    speed = xp.vecdot(xy - xy_before, direction) / (scene.CONTROL_DT * xp.maximum(distance, 1e-12))
    move = MOVE_COEF * xp.maximum(speed, 0.0)
    ctrl, push, move = xp.where(stable, ctrl, 0.0), xp.where(stable, push, 0.0), xp.where(stable, move, 0.0)
    shaping = ctrl + push + move

    # The end of a game: out of bounds or fallen loses (``_outcomes_of_case`` says the rest).
    beyond = xp.abs(xy) >= scene.OUT_OF_BOUNDS
    lost = (torso_z < FALL_Z) | beyond[..., 0] | beyond[..., 1]  # (G, 2)
    case = lost[:, 0] + 2 * lost[:, 1] + 4 * (steps >= config.max_cycles) + 8 * unstable  # (G,)
    outcome_by_case, main_by_case = _result_tables(
        xp, ctrl.dtype, xy.device, config.win_reward, config.lose_reward, config.draw_reward
    )
    outcome, main = outcome_by_case[case], main_by_case[case]
    if config.win_needs_contact:
        if touched is None:
            raise ValueError("win_needs_contact needs each game's touched flag")
        contactless_win = (outcome == int(Outcome.WIN)) & ~touched[:, None]
        main = xp.where(contactless_win, config.draw_reward, main)
    return Judgement(
        shaping_terms=dict(zip(SHAPING_TERMS, (ctrl, push, move))),
        shaping=shaping,
        outcome=outcome,
        main=main,
    )


class SumoAntGames:
    """M sumo-ant games on one compiled scene: reset, step, observe, judge.

    This class knows no API convention: it takes and returns arrays. The PettingZoo environment
    and the batched form wrap it.
    """

    def __init__(self, num_games: int, config: GameConfig | None = None, model: mujoco.MjModel | None = None):
        if isinstance(num_games, bool) or not isinstance(num_games, (int, np.integer)) or num_games < 1:
            raise ValueError(f"num_games must be a positive integer, got {num_games!r}")
        route_mujoco_warnings()
        self.config = config if config is not None else GameConfig()
        self.model = model if model is not None else scene.compile_scene()
        self.datas = [mujoco.MjData(self.model) for _ in range(num_games)]
        self._warnings = [data.warning.number for data in self.datas]
        """Each game's warning counts, as live views of its MjData (read once per step for all games)."""
        self._views = [(data.ctrl, data.qpos, data.qvel, data.cfrc_ext.reshape(-1)) for data in self.datas]
        """Each game's ctrl, qpos, qvel and contact forces as live views of its MjData (an MjData never moves its
        arrays), taken once: each attribute read builds a new NumPy view."""
        self.num_games = int(num_games)
        self._torso_qpos = torso_columns(self.model)
        self._torso_xy = self._torso_qpos[:, None] + np.arange(2)
        self._torso_z = self._torso_qpos + 2
        self._obs_index = observation_index(self.model)
        self._obs_offset = observation_offset(self.config)
        self._state = np.zeros((num_games, _STATE_SIZE))
        self._xy = np.zeros((num_games, NUM_AGENTS, 2))
        self.steps = np.zeros(num_games, dtype=np.int64)
        """Control steps played in each game since its reset."""
        self.start_radius = float(self.config.start_radius)
        """Distance of the torsos from the centre at the next resets (a trainer's curriculum may change it)."""
        self._geom_bits = geom_agent_bits(self.model)
        self.touched = np.zeros(num_games, dtype=bool)
        """Whether the two ants of each game have touched since its reset, at the end of some control step (tracked
        with ``config.win_needs_contact`` only: a contact checked once per control step, not per physics step)."""

    # --- physics ---------------------------------------------------------------------------
    def _read(self, game: int) -> None:
        """Copy one game's qpos, qvel and contact forces into the state vector."""
        _, qpos, qvel, forces = self._views[game]
        row = self._state[game]
        row[:_QVEL_AT] = qpos
        row[_QVEL_AT:_FORCE_AT] = qvel
        row[_FORCE_AT:] = forces

    def reset_game(self, game: int, rng: np.random.Generator) -> np.ndarray:
        """Start game ``game`` afresh with randomness from ``rng``; returns its (2, 120) observation."""
        model, data = self.model, self.datas[game]
        mujoco.mj_resetData(model, data)
        phi = rng.uniform(0.0, 2.0 * np.pi)
        noise = rng.uniform(-QPOS_NOISE, QPOS_NOISE, size=model.nq)
        qvel = QVEL_NOISE * rng.standard_normal(model.nv)
        qpos = start_qpos(model.qpos0, np.array([phi]), noise[None], self._torso_qpos.tolist(), self.start_radius)[0]
        data.qpos[:] = qpos
        data.qvel[:] = qvel
        mujoco.mj_forward(model, data)
        mujoco.mj_rnePostConstraint(model, data)
        self._read(game)
        self._xy[game] = qpos[self._torso_xy]
        self.steps[game] = 0
        self.touched[game] = False
        return observe(self._state[[game]], self._obs_index, self._obs_offset)[0]

    def check_actions(self, actions) -> np.ndarray:
        """Actions as a float64 (M, 2, 8) array; refuses a wrong shape, a non-finite value or one beyond MAX_ACTION."""
        return check_actions(actions, self.num_games)

    def step(self, actions, active: np.ndarray | None = None) -> StepResult:
        """One control step (FRAME_SKIP MuJoCo steps) of every game; ``actions`` is (M, 2, 8).

        ``active`` (M,) bool, optional: only those games move (the others' entries in the result
        repeat their last state and mean nothing). Games that have ended must be reset by the
        caller before they are stepped again.
        """
        actions = self.check_actions(actions)
        model = self.model
        xy_before = self._xy  # replaced, not written into, below
        playing = range(self.num_games) if active is None else np.flatnonzero(active)
        unstable = np.zeros(self.num_games, dtype=bool)
        failed = []  # the games found unstable in this step
        track_contact = self.config.win_needs_contact
        for game in playing:
            data = self.datas[game]
            self._views[game][0][:] = actions[game].reshape(-1)
            mujoco.mj_step(model, data, nstep=scene.FRAME_SKIP)
            mujoco.mj_rnePostConstraint(model, data)
            self._read(game)
            if track_contact and not self.touched[game]:
                self.touched[game] = ants_touching(data, self._geom_bits)
            # A game's warnings start at zero (mj_resetData), and it ends at its first instability.
            if any(self._warnings[game][_INSTABILITY_SLICE].tolist()):
                failed.append(game)
        if failed:
            unstable[failed] = True
        for game in failed:
            _log.warning(
                "game %d: MuJoCo found the simulation unstable at step %d and reset it; the game "
                "ends with outcome 'unstable' (no result)",
                game,
                self.steps[game] + 1,
            )
        if active is None:
            self.steps += 1
        else:
            self.steps[active] += 1
        qpos = self._state[:, :_QVEL_AT]
        xy = self._xy = qpos[:, self._torso_xy]  # a new array (an index array's gather)
        torso_z = qpos[:, self._torso_z] + self.config.fall_z_offset
        obs = observe(self._state, self._obs_index, self._obs_offset)
        judged = judge(self.config, actions, xy_before, xy, torso_z, self.steps, unstable, self.touched)
        return StepResult(
            obs=obs,
            reward=judged.main + judged.shaping,
            main_reward=judged.main,
            shaping_reward=judged.shaping,
            shaping_terms=judged.shaping_terms,
            terminated=judged.outcome[:, 0] != int(Outcome.NONE),  # an int: an enum member costs a conversion
            outcome=judged.outcome,
            episode_length=self.steps.copy(),
            touched=self.touched.copy() if track_contact else None,
        )

    # --- saving and restoring -------------------------------------------------------------
    _STATE_SIG = mujoco.mjtState.mjSTATE_INTEGRATION

    def get_state(self) -> dict[str, np.ndarray]:
        """Everything needed to continue these games bit for bit (physics, warm start, step counts)."""
        size = mujoco.mj_stateSize(self.model, self._STATE_SIG)
        physics = np.zeros((self.num_games, size))
        for game, data in enumerate(self.datas):
            mujoco.mj_getState(self.model, data, physics[game], self._STATE_SIG)
        return {"physics": physics, "steps": self.steps.copy(), "xy": self._xy.copy(), "touched": self.touched.copy()}

    def set_state(self, state: dict[str, np.ndarray]) -> None:
        """Restore what ``get_state`` returned (from games on the same scene)."""
        physics = np.asarray(state["physics"], dtype=np.float64)
        size = mujoco.mj_stateSize(self.model, self._STATE_SIG)
        if physics.shape != (self.num_games, size):
            raise ValueError(f"physics state must have shape {(self.num_games, size)}, got {physics.shape}")
        for game, data in enumerate(self.datas):
            mujoco.mj_setState(self.model, data, physics[game], self._STATE_SIG)
            mujoco.mj_forward(self.model, data)
            mujoco.mj_rnePostConstraint(self.model, data)
            self._read(game)
        self.steps[:] = state["steps"]
        self._xy[:] = state["xy"]
        self.touched[:] = state["touched"]
