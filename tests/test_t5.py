"""T5 encoder-decoder: structure, masking, KV-cache decoding, position buckets, loss, lowering."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from vla3d_jax.models import t5
from vla3d_jax.models.layers import relative_position_bucket
from vla3d_jax.testing import assert_lowers

CFG = t5.T5Config.debug()
B, L, T = 2, 7, 6


@functools.cache
def model_and_batch():
    model = CFG.create(nnx.Rngs(0))
    return model, CFG.fake_inputs(jax.random.key(1), B, L, T)


@functools.cache
def jitted(method: str):
    """The shared model's `method(*args)`, jitted (eager op-by-op dispatch is slow on CPU).
    "encode_ids" embeds then encodes; `dropout=key` turns dropout on."""
    graphdef, params = nnx.split(model_and_batch()[0])

    def call(params, *args, dropout=None):
        model = nnx.merge(graphdef, params)
        rngs = None if dropout is None else nnx.Rngs(dropout=dropout)
        if method == "encode_ids":
            return model.encode(model.embed(args[0]), args[1], rngs=rngs)
        return getattr(model, method)(*args, rngs=rngs)

    return functools.partial(jax.jit(call), params)


def test_structure_on_the_abstract_model():
    model = nnx.eval_shape(lambda: CFG.create(nnx.Rngs(0)))
    params = nnx.to_pure_dict(nnx.state(model, nnx.Param))
    d, v, inner = CFG.d_model, CFG.vocab_size, CFG.num_heads * CFG.d_kv
    assert params["shared"]["embedding"].shape == (v, d)
    assert params["lm_head"]["kernel"].shape == (d, v)  # untied from `shared`
    assert len(params["encoder"]["blocks"]) == CFG.num_encoder_layers
    assert len(params["decoder"]["blocks"]) == CFG.num_decoder_layers
    assert params["decoder"]["rel_bias"]["embedding"].shape == (8, CFG.num_heads)
    block = params["decoder"]["blocks"][1]
    assert set(block) == {"self_norm", "self_attn", "cross_norm", "cross_attn", "mlp_norm", "mlp"}
    assert block["cross_attn"]["q"]["kernel"].shape == (d, inner)
    assert block["mlp"]["wo"]["kernel"].shape == (CFG.d_ff, d)
    assert "bias" not in str(jax.tree_util.tree_structure(params)).replace("rel_bias", "")
    assert {x.dtype for x in jax.tree.leaves(params)} == {jnp.dtype("float32")}
    # The whole forward, shapes only.
    graphdef, state = nnx.split(model)

    def forward(state, b):
        return nnx.merge(graphdef, state)(b["input_ids"], b["input_mask"], b["decoder_ids"])

    out = jax.eval_shape(forward, state, CFG.inputs_spec(B, L, T))
    assert out.shape == (B, T, v)


def test_flan_t5_small_preset_has_the_published_parameter_count():
    model = nnx.eval_shape(lambda: t5.T5Config.preset("flan-t5-small").create(nnx.Rngs(0)))
    assert t5.num_params(nnx.state(model, nnx.Param)) == 76_961_152  # HF google/flan-t5-small
    with pytest.raises(ValueError, match="flan-t5-base"):
        t5.T5Config.preset("flan-t5-tiny")


def test_config_rejects_bad_fields():
    with pytest.raises(ValueError, match="num_heads"):
        t5.T5Config(num_heads=0)
    with pytest.raises(ValueError, match="relative_attention_num_buckets"):
        t5.T5Config(relative_attention_num_buckets=7)
    with pytest.raises(ValueError, match="eos_id"):
        t5.T5Config(vocab_size=1, eos_id=1)
    with pytest.raises(ValueError, match="dtype"):
        t5.T5Config(dtype="int32")
    assert t5.T5Config(dtype=jnp.bfloat16).dtype == "bfloat16"


def test_relative_position_buckets_match_hand_computed_values():
    def bucket(rel, bidirectional):
        return int(
            relative_position_bucket(
                jnp.array(rel), bidirectional=bidirectional, num_buckets=32, max_distance=128
            )
        )

    # Bidirectional: 16 buckets per side, 8 exact; key after the query -> +16.
    # Log range: 8 + floor(log(d / 8) / log(128 / 8) * 8), capped at 15.
    for rel, expected in [
        (0, 0),
        (-1, 1),
        (-7, 7),
        (-8, 8),
        (-16, 10),
        (-40, 12),
        (-127, 15),
        (-1000, 15),
        (1, 17),
        (20, 26),
        (1000, 31),
    ]:
        assert bucket(rel, True) == expected, rel
    # Causal: keys after the query share bucket 0; 16 exact, then
    # 16 + floor(log(d / 16) / log(8) * 16), capped at 31.
    for rel, expected in [
        (5, 0),
        (0, 0),
        (-3, 3),
        (-15, 15),
        (-16, 16),
        (-32, 21),
        (-100, 30),
        (-128, 31),
        (-5000, 31),
    ]:
        assert bucket(rel, False) == expected, rel


def test_decoder_is_causal_and_encoder_ignores_padding():
    _, b = model_and_batch()
    encode, decode = jitted("encode_ids"), jitted("decode")
    enc = encode(b["input_ids"], b["input_mask"])
    logits = decode(b["decoder_ids"], enc, b["input_mask"])
    changed = b["decoder_ids"].at[:, 3].set(5)
    logits2 = decode(changed, enc, b["input_mask"])
    np.testing.assert_allclose(logits2[:, :3], logits[:, :3], atol=1e-5)
    assert np.abs(logits2[:, 3:] - logits[:, 3:]).max() > 1e-2
    # Padding tokens of the encoder input change nothing at real positions, nor the decoder.
    mask = b["input_mask"]
    noisy = jnp.where(mask, b["input_ids"], 7)
    enc2 = encode(noisy, mask)
    np.testing.assert_allclose(
        jnp.where(mask[..., None], enc2, 0), jnp.where(mask[..., None], enc, 0), atol=1e-5
    )
    np.testing.assert_allclose(decode(b["decoder_ids"], enc2, mask), logits, atol=1e-5)
    assert not np.all(mask), "the fake batch should carry padding"


def test_kv_cached_steps_equal_the_teacher_forced_decode():
    model, b = model_and_batch()
    enc = jitted("encode_ids")(b["input_ids"], b["input_mask"])
    full = jitted("decode")(b["decoder_ids"], enc, b["input_mask"])
    cache = model.init_cache(enc, b["input_mask"], max_len=T + 3)  # longer than used
    graphdef, params = nnx.split(model)

    @jax.jit
    def step(params, ids, t, cache):  # one compile serves every (traced) position t
        return nnx.merge(graphdef, params).decode_step(ids, t, cache)

    steps = []
    for t in range(T):
        logits, cache = step(params, b["decoder_ids"][:, t], jnp.int32(t), cache)
        steps.append(logits)
    assert step._cache_size() == 1
    np.testing.assert_allclose(jnp.stack(steps, 1), full, atol=1e-4, rtol=1e-4)
    hidden = jitted("decode_hidden")(b["decoder_ids"], enc, b["input_mask"])
    assert hidden.shape == (B, T, CFG.d_model)
    np.testing.assert_allclose(hidden @ model.lm_head.kernel[...], full, atol=1e-4, rtol=1e-4)


def test_one_hot_embedding_equals_the_gather_with_its_gradient():
    model, b = model_and_batch()
    graphdef, params = nnx.split(model)
    one_hot_def, _ = nnx.split(dataclasses.replace(CFG, one_hot_embed=True).create(nnx.Rngs(0)))

    def loss(params, gd):  # the token loss through both embedding lookups
        m = nnx.merge(gd, params)
        logits = m(b["input_ids"], b["input_mask"], b["decoder_ids"])
        return t5.loss(logits, b["targets"], b["target_mask"])[0]

    (a, ga), (h, gh) = (jax.value_and_grad(loss)(params, gd) for gd in (graphdef, one_hot_def))
    np.testing.assert_allclose(h, a, rtol=1e-6)
    np.testing.assert_allclose(gh["shared"]["embedding"], ga["shared"]["embedding"], atol=1e-6)
    assert np.abs(np.asarray(ga["shared"]["embedding"])).max() > 0
    np.testing.assert_array_equal(
        nnx.merge(one_hot_def, params).embed(b["input_ids"]), model.embed(b["input_ids"])
    )


def test_loss_and_accuracy_over_masked_tokens():
    logits = jnp.log(jnp.array([[[0.7, 0.2, 0.1], [0.1, 0.1, 0.8], [0.3, 0.3, 0.4]]]))
    targets = jnp.array([[0, 1, 2]])
    mask = jnp.array([[True, True, False]])
    loss, acc = t5.loss(logits, targets, mask)
    np.testing.assert_allclose(loss, -(np.log(0.7) + np.log(0.1)) / 2, rtol=1e-5)
    np.testing.assert_allclose(acc, 0.5)
    assert t5.loss(logits, targets, jnp.zeros_like(mask)) == (0.0, 0.0)
    with pytest.raises(ValueError, match="disagree"):
        t5.loss(logits, targets[:, :2], mask)


def test_dropout_only_with_rngs():
    _, b = model_and_batch()
    forward = jitted("__call__")
    args = (b["input_ids"], b["input_mask"], b["decoder_ids"])
    plain = forward(*args)
    np.testing.assert_array_equal(forward(*args), plain)
    first = forward(*args, dropout=jax.random.key(3))
    np.testing.assert_array_equal(forward(*args, dropout=jax.random.key(3)), first)
    assert np.abs(first - plain).max() > 1e-3
    assert np.abs(forward(*args, dropout=jax.random.key(4)) - first).max() > 1e-3


def test_bfloat16_compute_keeps_float32_params():
    cfg = t5.T5Config.debug(vocab_size=64)
    f32 = cfg.create(nnx.Rngs(0))
    bf16 = dataclasses.replace(cfg, dtype="bfloat16").create(nnx.Rngs(0))
    assert {x.dtype for x in jax.tree.leaves(nnx.state(bf16))} == {jnp.dtype("float32")}
    b = cfg.fake_inputs(jax.random.key(0), B, L, T)
    args = (b["input_ids"], b["input_mask"], b["decoder_ids"])
    out, ref = (jax.jit(lambda m, *a: m(*a))(m, *args) for m in (bf16, f32))
    assert out.dtype == jnp.bfloat16
    assert np.abs(out.astype(np.float32) - ref).max() < 0.1 * np.abs(ref).max()


def test_bad_inputs_name_the_argument():
    model, b = model_and_batch()
    with pytest.raises(ValueError, match="mask must be bool"):
        model.encode(model.embed(b["input_ids"]), b["input_mask"].astype(jnp.int32))
    with pytest.raises(ValueError, match="embeds"):
        model.encode(jnp.zeros((B, L, 3)), b["input_mask"])
    with pytest.raises(ValueError, match="max_len"):
        model.init_cache(jnp.zeros((B, L, CFG.d_model)), b["input_mask"], 0)


def train_like_forward(graphdef, params, batch, rng):
    """Loss and grads through embed -> encode -> decode with dropout (what a train step does)."""

    def loss_fn(params):
        model = nnx.merge(graphdef, params)
        rngs = nnx.Rngs(dropout=rng)
        enc = model.encode(model.embed(batch["input_ids"]), batch["input_mask"], rngs=rngs)
        logits = model.decode(batch["decoder_ids"], enc, batch["input_mask"], rngs=rngs)
        return t5.loss(logits, batch["targets"], batch["target_mask"])

    (loss, acc), grads = jax.value_and_grad(loss_fn, has_aux=True)(params)
    return loss, acc, grads


def test_train_like_forward_lowers_for_cpu_and_tpu():
    model, b = model_and_batch()
    graphdef, params = nnx.split(model)
    fn = jax.jit(train_like_forward, static_argnums=0)
    assert_lowers(fn, graphdef, params, CFG.inputs_spec(B, L, T), jax.random.key(0))
    loss, acc, grads = fn(graphdef, params, b, jax.random.key(0))
    assert np.isfinite(loss) and 0 <= acc <= 1
    assert all(np.isfinite(g).all() for g in jax.tree.leaves(grads))
