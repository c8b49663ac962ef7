"""HF FlanT5 converter: a tiny random checkpoint written with HF names loads into our model and
gives the logits of an independent numpy T5 v1.1 forward; bad checkpoints fail naming the tensor;
vocabulary resizing keeps old tokens' outputs."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import ml_dtypes
import numpy as np
import pytest
from flax import nnx
from safetensors.numpy import save_file

from vla3d_jax.models.convert import t5_hf

# Different encoder / decoder depths catch mixed-up layer names; 8 buckets over distance 20 puts
# the sequences below into the log-spaced buckets.
HF_CONFIG = {
    "vocab_size": 48,
    "d_model": 16,
    "d_kv": 4,
    "num_heads": 3,
    "d_ff": 24,
    "num_layers": 2,
    "num_decoder_layers": 3,
    "relative_attention_num_buckets": 8,
    "relative_attention_max_distance": 20,
    "dropout_rate": 0.1,
    "feed_forward_proj": "gated-gelu",
    "tie_word_embeddings": False,
    "layer_norm_epsilon": 1e-6,
    "pad_token_id": 0,
    "eos_token_id": 1,
    "decoder_start_token_id": 0,
}


def random_hf_tensors(seed: int = 0) -> dict[str, np.ndarray]:
    """A random FlanT5-layout state dict (torch Linear weights are [out, in])."""
    c, rng = HF_CONFIG, np.random.default_rng(seed)
    d, inner, f = c["d_model"], c["num_heads"] * c["d_kv"], c["d_ff"]

    def w(*shape, std=None):
        std = shape[-1] ** -0.5 if std is None else std
        return (rng.normal(size=shape) * std).astype(np.float32)

    def norm():
        return (1 + 0.2 * rng.normal(size=d)).astype(np.float32)

    out = {"shared.weight": w(c["vocab_size"], d, std=1.0), "lm_head.weight": w(c["vocab_size"], d)}
    attn = {"q": (inner, d), "k": (inner, d), "v": (inner, d), "o": (d, inner)}
    mlp = {"wi_0": (f, d), "wi_1": (f, d), "wo": (d, f)}
    for stack, n in (("encoder", c["num_layers"]), ("decoder", c["num_decoder_layers"])):
        kinds = ["SelfAttention", "DenseReluDense"]
        if stack == "decoder":
            kinds.insert(1, "EncDecAttention")
        for i in range(n):
            for j, kind in enumerate(kinds):
                pre = f"{stack}.block.{i}.layer.{j}"
                out[f"{pre}.layer_norm.weight"] = norm()
                for name, shape in (mlp if kind == "DenseReluDense" else attn).items():
                    out[f"{pre}.{kind}.{name}.weight"] = w(*shape)
        bias = f"{stack}.block.0.layer.0.SelfAttention.relative_attention_bias.weight"
        out[bias] = w(c["relative_attention_num_buckets"], c["num_heads"], std=1.0)
        out[f"{stack}.final_layer_norm.weight"] = norm()
    return out


# ----- an independent numpy T5 v1.1 forward over the HF tensors (float64) -----


def np_bucket(rel, bidirectional, num_buckets, max_distance):
    out = np.zeros_like(rel)
    if bidirectional:
        num_buckets //= 2
        out += (rel > 0) * num_buckets
        rel = np.abs(rel)
    else:
        rel = np.maximum(-rel, 0)
    exact = num_buckets // 2
    with np.errstate(divide="ignore"):
        log = np.log(rel / exact) / np.log(max_distance / exact) * (num_buckets - exact)
    large = np.minimum(exact + np.nan_to_num(log, neginf=0).astype(int), num_buckets - 1)
    return out + np.where(rel < exact, rel, large)


def np_logits(w, input_ids, input_mask, decoder_ids):
    c = HF_CONFIG
    w = {k: v.astype(np.float64) for k, v in w.items()}
    heads = c["num_heads"]

    def rms(x, g):
        return x / np.sqrt(np.mean(x * x, -1, keepdims=True) + 1e-6) * g

    def attention(pre, x, kv, bias):  # bias: additive [B or 1, N, T, S]
        def split(y):
            return y.reshape(*y.shape[:2], heads, -1).transpose(0, 2, 1, 3)  # [B, N, T, H]

        q, k, v = (split(y @ w[f"{pre}.{n}.weight"].T) for n, y in (("q", x), ("k", kv), ("v", kv)))
        s = q @ k.transpose(0, 1, 3, 2) + bias  # no 1/sqrt(d) in T5
        p = np.exp(s - s.max(-1, keepdims=True))
        p /= p.sum(-1, keepdims=True)
        ctx = (p @ v).transpose(0, 2, 1, 3).reshape(*x.shape[:2], -1)
        return ctx @ w[f"{pre}.o.weight"].T

    def ff(pre, x):
        a = x @ w[f"{pre}.wi_0.weight"].T
        gelu = 0.5 * a * (1 + np.tanh(np.sqrt(2 / np.pi) * (a + 0.044715 * a**3)))
        return (gelu * (x @ w[f"{pre}.wi_1.weight"].T)) @ w[f"{pre}.wo.weight"].T

    def pos_bias(stack, n, bidirectional):
        rel = np.arange(n)[None, :] - np.arange(n)[:, None]
        buckets = np_bucket(
            rel,
            bidirectional,
            c["relative_attention_num_buckets"],
            c["relative_attention_max_distance"],
        )
        table = w[f"{stack}.block.0.layer.0.SelfAttention.relative_attention_bias.weight"]
        return table[buckets].transpose(2, 0, 1)[None]

    neg = -1e9
    key_mask = np.where(input_mask, 0.0, neg)[:, None, None, :]
    x = w["shared.weight"][input_ids]
    bias = pos_bias("encoder", x.shape[1], True) + key_mask
    for i in range(c["num_layers"]):
        pre = f"encoder.block.{i}"
        h = rms(x, w[f"{pre}.layer.0.layer_norm.weight"])
        x = x + attention(f"{pre}.layer.0.SelfAttention", h, h, bias)
        x = x + ff(f"{pre}.layer.1.DenseReluDense", rms(x, w[f"{pre}.layer.1.layer_norm.weight"]))
    enc = rms(x, w["encoder.final_layer_norm.weight"])

    y = w["shared.weight"][decoder_ids]
    n = y.shape[1]
    causal = np.where(np.tril(np.ones((n, n), bool)), 0.0, neg)[None, None]
    self_bias = pos_bias("decoder", n, False) + causal
    for i in range(c["num_decoder_layers"]):
        pre = f"decoder.block.{i}"
        h = rms(y, w[f"{pre}.layer.0.layer_norm.weight"])
        y = y + attention(f"{pre}.layer.0.SelfAttention", h, h, self_bias)
        h = rms(y, w[f"{pre}.layer.1.layer_norm.weight"])
        y = y + attention(f"{pre}.layer.1.EncDecAttention", h, enc, key_mask)
        y = y + ff(f"{pre}.layer.2.DenseReluDense", rms(y, w[f"{pre}.layer.2.layer_norm.weight"]))
    return rms(y, w["decoder.final_layer_norm.weight"]) @ w["lm_head.weight"].T


# ----- tests -----


@functools.cache
def converted():
    cfg = t5_hf.config_from_hf(HF_CONFIG)
    graphdef = nnx.graphdef(nnx.eval_shape(lambda: cfg.create(nnx.Rngs(0))))
    return cfg, graphdef


def inputs(cfg, seed=0):
    b = cfg.fake_inputs(jax.random.key(seed), 2, 12, 14)
    b["input_mask"] = b["input_mask"].at[0].set(True)  # one full row: the longest distances
    return b


@jax.jit
def _forward(params, b):
    model = nnx.merge(converted()[1], params)
    return model(b["input_ids"], b["input_mask"], b["decoder_ids"])


def test_converted_checkpoint_matches_the_numpy_reference(tmp_path):
    tensors = random_hf_tensors()
    path = tmp_path / "model.safetensors"
    save_file(tensors, str(path))
    cfg, _ = converted()
    params = t5_hf.load_t5(path, cfg)
    assert {x.dtype for x in jax.tree.leaves(params)} == {np.dtype("float32")}
    b = inputs(cfg)
    ours = _forward(params, b)
    ref = np_logits(
        tensors, *(np.asarray(b[k]) for k in ("input_ids", "input_mask", "decoder_ids"))
    )
    np.testing.assert_allclose(ours, ref, atol=2e-4, rtol=2e-4)
    # The reference is sensitive to what we map: a wrong relative bias would show.
    wrong = dict(tensors)
    name = "decoder.block.0.layer.0.SelfAttention.relative_attention_bias.weight"
    wrong[name] = tensors[name][::-1].copy()
    bad = np_logits(wrong, *(np.asarray(b[k]) for k in ("input_ids", "input_mask", "decoder_ids")))
    assert np.abs(bad - ref).max() > 1e-2


def test_half_precision_checkpoints_load_as_float32(tmp_path):
    tensors = {k: v.astype(ml_dtypes.bfloat16) for k, v in random_hf_tensors().items()}
    save_file(tensors, str(tmp_path / "model.safetensors"))
    params = t5_hf.load_t5(tmp_path / "model.safetensors", converted()[0])
    kernel = params["decoder"]["blocks"][2]["cross_attn"]["o"]["kernel"]
    assert kernel.dtype == np.float32
    hf = tensors["decoder.block.2.layer.1.EncDecAttention.o.weight"].astype(np.float32)
    np.testing.assert_array_equal(kernel, hf.T)


def test_tied_copies_and_the_stray_cross_attention_bias_are_accepted():
    cfg, tensors = converted()[0], random_hf_tensors()
    tensors["encoder.embed_tokens.weight"] = tensors["shared.weight"].copy()
    tensors["decoder.block.0.layer.1.EncDecAttention.relative_attention_bias.weight"] = np.zeros(
        (8, 3), np.float32
    )
    t5_hf.hf_to_params(tensors, cfg)
    tensors["decoder.embed_tokens.weight"] = tensors["shared.weight"] + 1
    with pytest.raises(t5_hf.CheckpointError, match="'decoder.embed_tokens.weight' differs"):
        t5_hf.hf_to_params(tensors, cfg)


def test_bad_checkpoints_name_the_tensor(tmp_path):
    cfg, tensors = converted()[0], random_hf_tensors()
    missing = dict(tensors)
    del missing["decoder.block.2.layer.2.DenseReluDense.wi_1.weight"]
    with pytest.raises(t5_hf.CheckpointError, match=r"missing 'decoder.block.2.layer.2.Dense"):
        t5_hf.hf_to_params(missing, cfg)
    extra = {**tensors, "decoder.block.3.layer.0.layer_norm.weight": np.ones(16, np.float32)}
    with pytest.raises(t5_hf.CheckpointError, match=r"unexpected 'decoder.block.3.layer.0"):
        t5_hf.hf_to_params(extra, cfg)
    shaped = {**tensors, "encoder.block.1.layer.0.SelfAttention.k.weight": np.ones((16, 12))}
    with pytest.raises(
        t5_hf.CheckpointError, match=r"SelfAttention.k.weight' has shape \(16, 12\)"
    ):
        t5_hf.hf_to_params(shaped, cfg)
    grown = dataclasses.replace(cfg, vocab_size=64)
    with pytest.raises(t5_hf.CheckpointError, match="vocab_size=48.*resize_vocab"):
        t5_hf.hf_to_params(tensors, grown)
    save_file(missing, str(tmp_path / "model.safetensors"))
    with pytest.raises(t5_hf.CheckpointError, match="model.safetensors: .*wi_1"):
        t5_hf.load_t5(tmp_path / "model.safetensors", cfg)
    with pytest.raises(FileNotFoundError):
        t5_hf.load_t5(tmp_path / "absent.safetensors", cfg)


def test_config_from_hf_refuses_other_t5_variants():
    cfg = t5_hf.config_from_hf(HF_CONFIG, dtype="bfloat16")
    assert (cfg.num_encoder_layers, cfg.num_decoder_layers, cfg.dtype) == (2, 3, "bfloat16")
    with pytest.raises(ValueError, match="feed_forward_proj='relu'"):
        t5_hf.config_from_hf({**HF_CONFIG, "feed_forward_proj": "relu"})
    with pytest.raises(ValueError, match="tie_word_embeddings"):
        t5_hf.config_from_hf({**HF_CONFIG, "tie_word_embeddings": True})


def test_resize_vocab_keeps_old_tokens_and_starts_new_rows_at_the_mean():
    cfg = converted()[0]
    params = t5_hf.hf_to_params(random_hf_tensors(), cfg)
    grown = t5_hf.resize_vocab(params, 60)
    old_shared, new_shared = params["shared"]["embedding"], grown["shared"]["embedding"]
    assert new_shared.shape == (60, 16) and grown["lm_head"]["kernel"].shape == (16, 60)
    np.testing.assert_array_equal(new_shared[:48], old_shared)
    np.testing.assert_allclose(new_shared[48:], np.broadcast_to(old_shared.mean(0), (12, 16)))
    np.testing.assert_allclose(
        grown["lm_head"]["kernel"][:, 55], params["lm_head"]["kernel"].mean(1), rtol=1e-6
    )
    assert params["shared"]["embedding"].shape == (48, 16)  # the input is left alone
    # The grown model gives the old logits on old tokens.
    big = dataclasses.replace(cfg, vocab_size=60)
    graphdef = nnx.graphdef(nnx.eval_shape(lambda: big.create(nnx.Rngs(0))))
    b = inputs(cfg, seed=1)
    model = nnx.merge(graphdef, jax.tree.map(jnp.asarray, grown))
    new = jax.jit(lambda m, b: m(b["input_ids"], b["input_mask"], b["decoder_ids"]))(model, b)
    np.testing.assert_allclose(new[..., :48], _forward(params, b), atol=1e-5)
    with pytest.raises(ValueError, match="new_vocab must be an int >= the current 48"):
        t5_hf.resize_vocab(params, 40)
