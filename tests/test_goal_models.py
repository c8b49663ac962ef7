"""The goal models' pieces without a dataset: point-cloud preparation and the transport targets,
"nothing changes" before training (zero-initialised residual head), and config checks."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from vla3d_jax.models.diffusion import goal, goal_clouds
from vla3d_jax.models.diffusion.point import POINT_DIFFUSION_DEBUG
from vla3d_jax.models.diffusion.unet import UNET_DEBUG
from vla3d_jax.models.diffusion.vae import VAEConfig

TEXT = goal.TextConfig(vocab_size=40, max_len=8, width=16, depth=1, num_heads=2)
CLOUDS = goal_clouds.CloudConfig(num_points=48)
POINT = goal.PointGoalConfig(
    net=dataclasses.replace(POINT_DIFFUSION_DEBUG, cond_dim=16), text=TEXT, clouds=CLOUDS,
    image_size=(16, 20),
)  # fmt: skip


def _cluster(rng, center, n, color):
    xyz = center + 0.02 * rng.standard_normal((n, 3))
    return np.concatenate([xyz, np.tile(color, (n, 1))], axis=-1).astype(np.float32)


def test_transport_sends_a_moved_block_to_where_it_went():
    """Red points that left A map onto the red points that appeared at B (not onto the grey ones
    nearer by), spread like the block rather than collapsed onto its centre."""
    rng = np.random.default_rng(0)
    red, grey = np.array([1.0, -1.0, -1.0]), np.array([0.0, 0.0, 0.0])
    moved = _cluster(rng, np.array([0.0, 0.0, 0.0]), 16, red)  # the block at A
    appeared = _cluster(rng, np.array([0.3, 0.2, 0.0]), 16, red)  # ... now at B
    distractor = _cluster(rng, np.array([0.05, 0.0, 0.0]), 16, grey)  # grey, next to A
    x = jnp.asarray(moved)[None]
    y = jnp.asarray(np.concatenate([appeared, distractor]))[None]
    out = np.asarray(goal_clouds.transport_targets(CLOUDS, x, jnp.ones((1, 16), bool), y,
                                                   jnp.ones((1, 32), bool)))[0]  # fmt: skip
    np.testing.assert_allclose(out[:, :3].mean(0), appeared[:, :3].mean(0), atol=0.02)
    np.testing.assert_allclose(out[:, 3:], np.tile(red, (16, 1)), atol=0.05)
    assert out[:, :3].std(0).mean() > 0.5 * appeared[:, :3].std(0).mean()


def test_training_pair_pins_pixels_the_goal_keeps():
    batch = POINT.fake_batch(jax.random.key(0), 2)
    batch["goal_depth"] = batch["depth"][:, 0]  # nothing moved
    batch["goal_rgb"] = batch["rgb"][:, 0]
    pair = jax.jit(lambda b, k: goal_clouds.training_pair(CLOUDS, b, k))(batch, jax.random.key(1))
    mask = np.asarray(pair["point_mask"])
    assert mask.any() and np.array_equal(np.asarray(pair["pinned"]), mask)
    np.testing.assert_array_equal(np.asarray(pair["target"])[mask], np.asarray(pair["start"])[mask])
    np.testing.assert_array_equal(np.asarray(pair["goal"]), np.asarray(pair["start"]))


def test_untrained_point_model_predicts_the_initial_cloud():
    model = POINT.create(nnx.Rngs(0))
    graphdef, state = nnx.split(model)
    batch = POINT.fake_batch(jax.random.key(2), 2)

    @jax.jit
    def run(state, batch, rng):
        m = nnx.merge(graphdef, state)
        cond, mask = m.text_condition(batch)
        loss, metrics = m.denoising_loss(batch, rng, cond, mask)
        return loss, m.sample(batch, rng, cond, mask, steps=3, guidance=2.0)

    loss, out = run(state, batch, jax.random.key(3))
    assert np.isfinite(float(loss))
    np.testing.assert_allclose(out["cloud"], out["start_cloud"], atol=1e-6)
    assert out["cloud"].shape == (2, CLOUDS.num_points, 6) and out["point_mask"].any()


def test_goal_configs_check_their_parts():
    vae = VAEConfig(block_out_channels=(16,), layers_per_block=1, norm_groups=8, image_size=16)
    unet = dataclasses.replace(UNET_DEBUG, cross_attention_dim=16)
    with pytest.raises(ValueError, match="text.width"):
        goal.RGBDGoalConfig(vae=vae, unet=dataclasses.replace(unet, cross_attention_dim=32),
                            text=TEXT, image_size=(16, 16))  # fmt: skip
    with pytest.raises(ValueError, match="multiples"):
        goal.RGBDGoalConfig(vae=vae, unet=unet, text=TEXT, image_size=(15, 16))
    with pytest.raises(ValueError, match="prediction_type"):
        goal.GoalDiffusion(prediction_type="x0")
    with pytest.raises(ValueError, match="num_points"):
        dataclasses.replace(POINT, clouds=goal_clouds.CloudConfig(num_points=10_000))
    with pytest.raises(ValueError, match="bounds_lo < bounds_hi"):
        goal_clouds.CloudConfig(bounds_lo=(0.5, 0.0, 0.0), bounds_hi=(0.0, 1.0, 1.0))
    text = goal.TextConditioner(TEXT, rngs=nnx.Rngs(0))
    with pytest.raises(ValueError, match="L <= 8"):
        text(jnp.zeros((1, 9), jnp.int32), jnp.ones((1, 9), bool))
