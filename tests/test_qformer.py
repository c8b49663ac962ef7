"""The Q-Former (shapes, key masking, dropout) and the BLIP-2 converter, checked against an
independent numpy forward pass of a tiny random model stored under Hugging Face names."""

import dataclasses
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from safetensors.numpy import save_file

from vla3d_jax.models.convert.blip2_qformer import convert_blip2_qformer, load_blip2_qformer
from vla3d_jax.models.qformer import QFormerConfig
from vla3d_jax.testing import assert_lowers

CFG = QFormerConfig(
    num_queries=4, width=16, depth=3, num_heads=2, mlp_dim=24, cross_attention_freq=2,
    encoder_width=12, out_width=10, dropout=0.1,
)  # fmt: skip
NUM_POINTS = 7


def _forward(graphdef, state, point_feats, mask, rng=None):
    return nnx.merge(graphdef, state)(point_feats, mask, rng=rng)


forward = jax.jit(_forward, static_argnums=0)


def inputs(seed=0):
    x = CFG.fake_inputs(3, NUM_POINTS, seed)
    return x["point_feats"], x["mask"]


# ---------------------------------------------------------------------------------- module


def test_shapes_and_layout():
    model = nnx.eval_shape(lambda: CFG.create(nnx.Rngs(0)))
    graphdef, state = nnx.split(model)
    out = jax.eval_shape(
        lambda s, x: _forward(graphdef, s, **x), state, CFG.inputs_spec(5, NUM_POINTS)
    )
    assert out.shape == (5, CFG.num_queries, CFG.out_width)
    assert [layer.cross_attn is not None for layer in model.layers] == [True, False, True]
    assert model.layers[0].cross_attn.key.kernel.shape == (CFG.encoder_width, CFG.width)
    assert model.query_tokens.shape == (CFG.num_queries, CFG.width)


def test_config_errors():
    with pytest.raises(ValueError, match="num_heads"):
        QFormerConfig(width=10, num_heads=3)
    with pytest.raises(ValueError, match="dropout"):
        QFormerConfig(dropout=1.0)
    with pytest.raises(ValueError, match="encoder_width"):
        nnx.eval_shape(lambda: CFG.create(nnx.Rngs(0)))(jnp.zeros((1, 3, 5)), jnp.ones((1, 3)))


def test_masked_points_do_not_change_the_output():
    graphdef, state = nnx.split(CFG.create(nnx.Rngs(0)))
    feats, mask = inputs()
    mask = mask.at[:, 0].set(True).at[:, -1].set(False)  # each scene: some in, some out
    base = forward(graphdef, state, feats, mask)
    noise = 100.0 * jax.random.normal(jax.random.key(1), feats.shape)
    np.testing.assert_allclose(
        forward(graphdef, state, jnp.where(mask[..., None], feats, noise), mask), base, atol=1e-5
    )
    moved = forward(graphdef, state, jnp.where(mask[..., None], noise, feats), mask)
    assert np.abs(np.asarray(moved - base)).max() > 1e-3  # the attended points do matter
    # A scene with no valid point still gives finite output that its features do not reach.
    empty = jnp.zeros_like(mask)
    a, b = forward(graphdef, state, feats, empty), forward(graphdef, state, noise, empty)
    assert np.isfinite(np.asarray(a)).all()
    np.testing.assert_allclose(a, b, atol=1e-5)


def test_dropout_only_with_an_rng():
    graphdef, state = nnx.split(CFG.create(nnx.Rngs(0)))
    feats, mask = inputs()
    a, b = forward(graphdef, state, feats, mask), forward(graphdef, state, feats, mask)
    np.testing.assert_array_equal(a, b)
    c = forward(graphdef, state, feats, mask, jax.random.key(0))
    d = forward(graphdef, state, feats, mask, jax.random.key(1))
    assert np.abs(np.asarray(c - a)).max() > 1e-3 and np.abs(np.asarray(c - d)).max() > 1e-3
    graphdef, state = nnx.split(dataclasses.replace(CFG, dropout=0.0).create(nnx.Rngs(0)))
    np.testing.assert_allclose(
        forward(graphdef, state, feats, mask, jax.random.key(0)),
        forward(graphdef, state, feats, mask),
        atol=1e-6,
    )


def test_forward_lowers():
    graphdef, state = nnx.split(nnx.eval_shape(lambda: CFG.create(nnx.Rngs(0))))
    spec = CFG.inputs_spec(2, NUM_POINTS)
    assert_lowers(lambda s, f, m: _forward(graphdef, s, f, m), state, spec["point_feats"],
                  spec["mask"])  # fmt: skip


# ----------------------------------------------------------------- a tiny Hugging Face model


def hf_tensors(cfg: QFormerConfig, encoder_width: int | None = None, seed: int = 0) -> dict:
    """Random weights under Blip2ForConditionalGeneration names, text side and a piece of the
    vision tower included (the converter must skip those)."""
    rng = np.random.default_rng(seed)
    d, e = cfg.width, encoder_width or cfg.encoder_width
    t = {"query_tokens": rng.normal(0, 1, (1, cfg.num_queries, d))}

    def linear(name, n_out, n_in):
        t[f"{name}.weight"] = rng.normal(0, 1 / math.sqrt(n_in), (n_out, n_in))
        t[f"{name}.bias"] = rng.normal(0, 0.1, n_out)

    def norm(name):
        t[f"{name}.weight"] = 1 + rng.normal(0, 0.1, d)
        t[f"{name}.bias"] = rng.normal(0, 0.1, d)

    norm("qformer.layernorm")
    for i in range(cfg.depth):
        p = f"qformer.encoder.layer.{i}."
        blocks = [("attention", d)] + ([("crossattention", e)] if i % 2 == 0 else [])
        for block, kv in blocks:
            linear(f"{p}{block}.attention.query", d, d)
            linear(f"{p}{block}.attention.key", d, kv)
            linear(f"{p}{block}.attention.value", d, kv)
            linear(f"{p}{block}.output.dense", d, d)
            norm(f"{p}{block}.output.LayerNorm")
        for side in ("_query", ""):  # "" is the text side, unused by the queries
            linear(f"{p}intermediate{side}.dense", cfg.mlp_dim, d)
            linear(f"{p}output{side}.dense", d, cfg.mlp_dim)
            norm(f"{p}output{side}.LayerNorm")
    linear("language_projection", cfg.out_width, d)
    t["vision_model.embeddings.class_embedding"] = rng.normal(0, 1, (1, 1, 8))
    t["vision_model.post_layernorm.weight"] = rng.normal(0, 1, 8)
    return {k: v.astype(np.float32) for k, v in t.items()}


def np_reference(t: dict, feats: np.ndarray, mask: np.ndarray, heads: int) -> np.ndarray:
    """Hugging Face's Blip2QFormerModel + language_projection, in float64 numpy."""
    erf = np.vectorize(math.erf)

    def linear(x, name):
        return x @ t[f"{name}.weight"].T.astype(np.float64) + t[f"{name}.bias"]

    def norm(x, name):
        mu = x.mean(-1, keepdims=True)
        var = ((x - mu) ** 2).mean(-1, keepdims=True)
        return (x - mu) / np.sqrt(var + 1e-12) * t[f"{name}.weight"] + t[f"{name}.bias"]

    def attention(x, kv, additive, prefix):
        def split(y):
            return y.reshape(y.shape[:2] + (heads, -1)).transpose(0, 2, 1, 3)

        q, k, v = (split(linear(y, f"{prefix}.attention.{n}")) for y, n in
                   ((x, "query"), (kv, "key"), (kv, "value")))  # fmt: skip
        scores = q @ k.transpose(0, 1, 3, 2) / math.sqrt(q.shape[-1]) + additive
        p = np.exp(scores - scores.max(-1, keepdims=True))
        p = p / p.sum(-1, keepdims=True)
        context = (p @ v).transpose(0, 2, 1, 3).reshape(x.shape)
        return norm(linear(context, f"{prefix}.output.dense") + x, f"{prefix}.output.LayerNorm")

    batch = feats.shape[0]
    x = norm(np.repeat(t["query_tokens"].astype(np.float64), batch, 0), "qformer.layernorm")
    cross_mask = ((1.0 - mask) * -10000.0)[:, None, None, :]
    layer = 0
    while f"qformer.encoder.layer.{layer}.attention.attention.query.weight" in t:
        p = f"qformer.encoder.layer.{layer}"
        x = attention(x, x, 0.0, f"{p}.attention")
        if f"{p}.crossattention.attention.query.weight" in t:
            x = attention(x, feats, cross_mask, f"{p}.crossattention")
        h = linear(x, f"{p}.intermediate_query.dense")
        h = 0.5 * h * (1 + erf(h / math.sqrt(2)))
        x = norm(linear(h, f"{p}.output_query.dense") + x, f"{p}.output_query.LayerNorm")
        layer += 1
    return linear(x, "language_projection")


# -------------------------------------------------------------------------------- converter


def test_converter_matches_the_reference_forward(tmp_path):
    tensors = hf_tensors(CFG)
    save_file(tensors, str(tmp_path / "model.safetensors"))
    model = CFG.create(nnx.Rngs(0))
    report = load_blip2_qformer(model, tmp_path)  # a checkpoint directory
    assert report.missing == []
    assert len(report.loaded) == sum(
        not k.startswith("vision_model.")
        and ".intermediate." not in k
        and ".output." not in k
        or "attention.output." in k
        for k in tensors
    )
    assert "vision_model.*" in report.skipped
    assert "text side" in report.skipped["qformer.encoder.layer.1.intermediate.dense.weight"]
    feats, mask = inputs()
    mask = mask.at[:, 0].set(True)
    ours = forward(*nnx.split(model), feats, mask)
    ref = np_reference(tensors, np.asarray(feats, np.float64), np.asarray(mask, np.float64), 2)
    np.testing.assert_allclose(ours, ref, atol=2e-5, rtol=1e-4)


def test_converter_reads_sharded_and_prefixless_checkpoints(tmp_path):
    tensors = hf_tensors(CFG)
    names = sorted(tensors)
    halves = {"a.safetensors": names[::2], "b.safetensors": names[1::2]}
    for file, part in halves.items():
        save_file({k: tensors[k] for k in part}, str(tmp_path / file))
    index = {"weight_map": {k: f for f, part in halves.items() for k in part}}
    (tmp_path / "model.safetensors.index.json").write_text(json.dumps(index))
    sharded, report = convert_blip2_qformer(tmp_path, CFG)
    assert report.missing == []
    # A standalone Blip2QFormerModel has no "qformer." prefix and no projection.
    bare = {k.removeprefix("qformer."): v for k, v in tensors.items() if k.startswith("qformer.")}
    bare["query_tokens"] = tensors["query_tokens"]
    params, report = convert_blip2_qformer(bare, CFG)
    assert report.missing == ["proj.bias", "proj.kernel"]
    for path, value in params.items():
        np.testing.assert_array_equal(value, sharded[path])


def test_converter_skips_cross_attention_of_another_encoder_width():
    params, report = convert_blip2_qformer(hf_tensors(CFG, encoder_width=20), CFG)
    skipped = [k for k, why in report.skipped.items() if "encoder_width=12" in why]
    assert len(skipped) == 2 * 4  # layers 0 and 2: key and value, weight and bias
    assert ("layers", 0, "cross_attn", "key", "kernel") not in params
    assert "layers.2.cross_attn.value.bias" in report.missing
    assert ("layers", 0, "cross_attn", "query", "kernel") in params  # the rest still loads
    assert "skipped" in str(report)


def test_converter_errors():
    tensors = hf_tensors(CFG)
    bad = dict(tensors)
    bad["qformer.encoder.layer.1.attention.attention.query.weight"] = np.zeros((16, 15))
    with pytest.raises(
        ValueError, match=r"layer\.1\.attention\.attention\.query\.weight.*\(16, 15\)"
    ):
        convert_blip2_qformer(bad, CFG)
    with pytest.raises(ValueError, match="cross_attention_freq=1"):
        convert_blip2_qformer(tensors, dataclasses.replace(CFG, cross_attention_freq=1))
    with pytest.raises(ValueError, match="depth=2"):
        convert_blip2_qformer(tensors, dataclasses.replace(CFG, depth=2))
    with pytest.raises(ValueError, match="query_tokens"):
        convert_blip2_qformer(tensors, dataclasses.replace(CFG, num_queries=5))
    with pytest.raises(ValueError, match="language_projection"):
        convert_blip2_qformer(tensors, dataclasses.replace(CFG, out_width=11))
    _, report = convert_blip2_qformer(tensors, dataclasses.replace(CFG, out_width=11), False)
    assert report.skipped["language_projection.weight"] == "load_projection=False"
    with pytest.raises(ValueError, match="no BLIP-2 Q-Former tensors"):
        convert_blip2_qformer({"vision_model.x": np.zeros(3)}, CFG)
    nan = dict(tensors, **{"qformer.layernorm.bias": np.full(16, np.nan, np.float32)})
    with pytest.raises(ValueError, match="non-finite"):
        convert_blip2_qformer(nan, CFG)
