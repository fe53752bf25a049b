"""push_buttons: "push the {c1} button[, then the {c2} button[, then the {c3} button]]" (RLBench).

Three buttons of distinct colours stand at random places on the table. Variation v (0..49)
fixes the colours and how many to push, n = 1 + v % 3, in the order buttons 0, 1, 2;
the 50 colour triples are drawn once from the 20-colour palette with a fixed seed, so every
run agrees on what variation v means, and the 3 - n buttons not to push take other colours at
random each episode (as RLBench's). A button is a spring-loaded cap on a slide joint; it
counts as pushed when the cap is pressed down by more than PRESS_THRESHOLD after a keyframe.
Success: the n buttons were pushed in the instructed order.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cpjax.sim import scene
from cpjax.sim.tasks import base

N_BUTTONS = 3
BASE_HALF, BASE_H = 0.035, 0.01  # base: half width, half height (m)
CAP_HALF, CAP_H = 0.02, 0.008  # cap: half width, half height
CAP_Z = BASE_H + CAP_H + 0.002  # cap centre above the base centre
TRAVEL = 0.012  # cap travel (m)
PRESS_THRESHOLD = 0.005
FINGERTIP_BELOW_TCP = 0.006  # closed fingertips reach 6 mm past the tool centre point
# The expert aims its fingertips this far below the cap's top, 4 mm past the cap's travel: the
# cap bottoms out, and a press aimed up to 11 mm higher still counts. Aimed 9 mm down (4 mm of
# margin) the expert's success fell to 61% under 5 mm of height noise on its keyframes
# (benchmarks/keypose_noise.py --axes z); a press aimed 1 cm lower still works (README).
PRESS_DEPTH = TRAVEL + 0.004


def _variation_colours() -> np.ndarray:
    rng = np.random.default_rng(2024)
    return np.stack([rng.choice(len(base.PALETTE), N_BUTTONS, replace=False) for _ in range(50)]).astype(np.int32)


VARIATION_COLOURS = _variation_colours()  # (50, 3) palette indices of buttons 0, 1, 2


class Info(NamedTuple):
    n: jax.Array  # int32, buttons to push
    button_pos: jax.Array  # (3, 3) base centres
    progress: jax.Array  # int32, buttons pushed in order so far


def button_colours(key: jax.Array, variation: jax.Array) -> jax.Array:
    """Palette indices int32 (3,) of buttons 0, 1, 2: the variation's colours for the n it
    names, and for the others two distinct palette colours not among those n, drawn from `key`
    (RLBench's push_buttons colours its buttons not to push at random each episode: the scene's
    colours then do not tell the variation, and so the order, without the instruction)."""
    n = 1 + variation % 3
    named = jnp.asarray(VARIATION_COLOURS)[variation]
    palette = jnp.arange(len(base.PALETTE))
    taken = jnp.any((palette[:, None] == named[None, :]) & (jnp.arange(N_BUTTONS)[None, :] < n), axis=1)
    spare = jax.random.choice(key, palette, (N_BUTTONS - 1,), replace=False, p=jnp.where(taken, 0.0, 1.0) / jnp.sum(~taken))
    # Button 0 is always named; buttons n..2 take spare[0], spare[1] in turn.
    return jnp.where(jnp.arange(N_BUTTONS) < n, named, jnp.concatenate([spare[:1], spare])).astype(jnp.int32)


class PushButtons(base.Task):
    name = "push_buttons"
    n_variations = 50
    max_keyframes = 2 * N_BUTTONS
    template = "push the {c1} button[, then the {c2} button[, then the {c3} button]]"
    yaw_symmetry = 4  # square caps pressed with closed fingers; every yaw 0

    def objects_xml(self) -> str:
        out = []
        for i in range(N_BUTTONS):
            out.append(
                f'<body name="button{i}" pos="0 {0.1 * i} {scene.TABLE_Z + BASE_H}">'
                f'<geom name="button{i}_base" type="box" size="{BASE_HALF} {BASE_HALF} {BASE_H}" '
                f'rgba="0.25 0.25 0.27 1" {scene.NO_CONTACT}/>'
                f'<body name="button{i}_cap" pos="0 0 {CAP_Z}">'
                f'<joint name="button{i}_press" type="slide" axis="0 0 1" range="{-TRAVEL} 0" '
                f'stiffness="300" damping="5" armature="0.01"/>'
                f'<geom name="button{i}_cap_g" type="box" size="{CAP_HALF} {CAP_HALF} {CAP_H}" mass="0.02" '
                f'rgba="1 0 0 1" contype="1" conaffinity="2"/></body></body>'
            )
        return "\n".join(out)

    def instruction(self, variation: int) -> str:
        v = self.check_variation(variation)
        names = [base.COLOUR_NAMES[c] for c in VARIATION_COLOURS[v]]
        text = f"push the {names[0]} button"
        for c in names[1:1 + v % 3]:
            text += f", then the {c} button"
        return text

    def sample(self, world, key, variation):
        variation = jnp.asarray(variation, jnp.int32)
        xy = base.slots(key, N_BUTTONS)
        pos = jnp.concatenate([xy, jnp.full((N_BUTTONS, 1), scene.TABLE_Z + BASE_H)], -1)
        body_pos = jnp.asarray(world.mj_model.body_pos)
        rgba = jnp.asarray(world.mj_model.geom_rgba)
        colours = jnp.asarray(base.COLOUR_RGBA)[button_colours(jax.random.fold_in(key, 1), variation)]
        for i in range(N_BUTTONS):
            body_pos = body_pos.at[world.body(f"button{i}")].set(pos[i])
            rgba = rgba.at[world.geom(f"button{i}_cap_g")].set(colours[i])
        info = Info(n=1 + variation % 3, button_pos=pos, progress=jnp.int32(0))
        return jnp.asarray(world.home_qpos), base.Episode(variation, body_pos, rgba, info)

    def expert(self, world, d, ep):
        """Per button: above it with the gripper closed, then straight down onto the cap, the
        fingertips aimed PRESS_DEPTH into it (past its travel: the cap bottoms out)."""
        q = base.top_down_quat(0.0)
        kfs = []
        for i in range(N_BUTTONS):
            top = ep.info.button_pos[i] + jnp.array([0.0, 0.0, CAP_Z + CAP_H])
            press = top + jnp.array([0.0, 0.0, FINGERTIP_BELOW_TCP - PRESS_DEPTH])
            kfs += [base.keypose(top + jnp.array([0.0, 0.0, 0.08]), q, 0.0, 1.0),
                    base.keypose(press, q, 0.0, 1.0)]
        return base.pad_keyframes(kfs, 2 * ep.info.n, self.max_keyframes), 2 * ep.info.n

    def pressed(self, world, d) -> jax.Array:
        """(3,) bool: which caps are pressed down now."""
        adr = jnp.array([world.joint_qadr(f"button{i}_press") for i in range(N_BUTTONS)])
        return d.qpos[adr] < -PRESS_THRESHOLD

    def update(self, world, d, ep):
        info = ep.info
        nxt = jnp.clip(info.progress, 0, N_BUTTONS - 1)
        advance = (info.progress < info.n) & self.pressed(world, d)[nxt]
        return ep._replace(info=info._replace(progress=info.progress + advance.astype(jnp.int32)))

    def success(self, world, d, ep):
        return ep.info.progress >= ep.info.n
