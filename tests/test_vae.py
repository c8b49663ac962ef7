"""The RGB-D KL autoencoder: preset shapes (abstract), RGB-D round trip, depth normalisation,
a few training steps, config / input errors, and that the loss + gradient lowers for CPU and TPU."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import nnx

from vla3d_jax.models.diffusion.vae import (
    VAE_DEBUG,
    VAE_SD,
    VAEConfig,
    VAELossConfig,
    denormalize_depth,
    depth_to_image,
    normalize_depth,
    rgb_to_unit,
    vae_loss,
)
from vla3d_jax.testing import assert_lowers

# Concrete (compiled) tests use a 2-block, 16-pixel autoencoder: CPU compiles stay short.
TINY = VAEConfig(block_out_channels=(16, 32), layers_per_block=1, norm_groups=8, image_size=16)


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
    return nnx.eval_shape(lambda: cfg.create(nnx.Rngs(0)))


@pytest.mark.parametrize("cfg", [VAE_DEBUG, VAE_SD], ids=["debug", "sd"])
def test_preset_shapes(cfg):
    graphdef, state = nnx.split(_abstract(cfg))
    spec = cfg.inputs_spec(batch_size=2)
    encode = lambda s, rgb, depth: nnx.merge(graphdef, s).encode_rgbd(rgb, depth)  # noqa: E731
    lat = jax.eval_shape(encode, state, spec["rgb"], spec["depth"])
    s = cfg.image_size // 8
    assert lat.shape == (2, s, s, 2 * cfg.latent_channels) and lat.dtype == jnp.float32
    rgb, depth = jax.eval_shape(lambda s, z: nnx.merge(graphdef, s).decode_rgbd(z), state, lat)
    assert rgb.shape == spec["rgb"].shape and depth.shape == spec["depth"].shape


def test_sd_preset_has_the_sd_autoencoder_parameter_count():
    params = jax.tree.leaves(nnx.state(_abstract(VAE_SD), nnx.Param))
    assert sum(int(np.prod(p.shape)) for p in params) == 83_653_863  # diffusers' SD AutoencoderKL
    assert all(p.dtype == jnp.float32 for p in params)


def test_rgbd_round_trip_shapes_and_ranges():
    cfg = TINY
    graphdef, state = _numpy_init(cfg)
    inputs = cfg.fake_inputs(jax.random.key(1), batch_size=2)

    @jax.jit
    def run(state, rgb, depth):
        model = nnx.merge(graphdef, state)
        mode = model.encode_rgbd(rgb, depth)
        sampled = model.encode_rgbd(rgb, depth, rng=jax.random.key(2))
        images = jnp.concatenate([rgb_to_unit(rgb), depth_to_image(depth, cfg)])
        return mode, sampled, model.encode(images).mean, model.decode_rgbd(mode)

    mode, sampled, means, (rgb, depth) = run(state, **inputs)
    mean_rgb, mean_depth = np.split(np.asarray(means), 2)
    assert mode.shape == sampled.shape == (2, 8, 8, 8)
    assert not np.allclose(mode, sampled)
    # the latents are the scaled posterior means, RGB first, then depth
    np.testing.assert_allclose(mode[..., :4], mean_rgb * cfg.scaling_factor, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(mode[..., 4:], mean_depth * cfg.scaling_factor, rtol=1e-5, atol=1e-6)
    assert rgb.shape == (2, 16, 16, 3) and depth.shape == (2, 16, 16)
    assert float(rgb.min()) >= 0 and float(rgb.max()) <= 1
    assert float(depth.min()) >= cfg.depth_near and float(depth.max()) <= cfg.depth_far


def test_bad_inputs_raise_clear_errors():
    graphdef, state = nnx.split(_abstract(VAE_DEBUG))
    spec = VAE_DEBUG.inputs_spec(batch_size=1)

    def shape_of(method, *args):
        fn = lambda s, *a: getattr(nnx.merge(graphdef, s), method)(*a)  # noqa: E731
        return jax.eval_shape(fn, state, *args)

    short = jax.ShapeDtypeStruct((1, 16, 32), jnp.float32)
    with pytest.raises(ValueError, match=r"depth \[B, H, W\]"):
        shape_of("encode_rgbd", spec["rgb"], short)
    with pytest.raises(ValueError, match="multiples of 8"):
        shape_of("encode", jax.ShapeDtypeStruct((1, 12, 12, 3), jnp.float32))
    with pytest.raises(ValueError, match=r"latents must be \[B, h, w, 8\]"):
        shape_of("decode_rgbd", jax.ShapeDtypeStruct((1, 4, 4, 4), jnp.float32))


def test_depth_normalisation_inverse_and_no_return():
    near, far = 0.2, 2.2
    d = jnp.array([0.2, 0.7, 1.2, 2.2, 0.05, 5.0, jnp.inf, jnp.nan, 0.0, -1.0])
    x, valid = normalize_depth(d, near, far)
    np.testing.assert_allclose(x[:4], [-1.0, -0.5, 0.0, 1.0], atol=1e-6)
    np.testing.assert_allclose(denormalize_depth(x[:4], near, far), d[:4], atol=1e-6)
    np.testing.assert_allclose(x[4:6], [-1.0, 1.0])  # clipped to the range
    np.testing.assert_array_equal(x[6:], 1.0)  # no return: the far plane, not zero (mid-range)
    np.testing.assert_array_equal(valid, [True] * 6 + [False] * 4)
    np.testing.assert_allclose(denormalize_depth(jnp.array([-3.0, 3.0]), near, far), [near, far])


def _toy_images() -> jax.Array:
    """Four fixed 16x16 images in [-1, 1]: gradients, stripes, a disc, and a depth map."""
    v, u = jnp.meshgrid(jnp.linspace(-1, 1, 16), jnp.linspace(-1, 1, 16), indexing="ij")
    grad = jnp.stack([u, v, -u], -1)
    stripes = jnp.repeat(jnp.sign(jnp.sin(4 * u))[..., None], 3, -1)
    disc = jnp.stack([jnp.where(u**2 + v**2 < 0.4, 0.8, -0.6)] * 3, -1)
    depth = depth_to_image(jnp.where(v > 0.5, jnp.inf, 1.0 + 0.5 * u)[None], TINY)[0]
    return jnp.stack([grad, stripes, disc, depth])


def test_a_few_optimiser_steps_reduce_the_reconstruction_loss():
    graphdef, params = _numpy_init(TINY)
    opt = optax.adam(2e-3)
    images = _toy_images()

    @jax.jit
    def step(params, opt_state, rng):
        def loss_fn(p):
            return vae_loss(nnx.merge(graphdef, p), images, rng)

        (_, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(params)
        updates, opt_state = opt.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, metrics

    opt_state = opt.init(params)
    history = []
    for i in range(12):
        params, opt_state, metrics = step(params, opt_state, jax.random.key(i))
        history.append({k: float(v) for k, v in metrics.items()})
    assert all(np.isfinite(list(h.values())).all() for h in history)
    assert history[-1]["recon"] < 0.6 * history[0]["recon"], [h["recon"] for h in history]
    assert history[-1]["psnr"] > history[0]["psnr"] + 2.0


def test_vae_loss_metrics():
    graphdef, state = _numpy_init(TINY)
    images, rng = _toy_images(), jax.random.key(0)

    @jax.jit
    def run(state):
        model = nnx.merge(graphdef, state)
        out = [vae_loss(model, images, rng, VAELossConfig(recon="l2", kl_weight=w)) for w in (0, 1)]
        return out, model(images, rng)[0]

    ((loss, m), (loss_kl, _)), recon = run(state)
    np.testing.assert_allclose(loss, m["recon"])
    mse01 = jnp.mean(jnp.square(jnp.clip(recon, -1, 1) - images), axis=(1, 2, 3)) / 4
    np.testing.assert_allclose(m["psnr"], jnp.mean(-10 * jnp.log10(mse01)), rtol=1e-5)
    np.testing.assert_allclose(m["recon"], jnp.mean(jnp.square(recon - images)), rtol=1e-5)
    assert float(m["kl"]) > 0
    np.testing.assert_allclose(loss_kl - loss, m["kl"] / images[0].size, rtol=1e-4)


def test_vae_loss_and_grad_lower_for_cpu_and_tpu():
    cfg = dataclasses.replace(VAE_DEBUG, dtype="bfloat16")
    graphdef, params = nnx.split(_abstract(cfg))

    def loss_and_grad(params, images, rng):
        loss_fn = lambda p: vae_loss(nnx.merge(graphdef, p), images, rng)  # noqa: E731
        return jax.value_and_grad(loss_fn, has_aux=True)(params)

    images = jax.ShapeDtypeStruct((2, 32, 32, 3), jnp.float32)
    assert_lowers(loss_and_grad, params, images, jax.random.key(0))


def test_config_errors_name_the_field():
    with pytest.raises(ValueError, match="norm_groups=8 must divide every width"):
        VAEConfig(block_out_channels=(32, 36), norm_groups=8)
    with pytest.raises(ValueError, match="image_size=36"):
        VAEConfig(image_size=36)
    with pytest.raises(ValueError, match="depth_near < depth_far"):
        VAEConfig(depth_near=2.0, depth_far=1.0)
    with pytest.raises(ValueError, match="recon"):
        VAELossConfig(recon="lpips")
    with pytest.raises(ValueError, match="VAEConfig.dtype='float33'"):
        VAEConfig(dtype="float33")
