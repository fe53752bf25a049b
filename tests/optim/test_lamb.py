"""32-bit LAMB: a hand-computed step, a NumPy reference, convergence, jit/vmap, one compile."""

import jax
import jax.numpy as jnp
import numpy as np

from cpjax.optim import apply_updates, chain, clip_by_global_norm, lamb, lamb_8bit, warmup_cosine


def _tree():
    # Two leaves: one with norm 5, one all-zero (its trust ratio must fall back to 1).
    params = {"a": jnp.array([3.0, 4.0]), "b": jnp.array([0.0, 0.0])}
    grads = {"a": jnp.array([1.0, -2.0]), "b": jnp.array([0.5, 0.0])}
    return params, grads


def _numpy_lamb(params, grads_seq, lr, b1=0.9, b2=0.999, eps=1e-6, wd=0.0, decay=None):
    """The LAMB paper's Algorithm 2, element by element in float64, for comparison."""
    w = {k: np.asarray(v, np.float64) for k, v in params.items()}
    m = {k: np.zeros_like(v) for k, v in w.items()}
    v = {k: np.zeros_like(x) for k, x in w.items()}
    for t, g in enumerate(grads_seq, start=1):
        for k in w:
            gk = np.asarray(g[k], np.float64)
            m[k] = b1 * m[k] + (1 - b1) * gk
            v[k] = b2 * v[k] + (1 - b2) * gk**2
            r = (m[k] / (1 - b1**t)) / (np.sqrt(v[k] / (1 - b2**t)) + eps)
            u = r + (wd * w[k] if decay is None or decay[k] else 0.0)
            wn, un = np.linalg.norm(w[k]), np.linalg.norm(u)
            trust = wn / un if wn > 0 and un > 0 else 1.0
            w[k] = w[k] - lr * trust * u
    return w


def test_first_step_by_hand():
    # Step 1: bias correction makes m_hat = g and v_hat = g^2, so r = g / (|g| + eps).
    # Leaf a: r = (1/1.000001, -2/2.000001) = (0.999999, -0.9999995); u = r + 0.1 w
    #   = (1.299999, -0.5999995), ||u|| = 1.4317810, trust = 5 / 1.4317810 = 3.4921542,
    #   update = -0.01 * 3.4921542 * u = (-0.0453980, 0.0209529).
    # Leaf b: w = 0, so decay adds nothing and trust = 1: update = -0.01 * (0.5 / 0.500001, 0)
    #   = (-0.00999998, 0).
    # Tolerance 1e-5: 1 - 0.999 in float32 is off by 1.3e-5 relative, which moves sqrt(v_hat)
    # by ~6e-6; everything else is exact to float32.
    params, grads = _tree()
    opt = lamb(0.01, weight_decay=0.1)
    updates, state = opt.update(grads, opt.init(params), params)
    np.testing.assert_allclose(updates["a"], [-0.0453980, 0.0209529], rtol=1e-5)
    np.testing.assert_allclose(updates["b"], [-0.00999998, 0.0], rtol=1e-5, atol=1e-12)
    assert int(state.count) == 1
    # With leaf a masked out of decay, u = r and trust = 5 / ||r|| = 5 / sqrt(2) (to 1e-6):
    # update = -0.01 * 3.5355339 * (1, -1) = (-0.0353553, 0.0353553).
    masked = lamb(0.01, weight_decay=0.1, mask={"a": False, "b": True})
    upd_m, _ = masked.update(grads, masked.init(params), params)
    np.testing.assert_allclose(upd_m["a"], [-0.0353553, 0.0353553], rtol=1e-5)


def test_matches_numpy_reference_over_steps():
    # Five steps with changing gradients (moments, bias corrections and the trust ratio all
    # in play), a callable mask, against the float64 reference: float32 agreement ~1e-6.
    params, _ = _tree()
    rng = np.random.default_rng(0)
    grads_seq = [
        {k: jnp.asarray(rng.normal(size=2), jnp.float32) for k in params} for _ in range(5)
    ]
    opt = lamb(0.05, b1=0.8, b2=0.99, weight_decay=0.3, mask=lambda p: {"a": True, "b": False})
    state, p = opt.init(params), params
    step = jax.jit(opt.update)
    for g in grads_seq:
        u, state = step(g, state, p)
        p = apply_updates(p, u)
    ref = _numpy_lamb(
        params, grads_seq, 0.05, b1=0.8, b2=0.99, wd=0.3, decay={"a": True, "b": False}
    )
    for k in params:
        np.testing.assert_allclose(p[k], ref[k], rtol=1e-5, atol=1e-6)


def test_schedule_sees_the_step_count():
    # lr(count) with count = updates already applied: the first update uses lr(0) = 0.01 and
    # the second lr(1) = 0.02. With a zero-norm leaf (trust 1) and a constant sign gradient,
    # r = 1 - O(eps) on both steps, so the leaf moves by 0.01 then 0.02 (to the ~1e-5 float32
    # error of the bias corrections).
    params = {"b": jnp.zeros(1)}
    g = {"b": jnp.ones(1)}
    opt = lamb(lambda c: 0.01 * (c + 1.0))
    s = opt.init(params)
    u1, s = opt.update(g, s, params)
    u2, s = opt.update(g, s, params)
    np.testing.assert_allclose([float(u1["b"][0]), float(u2["b"][0])], [-0.01, -0.02], rtol=5e-5)


def _minimise(f, w0, opt, steps):
    def body(carry, _):
        w, s = carry
        loss, g = jax.value_and_grad(f)(w)
        u, s = opt.update(g, s, w)
        return (apply_updates(w, u), s), loss

    (w, _), losses = jax.jit(lambda w: jax.lax.scan(body, (w, opt.init(w)), None, length=steps))(w0)
    return w, losses


def test_converges_on_a_quadratic():
    # An ill-conditioned parabola (curvatures 0.1 .. 10) with minimum c. LAMB moves a leaf by
    # about lr * ||w|| a step, so with a constant lr it would circle c at that radius; the
    # cosine decay to 0 shrinks the radius, and 300 steps land within 1e-3 of c.
    c = jnp.array([1.0, -2.0, 3.0, 0.5])
    a = jnp.array([1.0, 10.0, 0.1, 3.0])
    w, losses = _minimise(
        lambda w: 0.5 * jnp.sum(a * (w - c) ** 2),
        jnp.full(4, 3.0),
        lamb(warmup_cosine(0.05, 10, 300)),
        300,
    )
    assert float(jnp.max(jnp.abs(w - c))) < 1e-3
    assert float(losses[-1]) < 1e-5 * float(losses[0])


def test_converges_on_rosenbrock():
    # Rosenbrock from the classic start (-1.2, 1): the curved valley y = x^2 down to (1, 1).
    # 2000 steps of warm-up + cosine (peak 0.05) reach the minimum to ~5e-4 (f ~ 2e-7); the
    # bounds leave room for float differences across machines.
    rb = lambda w: (1 - w[0]) ** 2 + 100 * (w[1] - w[0] ** 2) ** 2  # noqa: E731
    w, losses = _minimise(rb, jnp.array([-1.2, 1.0]), lamb(warmup_cosine(0.05, 50, 2000)), 2000)
    assert float(jnp.max(jnp.abs(w - 1.0))) < 5e-3
    assert float(losses[-1]) < 1e-5


def test_jits_vmaps_and_compiles_once():
    # An ensemble of 3 trees through vmap equals 3 separate updates (the trust ratio is per
    # member, not over the stacked leaf), for LAMB and 8-bit LAMB (its 8 KiB leaf is quantised).
    # The jitted step traces once: a second call with new values of the same shapes reuses it.
    rng = np.random.default_rng(1)
    stack = lambda n, shape: jnp.asarray(rng.normal(size=(n, *shape)), jnp.float32)  # noqa: E731
    params = {"w": stack(3, (64, 128)), "b": stack(3, (16,))}
    grads = {"w": stack(3, (64, 128)), "b": stack(3, (16,))}
    for opt in (lamb(0.01, weight_decay=0.01), lamb_8bit(0.01, weight_decay=0.01)):
        traces = []

        def step(g, s, p, opt=opt):
            traces.append(1)  # runs only while tracing
            return opt.update(g, s, p)

        vstep = jax.jit(jax.vmap(step))
        states = jax.vmap(opt.init)(params)
        u, states2 = vstep(grads, states, params)
        for i in range(3):
            pick = lambda t: jax.tree.map(lambda x: x[i], t)  # noqa: E731
            ui, _ = opt.update(pick(grads), opt.init(pick(params)), pick(params))
            for k in ui:
                np.testing.assert_allclose(u[k][i], ui[k], rtol=1e-5, atol=1e-7)
        vstep(jax.tree.map(lambda x: -x, grads), states2, params)
        assert len(traces) == 1 and vstep._cache_size() == 1


def test_chain_with_clipping():
    # Clipping to norm 1e-3 first: LAMB's update is invariant to the gradient's scale on the
    # first step (r = g / (|g| + eps)): with clipped entries of 4.4e-4 and 8.7e-4, eps = 1e-6
    # shifts r by under 0.3%, so chained and unchained steps agree to 1%, while the chained
    # state stores the clipped moments: m = 0.1 * g * 1e-3 / ||g||, ||g|| = sqrt(5.25).
    params, grads = _tree()
    opt = chain(clip_by_global_norm(1e-3), lamb(0.01))
    state = opt.init(params)
    u, state = opt.update(grads, state, params)
    u_plain, _ = lamb(0.01).update(grads, lamb(0.01).init(params), params)
    np.testing.assert_allclose(u["a"], u_plain["a"], rtol=1e-2)
    norm = np.sqrt(1 + 4 + 0.25)
    np.testing.assert_allclose(
        state[1].mu["a"], 0.1 * np.array([1.0, -2.0]) * 1e-3 / norm, rtol=1e-5
    )


def test_stacked_leaf_gets_a_trust_ratio_per_layer():
    # A [2, 3] leaf marked stacked must move exactly as two separate [3] leaves would: the
    # scan-stacked blocks of the networks keep their per-layer LAMB step sizes.
    rng = np.random.default_rng(0)
    w = jnp.asarray(rng.normal(size=(2, 3)), jnp.float32) * jnp.array([[1.0], [100.0]])
    g = jnp.asarray(rng.normal(size=(2, 3)), jnp.float32)
    opt = lamb(0.1, weight_decay=0.01, stacked={"w": True})
    up, _ = opt.update({"w": g}, opt.init({"w": w}), {"w": w})
    split = lamb(0.1, weight_decay=0.01)
    sp = {"l0": w[0], "l1": w[1]}
    ups, _ = split.update({"l0": g[0], "l1": g[1]}, split.init(sp), sp)
    np.testing.assert_allclose(up["w"], jnp.stack([ups["l0"], ups["l1"]]), rtol=1e-6)
    # Each layer moves by lr * ||w_l|| (the trust ratio's defining property), so the layer
    # with 100x the norm moves 100x as far.
    np.testing.assert_allclose(jnp.linalg.norm(up["w"], axis=1), 0.1 * jnp.linalg.norm(w, axis=1), rtol=1e-5)
