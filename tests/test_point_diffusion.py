"""The point-cloud diffusion transformer: shapes, equivariance, masks, data, training, sampling."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import nnx

from vla3d_jax.models.diffusion import point, samplers
from vla3d_jax.testing import assert_lowers

# The head is randomly initialised (not zero) so that outputs carry the inputs' structure.
TINY = dataclasses.replace(point.POINT_DIFFUSION_DEBUG, zero_init_output=False)


@functools.cache
def _init(seed=0):
    """TINY's (graphdef, params), initialised under jit (eager init runs op by op, slowly)."""
    graphdef, _ = nnx.split(nnx.eval_shape(lambda: TINY.create(nnx.Rngs(seed))))
    return graphdef, jax.jit(lambda: nnx.state(TINY.create(nnx.Rngs(seed))))()


@functools.cache
def _model(cfg=TINY):
    """The forward of TINY's parameters under `cfg` (which may change static fields only),
    jitted, as forward(x_t, t, start, cond, cond_mask, ...)."""
    graphdef, _ = nnx.split(nnx.eval_shape(lambda: cfg.create(nnx.Rngs(0))))
    jitted = jax.jit(lambda state, *args: nnx.merge(graphdef, state)(*args))

    def forward(x_t, t, start, cond, cond_mask, null_cond=None, point_mask=None):
        b, n = x_t.shape[:2]  # the masks always given, so that one compile serves every call
        null_cond = jnp.zeros((b,), bool) if null_cond is None else null_cond
        point_mask = jnp.ones((b, n), bool) if point_mask is None else point_mask
        return jitted(_init()[1], x_t, t, start, cond, cond_mask, null_cond, point_mask)

    return forward


def _batch(seed, b, n, cfg=TINY):
    """A train batch of `cfg.inputs_spec` from numpy (no per-shape PRNG compiles)."""
    rng = np.random.default_rng(seed)
    spec = cfg.inputs_spec(b, n)
    return {
        k: jnp.ones(v.shape, bool)
        if v.dtype == bool
        else jnp.asarray(rng.uniform(-1, 1, v.shape), v.dtype)
        for k, v in spec.items()
    }


def _call_args(seed, b, n):
    batch = _batch(seed, b, n)
    x_t = np.random.default_rng(seed + 1000).normal(size=(b, n, TINY.out_channels))
    t = jnp.arange(b) * 97 % TINY.num_train_steps
    return jnp.asarray(x_t, jnp.float32), t, batch


def test_fake_inputs_follow_inputs_spec():
    cfg = point.POINT_DIFFUSION_DEBUG
    fake = cfg.fake_inputs(jax.random.key(0), 3)
    spec = cfg.inputs_spec(3)
    assert {k: (v.shape, v.dtype) for k, v in fake.items()} == {
        k: (v.shape, v.dtype) for k, v in spec.items()
    }
    assert spec["start"].shape == (3, cfg.num_points, 6)
    assert float(jnp.abs(fake["goal"]).max()) <= 1.0 and bool(fake["cond_mask"].all())


def test_full_size_shapes_from_abstract_model():
    cfg = point.POINT_DIFFUSION
    assert (cfg.width, cfg.depth, cfg.num_heads) == (512, 12, 8)
    assert (cfg.in_channels, cfg.out_channels, cfg.num_train_steps) == (12, 6, 1024)
    assert (cfg.schedule, cfg.sample_steps, cfg.guidance_scale) == ("cosine", 64, 2.0)
    model = nnx.eval_shape(lambda: cfg.create(nnx.Rngs(0)))
    assert model.input_proj.kernel.shape == (12, 512)
    assert model.output_proj.kernel.shape == (512, 6)
    assert model.cond_proj.kernel.shape == (cfg.cond_dim, 512)
    assert len(model.blocks) == 12 and model.blocks[0].mlp.fc1.kernel.shape == (512, 2048)
    params = nnx.state(model, nnx.Param)
    assert {leaf.dtype for leaf in jax.tree.leaves(params)} == {jnp.dtype(jnp.float32)}
    n_params = sum(leaf.size for leaf in jax.tree.leaves(params))
    assert 38e6 < n_params < 41e6  # 12 blocks of 12 * 512^2 plus embeddings
    graphdef, state = nnx.split(model)
    spec = cfg.inputs_spec(batch_size=2)
    assert spec["start"].shape == (2, 2048, 6) and spec["cond"].shape == (2, 77, 768)
    loss = jax.eval_shape(
        lambda s, b, r: point.train_loss(nnx.merge(graphdef, s), b, r)[0],
        state,
        spec,
        jax.eval_shape(lambda: jax.random.key(0)),
    )
    assert loss.shape == () and loss.dtype == jnp.float32


def test_bfloat16_compute_keeps_float32_params_loss_and_output():
    cfg = dataclasses.replace(TINY, dtype="bfloat16")
    graphdef, state = nnx.split(nnx.eval_shape(lambda: cfg.create(nnx.Rngs(0))))
    assert {leaf.dtype for leaf in jax.tree.leaves(state)} == {jnp.dtype(jnp.float32)}
    spec = cfg.inputs_spec(2, 16)
    rng = jax.eval_shape(lambda: jax.random.key(0))
    loss, metrics = jax.eval_shape(
        lambda s, b, r: point.train_loss(nnx.merge(graphdef, s), b, r), state, spec, rng
    )
    assert loss.dtype == jnp.float32 and metrics["prediction_rms"].dtype == jnp.float32
    with pytest.raises(ValueError, match="dtype='float64' must be"):
        dataclasses.replace(TINY, dtype="float64")


def test_output_is_permutation_equivariant_over_points():
    model = _model()
    x_t, t, batch = _call_args(1, 2, 24)
    out = model(x_t, t, batch["start"], batch["cond"], batch["cond_mask"])
    perm = np.random.default_rng(2).permutation(24)
    out_p = model(x_t[:, perm], t, batch["start"][:, perm], batch["cond"], batch["cond_mask"])
    np.testing.assert_allclose(out_p, out[:, perm], atol=1e-5)
    assert float(jnp.std(out)) > 0.05  # a real, input-dependent output


def test_runs_at_training_and_sampling_point_counts():
    forward = _model(dataclasses.replace(TINY, query_chunk=1024))
    for n in (2048, 8192):
        x_t, t, batch = _call_args(3, 1, n)
        out = forward(x_t, t, batch["start"], batch["cond"], batch["cond_mask"])
        assert out.shape == (1, n, 6) and bool(jnp.all(jnp.isfinite(out)))


def test_chunked_attention_equals_full_attention():
    model = _model()
    chunked = _model(dataclasses.replace(TINY, query_chunk=16))
    x_t, t, batch = _call_args(4, 2, 24)  # 29 tokens: a padded chunk
    args = (x_t, t, batch["start"], batch["cond"], batch["cond_mask"])
    np.testing.assert_allclose(chunked(*args), model(*args), atol=1e-5)


def test_masks_hide_what_they_mask():
    model = _model()
    x_t, t, batch = _call_args(5, 2, 24)
    start, cond, cond_mask = batch["start"], batch["cond"], batch["cond_mask"]
    other_cond = np.random.default_rng(50).normal(size=cond.shape)  # a shift would be normed away
    base = model(x_t, t, start, cond, cond_mask)
    assert float(jnp.abs(model(x_t, t, start, other_cond, cond_mask) - base).max()) > 1e-3
    # The null token replaces the conditioning: its content no longer matters.
    null = jnp.ones((2,), bool)
    a = model(x_t, t, start, cond, cond_mask, null_cond=null)
    np.testing.assert_allclose(model(x_t, t, start, other_cond, cond_mask, null_cond=null), a)
    assert float(jnp.abs(a - base).max()) > 1e-3
    # Masked conditioning tokens and padding points are invisible to the rest.
    cm = cond_mask.at[:, 2:].set(False)
    np.testing.assert_allclose(
        model(x_t, t, start, cond.at[:, 2:].set(9.0), cm), model(x_t, t, start, cond, cm), atol=1e-6
    )
    pm = jnp.ones((2, 24), bool).at[:, 10:].set(False)
    moved = start.at[:, 10:].set(5.0)
    out_a = model(x_t, t, start, cond, cond_mask, point_mask=pm)
    out_b = model(x_t, t, moved, cond, cond_mask, point_mask=pm)
    np.testing.assert_allclose(out_a[:, :10], out_b[:, :10], atol=1e-6)


def test_rejects_bad_shapes_and_config():
    model = nnx.merge(*_init())
    x_t, t, batch = _call_args(6, 2, 8)
    with pytest.raises(ValueError, match="start"):
        model(x_t, t, batch["start"][:, :5], batch["cond"], batch["cond_mask"])
    with pytest.raises(ValueError, match="cond must have shape"):
        model(x_t, t, batch["start"], batch["cond"][..., :3], batch["cond_mask"])
    with pytest.raises(ValueError, match="num_heads=3 must be a divisor of width=32"):
        dataclasses.replace(TINY, num_heads=3)
    with pytest.raises(ValueError, match="in_channels=6 must be 2 \\* out_channels = 12"):
        dataclasses.replace(TINY, in_channels=6)
    with pytest.raises(KeyError, match="cond_mask"):
        point.train_loss(model, {k: batch[k] for k in ("start", "goal", "cond")}, jax.random.key(0))


def test_prepare_pair_normalises_over_union_and_shares_indices():
    rng = np.random.default_rng(0)
    n = 50
    start = rng.normal(size=(2, n, 3)).astype(np.float32)
    offset = np.array([3.0, 0.0, 0.0], np.float32)
    goal = start + offset  # point i of the goal is point i of the start, moved
    rgb = rng.uniform(size=(2, n, 3)).astype(np.float32)
    valid = np.ones((2, n), bool)
    valid[1, 20:] = False  # the second pair has only 20 points
    out = point.prepare_pair(start, rgb, valid, goal, rgb, valid, jax.random.key(7), 32)
    assert out["start"].shape == (2, 32, 6) and out["point_mask"].shape == (2, 32)
    np.testing.assert_array_equal(out["count"], [32, 20])
    np.testing.assert_array_equal(out["point_mask"][1], np.arange(32) < 20)
    # Same indices: every goal point is its start point moved by offset / scale.
    shift = (out["goal"][..., :3] - out["start"][..., :3]) * out["scale"][:, None, None]
    np.testing.assert_allclose(shift, np.broadcast_to(offset, shift.shape), atol=1e-4)
    np.testing.assert_allclose(out["goal"][..., 3:], out["start"][..., 3:])
    # Unit sphere over start and goal together, and no repeated picks among real slots.
    xyz = jnp.concatenate([out["start"][0, :, :3], out["goal"][0, :, :3]])
    assert float(jnp.linalg.norm(xyz, axis=-1).max()) <= 1.0 + 1e-5
    assert len({tuple(p) for p in np.asarray(out["start"][1, :20, :3]).round(5)}) == 20
    assert float(out["start"][..., 3:].min()) >= -1.0 and float(out["start"][..., 3:].max()) <= 1.0
    points, colours = point.to_world(out["goal"], out["center"], out["scale"])
    picked = np.asarray(points[0])
    dists = np.linalg.norm(picked[:, None] - goal[0][None], axis=-1).min(axis=1)
    assert dists.max() < 1e-4  # back in world coordinates, on original goal points
    assert float(colours.min()) >= 0.0 and float(colours.max()) <= 1.0


def _step_fn(graphdef, tx):
    def step(params, opt_state, batch, rng):
        def loss_fn(p):
            return point.train_loss(nnx.merge(graphdef, p), batch, rng)

        (loss, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(params)
        updates, opt_state = tx.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, metrics

    return step


def test_optimiser_steps_reduce_loss_on_fixed_batch():
    graphdef, params = _init()
    batch = _batch(8, 4, 32)
    tx = optax.adam(3e-3)
    opt_state = tx.init(params)
    step = jax.jit(_step_fn(graphdef, tx))
    rng = jax.random.key(9)  # the same timesteps and noise every step: a fixed toy problem
    losses = []
    for _ in range(30):
        params, opt_state, metrics = step(params, opt_state, batch, rng)
        losses.append(float(metrics["loss"]))
    assert np.isfinite(losses).all()
    assert losses[-1] < 0.6 * losses[0], losses


def test_train_step_lowers_for_cpu_and_tpu():
    cfg = point.POINT_DIFFUSION_DEBUG
    graphdef, params = nnx.split(nnx.eval_shape(lambda: cfg.create(nnx.Rngs(0))))
    tx = optax.adam(1e-3)
    opt_state = jax.eval_shape(tx.init, params)
    spec = cfg.inputs_spec(batch_size=2)
    rng = jax.eval_shape(lambda: jax.random.key(0))
    assert_lowers(_step_fn(graphdef, tx), params, opt_state, spec, rng)


def _sample_fn(graphdef, sampler=None, scale=None):
    def run(params, start, cond, cond_mask, rng, scale=scale):
        model = nnx.merge(graphdef, params)
        return point.sample(
            model, start, cond, cond_mask, rng, guidance_scale=scale, sampler=sampler
        )

    return run


@pytest.mark.parametrize("kind", ["ddim", "ddpm"])
def test_sampling_lowers_for_cpu_and_tpu(kind):
    cfg = TINY
    graphdef, params = nnx.split(nnx.eval_shape(lambda: cfg.create(nnx.Rngs(0))))
    sampler = samplers.SamplerConfig(kind=kind, num_steps=4, clip_x0=1.0)
    spec = cfg.inputs_spec(batch_size=2, num_points=40)
    rng = jax.eval_shape(lambda: jax.random.key(0))
    assert_lowers(
        _sample_fn(graphdef, sampler), params, spec["start"], spec["cond"], spec["cond_mask"], rng
    )


def test_sample_guidance_and_determinism():
    graphdef, params = _init()
    batch = _batch(10, 2, 24)
    args = (params, batch["start"], batch["cond"], batch["cond_mask"], jax.random.key(11))
    run = jax.jit(_sample_fn(graphdef))  # config defaults: DDIM, 8 steps, clip to [-1, 1]
    a, b = run(*args, jnp.float32(2.0)), run(*args, jnp.float32(2.0))
    c = run(*args, jnp.float32(1.0))  # a traced scale of 1 still runs both branches
    assert a.shape == (2, 24, 6) and float(jnp.abs(a).max()) <= 1.0 + 1e-5  # clipped x0
    np.testing.assert_array_equal(a, b)
    assert float(jnp.abs(a - c).max()) > 1e-3
