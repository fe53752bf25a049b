"""What every task provides, and the pieces tasks share (palette, placement, gripper poses).

A task is a static Python object (hashed by identity, so it can be a static jit argument)
with pure functions over one environment:

  objects_xml()                    MJCF worldbody fragment of its bodies
  sample(world, key, variation)    -> (qpos (nq,), Episode): placements, colours, counts
  expert(world, d, ep)             -> (keyframes (K, 9), n_keyframes): the demonstration
  update(world, d, ep)             -> ep, after each executed keyframe (progress bookkeeping)
  success(world, d, ep)            -> bool
  replan(world, d, ep)             -> keyframe (9,): the expert from the true state (tasks
                                      with `displaceable` settings, `cpjax.sim.displace`)
  resize(world, qpos, ep)          -> (qpos, ep): the objects back at rest after COLOSSEUM's
                                      size factors scaled them (`cpjax.sim.perturb`; the
                                      experts and success read `scale_of`)
  instruction(variation)           -> str, RLBench's template filled in (Python, static)

`Episode` carries what differs between environments of one compiled world: per-env model
fields (body positions of fixed bodies, geom colours), the task's own arrays and, under an
evaluation setting of `cpjax.sim.perturb`, the fields its factors change.
"""

from __future__ import annotations

import functools
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cpjax import geometry as geo
from cpjax.sim import scene

# RLBench's 20 named colours (rlbench/const.py lists the same names; RGB in [0, 1]).
PALETTE = (
    ("red", (1.0, 0.0, 0.0)), ("maroon", (0.5, 0.0, 0.0)), ("lime", (0.0, 1.0, 0.0)),
    ("green", (0.0, 0.5, 0.0)), ("blue", (0.0, 0.0, 1.0)), ("navy", (0.0, 0.0, 0.5)),
    ("yellow", (1.0, 1.0, 0.0)), ("cyan", (0.0, 1.0, 1.0)), ("magenta", (1.0, 0.0, 1.0)),
    ("silver", (0.75, 0.75, 0.75)), ("gray", (0.5, 0.5, 0.5)), ("orange", (1.0, 0.5, 0.0)),
    ("olive", (0.5, 0.5, 0.0)), ("purple", (0.5, 0.0, 0.5)), ("teal", (0.0, 0.5, 0.5)),
    ("azure", (0.0, 0.5, 1.0)), ("violet", (0.5, 0.0, 1.0)), ("rose", (1.0, 0.0, 0.5)),
    ("black", (0.0, 0.0, 0.0)), ("white", (1.0, 1.0, 1.0)),
)
COLOUR_NAMES = tuple(n for n, _ in PALETTE)
COLOUR_RGBA = np.array([(*c, 1.0) for _, c in PALETTE], np.float32)  # (20, 4)

# Where tasks put objects on the table: reachable, inside the scene bounds, in front of the
# robot (x forward, y left), metres.
WORKSPACE = ((0.0, 0.36), (-0.28, 0.28))


class Episode(NamedTuple):
    """One environment's episode: variation, per-env model fields, task state."""

    variation: jax.Array  # int32 ()
    body_pos: jax.Array  # (nbody, 3): replaces the model's body_pos (fixed bodies move)
    geom_rgba: jax.Array  # (ngeom, 4): colours seen by the cameras
    info: Any  # task-specific pytree of arrays
    # An evaluation setting's other per-env fields (cpjax.sim.perturb.SceneFields: cameras,
    # friction, mass, textures, lights); None: the model's own (every task's sample).
    scene: Any = None
    # An object moved mid-motion (cpjax.sim.displace.Displacement); None: nothing moves.
    displace: Any = None


class Task:
    """Base class; subclasses set the class attributes and implement the hooks."""

    name: str = ""
    n_variations: int = 0
    max_keyframes: int = 0
    graspable: tuple[str, ...] = ()
    template: str = ""
    # n-fold symmetry of every keyframe's top-down yaw: turning any of the expert's keyposes by
    # 2 pi / n about the world z leaves the action's effect unchanged, and the expert folds its
    # yaws into [-pi / n, pi / n). The training step folds yaw-augmented labels back into that
    # range, so one scene never gets two labels (see render.augment.fold_yaw). 1: no symmetry.
    yaw_symmetry: int = 1
    # MJX collides every candidate geom pair of a kind at every step (four contact slots a
    # box-box pair), touching or not. > 0: collide only this many closest pairs of each kind
    # (MJX's max_geom_pairs, a bounding-sphere broad phase; planes are exempt). Set it above
    # the most pairs whose bounding spheres overlap at once, and none that can touch is lost.
    max_geom_pairs: int = -1
    # Mid-motion displacements (cpjax.sim.displace): setting -> (body moved, body held as its
    # motion starts, or None for nothing); and `replan`, the expert from the true state, which
    # such a task defines as a method (world, d, ep) -> keypose (9,). None: neither.
    displaceable: dict = {}
    replan = None
    # COLOSSEUM's object-size factors (cpjax.sim.perturb.mo_size / ro_size) scale the geoms of
    # the objects it names; `resize(world, qpos, ep) -> (qpos, ep)`, which such a task defines,
    # puts them back at rest (a smaller cube's centre lower) and its plan where they now are.
    # None: the size factors do not apply.
    resize = None

    def objects_xml(self) -> str:
        raise NotImplementedError

    def instruction(self, variation: int) -> str:
        raise NotImplementedError

    def sample(self, world: scene.World, key: jax.Array, variation: jax.Array):
        raise NotImplementedError

    def expert(self, world: scene.World, d, ep: Episode):
        raise NotImplementedError

    def update(self, world: scene.World, d, ep: Episode) -> Episode:
        return ep

    def success(self, world: scene.World, d, ep: Episode) -> jax.Array:
        raise NotImplementedError

    def textures(self) -> dict[str, int]:
        return {}

    def interchangeable(self, keyframe: int, n_keyframes: int) -> tuple[int, ...]:
        """The keyframes of one demo (of `n_keyframes`) whose keyposes are as right an answer
        at `keyframe` as the expert's own, which picked one of them arbitrarily (which of
        several like blocks to take first); `cpjax.train.validate` scores a prediction against
        the nearest. Default: the expert's keyframe alone."""
        return (keyframe,)

    def check_variation(self, variation: int) -> int:
        """The variation as an int, or ValueError naming the valid range."""
        v = int(variation)
        if not 0 <= v < self.n_variations:
            raise ValueError(f"variation {v} out of range for task {self.name!r}: expected 0..{self.n_variations - 1}")
        return v

    def world(self, cfg: scene.SceneConfig = scene.SceneConfig(), capped: bool = True, distractors: int = 0) -> scene.World:
        """The compiled world of this task (cached per config). capped=False: without the
        max_geom_pairs cap, every candidate pair collided (for measuring what the cap drops).
        distractors: parked distractor slots (scene.DISTRACTOR; `cpjax.sim.perturb.world`
        builds the world of the evaluation settings with the task's count)."""
        return _world(self, cfg, capped, distractors)

    def __repr__(self) -> str:
        return f"<task {self.name}: {self.n_variations} variations>"


@functools.lru_cache(maxsize=None)
def _world(task: Task, cfg: scene.SceneConfig, capped: bool = True, distractors: int = 0) -> scene.World:
    return scene.build_world(task.objects_xml(), task.graspable, cfg, task.textures(),
                             max_geom_pairs=task.max_geom_pairs if capped else -1, distractors=distractors)


# --- shared helpers -----------------------------------------------------------------------------


def slots(key: jax.Array, n: int, grid=(4, 5), region=WORKSPACE, jitter: float = 0.015) -> jax.Array:
    """n distinct table positions (n, 2): cells of a grid over `region`, drawn without
    replacement, jittered. Cells are >= 0.12 m apart, so objects never start overlapping."""
    (x0, x1), (y0, y1) = region
    gx, gy = grid
    xs = np.linspace(x0, x1, gx)
    ys = np.linspace(y0, y1, gy)
    cells = np.stack(np.meshgrid(xs, ys, indexing="ij"), -1).reshape(-1, 2).astype(np.float32)
    k_perm, k_jit = jax.random.split(key)
    idx = jax.random.permutation(k_perm, cells.shape[0])[:n]
    return jnp.asarray(cells)[idx] + jax.random.uniform(k_jit, (n, 2), minval=-jitter, maxval=jitter)


def top_down_quat(yaw: jax.Array) -> jax.Array:
    """Gripper quaternion pointing straight down, turned by `yaw` about the world z.

    At yaw = 0 the hand's x axis is the world x and the fingers close along the world y.
    """
    down = jnp.array([0.0, 1.0, 0.0, 0.0])  # 180 degrees about x
    return geo.quat_mul(geo.axis_angle_to_quat(jnp.array([0.0, 0.0, 1.0]), yaw), down)


def grasp_yaw(object_yaw: jax.Array) -> jax.Array:
    """Gripper yaw for a box of 90-degree symmetry: the object's yaw folded into [-45, 45)."""
    return jnp.mod(object_yaw + math.pi / 4, math.pi / 2) - math.pi / 4


def keypose(pos, quat, grip_open, ignore_collision) -> jax.Array:
    """Pack an action (9,): translation, quaternion, gripper_open, ignore_collision."""
    return jnp.concatenate([jnp.asarray(pos, jnp.float32), jnp.asarray(quat, jnp.float32),
                            jnp.array([grip_open, ignore_collision], jnp.float32)])


def pad_keyframes(kfs: list[jax.Array], n_valid: jax.Array, max_k: int) -> jax.Array:
    """Stack keyframes (K, 9); rows from n_valid on repeat the last valid one (a no-op move)."""
    k = jnp.stack(kfs)
    assert k.shape[0] == max_k, (k.shape, max_k)
    last = k[jnp.clip(n_valid - 1, 0, max_k - 1)]
    return jnp.where((jnp.arange(max_k) < n_valid)[:, None], k, last)


def free_qpos(world: scene.World, qpos: jax.Array, body: str, pos, yaw=0.0) -> jax.Array:
    """Set a free-jointed body's position and yaw in qpos."""
    m = world.mj_model
    jid = m.body_jntadr[world.body(body)]
    adr = int(m.jnt_qposadr[jid])
    quat = geo.axis_angle_to_quat(jnp.array([0.0, 0.0, 1.0]), yaw)
    return qpos.at[adr:adr + 3].set(jnp.asarray(pos, jnp.float32)).at[adr + 3:adr + 7].set(quat)


def free_z(world: scene.World, qpos: jax.Array, body: str, z) -> jax.Array:
    """Set a free-jointed body's height in qpos (its x, y and orientation kept)."""
    m = world.mj_model
    adr = int(m.jnt_qposadr[m.body_jntadr[world.body(body)]])
    return qpos.at[adr + 2].set(z)


def scale_of(world: scene.World, ep: Episode, geom: str):
    """The scale COLOSSEUM's size factors gave geom `geom` in this episode (`cpjax.sim.perturb`:
    Episode.scene.geom_scale); the Python float 1.0 where the episode has no setting, so that
    an unperturbed program traces nothing new."""
    return 1.0 if ep.scene is None else ep.scene.geom_scale[world.geom(geom)]


def grown(x, *parts):
    """x + sum((s - 1) * p for (s, p) in parts): a length x whose parts p scale by s each. At
    s = 1 it is x exactly, traced or not (x * s + ... would round differently from the
    constant x), which keeps a size factor at strength 0 bit for bit the unperturbed episode."""
    for s, p in parts:
        if not (isinstance(s, float) and s == 1.0):  # no setting: nothing traced
            x = x + (s - 1.0) * p
    return x


def free_pos(world: scene.World, d, body: str) -> jax.Array:
    """World position (3,) of a body in the simulated state."""
    return d.xpos[world.body(body)]
