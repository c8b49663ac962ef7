"""The scene reconstruction head: its targets against a numpy reference, its loss beside the
token loss (which it leaves unchanged), gradients into the encoder, the 2D variant, config
checks and the pretraining run's config round trip (lowering for CPU and TPU: `test_vla`)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from vla3d_jax.models import vla
from vla3d_jax.models.encoder3d import Encoder3DConfig, SceneTokens
from vla3d_jax.models.scene_recon import SceneRecon, SceneReconConfig, cell_coordinates, targets

RECON = SceneReconConfig(weight=0.5, bins=4, width=16, num_heads=2)
B, LP, LA = 2, 12, 10


def _batch(cfg: vla.VLAConfig) -> dict:
    return cfg.fake_batch(jax.random.key(0), B, LP, LA)


def test_targets_match_a_numpy_reference():
    enc = Encoder3DConfig(num_points=64)  # bounds x, y in [-0.5, 0.5], z in [0, 1]
    rng = np.random.default_rng(0)
    points = rng.uniform(-0.7, 1.2, (3, 64, 3)).astype(np.float32)  # some outside the bounds
    colors = rng.uniform(0, 1, (3, 64, 3)).astype(np.float32)
    valid = rng.uniform(size=(3, 64)) < 0.8
    tokens = SceneTokens(
        jnp.zeros((3, 64, 8)), jnp.asarray(points), jnp.asarray(valid), jnp.zeros(3), colors
    )
    occupied, mean_color = targets(RECON, enc, tokens)
    lo, hi, bins = np.array([-0.5, -0.5, 0.0]), np.array([0.5, 0.5, 1.0]), RECON.bins
    want_count = np.zeros((3, bins**3))
    want_sum = np.zeros((3, bins**3, 3))
    for b in range(3):
        for n in range(64):
            rel = (points[b, n] - lo) / (hi - lo)
            if valid[b, n] and np.all((rel >= 0) & (rel < 1)):
                i, j, k = np.minimum((rel * bins).astype(int), bins - 1)
                want_count[b, (i * bins + j) * bins + k] += 1
                want_sum[b, (i * bins + j) * bins + k] += colors[b, n]
    np.testing.assert_array_equal(np.asarray(occupied), want_count > 0)
    want_color = want_sum / np.maximum(want_count, 1)[..., None]
    np.testing.assert_allclose(np.asarray(mean_color), want_color, rtol=1e-5, atol=1e-6)
    assert 0 < want_count.astype(bool).sum() < want_count.size  # the test sees both kinds


def test_cell_coordinates_cover_the_voxel_range():
    enc = Encoder3DConfig(num_points=64)
    coords = cell_coordinates(RECON, enc)
    assert coords.shape == (RECON.bins**3, 3)
    np.testing.assert_allclose(coords[0], [32.0, 32.0, 32.0])  # 256 voxel bins over 4 cells
    np.testing.assert_allclose(coords[-1], [224.0, 224.0, 224.0])
    enc2 = dataclasses.replace(enc, mode="2d", num_views=2, num_points=32)
    assert cell_coordinates(RECON, enc2).shape == (32, 3)  # the 2D token grid


@pytest.mark.parametrize("mode", ["3d", "2d"])
def test_loss_adds_to_an_unchanged_token_loss(mode):
    plain = vla.VLAConfig.debug(mode=mode)
    cfg = dataclasses.replace(plain, recon=RECON)
    batch = _batch(cfg)
    rng = jax.random.key(1)
    with_head = cfg.create(nnx.Rngs(0))
    assert with_head.recon is not None and plain.create(nnx.Rngs(0)).recon is None
    loss, metrics = vla.loss_fn(with_head, batch, rng)
    base_loss, base_metrics = vla.loss_fn(plain.create(nnx.Rngs(0)), batch, rng)
    # The head is built after the other parts: they start the same and see the same keys.
    np.testing.assert_allclose(float(metrics["token_loss"]), float(base_loss), rtol=1e-6)
    np.testing.assert_allclose(float(metrics["accuracy"]), float(base_metrics["accuracy"]))
    recon_loss = metrics["recon_occupancy"] + RECON.color_weight * metrics["recon_color"]
    np.testing.assert_allclose(float(loss), float(base_loss + RECON.weight * recon_loss), rtol=1e-5)
    assert float(metrics["recon_color"]) > 0
    if mode == "2d":
        assert float(metrics["recon_occupancy"]) == 0.0  # no depth: colour only
    else:
        assert float(metrics["recon_occupancy"]) > 0


def test_recon_gradient_reaches_the_encoder_and_qformer():
    cfg = dataclasses.replace(vla.VLAConfig.debug(), recon=RECON)
    model = cfg.create(nnx.Rngs(0))
    graphdef, params = nnx.split(model, nnx.Param)
    batch = _batch(cfg)

    def recon_only(params):
        m = nnx.merge(graphdef, params)
        tokens, scenes = m.scene_pass(batch)
        return m.recon.loss(scenes, tokens, batch["scene_valid"])[0]

    grads = nnx.to_pure_dict(jax.grad(recon_only)(params))
    for part in ("encoder", "qformer", "recon"):
        norm = sum(float(jnp.sum(g**2)) for g in jax.tree.leaves(grads[part]))
        assert norm > 0, part
    assert all(float(jnp.sum(g**2)) == 0 for g in jax.tree.leaves(grads["t5"]))


def test_head_computes_in_the_model_dtype():
    # The same weights in float32 and in bfloat16 compute: float32 outputs either way, close.
    enc = Encoder3DConfig(num_views=1, height=16, width=16, num_points=8, feature_dim=16)
    full = SceneRecon(RECON, enc, 24, rngs=nnx.Rngs(0))
    half = SceneRecon(RECON, enc, 24, rngs=nnx.Rngs(0), dtype="bfloat16")
    scenes = jax.random.normal(jax.random.key(1), (3, 5, 24))
    a, b = full(scenes), half(scenes)
    assert a.dtype == b.dtype == jnp.float32 and a.shape == (3, RECON.bins**3, 4)
    assert not np.array_equal(a, b)  # bfloat16 rounding shows
    np.testing.assert_allclose(b, a, atol=0.1)
    assert jax.tree.leaves(nnx.state(half, nnx.Param))[0].dtype == jnp.float32


def test_empty_scene_slots_do_not_count():
    cfg = dataclasses.replace(vla.VLAConfig.debug(), recon=RECON)
    model = cfg.create(nnx.Rngs(0))
    batch = _batch(cfg)
    tokens, scenes = model.scene_pass(batch)
    flat = scenes.reshape((-1,) + scenes.shape[2:])
    valid = jnp.asarray(batch["scene_valid"]).reshape(-1)
    assert not bool(valid.all())  # fake batches leave some slots empty
    loss, _ = model.recon.loss(flat, tokens, valid)
    ones = jnp.ones_like(valid)
    # Only the present scenes enter the mean: changing an empty slot's embedding changes nothing.
    moved = jnp.where(valid[:, None, None], flat, flat + 3.0)
    np.testing.assert_allclose(float(model.recon.loss(moved, tokens, valid)[0]), float(loss))
    assert float(model.recon.loss(moved, tokens, ones)[0]) != float(loss)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"weight": -1.0}, "weight must be finite and >= 0"),
        ({"weight": float("nan")}, "weight must be finite and >= 0"),
        ({"color_weight": -0.5}, "color_weight must be finite and >= 0"),
        ({"bins": 0}, "bins must be >= 1"),
        ({"width": 30, "num_heads": 4}, "width=30 must be a multiple of num_heads=4"),
    ],
)
def test_bad_config_is_a_clear_error(kwargs, match):
    with pytest.raises(ValueError, match=match):
        SceneReconConfig(**kwargs)


def test_pretrain_run_config_keeps_the_head():
    from vla3d_jax.train.pretrain import PretrainConfig, run_config

    stored = dataclasses.asdict(PretrainConfig(recon=RECON))
    assert run_config(stored).recon == RECON
    older = {k: v for k, v in stored.items() if k != "recon"}  # saved before the field
    assert not run_config(older).recon.enabled
