"""What a policy sees: the raw observation, or the raw observation plus egocentric features (and the time left).

Walking up to the opponent needs the opponent's direction relative to the ant's own heading.
The raw observation holds it only implicitly (both torso positions in the world frame and the
ant's quaternion), and an MLP learns such a rotation slowly. ``egocentric`` adds it explicitly,
computed from the observation alone, so a snapshot plays anywhere the raw observation is given:

| index | feature |
| --- | --- |
| 120-122 | opponent torso minus own torso, in the own torso's frame |
| 123-125 | the mat's centre (at the own torso's height) minus own torso, in the own torso's frame |
| 126-128 | own torso's linear velocity, in the own torso's frame |
| 129 | distance between the torsos in x, y |
| 130 | own distance to the edge: OUT_OF_BOUNDS - max(abs(x), abs(y)) |
| 131 | the opponent's distance to the edge |

``egocentric-timed`` adds one more, at index 132: the fraction of the game's step limit still to play (1 at
its start, 0 at the draw). A game that reaches its limit ends as a draw, which the training games pay as a
loss; without the time the observation does not tell a stand-off with 400 steps to go from one with 4, so
neither the value nor the policy can tell when waiting stops paying (Pardo et al. 2018, "Time limits in
reinforcement learning"; Bansal et al. 2018 give their sumo agents the time remaining). A timed policy
needs the time from whoever plays it (``time_left``); the other kinds play from the observation alone.

The policy's metadata names its features; ``policy_input`` is the one place they are computed.
"""

from __future__ import annotations

import numpy as np
import torch

from envs.game import OBS_SIZE, OPPONENT_XY, OWN_XY, array_namespace
from envs.scene import OUT_OF_BOUNDS

FEATURE_SIZES = {"raw": OBS_SIZE, "egocentric": OBS_SIZE + 12, "egocentric-timed": OBS_SIZE + 13}
"""Size of the policy's input for each kind of features."""
TIMED_FEATURES = frozenset({"egocentric-timed"})
"""The kinds of features that include the time left, and so need it from whoever plays the policy."""

_OWN_POS = slice(0, 3)
_OWN_QUAT = slice(3, 7)
_OWN_VEL = slice(15, 18)
_OPP_POS = slice(107, 110)


def input_size(features: str) -> int:
    if features not in FEATURE_SIZES:
        raise ValueError(f"features must be one of {', '.join(FEATURE_SIZES)}, got {features!r}")
    return FEATURE_SIZES[features]


def time_left(steps, max_steps: int):
    """The fraction of a game's step limit ``max_steps`` still to play after ``steps`` control steps (an int or
    an array of them: NumPy, or a torch tensor on its device), in [0, 1]; what ``egocentric-timed`` sees."""
    if isinstance(steps, torch.Tensor):
        return (1.0 - steps.to(torch.float32) / max_steps).clamp(0.0, 1.0)
    return np.clip(1.0 - np.asarray(steps, dtype=np.float64) / max_steps, 0.0, 1.0)


def to_body_frame(quat, vectors):
    """World vectors (..., 3), or (..., K, 3) for K vectors per body, in the frame of bodies with unit
    quaternions (..., 4) (MuJoCo order w, x, y, z): the rotation by the conjugate quaternion,
    ``v - w t + u x t`` with ``u`` the quaternion's vector part and ``t = 2 u x v``.

    NumPy arrays or torch tensors: the rollout on a GPU computes features where its games are."""
    xp = array_namespace(quat)
    w, u = quat[..., :1], quat[..., 1:]
    if vectors.ndim == quat.ndim + 1:  # several vectors per body
        w, u = w[..., None, :], u[..., None, :]
    t = 2.0 * xp.linalg.cross(u, vectors)
    return vectors - w * t + xp.linalg.cross(u, t)


def egocentric(obs):
    """The 12 egocentric features of raw observations (..., 120): float64 for NumPy, the tensor's dtype for torch."""
    if not isinstance(obs, torch.Tensor):
        obs = np.asarray(obs, dtype=np.float64)
    xp = array_namespace(obs)
    quat = obs[..., _OWN_QUAT]
    quat = quat / xp.clip(xp.linalg.vector_norm(quat, axis=-1, keepdims=True), 1e-12, None)
    own = obs[..., _OWN_POS]
    to_opponent = obs[..., _OPP_POS] - own
    to_centre = xp.concat([-own[..., :2], xp.zeros_like(own[..., :1])], axis=-1)
    world = xp.stack([to_opponent, to_centre, obs[..., _OWN_VEL]], axis=-2)  # (..., 3 vectors, 3)
    local = to_body_frame(quat, world)  # all three rotated at once
    own_xy, opp_xy = obs[..., OWN_XY], obs[..., OPPONENT_XY]
    return xp.concat(
        [
            xp.reshape(local, local.shape[:-2] + (9,)),
            xp.linalg.vector_norm(own_xy - opp_xy, axis=-1, keepdims=True),
            OUT_OF_BOUNDS - xp.max(xp.abs(own_xy), axis=-1, keepdims=True),
            OUT_OF_BOUNDS - xp.max(xp.abs(opp_xy), axis=-1, keepdims=True),
        ],
        axis=-1,
    )


def policy_input(obs, features: str, time_left=None):
    """The policy's input (..., input_size(features)) for raw observations (..., 120), as float32: a
    NumPy array, or for a torch tensor a tensor on its device (the GPU rollout's observations).

    ``time_left``: for timed features, the fraction of each game's step limit still to play (``time_left()``),
    of a shape that broadcasts to the observations' leading axes (a number, (games, 1) for (games, 2, 120));
    ignored by the other kinds."""
    if not isinstance(obs, torch.Tensor):
        obs = np.asarray(obs)
    if obs.shape[-1] != OBS_SIZE:
        raise ValueError(f"observations must have {OBS_SIZE} numbers on the last axis, got shape {tuple(obs.shape)}")
    if features not in FEATURE_SIZES:
        raise ValueError(f"features must be one of {', '.join(FEATURE_SIZES)}, got {features!r}")
    if features == "raw":
        return obs.to(torch.float32) if isinstance(obs, torch.Tensor) else obs.astype(np.float32, copy=False)
    parts = [obs, egocentric(obs)]
    if features in TIMED_FEATURES:
        if time_left is None:
            raise ValueError(f"features {features!r} include the time left: pass each game's time_left")
        if isinstance(obs, torch.Tensor):
            time = torch.as_tensor(time_left, dtype=obs.dtype, device=obs.device)
            parts.append(torch.broadcast_to(time, obs.shape[:-1]).unsqueeze(-1))
        else:
            parts.append(np.broadcast_to(np.asarray(time_left, dtype=np.float64), obs.shape[:-1])[..., None])
    if isinstance(obs, torch.Tensor):  # the features in the observations' precision (Warp's: float32)
        return torch.cat(parts, dim=-1).to(torch.float32)
    return np.concatenate(parts, axis=-1).astype(np.float32)
