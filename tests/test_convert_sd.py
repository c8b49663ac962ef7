"""SD converters: tiny random checkpoints written with diffusers' tensor names (built here from
diffusers' construction rules, not from our converter), checked against an independent NumPy
forward pass in torch's NCHW layout, plus the 4 -> 16 / 4 -> 8 channel surgery and the errors."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from safetensors.numpy import save_file
from scipy.special import erf

from vla3d_jax.models.convert.sd_unet import load_sd_unet
from vla3d_jax.models.convert.sd_vae import CheckpointMismatchError, load_sd_vae, to_diffusers
from vla3d_jax.models.diffusion.unet import UNetConfig
from vla3d_jax.models.diffusion.vae import VAEConfig

VAE = VAEConfig(block_out_channels=(16, 32), layers_per_block=1, norm_groups=8, image_size=8)
UNET4 = UNetConfig(
    in_channels=4, out_channels=4, cond_image_channels=0, block_out_channels=(16, 32),
    cross_attention=(True, False), attention_heads=(2, 4), layers_per_block=1, norm_groups=8,
    cross_attention_dim=12, cond_len=5, sample_size=4,
)  # fmt: skip
UNET16 = dataclasses.replace(UNET4, in_channels=16, out_channels=8, cond_image_channels=8)


# ------------------------------------------------------------- diffusers-named random tensors


class Writer:
    """Random torch-layout tensors under diffusers names, scaled to keep activations O(1)."""

    def __init__(self, seed: int, conv_proj: bool = True):
        self.rng, self.t, self.conv_proj = np.random.default_rng(seed), {}, conv_proj

    def _rand(self, *shape, scale=1.0):
        return (self.rng.standard_normal(shape) * scale).astype(np.float32)

    def conv(self, name, o, i, k):
        self.t[f"{name}.weight"] = self._rand(o, i, k, k, scale=1 / math.sqrt(i * k * k))
        self.t[f"{name}.bias"] = self._rand(o, scale=0.1)

    def linear(self, name, o, i, bias=True, as_conv=False):
        w = self._rand(o, i, scale=1 / math.sqrt(i))
        self.t[f"{name}.weight"] = w[:, :, None, None] if as_conv else w
        if bias:
            self.t[f"{name}.bias"] = self._rand(o, scale=0.1)

    def norm(self, name, c):
        self.t[f"{name}.weight"] = 1 + self._rand(c, scale=0.1)
        self.t[f"{name}.bias"] = self._rand(c, scale=0.1)

    def resnet(self, name, i, o, temb=None):
        self.norm(f"{name}.norm1", i)
        self.conv(f"{name}.conv1", o, i, 3)
        if temb:
            self.linear(f"{name}.time_emb_proj", o, temb)
        self.norm(f"{name}.norm2", o)
        self.conv(f"{name}.conv2", o, o, 3)
        if i != o:
            self.conv(f"{name}.conv_shortcut", o, i, 1)

    def vae_attention(self, name, c, old_names=False):
        self.norm(f"{name}.group_norm", c)
        names = (
            ("query", "key", "value", "proj_attn")
            if old_names
            else ("to_q", "to_k", "to_v", "to_out.0")
        )
        for n in names:
            self.linear(f"{name}.{n}", c, c, as_conv=old_names)

    def transformer(self, name, c, dc):
        self.norm(f"{name}.norm", c)
        self.linear(f"{name}.proj_in", c, c, as_conv=self.conv_proj)
        b = f"{name}.transformer_blocks.0"
        for k in (1, 2, 3):
            self.norm(f"{b}.norm{k}", c)
        for attn, kv in (("attn1", c), ("attn2", dc)):
            self.linear(f"{b}.{attn}.to_q", c, c, bias=False)
            self.linear(f"{b}.{attn}.to_k", c, kv, bias=False)
            self.linear(f"{b}.{attn}.to_v", c, kv, bias=False)
            self.linear(f"{b}.{attn}.to_out.0", c, c)
        self.linear(f"{b}.ff.net.0.proj", 8 * c, c)
        self.linear(f"{b}.ff.net.2", c, 4 * c)
        self.linear(f"{name}.proj_out", c, c, as_conv=self.conv_proj)


def vae_tensors(cfg: VAEConfig, seed=0, old_names=False) -> dict:
    w, widths, lat, n = (
        Writer(seed),
        cfg.block_out_channels,
        cfg.latent_channels,
        len(cfg.block_out_channels),
    )
    w.conv("encoder.conv_in", widths[0], cfg.in_channels, 3)
    out = widths[0]
    for i, width in enumerate(widths):
        for j in range(cfg.layers_per_block):
            w.resnet(f"encoder.down_blocks.{i}.resnets.{j}", out if j == 0 else width, width)
        out = width
        if i < n - 1:
            w.conv(f"encoder.down_blocks.{i}.downsamplers.0.conv", width, width, 3)
    for part in ("encoder", "decoder"):
        w.resnet(f"{part}.mid_block.resnets.0", widths[-1], widths[-1])
        w.vae_attention(f"{part}.mid_block.attentions.0", widths[-1], old_names)
        w.resnet(f"{part}.mid_block.resnets.1", widths[-1], widths[-1])
    w.norm("encoder.conv_norm_out", widths[-1])
    w.conv("encoder.conv_out", 2 * lat, widths[-1], 3)
    w.conv("quant_conv", 2 * lat, 2 * lat, 1)
    w.conv("post_quant_conv", lat, lat, 1)
    rev = widths[::-1]
    w.conv("decoder.conv_in", rev[0], lat, 3)
    prev = rev[0]
    for i, width in enumerate(rev):
        for j in range(cfg.layers_per_block + 1):
            w.resnet(f"decoder.up_blocks.{i}.resnets.{j}", prev if j == 0 else width, width)
        prev = width
        if i < n - 1:
            w.conv(f"decoder.up_blocks.{i}.upsamplers.0.conv", width, width, 3)
    w.norm("decoder.conv_norm_out", rev[-1])
    w.conv("decoder.conv_out", cfg.out_channels, rev[-1], 3)
    return w.t


def unet_tensors(cfg: UNetConfig, seed=0, conv_proj=True, in_channels=None) -> dict:
    """UNet2DConditionModel tensors; `in_channels` overrides conv_in's (e.g. an IP2P 8)."""
    w, widths, n, dc = (
        Writer(seed, conv_proj),
        cfg.block_out_channels,
        len(cfg.block_out_channels),
        cfg.cross_attention_dim,
    )
    temb, layers = 4 * widths[0], cfg.layers_per_block
    w.conv("conv_in", widths[0], in_channels or cfg.in_channels, 3)
    w.linear("time_embedding.linear_1", temb, widths[0])
    w.linear("time_embedding.linear_2", temb, temb)
    out = widths[0]
    for i, width in enumerate(widths):
        for j in range(layers):
            w.resnet(f"down_blocks.{i}.resnets.{j}", out if j == 0 else width, width, temb)
            if cfg.cross_attention[i]:
                w.transformer(f"down_blocks.{i}.attentions.{j}", width, dc)
        out = width
        if i < n - 1:
            w.conv(f"down_blocks.{i}.downsamplers.0.conv", width, width, 3)
    w.resnet("mid_block.resnets.0", widths[-1], widths[-1], temb)
    w.transformer("mid_block.attentions.0", widths[-1], dc)
    w.resnet("mid_block.resnets.1", widths[-1], widths[-1], temb)
    rev, attn = widths[::-1], cfg.cross_attention[::-1]
    prev = rev[0]
    for i, width in enumerate(rev):
        skip_in = rev[min(i + 1, n - 1)]
        for j in range(layers + 1):
            res_skip = skip_in if j == layers else width
            w.resnet(
                f"up_blocks.{i}.resnets.{j}", (prev if j == 0 else width) + res_skip, width, temb
            )
            if attn[i]:
                w.transformer(f"up_blocks.{i}.attentions.{j}", width, dc)
        prev = width
        if i < n - 1:
            w.conv(f"up_blocks.{i}.upsamplers.0.conv", width, width, 3)
    w.norm("conv_norm_out", widths[0])
    w.conv("conv_out", cfg.out_channels, widths[0], 3)
    return w.t


# ----------------------------------------------------------- NumPy reference (NCHW, float64)


def np_conv(x, t, name, stride=1, pad=None):
    wt, b = t[f"{name}.weight"].astype(np.float64), t[f"{name}.bias"]
    k = wt.shape[2]
    pad = (k // 2,) * 4 if pad is None else pad  # top, bottom, left, right
    xp = np.pad(x, ((0, 0), (0, 0), pad[:2], pad[2:]))
    ho, wo = (xp.shape[2] - k) // stride + 1, (xp.shape[3] - k) // stride + 1
    out = sum(
        np.einsum(
            "bchw,oc->bohw",
            xp[:, :, i : i + stride * ho : stride, j : j + stride * wo : stride],
            wt[:, :, i, j],
        )
        for i in range(k)
        for j in range(k)
    )
    return out + b[None, :, None, None]


def np_gn(x, t, name, groups, eps):
    b, c, h, w = x.shape
    g = x.reshape(b, groups, -1)
    g = (g - g.mean(-1, keepdims=True)) / np.sqrt(g.var(-1, keepdims=True) + eps)
    return (
        g.reshape(b, c, h, w) * t[f"{name}.weight"][None, :, None, None]
        + t[f"{name}.bias"][None, :, None, None]
    )


def np_ln(x, t, name):
    x = (x - x.mean(-1, keepdims=True)) / np.sqrt(x.var(-1, keepdims=True) + 1e-5)
    return x * t[f"{name}.weight"] + t[f"{name}.bias"]


def np_linear(x, t, name):
    w = t[f"{name}.weight"]
    w = w[:, :, 0, 0] if w.ndim == 4 else w
    b = t.get(f"{name}.bias", 0.0)
    return x @ w.T.astype(np.float64) + b


silu = lambda x: x / (1 + np.exp(-x))  # noqa: E731


def np_attention(q, k, v, heads, mask=None):
    b, tq, d = q.shape
    sp = lambda x: x.reshape(b, x.shape[1], heads, d // heads).transpose(0, 2, 1, 3)  # noqa: E731
    s = sp(q) @ sp(k).transpose(0, 1, 3, 2) / math.sqrt(d // heads)
    if mask is not None:
        s = np.where(mask[:, None, None, :], s, -np.inf)
    p = np.exp(s - s.max(-1, keepdims=True))
    p /= p.sum(-1, keepdims=True)
    return (p @ sp(v)).transpose(0, 2, 1, 3).reshape(b, tq, d)


def np_resnet(x, t, name, groups, eps, temb=None):
    h = np_conv(silu(np_gn(x, t, f"{name}.norm1", groups, eps)), t, f"{name}.conv1")
    if temb is not None:
        h = h + np_linear(silu(temb), t, f"{name}.time_emb_proj")[:, :, None, None]
    h = np_conv(silu(np_gn(h, t, f"{name}.norm2", groups, eps)), t, f"{name}.conv2")
    return (
        np_conv(x, t, f"{name}.conv_shortcut") if f"{name}.conv_shortcut.weight" in t else x
    ) + h


def np_vae_mid(x, t, name, groups):
    x = np_resnet(x, t, f"{name}.resnets.0", groups, 1e-6)
    a, (b, c, h, w) = f"{name}.attentions.0", x.shape
    tok = np_gn(x, t, f"{a}.group_norm", groups, 1e-6).reshape(b, c, h * w).transpose(0, 2, 1)
    q, k, v = (np_linear(tok, t, f"{a}.{n}") for n in ("to_q", "to_k", "to_v"))
    out = np_linear(np_attention(q, k, v, 1), t, f"{a}.to_out.0")
    x = x + out.transpose(0, 2, 1).reshape(b, c, h, w)
    return np_resnet(x, t, f"{name}.resnets.1", groups, 1e-6)


def np_vae(t, x, cfg: VAEConfig):
    """Images [B, C, H, W] -> (mean, logvar, reconstruction of the mean), torch layout."""
    g, n = cfg.norm_groups, len(cfg.block_out_channels)
    h = np_conv(x, t, "encoder.conv_in")
    for i in range(n):
        for j in range(cfg.layers_per_block):
            h = np_resnet(h, t, f"encoder.down_blocks.{i}.resnets.{j}", g, 1e-6)
        if i < n - 1:  # diffusers' encoder pads one row / column at the bottom / right
            h = np_conv(h, t, f"encoder.down_blocks.{i}.downsamplers.0.conv", 2, (0, 1, 0, 1))
    h = np_vae_mid(h, t, "encoder.mid_block", g)
    h = np_conv(silu(np_gn(h, t, "encoder.conv_norm_out", g, 1e-6)), t, "encoder.conv_out")
    mean, logvar = np.split(np_conv(h, t, "quant_conv", pad=(0,) * 4), 2, axis=1)
    h = np_conv(np_conv(mean, t, "post_quant_conv", pad=(0,) * 4), t, "decoder.conv_in")
    h = np_vae_mid(h, t, "decoder.mid_block", g)
    for i in range(n):
        for j in range(cfg.layers_per_block + 1):
            h = np_resnet(h, t, f"decoder.up_blocks.{i}.resnets.{j}", g, 1e-6)
        if i < n - 1:
            h = np_conv(
                h.repeat(2, axis=2).repeat(2, axis=3), t, f"decoder.up_blocks.{i}.upsamplers.0.conv"
            )
    h = np_conv(silu(np_gn(h, t, "decoder.conv_norm_out", g, 1e-6)), t, "decoder.conv_out")
    return mean, np.clip(logvar, -30, 20), h


def np_transformer(x, t, name, cond, mask, heads, groups):
    b, c, hh, ww = x.shape
    tok = np_linear(
        np_gn(x, t, f"{name}.norm", groups, 1e-6).reshape(b, c, -1).transpose(0, 2, 1),
        t,
        f"{name}.proj_in",
    )
    blk = f"{name}.transformer_blocks.0"
    for k, ctx in ((1, None), (2, cond)):
        a, hn = f"{blk}.attn{k}", np_ln(tok, t, f"{blk}.norm{k}")
        ctx = hn if ctx is None else ctx
        q, kk, v = (
            np_linear(hn, t, f"{a}.to_q"),
            np_linear(ctx, t, f"{a}.to_k"),
            np_linear(ctx, t, f"{a}.to_v"),
        )
        tok = tok + np_linear(
            np_attention(q, kk, v, heads, mask if k == 2 else None), t, f"{a}.to_out.0"
        )
    val, gate = np.split(
        np_linear(np_ln(tok, t, f"{blk}.norm3"), t, f"{blk}.ff.net.0.proj"), 2, axis=-1
    )
    tok = tok + np_linear(val * 0.5 * gate * (1 + erf(gate / math.sqrt(2))), t, f"{blk}.ff.net.2")
    return x + np_linear(tok, t, f"{name}.proj_out").transpose(0, 2, 1).reshape(b, c, hh, ww)


def np_unet(t, x, steps, cond, mask, cfg: UNetConfig):
    g, n, c0, heads = (
        cfg.norm_groups,
        len(cfg.block_out_channels),
        cfg.block_out_channels[0],
        cfg.attention_heads,
    )
    half = c0 // 2
    args = steps[:, None] * np.exp(-math.log(10000) * np.arange(half) / half)[None]
    emb = np.concatenate([np.sin(args), np.cos(args)], -1)
    emb = np.concatenate([emb[:, half:], emb[:, :half]], -1)  # flip_sin_to_cos
    temb = np_linear(
        silu(np_linear(emb, t, "time_embedding.linear_1")), t, "time_embedding.linear_2"
    )
    h = np_conv(x, t, "conv_in")
    skips = [h]
    for i in range(n):
        for j in range(cfg.layers_per_block):
            h = np_resnet(h, t, f"down_blocks.{i}.resnets.{j}", g, 1e-5, temb)
            if cfg.cross_attention[i]:
                h = np_transformer(h, t, f"down_blocks.{i}.attentions.{j}", cond, mask, heads[i], g)
            skips.append(h)
        if i < n - 1:
            h = np_conv(h, t, f"down_blocks.{i}.downsamplers.0.conv", 2)
            skips.append(h)
    h = np_resnet(h, t, "mid_block.resnets.0", g, 1e-5, temb)
    h = np_transformer(h, t, "mid_block.attentions.0", cond, mask, heads[-1], g)
    h = np_resnet(h, t, "mid_block.resnets.1", g, 1e-5, temb)
    for i in range(n):
        for j in range(cfg.layers_per_block + 1):
            h = np_resnet(
                np.concatenate([h, skips.pop()], 1), t, f"up_blocks.{i}.resnets.{j}", g, 1e-5, temb
            )
            if cfg.cross_attention[n - 1 - i]:
                h = np_transformer(
                    h, t, f"up_blocks.{i}.attentions.{j}", cond, mask, heads[n - 1 - i], g
                )
        if i < n - 1:
            h = np_conv(
                h.repeat(2, axis=2).repeat(2, axis=3), t, f"up_blocks.{i}.upsamplers.0.conv"
            )
    return np_conv(silu(np_gn(h, t, "conv_norm_out", g, 1e-5)), t, "conv_out")


nchw = lambda x: np.asarray(x, np.float64).transpose(0, 3, 1, 2)  # noqa: E731


# ------------------------------------------------------------------------------------- tests


def test_vae_matches_numpy_reference(tmp_path):
    tensors = vae_tensors(VAE)
    save_file(tensors, tmp_path / "vae.safetensors")
    model = load_sd_vae(tmp_path / "vae.safetensors", VAE)
    x = np.random.default_rng(1).uniform(-1, 1, (2, 8, 8, 3)).astype(np.float32)
    graphdef, state = nnx.split(model)

    @jax.jit
    def run(state, x):
        m = nnx.merge(graphdef, state)
        post = m.encode(x)
        return post.mean, post.logvar, m.decode(post.mean)

    mean, logvar, recon = run(state, x)
    ref = np_vae(tensors, nchw(x), VAE)
    for ours, theirs in zip((mean, logvar, recon), ref, strict=True):
        np.testing.assert_allclose(nchw(ours), theirs, rtol=1e-4, atol=1e-4)
    assert np.abs(ref[2]).mean() > 0.1  # the comparison is not between near-zero maps


def test_vae_old_attention_names_and_conv_shapes_load_the_same():
    new, old = vae_tensors(VAE, seed=3), vae_tensors(VAE, seed=3, old_names=True)
    assert "encoder.mid_block.attentions.0.query.weight" in old
    assert old["encoder.mid_block.attentions.0.query.weight"].ndim == 4
    a, b = to_diffusers(load_sd_vae(new, VAE)), to_diffusers(load_sd_vae(old, VAE))
    assert a.keys() == b.keys()
    for name in a:
        np.testing.assert_array_equal(a[name], b[name])
    # and the export round-trips to the checkpoint it came from
    for name, value in new.items():
        np.testing.assert_allclose(a[name], value, err_msg=name)


def _unet_fn(model):
    graphdef, state = nnx.split(model)
    fn = jax.jit(lambda s, x, t, c, m: nnx.merge(graphdef, s)(x, t, c, m))
    return lambda *a: fn(state, *a)


def _unet_inputs(cfg, seed=2):
    rng = np.random.default_rng(seed)
    x = rng.standard_normal((2, cfg.sample_size, cfg.sample_size, cfg.in_channels)).astype(
        np.float32
    )
    cond = rng.standard_normal((2, cfg.cond_len, cfg.cross_attention_dim)).astype(np.float32)
    mask = np.array([[1, 1, 0, 1, 0], [1, 0, 0, 0, 0]], bool)
    return x, np.array([3, 801], np.int32), cond, mask


@pytest.mark.parametrize("conv_proj", [True, False], ids=["sd1_conv_proj", "sd2_linear_proj"])
def test_unet_matches_numpy_reference(conv_proj):
    tensors = unet_tensors(UNET4, conv_proj=conv_proj)
    x, t, cond, mask = _unet_inputs(UNET4)
    out = _unet_fn(load_sd_unet(tensors, UNET4))(x, t, cond, mask)
    ref = np_unet(tensors, nchw(x), t.astype(np.float64), cond, mask, UNET4)
    np.testing.assert_allclose(nchw(out), ref, rtol=1e-4, atol=1e-4)
    assert np.abs(ref).mean() > 0.1


@pytest.mark.parametrize("extra_out", ["zero", "copy"])
def test_unet_channel_surgery_keeps_the_rgb_prediction(extra_out):
    tensors = unet_tensors(UNET4, seed=5)
    x4, t, cond, mask = _unet_inputs(UNET4)
    out4 = _unet_fn(load_sd_unet(tensors, UNET4))(x4, t, cond, mask)
    wide = load_sd_unet(tensors, UNET16, extra_out=extra_out)
    kernel = np.asarray(wide.conv_in.kernel[...])  # [3, 3, 16, C0]
    assert np.abs(kernel[:, :, 4:]).max() == 0 and np.abs(kernel[:, :, :4]).max() > 0
    rest = np.random.default_rng(9).standard_normal(x4.shape[:3] + (12,)).astype(np.float32)
    out16 = _unet_fn(wide)(np.concatenate([x4, rest], -1), t, cond, mask)
    np.testing.assert_allclose(out16[..., :4], out4, rtol=1e-5, atol=1e-5)
    if extra_out == "zero":
        np.testing.assert_array_equal(out16[..., 4:], 0.0)
    else:
        np.testing.assert_allclose(out16[..., 4:], out4, rtol=1e-5, atol=1e-5)


def test_unet_surgery_from_an_instruct_pix2pix_checkpoint():
    ip2p = dataclasses.replace(UNET4, in_channels=8, cond_image_channels=4)
    tensors = unet_tensors(ip2p, seed=6)
    x8, t, cond, mask = _unet_inputs(ip2p)
    out8 = _unet_fn(load_sd_unet(tensors, ip2p))(x8, t, cond, mask)
    rng = np.random.default_rng(4)
    noise = lambda: rng.standard_normal(x8.shape[:3] + (4,)).astype(np.float32)  # noqa: E731
    # ours: noisy RGB, noisy depth, initial RGB, initial depth
    x16 = np.concatenate([x8[..., :4], noise(), x8[..., 4:], noise()], -1)
    out16 = _unet_fn(load_sd_unet(tensors, UNET16))(x16, t, cond, mask)
    np.testing.assert_allclose(out16[..., :4], out8, rtol=1e-5, atol=1e-5)


def test_errors_name_missing_unexpected_and_misshaped_tensors():
    tensors = vae_tensors(VAE)
    del tensors["decoder.up_blocks.1.resnets.0.conv2.weight"]
    tensors["decoder.extra.weight"] = np.zeros(3, np.float32)
    tensors["encoder.conv_in.weight"] = np.zeros((16, 4, 3, 3), np.float32)
    with pytest.raises(CheckpointMismatchError) as err:
        load_sd_vae(tensors, VAE)
    msg = str(err.value)
    assert (
        "1 missing tensors" in msg
        and "decoder.up_blocks.1.resnets.0.conv2.weight (16, 16, 3, 3)" in msg
    )
    assert "1 unexpected tensors" in msg and "decoder.extra.weight" in msg
    assert "encoder.conv_in.weight: checkpoint (16, 4, 3, 3), expected (16, 3, 3, 3)" in msg
    with pytest.raises(CheckpointMismatchError, match="original .LDM."):
        load_sd_vae({"first_stage_model.encoder.conv_in.weight": np.zeros(1)}, VAE)
    bad_in = unet_tensors(UNET4, in_channels=6)
    with pytest.raises(CheckpointMismatchError, match="conv_in.weight has 6 input channels"):
        load_sd_unet(bad_in, UNET16)
    with pytest.raises(CheckpointMismatchError, match="out_channels = 8"):
        load_sd_unet(
            unet_tensors(UNET4), dataclasses.replace(UNET16, out_channels=12, in_channels=20)
        )
    with pytest.raises(FileNotFoundError):
        load_sd_vae("no/such/vae.safetensors", VAE)


def test_loaded_parameters_are_float32_from_half_precision_files(tmp_path):
    half = {k: v.astype(np.float16) for k, v in vae_tensors(VAE).items()}
    (tmp_path / "vae").mkdir()
    save_file(half, tmp_path / "vae" / "diffusion_pytorch_model.safetensors")
    model = load_sd_vae(tmp_path / "vae", VAE)
    leaves = jax.tree.leaves(nnx.state(model, nnx.Param))
    assert leaves and all(x.dtype == jnp.float32 for x in leaves)
    np.testing.assert_array_equal(
        np.asarray(model.encoder.conv_in.bias[...]), half["encoder.conv_in.bias"].astype(np.float32)
    )
