"""The sumo-ant scene, built in code with ``mujoco.MjSpec``.

One ant model, written for this project after RoboSumo's ``ant.xml``, is attached twice to a
scene holding the floor, the square mat ("tatami") and its four border markers. Every figure
below is one of ``docs/environment.md``; the tests check the compiled model against
them.
"""

from __future__ import annotations

import mujoco
import numpy as np

# --- physics -------------------------------------------------------------------------------
TIMESTEP = 0.01
"""Seconds per MuJoCo step (RK4 integrator)."""
FRAME_SKIP = 5
"""MuJoCo steps per control step: one control step is 0.05 s."""
CONTROL_DT = TIMESTEP * FRAME_SKIP

# --- scene ---------------------------------------------------------------------------------
FLOOR_Z = -0.025
MAT_HALF_SIZE = 2.3
"""Half-width of the square mat in x and y."""
MAT_HALF_HEIGHT = 0.25
MAT_TOP_Z = 2 * MAT_HALF_HEIGHT
BORDER = 2.0
"""The border markers lie along x = +-BORDER and y = +-BORDER."""
BORDER_RADIUS = 0.03
OUT_OF_BOUNDS = BORDER + 0.1
"""A torso with max(|x|, |y|) >= OUT_OF_BOUNDS is out (Chebyshev distance, square mat)."""

# --- each ant ------------------------------------------------------------------------------
ANT_DENSITY = 13.0
TORSO_RADIUS = 0.25
LIMB_RADIUS = 0.08
GEAR = 150.0
MOTOR_RANGE = 1.0
"""Every motor's control range is [-MOTOR_RANGE, MOTOR_RANGE]: MuJoCo clamps an action beyond it."""
HIP_RANGE_DEG = (-30.0, 30.0)
ANT_PREFIXES = ("ant0/", "ant1/")
"""Name prefixes of the two ants in the compiled scene (the original's scopes)."""
ANT_NQ, ANT_NV, ANT_NU, ANT_NBODY = 15, 14, 8, 13

# Each leg: (name, direction of the leg in the xy plane, ankle axis, ankle range in degrees).
# Order and geometry follow RoboSumo's ant.xml; the actuator order is hip_1, ankle_1, ..., ankle_4.
_LEGS = (
    ("front_left", (-1.0, 1.0), (1.0, 1.0, 0.0), (-70.0, -30.0)),
    ("front_right", (1.0, 1.0), (-1.0, 1.0, 0.0), (30.0, 70.0)),
    ("back_left", (-1.0, -1.0), (-1.0, 1.0, 0.0), (-70.0, -30.0)),
    ("back_right", (1.0, -1.0), (1.0, 1.0, 0.0), (30.0, 70.0)),
)
ANT_COLOURS = ((0.5, 0.25, 0.25, 1.0), (0.25, 0.5, 0.5, 1.0))
"""Torso-and-leg colours of ant 0 (red) and ant 1 (teal), RoboSumo's distinct HSV colours."""


def _set_ant_geom(geom: mujoco.MjsGeom, rgba) -> None:
    """Contact and mass properties shared by every geom of the ant (RoboSumo's defaults)."""
    geom.density = ANT_DENSITY
    geom.friction = [1.0, 0.5, 0.5]
    geom.margin = 0.01
    geom.condim = 3
    geom.contype = 1
    geom.conaffinity = 1
    geom.rgba = rgba


def _capsule(body: mujoco.MjsBody, name: str, end_xy, rgba) -> None:
    geom = body.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_CAPSULE)
    geom.fromto = [0.0, 0.0, 0.0, end_xy[0], end_xy[1], 0.0]
    geom.size = [LIMB_RADIUS, 0.0, 0.0]
    _set_ant_geom(geom, rgba)


def _hinge(body: mujoco.MjsBody, name: str, axis, range_deg) -> None:
    joint = body.add_joint(name=name, type=mujoco.mjtJoint.mjJNT_HINGE)
    joint.axis = list(axis)
    joint.range = list(np.deg2rad(range_deg))
    joint.limited = mujoco.mjtLimited.mjLIMITED_TRUE
    joint.armature = 1.0
    joint.damping = [1.0, 0.0, 0.0]  # linear damping 1 (MuJoCo 4 holds a polynomial)


def build_ant_spec(rgba=ANT_COLOURS[0]) -> mujoco.MjSpec:
    """One ant: a sphere torso on a free joint and four two-segment legs with eight motors.

    The torso body is named ``torso``; attaching under a prefix makes it ``<prefix>torso``.
    """
    spec = mujoco.MjSpec()
    spec.compiler.degree = False
    spec.compiler.inertiafromgeom = mujoco.mjtInertiaFromGeom.mjINERTIAFROMGEOM_TRUE
    torso = spec.worldbody.add_body(name="torso")
    geom = torso.add_geom(name="torso_geom", type=mujoco.mjtGeom.mjGEOM_SPHERE)
    geom.size = [TORSO_RADIUS, 0.0, 0.0]
    _set_ant_geom(geom, rgba)
    root = torso.add_freejoint(name="root")
    root.armature = 0.0
    root.damping = [0.0, 0.0, 0.0]
    root.margin = 0.01
    motors = []
    for index, (leg, (dx, dy), ankle_axis, ankle_range) in enumerate(_LEGS, start=1):
        hip_body = torso.add_body(name=f"{leg}_leg")
        _capsule(hip_body, f"aux_{index}_geom", (0.2 * dx, 0.2 * dy), rgba)
        thigh = hip_body.add_body(name=f"aux_{index}1", pos=[0.2 * dx, 0.2 * dy, 0.0])
        _hinge(thigh, f"hip_{index}", (0.0, 0.0, 1.0), HIP_RANGE_DEG)
        _capsule(thigh, f"{leg}_leg_geom", (0.2 * dx, 0.2 * dy), rgba)
        shin = thigh.add_body(name=f"aux_{index}2", pos=[0.2 * dx, 0.2 * dy, 0.0])
        _hinge(shin, f"ankle_{index}", ankle_axis, ankle_range)
        _capsule(shin, f"{leg}_ankle_geom", (0.4 * dx, 0.4 * dy), rgba)
        motors += [f"hip_{index}", f"ankle_{index}"]
    for joint in motors:
        motor = spec.add_actuator(name=joint, target=joint)
        motor.trntype = mujoco.mjtTrn.mjTRN_JOINT
        motor.gear = [GEAR, 0, 0, 0, 0, 0]
        motor.ctrlrange = [-MOTOR_RANGE, MOTOR_RANGE]
        motor.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
    return spec


def build_scene_spec() -> mujoco.MjSpec:
    """The floor, the mat, its border markers, a light, and two ants under ``ANT_PREFIXES``."""
    spec = mujoco.MjSpec()
    spec.modelname = "sumo_ant"
    spec.compiler.degree = False
    spec.option.timestep = TIMESTEP
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_RK4
    spec.add_texture(
        name="sky",
        type=mujoco.mjtTexture.mjTEXTURE_SKYBOX,
        builtin=mujoco.mjtBuiltin.mjBUILTIN_GRADIENT,
        rgb1=[0.8, 0.8, 1.0],
        rgb2=[0.0, 0.0, 0.0],
        width=100,
        height=100,
    )
    world = spec.worldbody
    light = world.add_light(pos=[0.0, 0.0, 4.0], dir=[0.0, 0.0, -1.0])
    light.type = mujoco.mjtLightType.mjLIGHT_DIRECTIONAL
    light.diffuse = [1.0, 1.0, 1.0]
    light.specular = [0.5, 0.5, 0.5]
    floor = world.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE)
    floor.pos = [0.0, 0.0, FLOOR_Z]
    floor.size = [20.0, 20.0, 0.125]
    floor.friction = [1.0, 0.1, 0.1]
    floor.rgba = [0.2, 0.2, 0.2, 1.0]
    mat = world.add_geom(name="tatami", type=mujoco.mjtGeom.mjGEOM_BOX)
    mat.pos = [0.0, 0.0, MAT_HALF_HEIGHT]
    mat.size = [MAT_HALF_SIZE, MAT_HALF_SIZE, MAT_HALF_HEIGHT]
    mat.friction = [1.0, 0.1, 0.1]
    mat.rgba = [0.65, 0.57, 0.31, 1.0]
    b, z = BORDER, MAT_TOP_Z
    for name, fromto in (
        ("topborder", [-b, b, z, b, b, z]),
        ("rightborder", [b, -b, z, b, b, z]),
        ("bottomborder", [-b, -b, z, b, -b, z]),
        ("leftborder", [-b, -b, z, -b, b, z]),
    ):
        border = world.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_CYLINDER)
        border.fromto = fromto
        border.size = [BORDER_RADIUS, 0.0, 0.0]
        border.rgba = [0.18, 0.23, 0.38, 1.0]
    for prefix, rgba in zip(ANT_PREFIXES, ANT_COLOURS):
        frame = world.add_frame()
        spec.attach(build_ant_spec(rgba), prefix=prefix, frame=frame)
    return spec


def compile_scene() -> mujoco.MjModel:
    """The compiled two-ant scene; one model can be shared by any number of ``MjData``."""
    return build_scene_spec().compile()
