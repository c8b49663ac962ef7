"""The latent UNet: preset shapes (abstract), output shape, the conditioning key mask, the
InstructPix2Pix conditioning dropout, config / input errors, and lowering for CPU and TPU."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from vla3d_jax.models.diffusion.unet import (
    UNET_DEBUG,
    UNET_SD1,
    UNET_SD2,
    UNetConfig,
    sample_dropout,
    timestep_embedding,
)
from vla3d_jax.testing import assert_lowers


def _numpy_init(cfg, seed: int = 0):
    """(graphdef, params) with LeCun-normal kernels drawn by NumPy: eager `create` compiles one
    small XLA program per parameter shape, which costs tens of seconds on a busy CPU."""
    graphdef, state = nnx.split(nnx.eval_shape(lambda: cfg.create(nnx.Rngs(0))))
    rng = np.random.default_rng(seed)

    flat = dict(nnx.to_flat_state(state))
    for path, var in flat.items():
        shape, leaf = var.shape, path[-1]
        value = np.zeros(shape) if leaf != "scale" else np.ones(shape)
        if leaf == "kernel":
            value = rng.standard_normal(shape) / np.sqrt(np.prod(shape[:-1]))
        flat[path] = var.replace(jnp.asarray(value, var.dtype))
    return graphdef, nnx.from_flat_state(flat)


def _abstract(cfg):
    return nnx.split(nnx.eval_shape(lambda: cfg.create(nnx.Rngs(0))))


def _n_params(state) -> int:
    return sum(int(np.prod(p.shape)) for p in jax.tree.leaves(state))


@pytest.mark.parametrize("cfg", [UNET_DEBUG, UNET_SD1, UNET_SD2], ids=["debug", "sd1", "sd2"])
def test_preset_shapes(cfg):
    graphdef, state = _abstract(cfg)
    spec = cfg.inputs_spec(batch_size=2)
    out = jax.eval_shape(lambda s, kw: nnx.merge(graphdef, s)(**kw), state, spec)
    s = cfg.sample_size
    assert out.shape == (2, s, s, cfg.out_channels) and out.dtype == jnp.float32
    assert spec["x_t"].shape[-1] == 16 and out.shape[-1] == 8


def test_sd_sized_presets_have_the_sd_unet_parameter_counts():
    # diffusers' UNet2DConditionModel: SD 1.x 859,520,964 and SD 2.x 865,910,724 parameters.
    for cfg, count in ((UNET_SD1, 859_520_964), (UNET_SD2, 865_910_724)):
        plain = dataclasses.replace(
            cfg, in_channels=4, out_channels=4, cond_image_channels=0, null_text="zeros"
        )
        assert _n_params(_abstract(plain)[1]) == count
        # ours: 12 more input channels, 4 more outputs (+ bias), and the learned null token
        extra = 12 * 320 * 9 + 4 * 320 * 9 + 4 + cfg.cross_attention_dim
        assert _n_params(_abstract(cfg)[1]) == count + extra


@pytest.fixture(scope="module")
def debug_unet():
    """(graphdef, params, jitted apply(params, inputs, drop_text, drop_image), inputs)."""
    model = nnx.merge(*_numpy_init(UNET_DEBUG))
    # A null token unlike a zero token, so the test sees it is the one used.
    model.null_text_embedding[...] = jnp.ones_like(model.null_text_embedding[...])
    graphdef, params = nnx.split(model)

    @jax.jit
    def apply(params, inputs, drop_text, drop_image):
        m = nnx.merge(graphdef, params)
        return m(**inputs, drop_text=drop_text, drop_image=drop_image)

    inputs = UNET_DEBUG.fake_inputs(jax.random.key(1), batch_size=3)
    return graphdef, params, apply, inputs


def test_output_shape_and_conditioning_mask(debug_unet):
    _, params, apply, inputs = debug_unet
    no = jnp.zeros(3, bool)
    out = apply(params, inputs, no, no)
    assert out.shape == (3, 8, 8, 8) and bool(jnp.isfinite(out).all())
    mask = inputs["cond_mask"]
    assert bool((~mask).any()), "the fake mask must hide some tokens for this test"
    # rewriting the masked tokens changes nothing ...
    noise = 100.0 * jax.random.normal(jax.random.key(2), inputs["cond"].shape)
    masked = dict(inputs, cond=jnp.where(mask[..., None], inputs["cond"], noise))
    np.testing.assert_allclose(apply(params, masked, no, no), out, rtol=1e-6, atol=1e-6)
    # ... rewriting a valid one does
    valid = dict(inputs, cond=inputs["cond"].at[:, 0].add(1.0))
    assert float(jnp.abs(apply(params, valid, no, no) - out).max()) > 1e-3


def test_text_and_image_dropout(debug_unet):
    graphdef, params, apply, inputs = debug_unet
    no, drop = jnp.zeros(3, bool), jnp.array([True, False, False])
    out = apply(params, inputs, no, no)
    # dropped text == the null conditioning, for that example only
    null, null_mask = nnx.merge(graphdef, params).null_cond(3, UNET_DEBUG.cond_len)
    np.testing.assert_allclose(null[:, 0], 1.0)
    as_null = dict(inputs, cond=null, cond_mask=null_mask)
    text = apply(params, inputs, drop, no)
    np.testing.assert_allclose(text[0], apply(params, as_null, no, no)[0], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(text[1:], out[1:], rtol=1e-6, atol=1e-6)
    assert float(jnp.abs(text[0] - out[0]).max()) > 1e-3
    # dropped image == zero initial-scene latents (the last 8 input channels)
    zeroed = dict(inputs, x_t=inputs["x_t"].at[..., 8:].set(0.0))
    image = apply(params, inputs, no, drop)
    np.testing.assert_allclose(image[0], apply(params, zeroed, no, no)[0], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(image[1:], out[1:], rtol=1e-6, atol=1e-6)
    assert float(jnp.abs(image[0] - out[0]).max()) > 1e-3


def test_rng_dropout_follows_instruct_pix2pix_rates():
    p = 0.05
    text, image = sample_dropout(jax.random.key(0), 200_000, p)
    text, image = np.asarray(text), np.asarray(image)
    for case, want in (
        ((True, False), p),
        ((True, True), p),
        ((False, True), p),
        ((False, False), 1 - 3 * p),
    ):
        got = np.mean((text == case[0]) & (image == case[1]))
        assert abs(got - want) < 0.003, (case, got)


def test_rng_dropout_is_the_sampled_flags(debug_unet):
    _, params, apply, inputs = debug_unet
    cfg = dataclasses.replace(UNET_DEBUG, cond_dropout=1 / 3)
    graphdef, _ = _abstract(cfg)  # same parameters, more dropout
    rng = jax.random.key(3)

    def with_rng(params):
        return nnx.merge(graphdef, params)(**inputs, rng=rng)

    drop_text, drop_image = sample_dropout(rng, 3, cfg.cond_dropout)
    np.testing.assert_allclose(
        jax.jit(with_rng)(params),
        apply(params, inputs, drop_text, drop_image),
        rtol=1e-6,
        atol=1e-6,
    )


def test_timestep_embedding_is_cos_then_sin():
    emb = timestep_embedding(jnp.array([0.0, 10.0]), 6)
    freqs = 10000.0 ** (-np.arange(3) / 3)
    want = np.concatenate([np.cos(10 * freqs), np.sin(10 * freqs)])
    np.testing.assert_allclose(emb[1], want, rtol=1e-5)
    np.testing.assert_allclose(emb[0], [1, 1, 1, 0, 0, 0])


def test_forward_lowers_for_cpu_and_tpu():
    cfg = dataclasses.replace(UNET_DEBUG, dtype="bfloat16")
    graphdef, params = _abstract(cfg)

    def forward(params, inputs, rng):
        return nnx.merge(graphdef, params)(**inputs, rng=rng)

    assert_lowers(forward, params, cfg.inputs_spec(batch_size=2), jax.random.key(0))


def test_config_and_input_errors():
    with pytest.raises(ValueError, match="in_channels=16 must be out_channels"):
        UNetConfig(cond_image_channels=4)
    with pytest.raises(ValueError, match="attention_heads needs one entry per block"):
        UNetConfig(attention_heads=(8, 8))
    with pytest.raises(ValueError, match="3 heads do not divide width 320"):
        UNetConfig(attention_heads=(3, 8, 8, 8))
    with pytest.raises(ValueError, match="cond_dropout"):
        UNetConfig(cond_dropout=0.5)
    with pytest.raises(ValueError, match="null_text"):
        UNetConfig(null_text="empty")
    with pytest.raises(ValueError, match="UNetConfig.dtype='bf16'"):
        UNetConfig(dtype="bf16")
    graphdef, state = _abstract(UNET_DEBUG)
    spec = UNET_DEBUG.inputs_spec(batch_size=2)

    def run(**changes):
        kw = dict(spec, **changes)
        return jax.eval_shape(lambda s, kw: nnx.merge(graphdef, s)(**kw), state, kw)

    f32 = jnp.float32
    with pytest.raises(ValueError, match="x_t must be"):
        run(x_t=jax.ShapeDtypeStruct((2, 8, 8, 12), f32))
    with pytest.raises(ValueError, match="t must be"):
        run(t=jax.ShapeDtypeStruct((3,), jnp.int32))
    with pytest.raises(ValueError, match="cond must be"):
        run(cond=jax.ShapeDtypeStruct((2, 8, 16), f32))
    with pytest.raises(ValueError, match="cond_mask must be"):
        run(cond_mask=jax.ShapeDtypeStruct((2, 7), bool))
    with pytest.raises(ValueError, match="drop_text / drop_image must be"):
        run(drop_image=jax.ShapeDtypeStruct((2, 1), bool))
