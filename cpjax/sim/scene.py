"""The tabletop world: table, walls, lights, the four RLBench cameras, the arm, a task's objects.

`build_world(task_xml, graspable, cfg)` compiles one MuJoCo model (MJCF text generated here,
no asset files) and returns a `World`: the MuJoCo C model (for parity tests and `scene.xml`),
the MJX model and the static indices every jitted function needs.

World frame (RLBench's, so RVT-2's numbers carry over): table top at z = 0.752, the robot base
at (-0.3, 0, 0.752) looking along +x, scene bounds [-0.3, -0.5, 0.6, 0.7, 0.5, 1.6].

Contact classes (contype / conaffinity bits, DESIGN.md's filtering):
  bit 1 "object"  objects, which touch objects, the hand and the table   contype 1, conaffinity 7
  bit 2 "hand"    hand and fingers, which touch objects only             contype 2, conaffinity 0
  bit 4 "static"  the table's collision plane, which touches objects     contype 4, conaffinity 0
Arm links, walls, the visual table and targets never collide (contype = conaffinity = 0).
Geom group 3 holds collision-only geoms: cameras and `mj_ray` skip it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
from typing import Sequence

import mujoco
import numpy as np
from mujoco import mjx

from cpjax import geometry as geo
from cpjax.schema import CAMERA_NAMES
from cpjax.sim import robot

TABLE_Z = 0.752
ROBOT_BASE = robot.BASE_POS

# Static cameras, (eye, look-at target, fovy degrees). Placed like RLBench's: the front camera
# faces the robot across the table, the shoulder cameras look over the robot's shoulders.
STATIC_CAMERAS = {
    "front": ((1.35, 0.0, 1.58), (0.2, 0.0, 0.85), 40.0),
    "left_shoulder": ((-0.15, 0.55, 1.62), (0.3, -0.08, 0.78), 45.0),
    "right_shoulder": ((-0.15, -0.55, 1.62), (0.3, 0.08, 0.78), 45.0),
}
WRIST_FOVY = 60.0

# Procedural texture ids the camera understands (see camera.py).
TEX_NONE, TEX_CHECKER, TEX_STRIPES = 0, 1, 2

OBJECT_CONTACT = 'contype="1" conaffinity="7"'
NO_CONTACT = 'contype="0" conaffinity="0"'
# Fixtures that objects rest on or are pushed against (shelves, floors, mouths), like the
# table's contact plane: they meet objects only.
STATIC_CONTACT = 'contype="4" conaffinity="0"'
# Handles and levers: touched by the hand and fingers only (their contype 1 meets the hand's
# conaffinity 1; conaffinity 0 spares pairs with the table and with each other).
HAND_ONLY_CONTACT = 'contype="1" conaffinity="0"'

# COLOSSEUM's distractor objects (`cpjax.sim.perturb`'s "distractor" factor): slots of static
# bodies "distractor{i}" with one geom "distractor{i}_g" each, a box at even i and an upright
# capsule at odd i, built at their largest size (so the bounding radius MuJoCo computes bounds
# every size drawn) and parked under the floor, out of every camera's sight, until a factor
# places them on the table. They are seen, not touched (NO_CONTACT): COLOSSEUM's distractors are
# free objects a push moves aside, which a static body here could not be (static, they blocked
# reach_and_drag's dragged cube: its expert 16 of 20), and without contact pairs the world with
# parked slots steps as the task's own, bit for bit.
DISTRACTOR = "distractor"
DISTRACTOR_TYPES = ("box", "capsule")
DISTRACTOR_MAX = {"box": (0.045, 0.045, 0.06), "capsule": (0.035, 0.05, 0.0)}  # half sizes (m): MuJoCo's size
DISTRACTOR_PARK_Z = -0.5  # below the floor plane: no ray reaches it, no object comes near


def distractor_type(i: int) -> str:
    return DISTRACTOR_TYPES[i % len(DISTRACTOR_TYPES)]


def distractors_mjcf(n: int) -> str:
    """n parked distractor slots (see DISTRACTOR)."""
    out = []
    for i in range(n):
        kind = distractor_type(i)
        size = _fmt(DISTRACTOR_MAX[kind][:3 if kind == "box" else 2])
        out.append(f'<body name="{DISTRACTOR}{i}" pos="{_fmt((0.2, 0.3 * i, DISTRACTOR_PARK_Z))}">'
                   f'<geom name="{DISTRACTOR}{i}_g" type="{kind}" size="{size}" rgba="0.5 0.5 0.5 1" {NO_CONTACT}/></body>')
    return "\n".join(out)


@dataclasses.dataclass(frozen=True)
class SceneConfig:
    """Physics and camera options of the world (static)."""

    timestep: float = 0.005
    image_size: int = 128
    solver_iterations: int = 4
    ls_iterations: int = 6


def _fmt(v) -> str:
    return " ".join(f"{float(x):.6g}" for x in v)


def _camera_mjcf(name: str, eye, target, fovy: float) -> str:
    cv = geo.look_at(eye, target)
    xyaxes = np.concatenate([cv[:3, 0], -cv[:3, 1]])  # MuJoCo camera y is up
    return f'<camera name="{name}" pos="{_fmt(eye)}" xyaxes="{_fmt(xyaxes)}" fovy="{fovy}"/>'


def scene_mjcf(task_xml: str, graspable: Sequence[str], cfg: SceneConfig, extra_actuators: str = "",
               max_geom_pairs: int = -1, distractors: int = 0) -> str:
    """Full MJCF text of the world with a task's bodies (`task_xml`, a worldbody fragment).

    Every name in `graspable` gets an inactive weld to the hand (RLBench-style attachment).
    max_geom_pairs > 0 caps the pairs MJX collides per geom-type kind (see Task.max_geom_pairs).
    distractors: parked distractor slots after the task's bodies (see DISTRACTOR).
    """
    custom = (f'<custom><numeric name="max_geom_pairs" data="{int(max_geom_pairs)}"/></custom>'
              if max_geom_pairs > 0 else "")
    cams = "\n".join(_camera_mjcf(n, *STATIC_CAMERAS[n]) for n in CAMERA_NAMES[:3])
    welds = "\n".join(
        f'<weld name="grasp_{b}" body1="hand" body2="{b}" active="false" solref="0.01 1"/>'
        for b in graspable
    )
    return f"""<mujoco model="cpjax_tabletop">
  <compiler angle="radian" autolimits="true"/>
  <size nuserdata="{mujoco.mjNEQDATA * len(graspable)}"/>
  {custom}
  <option timestep="{cfg.timestep}" integrator="implicitfast" iterations="{cfg.solver_iterations}"
          ls_iterations="{cfg.ls_iterations}" cone="pyramidal">
    <flag eulerdamp="disable"/>
  </option>
  <visual><global offwidth="{cfg.image_size}" offheight="{cfg.image_size}"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.3 0.3 0.3"/></visual>
  <asset><material name="default" rgba="1 1 1 1"/></asset>
  <default><geom material="default" solref="0.01 1" solimp="0.9 0.95 0.001"/></default>
  <worldbody>
    <light name="sun" directional="true" pos="0.5 0.3 3" dir="-0.3 -0.2 -1" diffuse="0.7 0.7 0.7"
           castshadow="false"/>
    <geom name="floor" type="plane" size="4 4 0.1" pos="0 0 0" rgba="0.35 0.33 0.3 1" {NO_CONTACT}/>
    <geom name="wall_back" type="box" pos="-1.3 0 1.5" size="0.02 2.5 1.5" rgba="0.75 0.78 0.8 1" {NO_CONTACT}/>
    <geom name="wall_front" type="box" pos="2.4 0 1.5" size="0.02 2.5 1.5" rgba="0.75 0.78 0.8 1" {NO_CONTACT}/>
    <geom name="wall_left" type="box" pos="0.5 2.0 1.5" size="2.5 0.02 1.5" rgba="0.72 0.75 0.78 1" {NO_CONTACT}/>
    <geom name="wall_right" type="box" pos="0.5 -2.0 1.5" size="2.5 0.02 1.5" rgba="0.72 0.75 0.78 1" {NO_CONTACT}/>
    <geom name="table" type="box" pos="0.2 0 {TABLE_Z - 0.025}" size="0.6 0.75 0.025"
          rgba="0.62 0.48 0.34 1" {NO_CONTACT}/>
    <geom name="table_base" type="box" pos="0.2 0 {(TABLE_Z - 0.05) / 2}" size="0.5 0.65 {(TABLE_Z - 0.05) / 2}"
          rgba="0.3 0.25 0.2 1" {NO_CONTACT}/>
    <geom name="table_contact" type="plane" size="0.6 0.75 0.1" pos="0.2 0 {TABLE_Z}" group="3"
          {STATIC_CONTACT}/>
    {cams}
    {robot.mjcf(ROBOT_BASE)}
    {task_xml}
    {distractors_mjcf(distractors)}
  </worldbody>
  <equality>
    {welds}
  </equality>
  <actuator>
    {robot.actuators_mjcf()}
    {extra_actuators}
  </actuator>
</mujoco>"""


@dataclasses.dataclass(frozen=True, eq=False)
class World:
    """A compiled world and its static indices. Hashed by identity: pass it as a static argument.

    Attributes:
      mj_model: the MuJoCo C model. mjx_model: the same on the device.
      arm_qadr, finger_qadr: qpos addresses of the 7 arm joints and the 2 fingers.
      arm_dofadr: qvel addresses of the arm joints. tcp_site, hand_body: ids.
      cam_ids: ids of the 4 cameras in CAMERA_NAMES order. intrinsics: (4, 3, 3).
      graspable: body ids of graspable objects; weld_ids: their weld equality ids.
      geom_texture: (ngeom,) procedural texture id a geom. render_geoms: ids the camera sees.
      home_qpos: (nq,) the reset configuration before a task places its objects.
    """

    xml: str
    mj_model: mujoco.MjModel
    mjx_model: mjx.Model
    cfg: SceneConfig
    arm_qadr: np.ndarray
    arm_dofadr: np.ndarray
    finger_qadr: np.ndarray
    finger_dofadr: np.ndarray
    tcp_site: int
    hand_body: int
    cam_ids: np.ndarray
    intrinsics: np.ndarray
    graspable: np.ndarray
    weld_ids: np.ndarray
    geom_texture: np.ndarray
    render_geoms: np.ndarray
    home_qpos: np.ndarray

    def body(self, name: str) -> int:
        return mujoco.mj_name2id(self.mj_model, mujoco.mjtObj.mjOBJ_BODY, name)

    def geom(self, name: str) -> int:
        return mujoco.mj_name2id(self.mj_model, mujoco.mjtObj.mjOBJ_GEOM, name)

    def joint_qadr(self, name: str) -> int:
        jid = mujoco.mj_name2id(self.mj_model, mujoco.mjtObj.mjOBJ_JOINT, name)
        if jid < 0:
            raise KeyError(f"no joint named {name!r}")
        return int(self.mj_model.jnt_qposadr[jid])


def build_world(
    task_xml: str,
    graspable: Sequence[str] = (),
    cfg: SceneConfig = SceneConfig(),
    textures: dict[str, int] | None = None,
    extra_actuators: str = "",
    max_geom_pairs: int = -1,
    distractors: int = 0,
) -> World:
    """Compile the world with a task's bodies; `textures` maps geom names to texture ids;
    `distractors` parked distractor slots (see DISTRACTOR)."""
    xml = scene_mjcf(task_xml, graspable, cfg, extra_actuators, max_geom_pairs, distractors)
    m = mujoco.MjModel.from_xml_string(xml)
    name = lambda kind, n: mujoco.mj_name2id(m, kind, n)  # noqa: E731
    jnt = [name(mujoco.mjtObj.mjOBJ_JOINT, f"joint{i + 1}") for i in range(robot.N_ARM)]
    fj = [name(mujoco.mjtObj.mjOBJ_JOINT, f"finger_{s}") for s in ("left", "right")]
    cam_ids = np.array([name(mujoco.mjtObj.mjOBJ_CAMERA, c) for c in CAMERA_NAMES])
    size = cfg.image_size
    k = np.stack([geo.intrinsics(float(m.cam_fovy[c]), size, size) for c in cam_ids])
    tex = np.zeros(m.ngeom, np.int32)
    tex_names = {"table": TEX_CHECKER, "floor": TEX_CHECKER, **{w: TEX_STRIPES for w in ("wall_back", "wall_front", "wall_left", "wall_right")}}
    for g, t in {**tex_names, **(textures or {})}.items():
        gid = name(mujoco.mjtObj.mjOBJ_GEOM, g)
        if gid >= 0:
            tex[gid] = t
    home = m.qpos0.copy()
    home[m.jnt_qposadr[jnt]] = robot.Q_HOME
    home[m.jnt_qposadr[fj]] = robot.FINGER_MAX
    with contextlib.redirect_stdout(io.StringIO()):
        mx = mjx.put_model(m, impl="jax")
    return World(
        xml=xml,
        mj_model=m,
        mjx_model=mx,
        cfg=cfg,
        arm_qadr=m.jnt_qposadr[jnt].astype(np.int32),
        arm_dofadr=m.jnt_dofadr[jnt].astype(np.int32),
        finger_qadr=m.jnt_qposadr[fj].astype(np.int32),
        finger_dofadr=m.jnt_dofadr[fj].astype(np.int32),
        tcp_site=name(mujoco.mjtObj.mjOBJ_SITE, "tcp"),
        hand_body=name(mujoco.mjtObj.mjOBJ_BODY, "hand"),
        cam_ids=cam_ids.astype(np.int32),
        intrinsics=k.astype(np.float32),
        graspable=np.array([name(mujoco.mjtObj.mjOBJ_BODY, b) for b in graspable], np.int32),
        weld_ids=np.array([name(mujoco.mjtObj.mjOBJ_EQUALITY, f"grasp_{b}") for b in graspable], np.int32),
        geom_texture=tex,
        render_geoms=np.nonzero(m.geom_group < 3)[0].astype(np.int32),
        home_qpos=home.astype(np.float32),
    )
