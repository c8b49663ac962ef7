"""The optimiser and the train step: schedule endpoints, frozen parameters, weight-decay mask,
gradient accumulation, the non-finite guard, recompiles and portable lowering."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import nnx
from train_tiny import ArrayIterator, TinyConfig, loss_fn, tiny_optimizer_config

from vla3d_jax import sharding
from vla3d_jax.testing import assert_lowers
from vla3d_jax.train import state as state_lib
from vla3d_jax.train import step as step_lib
from vla3d_jax.train.optimizer import OptimizerConfig, decay_mask, make_optimizer, make_schedule


@pytest.fixture(scope="module")
def mesh():
    return sharding.make_mesh(sharding.MeshConfig(data=4, fsdp=2))


def _setup(mesh, opt_cfg, trainable=None, loss=loss_fn, seed=0, quick_compile=False):
    opt = make_optimizer(opt_cfg, trainable=trainable)
    graphdef, state = state_lib.create(TinyConfig().create, opt, mesh, jax.random.key(seed))
    step = step_lib.jit_train_step(
        step_lib.make_train_step(graphdef, opt, loss),
        state_lib.state_shardings(state),
        mesh,
        quick_compile,
    )
    return opt, graphdef, state, step


def _batch(mesh, index, **kw):
    return sharding.shard_batch(ArrayIterator(**kw).global_batch_at(index), mesh)


def _host(tree):
    return jax.tree.map(np.asarray, tree)


def test_schedule_endpoints():
    cfg = OptimizerConfig(peak_lr=1e-2, init_lr=1e-8, warmup_steps=10, end_lr=1e-6, total_steps=50)
    lr = make_schedule(cfg)
    assert float(lr(0)) == np.float32(1e-8)  # exact: optax's own warm-up gives 9.3e-9 here
    assert float(lr(5)) == pytest.approx(0.5 * (1e-8 + 1e-2), rel=1e-6)
    np.testing.assert_allclose(float(lr(10)), 1e-2, rtol=1e-6)
    np.testing.assert_allclose(float(lr(30)), 1e-6 + (1e-2 - 1e-6) / 2, rtol=1e-5)  # midpoint
    assert float(lr(50)) == np.float32(1e-6)
    assert float(lr(10_000)) == np.float32(1e-6)
    values = np.array([float(lr(i)) for i in range(51)])
    assert np.all(np.diff(values[:11]) > 0) and np.all(np.diff(values[10:]) < 0)
    # The paper's defaults.
    paper = make_schedule(OptimizerConfig(total_steps=5000))
    np.testing.assert_allclose([float(paper(i)) for i in (0, 1000, 5000)], [1e-8, 1e-5, 1e-6])


def test_config_errors_name_the_field():
    for bad, match in [
        (dict(total_steps=10, warmup_steps=10), "total_steps=10 must be greater"),
        (dict(peak_lr=0.0), "peak_lr must be > 0"),
        (dict(b2=1.0), "b2 must be in"),
        (dict(grad_clip_norm=0.0), "grad_clip_norm must be > 0 or None"),
        (dict(accumulate_steps=0), "accumulate_steps must be >= 1"),
        (dict(end_lr=float("nan")), "end_lr must be finite"),
    ]:
        with pytest.raises(ValueError, match=match):
            OptimizerConfig(**bad)


def test_decay_mask_skips_biases_and_scales():
    class Net(nnx.Module):
        def __init__(self, rngs):
            self.dense = nnx.Linear(3, 4, rngs=rngs)
            self.norm = nnx.LayerNorm(4, rngs=rngs)
            self.embed = nnx.Embed(5, 4, rngs=rngs)

    params = nnx.state(Net(nnx.Rngs(0)), nnx.Param)
    mask = nnx.to_pure_dict(decay_mask(params))
    assert mask == {
        "dense": {"kernel": True, "bias": False},
        "norm": {"scale": False, "bias": False},
        "embed": {"embedding": True},
    }


def test_weight_decay_shrinks_kernels_only(mesh):
    # A loss with zero gradient: AdamW's update is then the decoupled decay alone.
    def zero_loss(model, batch, rng):
        return 0.0 * jnp.sum(model(batch["x"])), {}

    cfg = tiny_optimizer_config(weight_decay=0.5, warmup_steps=0)
    _, _, state, step = _setup(mesh, cfg, loss=zero_loss)
    before = _host(nnx.to_pure_dict(state.params))
    state, metrics = step(state, _batch(mesh, 0), jax.random.key(1))
    after = _host(nnx.to_pure_dict(state.params))
    lr = 1e-2  # warmup_steps=0: the first update runs at the peak
    np.testing.assert_allclose(
        after["hidden"]["kernel"], before["hidden"]["kernel"] * (1 - lr / 2), rtol=1e-6
    )
    np.testing.assert_array_equal(after["hidden"]["bias"], before["hidden"]["bias"])
    assert float(metrics["grad_norm"]) == 0.0 and float(metrics["learning_rate"]) == np.float32(lr)


def _leaf(variable):
    (leaf,) = jax.tree.leaves(variable)  # version-proof: no Variable value-access API
    return leaf


def _adam_state(opt_state):
    def is_adam(x):
        return isinstance(x, optax.ScaleByAdamState)

    (adam,) = [s for s in jax.tree.leaves(opt_state, is_leaf=is_adam) if is_adam(s)]
    return adam


def _bits(x):
    return np.asarray(x).view(np.uint32)


def test_frozen_params_bit_identical_and_carry_no_moments(mesh):
    def freeze_hidden(params):
        return jax.tree_util.tree_map_with_path(
            lambda path, _: "hidden" not in jax.tree_util.keystr(path), params
        )

    opt, _, state, step = _setup(mesh, tiny_optimizer_config(), trainable=freeze_hidden)
    # A negative zero in a frozen leaf: `p + 0.0` would turn it into +0.0.
    params = jax.tree_util.tree_map_with_path(
        lambda path, x: (
            x.at[0].set(-0.0) if "['hidden']['bias']" in jax.tree_util.keystr(path) else x
        ),
        state.params,
    )
    state = state.replace(params=params)
    before = _host(nnx.to_pure_dict(state.params))
    for i in range(3):
        state, metrics = step(state, _batch(mesh, i), jax.random.key(1))
    after = _host(nnx.to_pure_dict(state.params))
    for name in ("kernel", "bias"):
        np.testing.assert_array_equal(_bits(after["hidden"][name]), _bits(before["hidden"][name]))
        assert not np.array_equal(after["out"][name], before["out"][name])
    assert np.signbit(after["hidden"]["bias"][0])

    # Adam moments exist for the trained leaves only.
    adam = _adam_state(state.opt_state)
    shapes = sorted(x.shape for x in jax.tree.leaves(adam.mu))
    assert shapes == sorted(x.shape for x in jax.tree.leaves(after["out"]))
    n_opt = sum(x.size for x in jax.tree.leaves(state.opt_state))
    n_out = sum(x.size for x in jax.tree.leaves(after["out"]))
    assert n_opt == 2 * n_out + 2  # mu + nu of the trained leaves, Adam's and the schedule's count
    # grad_norm covers trained leaves only: the frozen ones are not even differentiated.
    assert float(metrics["param_norm"]) == pytest.approx(
        float(optax.tree.norm(jax.tree.leaves(after["out"]))), rel=1e-6
    )
    assert _leaf(opt.trainable_mask(state.params)["hidden"]["kernel"]) is False


def test_mask_errors(mesh):
    with pytest.raises(ValueError, match="freezes every parameter"):
        _setup(mesh, tiny_optimizer_config(), trainable=lambda p: jax.tree.map(lambda _: False, p))
    with pytest.raises(ValueError, match="structure of the parameters"):
        _setup(mesh, tiny_optimizer_config(), trainable={"out": True})
    with pytest.raises(TypeError, match="Python bools"):
        _setup(mesh, tiny_optimizer_config(), trainable=lambda p: jax.tree.map(lambda _: 1, p))


def test_accumulation_of_micro_batches_equals_one_big_batch(mesh):
    k = 4
    no_noise = TinyConfig(noise=0.0)

    def run(cfg, batches):
        opt = make_optimizer(cfg)
        graphdef, state = state_lib.create(no_noise.create, opt, mesh, jax.random.key(0))
        step = step_lib.jit_train_step(
            step_lib.make_train_step(graphdef, opt, loss_fn), state_lib.state_shardings(state), mesh
        )
        history = []
        for b in batches:
            state, metrics = step(state, sharding.shard_batch(b, mesh), jax.random.key(1))
            history.append(_host(metrics))
        return _host(nnx.to_pure_dict(state.params)), history

    data = ArrayIterator(global_batch=8 * k, cfg=no_noise)
    big = [data.global_batch_at(i) for i in range(2)]
    micro = [{n: v[j * 8 : (j + 1) * 8] for n, v in b.items()} for b in big for j in range(k)]
    base = tiny_optimizer_config(grad_clip_norm=0.5)
    want, big_history = run(base, big)
    got, history = run(dataclasses.replace(base, accumulate_steps=k), micro)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=2e-5, atol=1e-7), got, want)
    # The update lands on every k-th micro-step, with the schedule counting updates.
    assert [h["update_norm"] > 0 for h in history] == [False, False, False, True] * 2
    assert [h["learning_rate"] for h in history[k:]] == [big_history[1]["learning_rate"]] * k


def test_quick_compile_gives_the_same_steps(mesh):
    """`quick_compile` (no LLVM optimisation on CPU) changes compile time; results agree to float
    rounding (reductions may be summed in another order)."""

    def run(quick):
        _, graphdef, state, step = _setup(
            mesh, tiny_optimizer_config(grad_clip_norm=0.5), quick_compile=quick
        )
        evaluate = step_lib.jit_eval_step(
            step_lib.make_eval_step(graphdef, loss_fn),
            state_lib.state_shardings(state),
            mesh,
            quick,
        )
        history = []
        for i in range(3):
            state, metrics = step(state, _batch(mesh, i), jax.random.key(i))
            history.append(_host(metrics))
        history.append(_host(evaluate(state, _batch(mesh, 9), jax.random.key(9))))
        return _host(nnx.to_pure_dict(state.params)), history

    want, got = run(False), run(True)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7), got, want)


def test_nonfinite_step_is_skipped(mesh):
    _, _, state, step = _setup(mesh, tiny_optimizer_config())
    state, _ = step(state, _batch(mesh, 0), jax.random.key(1))
    before = _host((state.params, state.opt_state))
    state, metrics = step(state, _batch(mesh, 1, nan_from=0), jax.random.key(1))
    assert float(metrics["nonfinite"]) == 1.0 and float(metrics["update_norm"]) == 0.0
    assert np.isnan(float(metrics["loss"]))
    after = _host((state.params, state.opt_state))
    jax.tree.map(lambda a, b: np.testing.assert_array_equal(_bits(a), _bits(b)), after, before)
    assert (int(state.step), int(state.nonfinite_streak), int(state.nonfinite_total)) == (2, 1, 1)
    state, metrics = step(state, _batch(mesh, 1, nan_from=0), jax.random.key(1))
    assert (int(state.nonfinite_streak), int(state.nonfinite_total)) == (2, 2)
    state, metrics = step(state, _batch(mesh, 2), jax.random.key(1))
    assert float(metrics["nonfinite"]) == 0.0 and float(metrics["update_norm"]) > 0
    assert (int(state.step), int(state.nonfinite_streak), int(state.nonfinite_total)) == (4, 0, 2)


def test_train_step_traces_once_and_lowers_for_tpu(mesh):
    traces = []

    def counting_loss(model, batch, rng):
        traces.append(1)
        return loss_fn(model, batch, rng)

    _, graphdef, state, step = _setup(mesh, tiny_optimizer_config(), loss=counting_loss)
    for i in range(3):
        state, metrics = step(state, _batch(mesh, i), jax.random.key(1))
    assert len(traces) == 1
    assert set(step_lib.TRAIN_METRICS) | {"mae"} == set(metrics)
    assert _leaf(state.params["out"]["kernel"]).sharding.spec == jax.sharding.PartitionSpec()
    assert_lowers(step, state, _batch(mesh, 0), jax.random.key(1))
    eval_step = step_lib.jit_eval_step(
        step_lib.make_eval_step(graphdef, loss_fn), state_lib.state_shardings(state), mesh
    )
    assert set(eval_step(state, _batch(mesh, 0), jax.random.key(2))) == {"loss", "mae"}
    assert_lowers(eval_step, state, _batch(mesh, 0), jax.random.key(2))


def test_flat_and_train_state_calls_run_one_program(mesh):
    _, _, state, step = _setup(mesh, tiny_optimizer_config())
    leaves = step.leaves(jax.tree.map(jnp.copy, state))  # `state` itself is donated below
    assert len(leaves) == len(jax.tree.leaves(state))
    for i in range(3):
        state, metrics = step(state, _batch(mesh, i), jax.random.key(1))
        leaves, flat_metrics = step.flat(leaves, _batch(mesh, i), jax.random.key(1))
        assert _host(metrics) == _host(flat_metrics)
    for a, b in zip(jax.tree.leaves(state), leaves, strict=True):
        assert a.sharding == b.sharding
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert int(leaves[step.index.step]) == 3 and int(leaves[step.index.nonfinite_streak]) == 0
    assert step.flat._cache_size() == 1
    jax.tree.map(np.testing.assert_array_equal, _host(step.state(leaves)), _host(state))


def test_bad_loss_fn_outputs_are_named(mesh):
    def vector_loss(model, batch, rng):
        return jnp.mean((model(batch["x"]) - batch["y"]) ** 2, axis=0), {}

    def reserved(model, batch, rng):
        return loss_fn(model, batch, rng)[0], {"grad_norm": 0.0}

    for fn, match in [(vector_loss, "float scalar loss"), (reserved, "'grad_norm' is reserved")]:
        _, _, state, step = _setup(mesh, tiny_optimizer_config(), loss=fn)
        with pytest.raises(ValueError, match=match):
            step(state, _batch(mesh, 0), jax.random.key(1))


def test_params_are_born_sharded_by_the_size_rule(mesh):
    opt = make_optimizer(tiny_optimizer_config())
    cfg = sharding.MeshConfig(fsdp=2, fsdp_min_size=32)
    _, state = state_lib.create(TinyConfig().create, opt, mesh, jax.random.key(0), cfg)
    kernel = _leaf(state.params["hidden"]["kernel"])  # [4, 16]: 64 elements, sharded
    assert kernel.sharding.spec == jax.sharding.PartitionSpec(None, "fsdp")
    assert {s.data.shape for s in kernel.addressable_shards} == {(4, 8)}
    adam = _adam_state(state.opt_state)
    assert _leaf(adam.mu["hidden"]["kernel"]).sharding.spec == kernel.sharding.spec
    assert _leaf(state.params["hidden"]["bias"]).sharding.spec == jax.sharding.PartitionSpec()


class _Counting(nnx.Module):
    """The tiny MLP plus a non-parameter variable the forward pass updates."""

    def __init__(self, rngs: nnx.Rngs):
        self.mlp = TinyConfig().create(rngs)
        self.calls = nnx.BatchStat(jnp.zeros((), jnp.float32))

    def __call__(self, x):
        self.calls[...] = self.calls[...] + 1.0
        return self.mlp(x)


def test_model_variables_are_carried_and_kept_on_skipped_steps(mesh):
    def counting_loss(model, batch, rng):
        err = model(batch["x"]) - batch["y"]
        return jnp.mean(err**2), {}

    opt = make_optimizer(tiny_optimizer_config())
    graphdef, state = state_lib.create(_Counting, opt, mesh, jax.random.key(0))
    assert jax.tree.leaves(state.model_state) and "calls" not in state.params
    step = step_lib.jit_train_step(
        step_lib.make_train_step(graphdef, opt, counting_loss),
        state_lib.state_shardings(state),
        mesh,
    )
    for i in range(2):
        state, _ = step(state, _batch(mesh, i), jax.random.key(1))
    state, metrics = step(state, _batch(mesh, 2, nan_from=0), jax.random.key(1))
    assert float(metrics["nonfinite"]) == 1.0
    assert float(_leaf(state.model_state["calls"])) == 2.0  # the skipped step's update is dropped
    assert float(state_lib.merge_model(graphdef, state).calls[...]) == 2.0


def test_models_holding_rng_streams_are_refused(mesh):
    class Noisy(nnx.Module):
        def __init__(self, rngs: nnx.Rngs):
            self.dropout = nnx.Dropout(0.5, rngs=rngs)

    with pytest.raises(ValueError, match="holds nnx.Rngs streams.*randomness is an argument"):
        state_lib.create(Noisy, make_optimizer(tiny_optimizer_config()), mesh, jax.random.key(0))
