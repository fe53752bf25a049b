"""place_cups: "place {n} cup[s] on the cup holder" (RLBench; 3 variations: 1, 2, 3 mugs).

A cup holder (a mug tree: base plate, vertical pole, three horizontal spokes with a knob at
each tip) stands on the table, and three mugs stand beside it. Variation v asks for n = v + 1
mugs on the holder, with RLBench's wording (rlbench/tasks/place_cups.py: "place 1 cup on the
cup holder", "place %d cups on the cup holder"; the template's "[s]" is the plural).

A mug is a cylinder (visual) with a D-shaped handle of capsules on its +x side. What touches
what (contact classes of this task, bit 16 "hook"): the spokes and knobs (contype 16) meet
only the handle's top and outer bars (conaffinity 16); the mug's base meets only the table.
So a mug hangs by its handle on a spoke: dropped with the spoke through the handle, the top
bar lands on the spoke, the mug swings down about it (its free joint is lightly damped, about
critically for that swing) and the spoke settles in the corner between the top and outer
bars, the knob keeping the handle from sliding off the tip. Mugs do not touch each other or
the hand (the weld grasp holds them).

The mug's body origin is the grasp point: on the rim opposite the handle, 5 mm below it,
where the expert grasps top-down with the fingers closing across the wall.

Placement: the holder's centre is uniform over HOLDER_REGION (its yaw stays fixed: an Episode
moves fixed bodies, it does not turn them); the mugs take three cells of a 3 x 3 grid over
MUG_REGION, each with a uniform random yaw (RLBench's spawn boundary samples mugs with
min_distance 0.1 and any yaw).

Success (RLBench: for each of mugs 0..n-1, OrConditions of DetectedCondition at the three
spokes' success detectors, and NothingGrasped): each of the first n mugs has its handle's
top bar within SUCCESS_DIST of some spoke's axis, and nothing is held.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cpjax.sim import scene
from cpjax.sim.tasks import base

N_MUGS = 3
MUG_R, MUG_H = 0.03, 0.08  # mug radius and height (m)
BASE_HZ = 0.004  # base disc half height (the collision geom on the table)
BAR_R = 0.004  # handle bar radius
HANDLE_OUT = 0.035  # outer bar axis, beyond the mug wall
HANDLE_TOP, HANDLE_BOT = 0.072, 0.02  # top and bottom bar heights
POLE_R, POLE_H = 0.012, 0.27
SPOKE_R, SPOKE_LEN, SPOKE_Z = 0.006, 0.09, 0.2  # spoke radius, length past the pole, height
KNOB_R = 0.01
# Spoke directions (rad about the world z): right, ahead-left, behind-left.
SPOKE_ANGLES = (-math.pi / 2, math.pi / 6, 5 * math.pi / 6)
HOLDER_REGION = ((0.15, 0.22), (-0.18, -0.12))  # holder centre (x, y)
MUG_REGION = ((0.05, 0.33), (0.04, 0.28))  # mug bottom centres (x, y)
MUG_DAMPING = 0.008  # free-joint damping (N s/m, N m s/rad)
# Mug-frame points (bottom centre origin, handle along +x): the grasp point, and where the
# spoke passes through the handle at insertion (9 mm clear of the outer bar, 14 mm below
# the top bar).
GRASP_N = np.array([-MUG_R + 0.003, 0.0, MUG_H - 0.005], np.float32)
LOOP_N = np.array([MUG_R + 0.016, 0.0, 0.048], np.float32)
TOP_BAR_N = np.array([MUG_R + HANDLE_OUT / 2, 0.0, HANDLE_TOP], np.float32)
INSERT_OUT, INSERT_IN = 0.035, 0.035  # the handle starts this far past the tip, ends this far in
CARRY_Z = 0.36  # grasp point height above the table while carrying
SUCCESS_DIST = 0.03
HOOK_SPOKE = 'contype="16" conaffinity="0"'
HOOK_HANDLE = 'contype="0" conaffinity="16"'
ON_TABLE = 'contype="0" conaffinity="4"'


class Info(NamedTuple):
    n: jax.Array  # int32, mugs to place
    holder: jax.Array  # (3,) holder centre on the table top
    bottom: jax.Array  # (3, 3) mug bottom centres at reset
    yaw: jax.Array  # (3,) mug yaws at reset


def _rz(yaw: jax.Array) -> jax.Array:
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    return jnp.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _wrap(a: jax.Array) -> jax.Array:
    return jnp.mod(a + math.pi, 2 * math.pi) - math.pi


def _mug_xml(i: int) -> str:
    o = -GRASP_N  # the bottom centre in the body frame
    f = lambda p: " ".join(f"{float(x):.6g}" for x in (np.asarray(p) + o))  # noqa: E731
    hx = MUG_R + HANDLE_OUT
    return (
        f'<body name="mug{i}" pos="0 {0.1 * i} {scene.TABLE_Z + MUG_H}">'
        f'<joint type="free" damping="{MUG_DAMPING}"/>'
        f'<geom name="mug{i}_base" type="box" pos="{f((0, 0, BASE_HZ))}" size="{MUG_R * 0.8} {MUG_R * 0.8} {BASE_HZ}" '
        f'mass="0.03" group="3" {ON_TABLE}/>'
        f'<geom name="mug{i}_body" type="cylinder" pos="{f((0, 0, MUG_H / 2))}" size="{MUG_R} {MUG_H / 2}" '
        f'mass="0.06" rgba="1 1 1 1" {scene.NO_CONTACT}/>'
        f'<geom name="mug{i}_inside" type="cylinder" pos="{f((0, 0, MUG_H - 0.0005))}" size="{MUG_R - 0.004} 0.001" '
        f'mass="0.001" rgba="0.2 0.2 0.2 1" {scene.NO_CONTACT}/>'
        f'<geom name="mug{i}_top" type="capsule" fromto="{f((MUG_R - 0.002, 0, HANDLE_TOP))} {f((hx, 0, HANDLE_TOP))}" '
        f'size="{BAR_R}" mass="0.004" rgba="1 1 1 1" {HOOK_HANDLE} friction="1 0.01 0.001"/>'
        f'<geom name="mug{i}_outer" type="capsule" fromto="{f((hx, 0, HANDLE_TOP))} {f((hx, 0, HANDLE_BOT))}" '
        f'size="{BAR_R}" mass="0.004" rgba="1 1 1 1" {HOOK_HANDLE} friction="1 0.01 0.001"/>'
        f'<geom name="mug{i}_bottom" type="capsule" fromto="{f((hx, 0, HANDLE_BOT))} {f((MUG_R - 0.002, 0, HANDLE_BOT))}" '
        f'size="{BAR_R}" mass="0.004" rgba="1 1 1 1" {scene.NO_CONTACT}/>'
        "</body>")


def spoke_axes(holder: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(root (3, 3), tip (3, 3), direction (3, 3)) of the spokes' axes in the world."""
    u = jnp.array([[math.cos(a), math.sin(a), 0.0] for a in SPOKE_ANGLES])
    mid = holder + jnp.array([0.0, 0.0, SPOKE_Z])
    return mid + POLE_R * u, mid + (POLE_R + SPOKE_LEN) * u, u


class PlaceCups(base.Task):
    name = "place_cups"
    n_variations = 3
    max_keyframes = 6 * N_MUGS
    graspable = tuple(f"mug{i}" for i in range(N_MUGS))
    template = "place {n} cup[s] on the cup holder"

    def objects_xml(self) -> str:
        out = [f'<body name="holder" pos="0.2 -0.15 {scene.TABLE_Z}">',
               (f'<geom name="holder_base" type="box" pos="0 0 0.006" size="0.05 0.05 0.006" rgba="0.45 0.3 0.18 1" '
                f'{scene.NO_CONTACT}/>'),
               (f'<geom name="holder_pole" type="capsule" fromto="0 0 0.01 0 0 {POLE_H}" size="{POLE_R}" '
                f'rgba="0.55 0.38 0.22 1" {scene.NO_CONTACT}/>')]
        for i, a in enumerate(SPOKE_ANGLES):
            c, s = math.cos(a), math.sin(a)
            r0, r1 = POLE_R * 0.5, POLE_R + SPOKE_LEN
            out.append(f'<geom name="holder_spoke{i}" type="capsule" fromto="{r0 * c:.6g} {r0 * s:.6g} {SPOKE_Z} '
                       f'{r1 * c:.6g} {r1 * s:.6g} {SPOKE_Z}" size="{SPOKE_R}" rgba="0.55 0.38 0.22 1" {HOOK_SPOKE} '
                       f'friction="1 0.01 0.001"/>')
            out.append(f'<geom name="holder_knob{i}" type="sphere" pos="{r1 * c:.6g} {r1 * s:.6g} {SPOKE_Z}" '
                       f'size="{KNOB_R}" rgba="0.55 0.38 0.22 1" {HOOK_SPOKE}/>')
        out.append("</body>")
        return "\n".join(out + [_mug_xml(i) for i in range(N_MUGS)])

    def instruction(self, variation: int) -> str:
        n = self.check_variation(variation) + 1
        return f"place {n} cup on the cup holder" if n == 1 else f"place {n} cups on the cup holder"

    def sample(self, world, key, variation):
        variation = jnp.asarray(variation, jnp.int32)
        k_h, k_pos, k_yaw = jax.random.split(key, 3)
        (x0, x1), (y0, y1) = HOLDER_REGION
        hxy = jax.random.uniform(k_h, (2,), minval=jnp.array([x0, y0]), maxval=jnp.array([x1, y1]))
        holder = jnp.array([hxy[0], hxy[1], scene.TABLE_Z])
        xy = base.slots(k_pos, N_MUGS, grid=(3, 3), region=MUG_REGION)
        bottom = jnp.concatenate([xy, jnp.full((N_MUGS, 1), scene.TABLE_Z)], -1)
        yaw = jax.random.uniform(k_yaw, (N_MUGS,), minval=-math.pi, maxval=math.pi)
        qpos = jnp.asarray(world.home_qpos)
        for i in range(N_MUGS):
            qpos = base.free_qpos(world, qpos, f"mug{i}", bottom[i] + _rz(yaw[i]) @ jnp.asarray(GRASP_N), yaw[i])
        body_pos = jnp.asarray(world.mj_model.body_pos).at[world.body("holder")].set(holder)
        rgba = jnp.asarray(world.mj_model.geom_rgba)
        info = Info(n=variation + 1, holder=holder, bottom=bottom, yaw=yaw)
        return qpos, base.Episode(variation, body_pos, rgba, info)

    def expert(self, world, d, ep):
        """Per mug k (onto spoke k): grasp its rim top-down, lift, carry it to above a point
        INSERT_OUT past the spoke's tip turned so the handle faces along the spoke, lower it
        there, slide the handle onto the spoke (INSERT_IN inside the tip) and release, retreat up.

        Hand yaws: the fingers close across the rim along the mug's x, so the hand's yaw is
        the mug's +-90 degrees; at the spoke the mug's x must be normal to the spoke (either
        side). Of the four combinations, the one that keeps both yaws nearest the wrist's
        neutral yaw (pi/4, see turn_tap) is used, and the turn on the way stays under 90 degrees.
        """
        info = ep.info
        _, tips, u = spoke_axes(info.holder)
        neutral = math.pi / 4
        kfs = []
        for k in range(N_MUGS):
            psi = info.yaw[k]
            theta = SPOKE_ANGLES[k]
            best = None
            for a in (math.pi / 2, -math.pi / 2):
                h_g = neutral + _wrap(psi + a - neutral)
                for side in (math.pi / 2, -math.pi / 2):
                    turn = _wrap(theta + side - psi)
                    h_h = h_g + turn
                    cost = (jnp.maximum(jnp.abs(h_g - neutral), jnp.abs(h_h - neutral))
                            + jnp.where(jnp.abs(turn) > math.pi / 2, 10.0, 0.0))
                    cand = (cost, h_g, h_h, psi + turn)
                    if best is None:
                        best = cand
                    else:
                        take = cand[0] < best[0]
                        best = tuple(jnp.where(take, c, b) for c, b in zip(cand, best))
            _, h_g, h_h, psi_h = best
            grasp = info.bottom[k] + _rz(psi) @ jnp.asarray(GRASP_N)
            q_g, q_h = base.top_down_quat(h_g), base.top_down_quat(h_h)
            offset = _rz(psi_h) @ jnp.asarray(GRASP_N - LOOP_N)  # loop centre -> grasp point
            start = tips[k] + INSERT_OUT * u[k] + offset
            end = tips[k] - INSERT_IN * u[k] + offset
            up = lambda p: jnp.array([p[0], p[1], scene.TABLE_Z + CARRY_Z])  # noqa: E731
            kfs += [
                base.keypose(grasp, q_g, 0.0, 0.0),  # grasp from above, close
                base.keypose(up(grasp), q_g, 0.0, 1.0),  # lift
                base.keypose(up(start), q_h, 0.0, 1.0),  # carry, turning the mug
                base.keypose(start, q_h, 0.0, 1.0),  # lower beside the spoke's tip
                base.keypose(end, q_h, 1.0, 1.0),  # slide the handle on, release
                base.keypose(end + jnp.array([0.0, 0.0, 0.1]), q_h, 1.0, 1.0),  # retreat up
            ]
        n = 6 * info.n
        return base.pad_keyframes(kfs, n, self.max_keyframes), n

    def handle_points(self, world, d) -> jax.Array:
        """(3, 3) world position of each mug's handle top-bar middle."""
        ids = np.array([world.body(f"mug{i}") for i in range(N_MUGS)])
        return d.xpos[ids] + jnp.einsum("nij,j->ni", d.xmat[ids], jnp.asarray(TOP_BAR_N - GRASP_N))

    def success(self, world, d, ep):
        roots, tips, _ = spoke_axes(ep.info.holder)
        p = self.handle_points(world, d)  # [M, 3]
        seg = tips - roots  # [S, 3]
        t = jnp.clip(jnp.einsum("msj,sj->ms", p[:, None] - roots[None], seg) / jnp.sum(seg * seg, -1), 0.0, 1.0)
        dist = jnp.linalg.norm(p[:, None] - (roots[None] + t[..., None] * seg[None]), axis=-1)  # [M, S]
        on = jnp.any(dist < SUCCESS_DIST, axis=-1)
        needed = jnp.arange(N_MUGS) < ep.info.n
        nothing_held = ~jnp.any(d.eq_active[np.asarray(world.weld_ids)])
        return jnp.all(on | ~needed) & nothing_held
