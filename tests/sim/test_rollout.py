"""Batched rollouts: the vmapped path that accelerators run gives what the CPU's loop gives.

On the CPU `rollout.batched` loops over environments with `lax.map`; on a GPU it vmaps them.
The rest of the suite only ever runs the loop, so this test forces vmap on a small scene (two
environments of push_buttons, physics and executor only, no cameras) and compares each
environment's recorded demo with the loop's. The two programs batch the same arithmetic
differently (XLA may fuse and reassociate a vmapped op otherwise), so positions agree to
float32 rounding, and every discrete outcome exactly.
"""

import jax
import jax.numpy as jnp
import numpy as np

from cpjax.sim import control, rollout
from cpjax.sim.config import SimConfig
from cpjax.sim.tasks import get_task

CFG = SimConfig(control=control.ControlConfig(record_every=0), render=False, record_wrist=False)


def test_vmapped_rollouts_match_the_loop():
    task = get_task("push_buttons")
    world = task.world()
    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(5), i))(jnp.arange(2))
    variations = jnp.array([0, task.n_variations - 1], jnp.int32)
    one = lambda k, v: rollout.demo(world, task, k, v, CFG)  # noqa: E731
    looped = jax.jit(rollout.batched(one, vectorise=False))(keys, variations)
    mapped = jax.jit(rollout.batched(one, vectorise=True))(keys, variations)
    for f in ("n_keyframes", "success", "failed", "reason", "variation"):
        np.testing.assert_array_equal(getattr(mapped, f), getattr(looped, f), err_msg=f)
    assert bool(np.all(looped.success))  # the expert's episodes, which succeed
    # The proprioception before each keyframe (gripper, fingers, index, the hand's pose) and
    # the expert's keyposes, which it computes from the sampled scene.
    np.testing.assert_allclose(mapped.obs.proprio, looped.obs.proprio, atol=1e-4)
    np.testing.assert_allclose(mapped.action, looped.action, atol=1e-5)
