"""What a policy sees: the raw observation, or the raw observation plus egocentric features.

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

The policy's metadata names its features; ``policy_input`` is the one place they are computed.
"""

from __future__ import annotations

import numpy as np

from envs.game import OBS_SIZE, OPPONENT_XY, OWN_XY
from envs.scene import OUT_OF_BOUNDS

FEATURE_SIZES = {"raw": OBS_SIZE, "egocentric": OBS_SIZE + 12}
"""Size of the policy's input for each kind of features."""

_OWN_POS = slice(0, 3)
_OWN_QUAT = slice(3, 7)
_OWN_VEL = slice(15, 18)
_OPP_POS = slice(107, 110)


def input_size(features: str) -> int:
    if features not in FEATURE_SIZES:
        raise ValueError(f"features must be one of {', '.join(FEATURE_SIZES)}, got {features!r}")
    return FEATURE_SIZES[features]


def to_body_frame(quat: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    """World vectors (..., 3) in the frame of bodies with unit quaternions (..., 4) (MuJoCo order w, x, y, z)."""
    w, x, y, z = np.moveaxis(quat, -1, 0)
    # Rows of the rotation matrix R (body -> world); R^T v gives body coordinates.
    r = np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], axis=-1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], axis=-1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=-1),
    ], axis=-2)
    return np.einsum("...ji,...j->...i", r, vectors)


def egocentric(obs: np.ndarray) -> np.ndarray:
    """The 12 egocentric features of raw observations (..., 120)."""
    obs = np.asarray(obs, dtype=np.float64)
    quat = obs[..., _OWN_QUAT]
    quat = quat / np.maximum(np.linalg.norm(quat, axis=-1, keepdims=True), 1e-12)
    own = obs[..., _OWN_POS]
    to_opponent = obs[..., _OPP_POS] - own
    to_centre = np.concatenate([-own[..., :2], np.zeros(own.shape[:-1] + (1,))], axis=-1)
    own_xy, opp_xy = obs[..., OWN_XY], obs[..., OPPONENT_XY]
    return np.concatenate([
        to_body_frame(quat, to_opponent),
        to_body_frame(quat, to_centre),
        to_body_frame(quat, obs[..., _OWN_VEL]),
        np.linalg.norm(own_xy - opp_xy, axis=-1, keepdims=True),
        OUT_OF_BOUNDS - np.abs(own_xy).max(axis=-1, keepdims=True),
        OUT_OF_BOUNDS - np.abs(opp_xy).max(axis=-1, keepdims=True),
    ], axis=-1)


def policy_input(obs: np.ndarray, features: str) -> np.ndarray:
    """The policy's input (..., input_size(features)) for raw observations (..., 120), as float32."""
    obs = np.asarray(obs)
    if obs.shape[-1] != OBS_SIZE:
        raise ValueError(f"observations must have {OBS_SIZE} numbers on the last axis, got shape {obs.shape}")
    if features == "raw":
        return obs.astype(np.float32, copy=False)
    if features == "egocentric":
        return np.concatenate([obs, egocentric(obs)], axis=-1).astype(np.float32)
    raise ValueError(f"features must be one of {', '.join(FEATURE_SIZES)}, got {features!r}")
