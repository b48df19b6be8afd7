"""Many sumo-ant games on one GPU: MuJoCo Warp physics, the rules in torch, nothing leaves the device.

``WarpSumoAntVectorEnv(M, device="cuda")`` is the GPU form of ``envs.vector.SumoAntVectorEnv``:
the same scene (``envs.scene``), the same rules and observation layout (the array-API functions
of ``envs.game``, run here on torch tensors), the same automatic reset in the same step. The M
games are M worlds of one ``mujoco_warp`` model; actions go in and observations, rewards and
outcomes come out as torch tensors on the device, so a policy on the same device never copies a
step's data to the host. Resets are drawn on the device from one seeded ``torch.Generator``.

What differs from the C backend, and why:

- float32 physics (MuJoCo Warp's), so trajectories part from C's within tens of steps (the
  game is chaotic: C itself, restarted from a float32-rounded state, parts as fast); parity is
  one step from a shared state, plus the statistics of whole games (``tests/test_warp.py``,
  ``bench/gpu_throughput.py``).
- The games reset together draw from one generator, so game m's start depends on which games
  reset at the same step (the C form gives each game its own generator).
- An unstable simulation (non-finite or huge qpos, qvel or qacc, MuJoCo's own tests) or a world
  that ran out of contact or constraint room ends that game with ``Outcome.UNSTABLE``, as in C,
  but is not logged game by game (that would read from the device every step); its
  ``final_obs`` row is zero.
- Action values are checked (finite, within ``MAX_ACTION``) with one read of a flag from the
  device per step; ``check_actions=False`` skips it (its shape, type and device are always checked).

It needs the ``gpu`` extra (``pip install -e '.[gpu]'``); Warp's CPU device runs it too, about
100 times slower than C, which is what the tests use. See ``docs/gpu.md``.
"""

from __future__ import annotations

import contextlib
import math

import numpy as np
import torch

from envs import game, scene
from envs.game import ACTION_SIZE, MAX_ACTION, NUM_AGENTS, QPOS_NOISE, QVEL_NOISE, GameConfig, Outcome
from envs.vector import VectorStep

try:
    import warp as wp

    if getattr(wp, "LOG_WARNING", None) is not None:  # no banner, no line per compiled kernel (Warp >= 1.20)
        wp.config.log_level = max(wp.config.log_level, wp.LOG_WARNING)
    else:
        wp.config.quiet = True
    import mujoco_warp as mjw
except ImportError as error:  # the CPU install has no Warp
    raise ImportError(
        f"envs.warp_vector needs MuJoCo Warp ({error}): install the gpu extra, pip install -e '.[gpu]' (docs/gpu.md)"
    ) from error


NCONMAX = 24
"""Contacts allocated per world (games seen so far used at most 6)."""
NJMAX = 128
"""Constraint rows allocated per world (games seen so far used at most 44)."""
SOLVER_ITERATIONS = (20, 10)
"""The constraint solver's limits on the device: iterations and line-search iterations (MuJoCo's defaults:
100 and 50). On a GPU the slowest world sets every world's count; the C backend's games under random
actions never used more than 7 (bench/solver_accuracy.py, 256 games: with 20 / 10 every game ended as with
100 / 50, bit for bit; with 10 / 5, 99 % did; docs/gpu.md)."""
MAX_VALUE = 1e10
"""MuJoCo's mjMAXVAL: a qpos, qvel or qacc beyond it (or not finite) is an unstable simulation."""
_CAPACITY_OVERFLOWS = int(
    mjw.OverflowType.NEFC | mjw.OverflowType.NJMAX_NNZ | mjw.OverflowType.BROADPHASE | mjw.OverflowType.NARROWPHASE
)
"""Overflows that drop contacts or constraints (a solver iteration limit drops nothing)."""
STATE_KEYS = ("qpos", "qvel", "qacc_warmstart", "ctrl", "time", "steps", "xy", "obs", "generator")


def warp_device(device: torch.device) -> "wp.context.Device":
    """The Warp device of a torch device (``cpu`` or ``cuda:N``)."""
    if device.type not in ("cpu", "cuda"):
        raise ValueError(f"device must be cpu or cuda, got {device}")
    wp.init()
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {device} asked for, but this torch has no CUDA (docs/gpu.md: install a CUDA torch)")
    if device.type == "cuda" and device.index is None:  # "cuda": torch's current GPU (Warp needs the index)
        device = torch.device("cuda", torch.cuda.current_device())
    return wp.device_from_torch(device)


class WarpSumoAntVectorEnv:
    """M sumo-ant games with automatic reset on MuJoCo Warp; keyword arguments as ``sumo_ant_v0.parallel_env``.

    ``step`` takes a float tensor (M, 2, 8) on ``device`` and returns a ``VectorStep`` whose
    arrays are torch tensors on ``device``: obs and final_obs (M, 2, 120) float32, rewards
    (M, 2) float32, terminated (M,) bool, outcome (M, 2) int8, episode_length (M,) int64.

    ``nconmax`` and ``njmax``: contacts and constraint rows allocated per world (a world that
    needs more ends its game as unstable). ``deterministic``: MuJoCo Warp's fixed contact order
    and atomic sums, so that a seeded run repeats on a GPU too. ``graphs``: record the physics,
    the reset and the forward pass once as Warp graphs and replay them (much faster: no Python
    launch of each kernel). ``check_actions``: refuse non-finite or huge action values, at the
    cost of reading one flag from the device per step.
    """

    def __init__(
        self,
        num_games: int,
        device: str | torch.device = "cuda",
        *,
        nconmax: int = NCONMAX,
        njmax: int = NJMAX,
        deterministic: bool = True,
        graphs: bool = True,
        check_actions: bool = True,
        **game_kwargs,
    ):
        if isinstance(num_games, bool) or not isinstance(num_games, (int, np.integer)) or num_games < 1:
            raise ValueError(f"num_games must be a positive integer, got {num_games!r}")
        self.config = GameConfig(**game_kwargs)
        for name, value in (("nconmax", nconmax), ("njmax", njmax)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        self.device = torch.device(device)
        self._wp_device = warp_device(self.device)
        if self.device.type == "cuda" and self.device.index is None:
            self.device = torch.device("cuda", torch.cuda.current_device())
        self.num_games = int(num_games)
        self.check_actions = bool(check_actions)
        self.model = scene.compile_scene()
        """The C model the worlds are built from (the scene of ``envs.scene``, with ``SOLVER_ITERATIONS``)."""
        self.model.opt.iterations, self.model.opt.ls_iterations = SOLVER_ITERATIONS
        with self._on_device():
            self._m = mjw.put_model(self.model)
            if deterministic:  # contact order and atomic sums fixed: a seeded run repeats on the GPU too
                self._m.opt.deterministic = int(mjw.DeterminismType.ALL)
            # Overflows are still flagged per world (d.overflow: a world out of room ends as unstable), but
            # not printed by each world that hits one: on a GPU, thousands of lines per step.
            self._m.opt.warn_overflow = 0
            self._d = mjw.make_data(self.model, nworld=self.num_games, nconmax=nconmax, njmax=njmax)
        d = self._d
        # Torch views of the worlds' arrays (shared memory): writing them writes the physics.
        self._qpos, self._qvel, self._qacc = wp.to_torch(d.qpos), wp.to_torch(d.qvel), wp.to_torch(d.qacc)
        self._warmstart, self._ctrl = wp.to_torch(d.qacc_warmstart), wp.to_torch(d.ctrl)
        self._time = wp.to_torch(d.time)
        self._cfrc_ext, self._overflow = wp.to_torch(d.cfrc_ext), wp.to_torch(d.overflow)
        self._contact_geom, self._contact_world = wp.to_torch(d.contact.geom), wp.to_torch(d.contact.worldid)
        self._nacon = wp.to_torch(d.nacon)
        self._contact_slot = torch.arange(self._contact_world.shape[0], device=self.device)
        self._reset_mask = torch.zeros(self.num_games, dtype=torch.bool, device=self.device)
        self._reset_mask_wp = wp.from_torch(self._reset_mask)

        torso = game.torso_columns(self.model)
        self._torso_qpos = torso.tolist()
        self._torso_xy = torch.as_tensor(torso[:, None] + np.arange(2), device=self.device)
        self._torso_z = torch.as_tensor(torso + 2, device=self.device)
        self._obs_index = torch.as_tensor(game.observation_index(self.model), device=self.device)
        offset = game.observation_offset(self.config)
        self._obs_offset = torch.as_tensor(offset, dtype=torch.float32, device=self.device)
        self._qpos0 = torch.as_tensor(self.model.qpos0, dtype=torch.float64, device=self.device)
        self._xy = torch.zeros((self.num_games, NUM_AGENTS, 2), device=self.device)
        self.steps = torch.zeros(self.num_games, dtype=torch.int64, device=self.device)
        """Control steps played in each game since its reset."""
        self._geom_bits = torch.as_tensor(game.geom_agent_bits(self.model), device=self.device)
        self.touched = torch.zeros(self.num_games, dtype=torch.bool, device=self.device)
        """Whether the two ants of each game have touched since its reset, at the end of some control step (tracked
        with ``config.win_needs_contact`` only, as ``envs.game.SumoAntGames.touched``)."""
        self.start_radius = float(self.config.start_radius)
        """Distance of the torsos from the centre at the next resets (a trainer's curriculum may change it)."""
        self.generator = torch.Generator(device=self.device)
        """The random generator of every reset (seeded by ``reset(seed)``)."""
        self._obs: torch.Tensor | None = None
        self._graphs: dict[str, object] = {}
        if graphs:
            self._capture_graphs()

    # --- physics ---------------------------------------------------------------------------
    def _torch_stream(self):
        """Torch's current stream on this env's GPU, as a Warp stream (None on the CPU)."""
        if self.device.type != "cuda":
            return None
        return wp.stream_from_torch(torch.cuda.current_stream(self.device))

    def _on_device(self):
        """Warp calls on this env's device, and on CUDA on torch's current stream (so torch's
        reads and writes of the shared arrays are ordered with Warp's kernels)."""
        stack = contextlib.ExitStack()
        stack.enter_context(wp.ScopedDevice(self._wp_device))
        if self.device.type == "cuda":
            stack.enter_context(wp.ScopedStream(self._torch_stream()))
        return stack

    def _launch_physics(self) -> None:
        for _ in range(scene.FRAME_SKIP):
            mjw.step(self._m, self._d)
        mjw.rne_postconstraint(self._m, self._d)  # cfrc_ext for the observation, as the C form

    def _launch_reset(self) -> None:
        mjw.reset_data(self._m, self._d, reset=self._reset_mask_wp)

    def _launch_forward(self) -> None:
        mjw.forward(self._m, self._d)
        mjw.rne_postconstraint(self._m, self._d)

    _PARTS = {"physics": _launch_physics, "reset": _launch_reset, "forward": _launch_forward}

    def _capture_graphs(self) -> None:
        """Record each part once as a Warp graph (a CUDA graph on a GPU; Warp records CPU kernels
        too): hundreds of small kernels, then one launch each, and no Python between them.

        A first reset and step, launched kernel by kernel from a valid start, compile and load
        every kernel (a capture executes nothing); ``reset`` overwrites the state they leave. On
        CUDA the capture runs on a stream of its own (torch's default stream cannot be captured),
        and ``_run`` launches the graphs on torch's current stream. A capture that fails raises,
        naming the part and why: launched kernel by kernel instead, MuJoCo Warp's solver reads its
        loop condition from the host at every iteration (10-100 x slower on a GPU); ``graphs=False``
        asks for that explicitly.
        """
        self.generator.manual_seed(0)
        self._reset_worlds(torch.ones(self.num_games, dtype=torch.bool, device=self.device))
        self.physics_step(torch.zeros((self.num_games, NUM_AGENTS, ACTION_SIZE), device=self.device))
        capture_stream = None
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
            capture_stream = wp.Stream(self._wp_device)
        for name, launch in self._PARTS.items():
            with contextlib.ExitStack() as scope:
                scope.enter_context(wp.ScopedDevice(self._wp_device))
                if capture_stream is not None:
                    scope.enter_context(wp.ScopedStream(capture_stream))
                try:
                    with wp.ScopedCapture() as capture:
                        launch(self)
                except Exception as error:
                    raise RuntimeError(
                        f"MuJoCo Warp's {name} could not be recorded as a graph on {self.device} "
                        f"({type(error).__name__}: {error}); graphs=False launches it kernel by "
                        "kernel, much slower"
                    ) from error
            self._graphs[name] = capture.graph

    def _run(self, part: str) -> None:
        """Run one part of the physics: its graph when recorded, else its kernels one by one."""
        if part in self._graphs:
            with wp.ScopedDevice(self._wp_device):
                wp.capture_launch(self._graphs[part], stream=self._torch_stream())
        else:
            with self._on_device():
                self._PARTS[part](self)

    def physics_step(self, actions: torch.Tensor) -> None:
        """One control step of the physics alone (ctrl, FRAME_SKIP ``mj_step``, ``mj_rnePostConstraint``)."""
        self._ctrl.copy_(actions.reshape(self.num_games, NUM_AGENTS * ACTION_SIZE))
        self._run("physics")

    def _state_rows(self) -> torch.Tensor:
        """(M, nq + nv + 6 nbody) rows [qpos, qvel, cfrc_ext], the layout ``game.observe`` reads."""
        return torch.cat([self._qpos, self._qvel, self._cfrc_ext.reshape(self.num_games, -1)], dim=1)

    def _touching(self) -> torch.Tensor:
        """(M,) bool: the worlds in which a contact is between a geom of each ant, after the last step (read on the
        device: the contacts of all worlds are one list, each tagged with its world, the first ``nacon`` valid)."""
        geom = self._contact_geom.clamp(min=0).long()  # slots past nacon hold stale values
        between = game.between_ants(self._geom_bits, geom) & (self._contact_slot < self._nacon)
        world = torch.where(between, self._contact_world.long(), 0)
        counts = torch.zeros(self.num_games, device=self.device).index_add_(0, world, between.to(torch.float32))
        return counts > 0

    def _unstable(self) -> torch.Tensor:
        """(M,) bool: worlds whose state MuJoCo would call unstable, or that dropped contacts."""
        bad = (self._overflow & _CAPACITY_OVERFLOWS) != 0
        for values in (self._qpos, self._qvel, self._qacc):
            bad |= ~(values.abs() <= MAX_VALUE).all(dim=1)  # NaN compares false
        return bad

    def _reset_worlds(self, mask: torch.Tensor) -> torch.Tensor:
        """Start the games of ``mask`` (M,) afresh on the device; returns every game's observation
        after it (the rows outside ``mask`` mean nothing)."""
        m = self.num_games
        phi = 2.0 * math.pi * torch.rand(m, generator=self.generator, dtype=torch.float64, device=self.device)
        noise = QPOS_NOISE * (
            2.0 * torch.rand((m, self.model.nq), generator=self.generator, dtype=torch.float64, device=self.device)
            - 1.0
        )
        qvel = QVEL_NOISE * torch.randn(
            (m, self.model.nv), generator=self.generator, dtype=torch.float64, device=self.device
        )
        qpos = game.start_qpos(self._qpos0, phi, noise, self._torso_qpos, self.start_radius)
        self._reset_mask.copy_(mask)
        warmstart = self._warmstart.clone()
        self._run("reset")
        rows = mask[:, None]
        self._qpos.copy_(torch.where(rows, qpos.to(torch.float32), self._qpos))
        self._qvel.copy_(torch.where(rows, qvel.to(torch.float32), self._qvel))
        self._run("forward")
        self._warmstart.copy_(torch.where(rows, self._warmstart, warmstart))  # the others continue as they were
        self._xy.copy_(torch.where(mask[:, None, None], self._qpos[:, self._torso_xy], self._xy))
        self.steps.masked_fill_(mask, 0)
        self.touched.masked_fill_(mask, False)
        return game.observe(self._state_rows(), self._obs_index, self._obs_offset)

    # --- the games -------------------------------------------------------------------------
    def reset(self, seed: int | None = None) -> torch.Tensor:
        """Start every game afresh (seeded: the same starts every time); returns obs (M, 2, 120)."""
        if seed is not None:
            if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
                raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
            self.generator.manual_seed(int(seed))
        else:
            self.generator.seed()
        self._obs = self._reset_worlds(torch.ones(self.num_games, dtype=torch.bool, device=self.device))
        return self._obs.clone()

    def _checked(self, actions) -> torch.Tensor:
        if not isinstance(actions, torch.Tensor):
            raise TypeError(f"actions must be a torch tensor on {self.device}, got {type(actions).__name__}")
        expected = (self.num_games, NUM_AGENTS, ACTION_SIZE)
        if tuple(actions.shape) != expected:
            raise ValueError(f"actions must have shape {expected}, got {tuple(actions.shape)}")
        if actions.device != self.device:
            raise ValueError(f"actions must be on {self.device}, got a tensor on {actions.device}")
        if not actions.is_floating_point():
            raise TypeError(f"actions must be a floating-point tensor, got {actions.dtype}")
        actions = actions.to(torch.float32)
        if self.check_actions and not bool((actions.abs() <= MAX_ACTION).all()):
            game.check_actions(actions.cpu().numpy(), self.num_games)  # raises, naming the bad value
        return actions

    def step(self, actions: torch.Tensor) -> VectorStep:
        """One control step of every game; finished games are reset in the same step."""
        if self._obs is None:
            raise RuntimeError("call reset() before step()")
        actions = self._checked(actions)
        xy_before = self._xy.clone()
        self.physics_step(actions)
        self.steps += 1
        track_contact = self.config.win_needs_contact
        if track_contact:
            self.touched |= self._touching()
        unstable = self._unstable()
        state = self._state_rows()
        qpos = state[:, : self.model.nq]
        self._xy.copy_(qpos[:, self._torso_xy])
        torso_z = qpos[:, self._torso_z] + self.config.fall_z_offset
        final_obs = game.observe(state, self._obs_index, self._obs_offset)
        final_obs = torch.where(unstable[:, None, None], torch.zeros_like(final_obs), final_obs)
        judged = game.judge(self.config, actions, xy_before, self._xy, torso_z, self.steps, unstable, self.touched)
        terminated = judged.outcome[:, 0] != int(Outcome.NONE)
        episode_length = self.steps.clone()
        touched = self.touched.clone() if track_contact else None
        obs = torch.where(terminated[:, None, None], self._reset_worlds(terminated), final_obs)
        self._obs = obs
        return VectorStep(
            obs=obs.clone(),
            reward=judged.main + judged.shaping,
            main_reward=judged.main,
            shaping_reward=judged.shaping,
            shaping_terms=judged.shaping_terms,
            terminated=terminated,
            outcome=judged.outcome,
            episode_length=episode_length,
            touched=touched,
            final_obs=final_obs,
        )

    # --- saving and restoring -------------------------------------------------------------
    def get_state(self) -> dict:
        """Everything needed to continue these games bit for bit: the worlds' integration state,
        step counts, torso positions, current observations and the reset generator (tensors on
        the device but the generator's, which torch keeps on the host)."""
        return {
            "qpos": self._qpos.clone(),
            "qvel": self._qvel.clone(),
            "qacc_warmstart": self._warmstart.clone(),
            "ctrl": self._ctrl.clone(),
            "time": self._time.clone(),
            "steps": self.steps.clone(),
            "xy": self._xy.clone(),
            "touched": self.touched.clone(),
            "obs": None if self._obs is None else self._obs.clone(),
            "generator": self.generator.get_state(),
        }

    def set_state(self, state: dict) -> None:
        """Continue exactly from what ``get_state`` returned (from games on the same scene)."""
        missing = [key for key in STATE_KEYS if key not in state]
        if missing:
            raise ValueError(f"state lacks {missing}; it must hold {list(STATE_KEYS)}")
        targets = {
            "qpos": self._qpos,
            "qvel": self._qvel,
            "qacc_warmstart": self._warmstart,
            "ctrl": self._ctrl,
            "time": self._time,
            "steps": self.steps,
            "xy": self._xy,
        }
        for key, target in targets.items():
            value = torch.as_tensor(state[key])
            if tuple(value.shape) != tuple(target.shape):
                raise ValueError(f"state[{key!r}] must have shape {tuple(target.shape)}, got {tuple(value.shape)}")
        for key, target in targets.items():
            target.copy_(torch.as_tensor(state[key]))
        # a state saved before the contact rule holds no flags: no game tracked them
        self.touched.copy_(torch.as_tensor(state.get("touched", torch.zeros(self.num_games, dtype=torch.bool))))
        self._overflow.zero_()
        self.generator.set_state(state["generator"])
        self._obs = None if state["obs"] is None else torch.as_tensor(state["obs"], device=self.device).clone()

    def close(self) -> None:
        pass


__all__ = ["WarpSumoAntVectorEnv", "NCONMAX", "NJMAX", "VectorStep"]
