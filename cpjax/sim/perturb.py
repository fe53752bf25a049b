"""COLOSSEUM's perturbation factors as evaluation settings of the batched world.

COLOSSEUM (Pumacay et al., RSS 2024; robot-colosseum/robot-colosseum) evaluates a policy trained
on unperturbed RLBench demos under one perturbation factor at a time, and under all of them at
once. There every factor is a scene edit in CoppeliaSim; here every factor is a pure function

    factor(world, task, ep, key, strength) -> ep

of one environment's `Episode`, applied by `rollout.reset` right after the task samples the
episode and before it settles, inside the batched program. Which factors are on, and how
strongly, is a per-episode input (`strengths`, one a factor), not part of the program: every
episode of a sweep draws its own perturbation under its own setting, and a task's whole
robustness table (every factor, "all" and none) is one compiled sweep. What a factor
changes goes into `Episode.scene` (`SceneFields`): per-environment model fields (cameras,
friction, mass) and render inputs (`raycast.Look`: textures, light colours), beside the
episode's own `geom_rgba`. The task's own sampling is untouched: the factors draw from
fold_in(the episode's key, PERTURB_SALT), each factor from its own fold_in of that, so a factor
draws the same values alone and inside "all".

strength in [0, 1] scales every factor: colours, light and physical values move
orig + strength * (drawn - orig), camera offsets scale by it, and a texture is replaced with
probability `strength`. At 0 every factor returns its input exactly (a test checks the episode,
its physics and its frames bit for bit); 1 is COLOSSEUM's setting.

Ranges (COLOSSEUM's colosseum/variations/*.py and colosseum/assets/configs/<task>.yaml, commit
098a910; quoted at each constant). Departures, also in the README's differences from the paper:
textures are procedural (checker or stripes of a random scale and contrast over the object's
own colour) where COLOSSEUM maps one of 212 image files; the camera's rotation offset is one
world-frame rotation vector where COLOSSEUM adds the offsets to CoppeliaSim's Euler angles (the
same to first order); friction is MuJoCo's sliding coefficient, which MuJoCo combines by the
larger of two geoms' (Bullet multiplies), so the table's contact surface takes the drawn value
as well (every other object's coefficient is 1, at or above the range, and keeps its contacts).
Distractors are seen, not touched (COLOSSEUM spawns free objects from its library): boxes and
upright capsules of random sizes and palette colours in parked slots of the world (`world`,
scene.DISTRACTOR) without contacts, so physics is the unperturbed one. Object size scales the
named objects' geoms (sizes, and offsets from their body's origin) uniformly, as CoppeliaSim's
set_scale does, and keeps their masses (CoppeliaSim scales those too); the task (`Task.resize`)
puts them back at rest and its expert and success read the scales.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cpjax import geometry as geo
from cpjax.errors import BadInput
from cpjax.schema import CAMERA_NAMES
from cpjax.sim import raycast, scene
from cpjax.sim.tasks import base

PERTURB_SALT = 0x70E7  # fold_in of the episode's key: the perturbation's draws, apart from the task's

# Which factors exist, in COLOSSEUM's json order (colosseum/assets/json/<task>.json, settings
# 2-17 less its RLBench-variation settings 13 and 15). The index of a factor is its key's fold_in.
# "distractor" (COLOSSEUM's setting 11), then "mo_size" and "ro_size" (its 6 and 7) came last,
# after the others' keys were fixed.
FACTOR_NAMES = ("mo_colour", "ro_colour", "mo_texture", "ro_texture", "light_colour", "table_colour", "table_texture",
                "background_texture", "camera_pose", "friction", "mass", "distractor", "mo_size", "ro_size")
# The order `apply` runs them in: the sizes before the distractors, which keep clear of the
# objects as they then are.
RUN_ORDER = FACTOR_NAMES[:11] + ("mo_size", "ro_size", "distractor")
ALL = "all"  # every factor that applies to the task, at once (COLOSSEUM's setting 1, "all_mixed")

# COLOSSEUM's ranges.
LIGHT_RGB = (0.0, 0.5)  # light_color: color_range [[0, 0, 0], [0.5, 0.5, 0.5]], one colour for all lights (color_same)
TABLE_RGB = (0.25, 1.0)  # table_color: color_range [[0.25] * 3, [1.0] * 3], the table top
CAMERA_POS = 0.1  # camera_pose: position_range [[-0.1] * 3, [0.1] * 3] m, uniform per axis
CAMERA_ROT = 0.05  # camera_pose: euler_range [[-0.05] * 3, [0.05] * 3] rad, uniform per axis
CAMERAS = ("front", "left_shoulder", "right_shoulder")  # camera_pose's targets: the wrist camera stays
FRICTION = (0.75, 1.0)  # object_friction: friction_range [0.75, 1.0], one value for all targets (friction_same)
# Ours (COLOSSEUM's textures are image files): the pattern's cell side (m) and its dark cells'
# brightness relative to the light ones.
TEXTURE_SCALE = (0.01, 0.08)
TEXTURE_DARK = (0.3, 0.8)
TABLE_GEOM = "table"  # the visible table top (scene.py)
TABLE_CONTACT = "table_contact"  # the plane objects rest on
WALLS = ("wall_back", "wall_front", "wall_left", "wall_right")  # background_texture: one texture on all four
# distractor_object: num_objects a task (its yaml; insert_onto_square_peg has two spawn
# boundaries of 2 each, stack_cups one object); 2, the usual count, for tasks COLOSSEUM lacks.
DISTRACTORS = {"reach_and_drag": 2, "place_wine_at_rack_location": 2, "stack_cups": 1, "insert_onto_square_peg": 4,
               "slide_block_to_color_target": 2}
DEFAULT_DISTRACTORS = 2
# Ours (COLOSSEUM spawns models from its object library): each distractor's half sizes (m), a
# box's x and y from BOX_HALF_XY and z from BOX_HALF_Z, a capsule's radius and half length;
# placed uniformly over base.WORKSPACE (the tasks' object region; COLOSSEUM's spawn_boundary0
# is the task's), DISTRACTOR_CLEAR from every object's bounding sphere and from each other,
# the first clear one of DISTRACTOR_TRIES candidates (none clear: it stays parked).
BOX_HALF_XY = (0.02, 0.045)
BOX_HALF_Z = (0.02, 0.06)
CAPSULE_R = (0.02, 0.035)
CAPSULE_HALF = (0.015, 0.05)
DISTRACTOR_CLEAR = 0.02
DISTRACTOR_TRIES = 64


@dataclasses.dataclass(frozen=True)
class Objects:
    """A task's objects in COLOSSEUM's roles: the manipulated object(s) (MO) and the receiver
    object(s) (RO). Each entry is a body (all its rendered geoms) or a geom name; each entry
    draws its own colour or texture (color_same False). An empty role: the factor does not
    apply (`why_not` says why when COLOSSEUM lists it). physics: bodies whose friction and mass
    vary, mass drawn from `mass` (kg)."""

    mo_colour: tuple[str, ...] = ()
    ro_colour: tuple[str, ...] = ()
    mo_texture: tuple[str, ...] = ()
    ro_texture: tuple[str, ...] = ()
    physics: tuple[str, ...] = ()
    mass: tuple[float, float] | None = None
    # object_size: the entries each role scales (a body: all its geoms, about its origin; a
    # geom: that box, about its foot), the scale range, and one scale for all (scale_same).
    mo_size: tuple[str, ...] = ()
    ro_size: tuple[str, ...] = ()
    mo_scale: tuple[float, float] = (1.0, 1.0)
    ro_scale: tuple[float, float] = (1.0, 1.0)
    mo_size_same: bool = False
    ro_size_same: bool = False
    why_not: tuple[tuple[str, str], ...] = ()  # (factor, reason) for factors left out on purpose


# From COLOSSEUM's per-task yaml (colosseum/assets/configs/<task>.yaml, env.scene.factors).
TASK_OBJECTS = {
    # MO_COLOR/MO_TEXTURE [stick], RO_COLOR/RO_TEXTURE [cube], object_friction [cube], object_mass [cube] [0.5, 2.5],
    # manip_obj_size [stick] scale_range [0.8, 1.1], recv_obj_size [cube] [0.5, 1.0].
    "reach_and_drag": Objects(mo_colour=("stick",), ro_colour=("cube",), mo_texture=("stick",), ro_texture=("cube",),
                              physics=("cube",), mass=(0.5, 2.5), mo_size=("stick",), mo_scale=(0.8, 1.1),
                              ro_size=("cube",), ro_scale=(0.5, 1.0)),
    # MO_COLOR [wine_bottle_visual], RO_COLOR/RO_TEXTURE [rack_bottom_visual, rack_top_visual] (one rack body
    # here); no MO_TEXTURE, friction or mass entry. manip_obj_size [wine_bottle] [0.85, 1.15],
    # recv_obj_size [rack_bottom, rack_top] [0.85, 1.15], scale_same (one body here).
    "place_wine_at_rack_location": Objects(mo_colour=("wine_bottle",), ro_colour=("rack",), ro_texture=("rack",),
                                           mo_size=("wine_bottle",), mo_scale=(0.85, 1.15),
                                           ro_size=("rack",), ro_scale=(0.85, 1.15), ro_size_same=True,
                                           why_not=(("mo_texture", "COLOSSEUM disables it for this task"),)),
    # MO_COLOR and MO_TEXTURE [cup1..3]; no RO entry. The cups' colours are the task's variation
    # (RLBench's init_episode recolours them after COLOSSEUM's factor, which so changes nothing).
    # manip_obj_size [cup1..3] [0.75, 1.25], scale_same.
    "stack_cups": Objects(mo_texture=("cup0", "cup1", "cup2"), mo_size=("cup0", "cup1", "cup2"), mo_scale=(0.75, 1.25),
                          mo_size_same=True,
                          why_not=(("mo_colour", "the cups' colours are the instruction's (the task recolours them after "
                                                 "COLOSSEUM's factor)"),)),
    # MO_COLOR [square_ring], RO_COLOR/RO_TEXTURE [pillar0..2]; no MO_TEXTURE. The spokes' colours are
    # the instruction's (the task recolours them), so RO colour changes the base they stand on.
    # manip_obj_size [square_ring] [1.0, 1.5], recv_obj_size [pillar0..2] [0.85, 1.15], scale_same:
    # the spokes, each about its foot on the base.
    "insert_onto_square_peg": Objects(mo_colour=("ring",), ro_colour=("peg_base_g",), ro_texture=("peg_base",),
                                      mo_size=("ring",), mo_scale=(1.0, 1.5),
                                      ro_size=("spoke0", "spoke1", "spoke2"), ro_scale=(0.85, 1.15), ro_size_same=True,
                                      why_not=(("mo_texture", "COLOSSEUM disables it for this task"),)),
    # COLOSSEUM's slide_block_to_target: MO_COLOR/MO_TEXTURE [block], object_friction [block],
    # object_mass [block] [1.0, 15.0]. The targets' colours are the instruction's. Its object_size
    # entries are commented out.
    "slide_block_to_color_target": Objects(mo_colour=("block",), mo_texture=("block",), physics=("block",), mass=(1.0, 15.0),
                                           why_not=(("mo_size", "COLOSSEUM's config comments it out for this task"),)),
}


class SceneFields(NamedTuple):
    """What the factors change beyond `Episode.geom_rgba`, one environment's: model fields
    (`rollout.env_model` puts them in) and the render's `Look`."""

    look: raycast.Look
    cam_pos: jax.Array  # (ncam, 3) in each camera's body frame (the world for the three fixed cameras)
    cam_quat: jax.Array  # (ncam, 4)
    geom_friction: jax.Array  # (ngeom, 3)
    body_mass: jax.Array  # (nbody,)
    body_inertia: jax.Array  # (nbody, 3)
    geom_size: jax.Array  # (ngeom, 3): the distractors' drawn sizes, the scaled objects' (physics and render)
    geom_pos: jax.Array  # (ngeom, 3) in the body frame: the scaled objects' geoms moved with the scale
    geom_rbound: jax.Array  # (ngeom,): bounding radii (MJX's broad phase under max_geom_pairs), scaled with them
    geom_scale: jax.Array  # (ngeom,): the size factors' scale of each geom (1: unscaled), for the tasks to read


@dataclasses.dataclass(frozen=True)
class Setting:
    """An evaluation setting: factors applied together at one strength. Hashable (a static
    argument of the sweep's program)."""

    factors: tuple[str, ...]
    strength: float = 1.0

    @property
    def name(self) -> str:
        s = "+".join(self.factors)
        return s if self.strength == 1.0 else f"{s}@{self.strength:g}"

    def strengths(self, task: base.Task) -> np.ndarray:
        """float32 [len(FACTOR_NAMES)]: each factor's strength on `task` (0 where off), the
        per-episode input of `apply`; BadInput naming a named factor that does not apply."""
        on = factors_of(task, self)
        return np.asarray([self.strength if f in on else 0.0 for f in FACTOR_NAMES], np.float32)


NONE = np.zeros(len(FACTOR_NAMES), np.float32)  # no factor: the unperturbed episode, through the perturbed program


def default_fields(world: scene.World) -> SceneFields:
    """The world's own values: an episode with these renders and simulates as one without."""
    m = world.mjx_model
    return SceneFields(raycast.default_look(world), m.cam_pos, m.cam_quat, m.geom_friction, m.body_mass, m.body_inertia,
                       m.geom_size, m.geom_pos, m.geom_rbound, jnp.ones(m.ngeom, jnp.float32))


def n_distractors(task: base.Task) -> int:
    """The distractor objects COLOSSEUM spawns for `task` (DISTRACTORS)."""
    return DISTRACTORS.get(task.name, DEFAULT_DISTRACTORS)


def world(task: base.Task, cfg: scene.SceneConfig = scene.SceneConfig()) -> scene.World:
    """The world the evaluation settings run in: the task's, with its distractor slots parked
    (where no setting places them it renders and simulates as the task's own world: a test
    checks frames and physics bit for bit)."""
    return task.world(cfg, distractors=n_distractors(task))


def distractor_slots(world: scene.World) -> list[tuple[int, int, str]]:
    """(body id, geom id, kind) of each distractor slot the world has, in slot order."""
    out = []
    while (b := world.body(f"{scene.DISTRACTOR}{len(out)}")) >= 0:
        out.append((b, world.geom(f"{scene.DISTRACTOR}{len(out)}_g"), scene.distractor_type(len(out))))
    return out


# --- which geoms a role names ----------------------------------------------------------------


def _geoms(world: scene.World, names: tuple[str, ...]) -> list[np.ndarray]:
    """Per name, the rendered geom ids it stands for: a body's rendered geoms, or one geom."""
    mm = world.mj_model
    shown = set(np.asarray(world.render_geoms).tolist())
    out = []
    for n in names:
        b = world.body(n)
        ids = [g for g in range(mm.ngeom) if mm.geom_bodyid[g] == b and g in shown] if b >= 0 else [world.geom(n)]
        if not ids or ids[0] < 0:
            raise KeyError(f"no body or geom named {n!r} with rendered geoms")
        out.append(np.asarray(ids, np.int32))
    return out


def _contact_geoms(world: scene.World, bodies: tuple[str, ...]) -> np.ndarray:
    mm = world.mj_model
    ids = {world.body(b) for b in bodies}
    return np.asarray([g for g in range(mm.ngeom) if mm.geom_bodyid[g] in ids and (mm.geom_contype[g] or mm.geom_conaffinity[g])],
                      np.int32)


def why_not(task: base.Task, factor: str) -> str | None:
    """None where `factor` applies to `task`, else why not (one phrase)."""
    if factor not in FACTOR_NAMES:
        raise BadInput(f"unknown perturbation factor {factor!r}; factors: {', '.join(FACTOR_NAMES + (ALL,))}")
    if factor in ("light_colour", "table_colour", "table_texture", "background_texture", "camera_pose", "distractor"):
        return None
    objs = TASK_OBJECTS.get(task.name)
    if objs is None:
        return f"task {task.name} names no manipulated or receiver objects (COLOSSEUM's tasks do)"
    reasons = dict(objs.why_not)
    if factor in reasons:
        return reasons[factor]
    if factor in ("friction", "mass"):
        return None if objs.physics else "COLOSSEUM's config varies no object's friction or mass for this task"
    if factor in ("mo_size", "ro_size") and getattr(objs, factor) and task.resize is None:
        return f"task {task.name} cannot put scaled objects back at rest (Task.resize)"
    return None if getattr(objs, factor) else "COLOSSEUM's config names no such object for this task"


def parse(text: str, strength: float = 1.0) -> Setting:
    """A --perturb value ("camera_pose", "mo_colour,light_colour", "all") as a Setting;
    BadInput naming the first unknown factor or a strength outside [0, 1]."""
    names = tuple(x.strip() for x in text.split(",") if x.strip())
    if not names:
        raise BadInput("--perturb: name at least one factor")
    for n in names:
        if n != ALL and n not in FACTOR_NAMES:
            raise BadInput(f"--perturb: unknown factor {n!r}; factors: {', '.join(FACTOR_NAMES + (ALL,))}")
    if len(set(names)) != len(names):
        raise BadInput(f"--perturb: a factor is named twice in {text!r}")
    if not 0.0 <= float(strength) <= 1.0:
        raise BadInput(f"--strength must be in [0, 1], got {strength}")
    return Setting(names, float(strength))


def factors_of(task: base.Task, setting: Setting) -> tuple[str, ...]:
    """The factors `setting` applies to `task`: "all" is every factor that applies; a named
    factor that does not apply raises BadInput saying why."""
    if ALL in setting.factors:
        return tuple(f for f in FACTOR_NAMES if why_not(task, f) is None)
    for f in setting.factors:
        reason = why_not(task, f)
        if reason is not None:
            raise BadInput(f"factor {f} does not apply to task {task.name}: {reason}")
    return setting.factors


def table_settings(task: base.Task, factors=FACTOR_NAMES) -> tuple[list[tuple[str, np.ndarray]], dict[str, str]]:
    """A robustness table's settings for `task`: [(name, strengths)], none first ("none",
    NONE), then each factor of `factors` that applies, alone, then "all" of them where any
    does; and {factor: why it does not apply} for the rest."""
    rows, skipped = [("none", NONE)], {}
    for f in factors:
        why = why_not(task, f)
        if why is None:
            rows.append((f, Setting((f,)).strengths(task)))
        else:
            skipped[f] = why
    if len(rows) > 1:
        rows.append((ALL, Setting(tuple(name for name, _ in rows[1:])).strengths(task)))
    return rows, skipped


# --- the factors ---------------------------------------------------------------------------


def _mix(orig, new, s):
    return orig + s * (new - orig)


def _colours(world, ep, names, key, s):
    rgba = ep.geom_rgba
    for i, ids in enumerate(_geoms(world, names)):  # each entry its own palette colour (color_same False)
        c = jnp.asarray(base.COLOUR_RGBA)[jax.random.randint(jax.random.fold_in(key, i), (), 0, len(base.PALETTE)), :3]
        rgba = rgba.at[ids, :3].set(_mix(rgba[ids, :3], c, s))
    return ep._replace(geom_rgba=rgba)


def _texture(look: raycast.Look, ids: np.ndarray, key, s) -> raycast.Look:
    """One procedural texture (checker or stripes, TEXTURE_SCALE, TEXTURE_DARK) on geoms `ids`."""
    k_on, k_kind, k_scale, k_dark = jax.random.split(key, 4)
    on = jax.random.uniform(k_on) < s
    kind = jnp.where(jax.random.bernoulli(k_kind), scene.TEX_CHECKER, scene.TEX_STRIPES).astype(jnp.int32)
    scale = jax.random.uniform(k_scale, (), minval=TEXTURE_SCALE[0], maxval=TEXTURE_SCALE[1])
    dark = jax.random.uniform(k_dark, (), minval=TEXTURE_DARK[0], maxval=TEXTURE_DARK[1])
    return look._replace(texture=look.texture.at[ids].set(jnp.where(on, kind, look.texture[ids])),
                         texture_scale=look.texture_scale.at[ids].set(jnp.where(on, scale, look.texture_scale[ids])),
                         texture_dark=look.texture_dark.at[ids].set(jnp.where(on, dark, look.texture_dark[ids])))


def _textures(world, ep, names, key, s):
    look = ep.scene.look
    for i, ids in enumerate(_geoms(world, names)):
        look = _texture(look, ids, jax.random.fold_in(key, i), s)
    return ep._replace(scene=ep.scene._replace(look=look))


def mo_colour(world, task, ep, key, s):
    return _colours(world, ep, TASK_OBJECTS[task.name].mo_colour, key, s)


def ro_colour(world, task, ep, key, s):
    return _colours(world, ep, TASK_OBJECTS[task.name].ro_colour, key, s)


def mo_texture(world, task, ep, key, s):
    return _textures(world, ep, TASK_OBJECTS[task.name].mo_texture, key, s)


def ro_texture(world, task, ep, key, s):
    return _textures(world, ep, TASK_OBJECTS[task.name].ro_texture, key, s)


def light_colour(world, task, ep, key, s):
    look = ep.scene.look
    c = jax.random.uniform(key, (3,), minval=LIGHT_RGB[0], maxval=LIGHT_RGB[1])  # one colour, every light
    return ep._replace(scene=ep.scene._replace(look=look._replace(light_diffuse=_mix(look.light_diffuse, c[None], s))))


def table_colour(world, task, ep, key, s):
    g = world.geom(TABLE_GEOM)
    c = jax.random.uniform(key, (3,), minval=TABLE_RGB[0], maxval=TABLE_RGB[1])
    return ep._replace(geom_rgba=ep.geom_rgba.at[g, :3].set(_mix(ep.geom_rgba[g, :3], c, s)))


def table_texture(world, task, ep, key, s):
    look = _texture(ep.scene.look, np.asarray([world.geom(TABLE_GEOM)]), key, s)
    return ep._replace(scene=ep.scene._replace(look=look))


def background_texture(world, task, ep, key, s):
    look = _texture(ep.scene.look, np.asarray([world.geom(w) for w in WALLS]), key, s)  # one texture, all walls
    return ep._replace(scene=ep.scene._replace(look=look))


def camera_pose(world, task, ep, key, s):
    f = ep.scene
    ids = np.asarray([world.cam_ids[CAMERA_NAMES.index(c)] for c in CAMERAS])
    k_pos, k_rot = jax.random.split(key)
    dpos = jax.random.uniform(k_pos, (len(ids), 3), minval=-CAMERA_POS, maxval=CAMERA_POS) * s
    rotvec = jax.random.uniform(k_rot, (len(ids), 3), minval=-CAMERA_ROT, maxval=CAMERA_ROT) * s
    angle = jnp.linalg.norm(rotvec, axis=-1)
    axis = rotvec / jnp.maximum(angle, 1e-12)[:, None]
    dq = jax.vmap(geo.axis_angle_to_quat)(axis, angle)
    quat = jax.vmap(geo.quat_mul)(dq, f.cam_quat[ids])  # a world-frame turn (the fixed cameras' parent is the world)
    quat = jnp.where((angle > 0)[:, None], quat, f.cam_quat[ids])
    return ep._replace(scene=f._replace(cam_pos=f.cam_pos.at[ids].add(dpos), cam_quat=f.cam_quat.at[ids].set(quat)))


def friction(world, task, ep, key, s):
    f = ep.scene
    ids = np.concatenate([_contact_geoms(world, TASK_OBJECTS[task.name].physics), [world.geom(TABLE_CONTACT)]])
    v = jax.random.uniform(key, (), minval=FRICTION[0], maxval=FRICTION[1])  # one value, every target (friction_same)
    return ep._replace(scene=f._replace(geom_friction=f.geom_friction.at[ids, 0].set(_mix(f.geom_friction[ids, 0], v, s))))


def mass(world, task, ep, key, s):
    f = ep.scene
    objs = TASK_OBJECTS[task.name]
    ids = np.asarray([world.body(b) for b in objs.physics])
    m = jax.random.uniform(key, (len(ids),), minval=objs.mass[0], maxval=objs.mass[1])  # each its own (mass_same False)
    new = _mix(f.body_mass[ids], m, s)
    scale = new / f.body_mass[ids]  # the same shape, denser: the inertia scales with the mass
    return ep._replace(scene=f._replace(body_mass=f.body_mass.at[ids].set(new),
                                        body_inertia=f.body_inertia.at[ids].multiply(scale[:, None])))


def _occupied(world: scene.World, ep, qpos) -> tuple[jax.Array, jax.Array]:
    """Where the task's objects are at reset, as the size factors left them: (xy (G, 2),
    bounding radius (G,)) of every geom of a body outside the world body, the robot and the
    distractor slots (planes left out)."""
    from mujoco import mjx

    mm = world.mj_model
    robot_root = mm.body_rootid[world.hand_body]
    slots = {b for b, _, _ in distractor_slots(world)}
    ids = np.asarray([g for g in range(mm.ngeom) if mm.geom_bodyid[g] != 0 and mm.body_rootid[mm.geom_bodyid[g]] != robot_root
                      and mm.geom_bodyid[g] not in slots and mm.geom_type[g] != 0], np.int32)  # 0: mjGEOM_PLANE
    f = ep.scene
    m = world.mjx_model.replace(body_pos=ep.body_pos, geom_pos=f.geom_pos)  # the objects as the size factors left them
    d = mjx.kinematics(m, mjx.make_data(world.mjx_model, impl="jax").replace(qpos=qpos))
    return d.geom_xpos[ids, :2], f.geom_rbound[ids]


def distractor(world, task, ep, key, s, qpos):
    """COLOSSEUM's distractor_object: each of the task's distractors (its world's slots) with
    probability s placed on the table clear of every object, with a drawn size and colour.
    Returns (qpos, ep), qpos as it was given."""
    slots = distractor_slots(world)
    if len(slots) < n_distractors(task):
        raise ValueError(f"this world has {len(slots)} distractor slots, task {task.name} needs {n_distractors(task)}: "
                         "build it with cpjax.sim.perturb.world")
    xy_obj, r_obj = _occupied(world, ep, qpos)
    (x0, x1), (y0, y1) = base.WORKSPACE
    f = ep.scene
    body_pos, rgba, size = ep.body_pos, ep.geom_rgba, f.geom_size
    placed_xy, placed_r = [], []
    for i, (b, g, kind) in enumerate(slots[:n_distractors(task)]):
        k_on, k_xy, k_size, k_col = jax.random.split(jax.random.fold_in(key, i), 4)
        u = jax.random.uniform(k_size, (3,))
        if kind == "box":
            half = jnp.array([_mix(BOX_HALF_XY[0], BOX_HALF_XY[1], u[0]), _mix(BOX_HALF_XY[0], BOX_HALF_XY[1], u[1]),
                              _mix(BOX_HALF_Z[0], BOX_HALF_Z[1], u[2])])
            new_size, radius, z = half, jnp.hypot(half[0], half[1]), half[2]
        else:
            r, hl = _mix(CAPSULE_R[0], CAPSULE_R[1], u[0]), _mix(CAPSULE_HALF[0], CAPSULE_HALF[1], u[1])
            new_size, radius, z = jnp.array([r, hl, 0.0]), r, r + hl
        cand = jax.random.uniform(k_xy, (DISTRACTOR_TRIES, 2), minval=jnp.array([x0, y0]), maxval=jnp.array([x1, y1]))
        xy_all = jnp.concatenate([xy_obj, *[p[None] for p in placed_xy]])  # the objects, then the distractors placed
        r_all = jnp.concatenate([jnp.asarray(r_obj), *[q[None] for q in placed_r]])
        gap = jnp.linalg.norm(cand[:, None] - xy_all[None], axis=-1) - r_all[None] - radius  # [tries, G]
        clear = jnp.all(gap > DISTRACTOR_CLEAR, axis=1)
        xy = cand[jnp.argmax(clear)]
        on = (jax.random.uniform(k_on) < s) & jnp.any(clear)
        colour = jnp.asarray(base.COLOUR_RGBA)[jax.random.randint(k_col, (), 0, len(base.PALETTE))]
        body_pos = body_pos.at[b].set(jnp.where(on, jnp.array([xy[0], xy[1], scene.TABLE_Z + z]), body_pos[b]))
        size = size.at[g].set(jnp.where(on, new_size, size[g]))
        rgba = rgba.at[g].set(jnp.where(on, colour, rgba[g]))
        # a parked slot blocks nothing: its footprint is moved far off the table
        placed_xy.append(jnp.where(on, xy, jnp.array([10.0, 10.0])))
        placed_r.append(jnp.where(on, radius, 0.0))
    return qpos, ep._replace(body_pos=body_pos, geom_rgba=rgba, scene=f._replace(geom_size=size))


def _sized(world: scene.World, names: tuple[str, ...]) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per entry of a size role, (geom ids, the points in their body's frame they scale about):
    a body's every geom (collision ones included) about the body's origin; a named box geom
    about its foot (the centre of its bottom face), so a spoke grows up from the base."""
    mm = world.mj_model
    out = []
    for n in names:
        b = world.body(n)
        if b >= 0:
            ids = np.flatnonzero(mm.geom_bodyid == b).astype(np.int32)
            out.append((ids, np.zeros((len(ids), 3), np.float32)))
            continue
        g = world.geom(n)
        if g < 0 or mm.geom_type[g] != 6:  # mjGEOM_BOX
            raise KeyError(f"no body or box geom named {n!r} to scale")
        foot = mm.geom_pos[g] - np.array([0.0, 0.0, mm.geom_size[g, 2]])  # geoms named here stand upright
        out.append((np.asarray([g], np.int32), foot[None].astype(np.float32)))
    return out


def _size(world, task, ep, key, s, qpos, names, scale_range, same):
    """COLOSSEUM's object_size: each entry (or all, `same`) scaled by k = 1 + s (u - 1),
    u ~ U(scale_range): geom sizes, bounding radii and offsets from the scaling point times k
    (masses kept), then the task puts its objects back at rest (`Task.resize`)."""
    f = ep.scene
    u = jax.random.uniform(key, (len(names),), minval=scale_range[0], maxval=scale_range[1])
    u = jnp.broadcast_to(u[0], u.shape) if same else u
    size, pos, rbound, gscale = f.geom_size, f.geom_pos, f.geom_rbound, f.geom_scale
    for (ids, about), ui in zip(_sized(world, names), u):
        k = _mix(1.0, ui, s)
        size = size.at[ids].multiply(k)
        pos = pos.at[ids].set(pos[ids] + (k - 1.0) * (pos[ids] - about))  # about + k (pos - about), exactly pos at k = 1
        rbound = rbound.at[ids].multiply(k)
        gscale = gscale.at[ids].multiply(k)
    ep = ep._replace(scene=f._replace(geom_size=size, geom_pos=pos, geom_rbound=rbound, geom_scale=gscale))
    return task.resize(world, qpos, ep)


def mo_size(world, task, ep, key, s, qpos):
    o = TASK_OBJECTS[task.name]
    return _size(world, task, ep, key, s, qpos, o.mo_size, o.mo_scale, o.mo_size_same)


def ro_size(world, task, ep, key, s, qpos):
    o = TASK_OBJECTS[task.name]
    return _size(world, task, ep, key, s, qpos, o.ro_size, o.ro_scale, o.ro_size_same)


FACTORS = {n: globals()[n] for n in FACTOR_NAMES}
# The factors that read where the objects are (qpos) and, the sizes, move them: (qpos, ep).
_PLACING = ("distractor", "mo_size", "ro_size")


def apply(world: scene.World, task: base.Task, ep: base.Episode, key: jax.Array, strengths: jax.Array,
          qpos: jax.Array | None = None) -> tuple[base.Episode, jax.Array]:
    """(`ep`, `qpos`) under the factors' `strengths` (float32 [len(FACTOR_NAMES)], traced: one
    program serves every setting; `Setting.strengths` makes them). One environment; key: the
    episode's perturbation key; qpos: the episode's initial configuration (where the objects
    are, which distractors keep clear of and the size factors put back at rest; default the
    world's home). world: `world(task)`'s, with the distractor slots. The factors that apply to
    the task run in RUN_ORDER, each from fold_in(key, its index in FACTOR_NAMES) at its
    strength (0: it returns its input exactly); the others are not traced."""
    strengths = jnp.asarray(strengths, jnp.float32)
    if strengths.shape != (len(FACTOR_NAMES),):
        raise ValueError(f"strengths must be [{len(FACTOR_NAMES)}] (one a factor of FACTOR_NAMES), got {strengths.shape}")
    if ep.scene is None:
        ep = ep._replace(scene=default_fields(world))
    qpos = jnp.asarray(world.home_qpos) if qpos is None else qpos
    for name in RUN_ORDER:
        if why_not(task, name) is None:
            i = FACTOR_NAMES.index(name)
            k = jax.random.fold_in(key, i)
            if name in _PLACING:
                qpos, ep = FACTORS[name](world, task, ep, k, strengths[i], qpos)
            else:
                ep = FACTORS[name](world, task, ep, k, strengths[i])
    return ep, qpos


__all__ = ["ALL", "DISTRACTORS", "FACTOR_NAMES", "NONE", "Objects", "PERTURB_SALT", "RUN_ORDER", "SceneFields", "Setting", "TASK_OBJECTS",
           "apply", "default_fields", "distractor_slots", "factors_of", "n_distractors", "parse", "table_settings", "why_not",
           "world"]
