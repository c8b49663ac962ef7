"""LoRA adapters: identity at start, merge / unmerge, einsum layouts, and adapter-only training."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import nnx

from vla3d_jax.models import lora
from vla3d_jax.models.diffusion import point
from vla3d_jax.testing import assert_lowers

TINY = dataclasses.replace(point.POINT_DIFFUSION_DEBUG, zero_init_output=False)
POINT_TARGETS = (r"^blocks/\d+/attn/(q|k|v|out)$", r"^blocks/\d+/mlp/fc[12]$", r"^output_proj$")


def _init(create):
    """A concrete `create()` whose initialisation runs under jit (eager init is slow)."""
    graphdef, _ = nnx.split(nnx.eval_shape(create))
    return nnx.merge(graphdef, jax.jit(lambda: nnx.state(create()))())


@functools.cache
def _wrapped_point_model():
    """(TINY model, the same wrapped with rank-2 adapters on POINT_TARGETS); copy before use."""
    model = _init(lambda: TINY.create(nnx.Rngs(0)))
    wrapped = nnx.clone(model)
    lora.apply(wrapped, POINT_TARGETS, rank=2, alpha=4.0, rngs=nnx.Rngs(1))
    return model, wrapped


def _point_model():
    return nnx.clone(_wrapped_point_model()[0])


def _lora_point_model():
    return nnx.clone(_wrapped_point_model()[1])


def _point_batch(seed=0, b=2, n=12):
    rng = np.random.default_rng(seed)
    spec = TINY.inputs_spec(b, n)
    batch = {k: jnp.asarray(rng.uniform(-1, 1, v.shape), v.dtype) for k, v in spec.items()}
    batch.update(point_mask=jnp.ones((b, n), bool), cond_mask=jnp.ones((b, TINY.cond_len), bool))
    return batch


def _forward(model, batch):
    """The model's output on `batch`, through split / merge and a plain jax.jit."""
    graphdef, state = nnx.split(model)

    @jax.jit
    def run(state, batch):
        m = nnx.merge(graphdef, state)
        t = jnp.array([5, 700])
        return m(batch["goal"], t, batch["start"], batch["cond"], batch["cond_mask"])

    return run(state, batch)


def _randomise_b(model, seed=1):
    for i, (_, layer) in enumerate(lora.adapters(model)):
        b = layer.lora_b[...]
        key = jax.random.fold_in(jax.random.key(seed), i)
        layer.lora_b[...] = 0.1 * jax.random.normal(key, b.shape)


def test_zero_b_adapters_leave_output_identical():
    model, batch = _point_model(), _point_batch()
    before = _forward(model, batch)
    wrapped = lora.apply(model, POINT_TARGETS, rank=4, alpha=8.0, rngs=nnx.Rngs(1))
    assert len(wrapped) == TINY.depth * 6 + 1 and "blocks/1/attn/v" in wrapped
    assert isinstance(model.blocks[0].attn.q, lora.LoRA)
    assert model.blocks[0].attn.q.lora_a.shape == (TINY.width, 4)
    assert model.blocks[0].mlp.fc1.lora_b.shape == (4, TINY.mlp_ratio * TINY.width)
    # Exactly the base layer's output per layer; the compiled model only up to XLA's fusion.
    x = jnp.ones((3, TINY.width))
    np.testing.assert_array_equal(model.blocks[0].attn.q(x), model.blocks[0].attn.q.base(x))
    np.testing.assert_allclose(_forward(model, batch), before, rtol=0, atol=1e-6)
    _randomise_b(model)
    assert float(jnp.abs(_forward(model, batch) - before).max()) > 1e-3


def test_merge_matches_unmerged_and_unmerge_restores_weights():
    model, batch = _lora_point_model(), _point_batch(1)
    _randomise_b(model)
    kernels = {p: np.asarray(layer.base.kernel[...]) for p, layer in lora.adapters(model)}
    unmerged = _forward(model, batch)
    lora.merge(model)
    assert all(layer.merged for _, layer in lora.adapters(model))
    changed = [
        p for p, layer in lora.adapters(model) if np.any(layer.base.kernel[...] != kernels[p])
    ]
    assert len(changed) == len(kernels)
    np.testing.assert_allclose(_forward(model, batch), unmerged, atol=1e-5)
    lora.merge(model)  # merging twice must not add the update twice
    np.testing.assert_allclose(_forward(model, batch), unmerged, atol=1e-5)
    lora.unmerge(model)
    for p, layer in lora.adapters(model):
        np.testing.assert_allclose(layer.base.kernel[...], kernels[p], atol=1e-6)
    np.testing.assert_allclose(_forward(model, batch), unmerged, atol=1e-5)


class Einsums(nnx.Module):
    """Einsum layers in the layouts attention code uses."""

    def __init__(self, rngs):
        self.qkv = nnx.Einsum("btd,dhk->bthk", (8, 2, 3), (2, 3), rngs=rngs)
        self.out = nnx.Einsum("bthk,hkd->btd", (2, 3, 8), (8,), rngs=rngs)
        self.dense = nnx.Einsum("...d,df->...f", (8, 5), rngs=rngs)
        self.per_head = nnx.Einsum("bhd,hdk->bhk", (2, 8, 4), rngs=rngs)


@pytest.mark.parametrize(
    "name, x_shape, a_shape, b_shape",
    [
        ("qkv", (2, 3, 8), (8, 2), (2, 2, 3)),
        ("out", (2, 3, 2, 3), (2, 3, 2), (2, 8)),
        ("dense", (4, 3, 8), (8, 2), (2, 5)),
        ("per_head", (3, 2, 8), (2, 8, 2), (2, 4)),
    ],
)
def test_einsum_adapters_equal_their_merged_kernel(name, x_shape, a_shape, b_shape):
    model = _init(lambda: Einsums(nnx.Rngs(0)))
    lora.apply(model, [f"^{name}$"], rank=2, alpha=3.0, rngs=nnx.Rngs(1))
    layer = getattr(model, name)
    assert layer.lora_a.shape == a_shape and layer.lora_b.shape == b_shape
    _randomise_b(model)
    x = np.random.default_rng(2).normal(size=x_shape).astype(np.float32)
    graphdef, state = nnx.split(layer)
    call = jax.jit(lambda state, x: nnx.merge(graphdef, state)(x))
    y = call(state, x)
    kernel = layer.base.kernel[...] + layer.delta()
    expected = np.einsum(layer.base.einsum_str, x, kernel)
    if layer.base.bias is not None:
        expected = expected + layer.base.bias[...]
    np.testing.assert_allclose(y, expected, atol=1e-5)
    lora.merge(model)
    merged = jax.jit(lambda state, x: nnx.merge(*nnx.split(layer)[:1], state)(x))
    np.testing.assert_allclose(merged(nnx.state(layer), x), y, atol=1e-5)


class Dense(nnx.Module):
    """A custom bias-free dense layer, made wrappable with `lora.register`."""

    def __init__(self, rngs):
        self.kernel = nnx.Param(jax.random.normal(rngs.params(), (4, 6)))

    def __call__(self, x):
        return x @ self.kernel[...]


def test_custom_layers_register_and_bad_targets_raise():
    class Net(nnx.Module):
        def __init__(self, rngs):
            self.proj = Dense(rngs)
            self.head = nnx.Linear(6, 2, rngs=rngs)

    net = Net(nnx.Rngs(0))
    with pytest.raises(TypeError, match="cannot wrap Dense"):
        lora.LoRA(net.proj, 2, 2.0, rngs=nnx.Rngs(1))
    lora.register(Dense, lambda m: "...i,io->...o")
    assert lora.wrappable_paths(net) == ["head", "proj"]
    assert lora.apply(net, ["proj"], rank=2, alpha=2.0, rngs=nnx.Rngs(1)) == ["proj"]
    _randomise_b(net)
    x = jnp.ones((3, 4))
    expected = x @ (net.proj.base.kernel[...] + net.proj.delta())
    np.testing.assert_allclose(net.proj(x), expected, atol=1e-5)
    with pytest.raises(ValueError, match="matches no wrappable layer.*'head'"):
        lora.apply(net, ["proj"], rank=2, alpha=2.0, rngs=nnx.Rngs(1))  # already wrapped
    with pytest.raises(ValueError, match="LoRA rank must be >= 1"):
        lora.apply(net, ["head"], rank=0, alpha=2.0, rngs=nnx.Rngs(1))


def _loss_fn(graphdef, batch):
    def loss(*states):
        return point.train_loss(nnx.merge(graphdef, *states), batch, jax.random.key(3))[0]

    return loss


def test_optimizer_moves_only_adapters():
    model, batch = _lora_point_model(), _point_batch(2)
    graphdef, params = nnx.split(model, nnx.Param)
    mask = lora.trainable_mask(params)
    assert mask["blocks"][0]["attn"]["q"]["lora_a"] is True
    assert mask["blocks"][0]["attn"]["q"]["base"]["kernel"] is False
    tx = lora.optimizer(optax.adamw(1e-2, weight_decay=0.1), params)

    @jax.jit
    def step(params):
        grads = jax.grad(_loss_fn(graphdef, batch))(params)
        updates, _ = tx.update(grads, tx.init(params), params)
        return optax.apply_updates(params, updates)

    new = step(params)
    flat_old, flat_new = dict(nnx.to_flat_state(params)), dict(nnx.to_flat_state(new))
    n_lora = 0
    for path, old in flat_old.items():
        if isinstance(old, lora.LoRAParam):
            n_lora += 1
            if path[-1] == "lora_b":  # B = 0 had a gradient, so Adam moved every entry
                assert np.all(flat_new[path][...] != old[...]), path
        else:
            np.testing.assert_array_equal(flat_new[path][...], old[...], err_msg=str(path))
    assert n_lora == 2 * (TINY.depth * 6 + 1)


def test_split_on_lora_param_trains_adapters_through_jit():
    model, batch = _lora_point_model(), _point_batch(3)
    graphdef, adapters, frozen = nnx.split(model, lora.LoRAParam, ...)
    assert all(isinstance(v, lora.LoRAParam) for _, v in nnx.to_flat_state(adapters))
    tx = optax.adam(1e-2)
    loss_fn = _loss_fn(graphdef, batch)

    @jax.jit
    def step(adapters, opt_state, frozen):
        loss, grads = jax.value_and_grad(loss_fn)(adapters, frozen)
        updates, opt_state = tx.update(grads, opt_state, adapters)
        return optax.apply_updates(adapters, updates), opt_state, loss

    opt_state = tx.init(adapters)
    losses = []
    for _ in range(6):
        adapters, opt_state, loss = step(adapters, opt_state, frozen)
        losses.append(float(loss))
    assert losses[-1] < losses[0], losses
    assert_lowers(step, adapters, opt_state, frozen)
