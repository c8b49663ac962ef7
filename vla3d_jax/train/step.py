"""Generic train and eval steps: a stage supplies `loss_fn(model, batch, rng) -> (loss, metrics)`.

The steps are pure functions of pytrees (`nnx.merge` inside, the graphdef closed over), meant for
`jax.jit` with the state donated (`jit_train_step`, over the state's leaves). A step whose loss
or trainable gradients are not finite leaves the parameters, model variables and optimiser state
exactly as they were; it still advances `step` (a fresh rng and the next batch follow) and the
non-finite counters, and reports `nonfinite = 1`.
"""

from collections.abc import Callable, Mapping
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import nnx
from jax.sharding import Mesh

from vla3d_jax import sharding
from vla3d_jax.train.optimizer import Optimizer
from vla3d_jax.train.state import TrainState, split_model

Batch = Mapping[str, Any]
Metrics = dict[str, jax.Array]
# loss_fn(model, batch, rng) -> (scalar float loss, dict of scalar metrics)
LossFn = Callable[[nnx.Module, Batch, jax.Array], tuple[jax.Array, Mapping[str, jax.Array]]]
TRAIN_METRICS = ("loss", "grad_norm", "param_norm", "update_norm", "learning_rate", "nonfinite")


def _scalar_metrics(loss: jax.Array, metrics: Mapping[str, jax.Array]) -> Metrics:
    loss = jnp.asarray(loss)
    if loss.shape != () or not jnp.issubdtype(loss.dtype, jnp.floating):
        raise ValueError(f"loss_fn must return a float scalar loss, got {loss.dtype}{loss.shape}")
    if not isinstance(metrics, Mapping):
        raise TypeError(f"loss_fn must return (loss, dict of metrics), got {type(metrics)}")
    out = {"loss": loss.astype(jnp.float32)}
    for name, value in metrics.items():
        value = jnp.asarray(value)
        if name in TRAIN_METRICS:
            raise ValueError(f"loss_fn metric name {name!r} is reserved for the train step")
        if value.shape != ():
            raise ValueError(f"loss_fn metric {name!r} must be a scalar, got shape {value.shape}")
        out[name] = value.astype(jnp.float32)
    return out


def _trained(tree: Any, mask: Any) -> list[jax.Array]:
    """The leaves of `tree` (structured like the parameters) where `mask` is True."""
    leaves, masks = jax.tree.leaves(tree), jax.tree.leaves(mask)
    if len(leaves) != len(masks):
        raise ValueError(f"{len(leaves)} leaves against a trainable mask of {len(masks)}")
    return [x for x, m in zip(leaves, masks, strict=True) if m]


def _norm(leaves: list[jax.Array]) -> jax.Array:
    return optax.tree.norm(leaves).astype(jnp.float32) if leaves else jnp.zeros((), jnp.float32)


def make_train_step(
    graphdef: nnx.GraphDef, optimizer: Optimizer, loss_fn: LossFn
) -> Callable[[TrainState, Batch, jax.Array], tuple[TrainState, Metrics]]:
    """The pure `train_step(state, batch, rng) -> (state, metrics)`.

    The step's randomness is `fold_in(rng, state.step)`, so one base key serves the whole run.
    Metrics (float32 scalars): the loss_fn's own, `loss`, `grad_norm` (trainable gradients,
    before clipping), `param_norm` (trainable parameters after the step), `update_norm` (the
    change applied; 0 between accumulation boundaries and on skipped steps), `learning_rate`
    (of the update this step contributes to) and `nonfinite` (1 if the step was skipped).
    """

    def train_step(state: TrainState, batch: Batch, rng: jax.Array) -> tuple[TrainState, Metrics]:
        rng = jax.random.fold_in(rng, state.step)
        mask = optimizer.trainable_mask(state.params)

        def compute(params):
            # Fresh variables created under this trace, so the forward pass may update them
            # (e.g. batch statistics); the state's own belong to the outer jit trace.
            model_state = jax.tree.map(lambda x: x, state.model_state)
            model = nnx.merge(graphdef, params, model_state)
            loss, metrics = loss_fn(model, batch, rng)
            _, _, model_state = split_model(model)
            return jnp.asarray(loss, jnp.float32), (_scalar_metrics(loss, metrics), model_state)

        (loss, (metrics, model_state)), grads = jax.value_and_grad(compute, has_aux=True)(
            state.params
        )
        picked = _trained(grads, mask)
        finite = jnp.isfinite(loss)
        for g in picked:
            finite &= jnp.all(jnp.isfinite(g))

        updates, opt_state = optimizer.tx.update(grads, state.opt_state, state.params)
        # Frozen leaves pass straight through (bit-identical, even -0.0); trained ones move.
        params = jax.tree.map(
            lambda m, p, u: (p + u).astype(p.dtype) if m else p, mask, state.params, updates
        )

        def keep_if_finite(new, old):
            return jax.tree.map(lambda n, o: jnp.where(finite, n, o), new, old)

        new_params = keep_if_finite(params, state.params)
        applied = [jnp.where(finite, u, 0) for u in _trained(updates, mask)]
        skipped = (~finite).astype(jnp.int32)
        new_state = TrainState(
            step=state.step + 1,
            params=new_params,
            model_state=keep_if_finite(model_state, state.model_state),
            opt_state=keep_if_finite(opt_state, state.opt_state),
            nonfinite_streak=(state.nonfinite_streak + 1) * skipped,
            nonfinite_total=state.nonfinite_total + skipped,
        )
        metrics |= {
            "grad_norm": _norm(picked),
            "param_norm": _norm(_trained(new_params, mask)),
            "update_norm": _norm(applied),
            "learning_rate": optimizer.learning_rate(state.opt_state),
            "nonfinite": skipped.astype(jnp.float32),
        }
        return new_state, metrics

    return train_step


def make_eval_step(
    graphdef: nnx.GraphDef, loss_fn: LossFn
) -> Callable[[TrainState, Batch, jax.Array], Metrics]:
    """The pure `eval_step(state, batch, rng) -> metrics`: the loss_fn's metrics and `loss`,
    with no gradient and no change to the state. `rng` is used as given."""

    def eval_step(state: TrainState, batch: Batch, rng: jax.Array) -> Metrics:
        model = nnx.merge(graphdef, state.params, state.model_state)
        loss, metrics = loss_fn(model, batch, rng)
        return _scalar_metrics(loss, metrics)

    return eval_step


class TrainStep:
    """A jitted train step (`jit_train_step`), callable two ways on one compiled program.

    `step(state, batch, rng) -> (state, metrics)` takes and returns a `TrainState`.
    `step.flat(leaves, batch, rng) -> (leaves, metrics)` takes and returns the state's leaves
    (`step.leaves(state)`, `step.state(leaves)`), for loops that call it every step: jit
    flattens and rebuilds a TrainState's nnx containers in Python on every call, one
    `nnx.Variable` per leaf, which for the small model (734 leaves) costs more than the
    dispatch itself. `step.index` is the state with each leaf replaced by its position in
    `leaves` (e.g. `leaves[step.index.nonfinite_streak]`).
    """

    def __init__(
        self,
        train_step: Callable[[TrainState, Batch, jax.Array], tuple[TrainState, Metrics]],
        state_shardings: TrainState,
        mesh: Mesh,
        quick_compile: bool = False,
    ):
        shardings, self.treedef = jax.tree.flatten(state_shardings)
        self.index: TrainState = self.treedef.unflatten(list(range(len(shardings))))

        def flat_step(leaves, batch, rng):
            state, metrics = train_step(self.treedef.unflatten(leaves), batch, rng)
            out, treedef = jax.tree.flatten(state)
            if treedef != self.treedef:
                raise ValueError(
                    f"the train step returned a state of another structure: {treedef}, "
                    f"expected {self.treedef}"
                )
            return out, metrics

        replicated = sharding.replicated(mesh)
        self.flat = jax.jit(
            flat_step,
            in_shardings=(shardings, sharding.batch_sharding(mesh), replicated),
            out_shardings=(shardings, replicated),
            donate_argnums=(0,),
            compiler_options=sharding.quick_compile_options(mesh, quick_compile),
        )

    def leaves(self, state: TrainState) -> list[Any]:
        return self.treedef.flatten_up_to(state)

    def state(self, leaves: list[Any]) -> TrainState:
        return self.treedef.unflatten(leaves)

    def __call__(self, state: TrainState, batch: Batch, rng: jax.Array):
        leaves, metrics = self.flat(self.leaves(state), batch, rng)
        return self.state(leaves), metrics

    def trace(self, state: TrainState, batch: Batch, rng: jax.Array):
        """`jax.jit`'s trace of the flat program (for lowering to other platforms)."""
        return self.flat.trace(self.leaves(state), batch, rng)


def jit_train_step(
    train_step: Callable[[TrainState, Batch, jax.Array], tuple[TrainState, Metrics]],
    state_shardings: TrainState,
    mesh: Mesh,
    quick_compile: bool = False,
) -> TrainStep:
    """`jax.jit` of a train step (see `TrainStep`): state donated and kept on its shardings,
    batch on the mesh's batch sharding, rng and metrics replicated. `quick_compile`: compile
    with `sharding.quick_compile_options` (for short runs on CPU)."""
    return TrainStep(train_step, state_shardings, mesh, quick_compile)


def jit_eval_step(
    eval_step: Callable[[TrainState, Batch, jax.Array], Metrics],
    state_shardings: TrainState,
    mesh: Mesh,
    quick_compile: bool = False,
) -> Callable[[TrainState, Batch, jax.Array], Metrics]:
    """`jax.jit` of an eval step (nothing donated) with the train step's shardings;
    `quick_compile` as for `jit_train_step`."""
    replicated = sharding.replicated(mesh)
    return jax.jit(
        eval_step,
        in_shardings=(state_shardings, sharding.batch_sharding(mesh), replicated),
        out_shardings=replicated,
        compiler_options=sharding.quick_compile_options(mesh, quick_compile),
    )
