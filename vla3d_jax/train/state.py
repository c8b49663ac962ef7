"""The train state: a pytree of everything a train step replaces, born sharded on the mesh.

The model's structure (`nnx.GraphDef`) stays outside as a static value; the state holds its
arrays. Creation is shape-first: `jax.eval_shape` of the initialiser gives every leaf's shape,
the size rule of `vla3d_jax.sharding` gives its sharding, and the real initialiser runs once
(`sharding.jit_once`: on the host's CPU for an accelerator mesh), each device receiving only its
slices, so no device ever holds a whole FSDP-sharded parameter.
"""

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx, struct
from jax.sharding import Mesh

from vla3d_jax import sharding
from vla3d_jax.sharding import MeshConfig
from vla3d_jax.train.optimizer import Optimizer

# Builds the model from its construction randomness, e.g. `ModelConfig.create`.
ModelFn = Callable[[nnx.Rngs], nnx.Module]


@struct.dataclass
class TrainState:
    step: jax.Array  # int32 []: train steps taken (micro-batches consumed, skipped ones too)
    params: nnx.State  # the model's nnx.Param variables, float32
    model_state: nnx.State  # its other variables (e.g. batch statistics); often empty
    opt_state: optax.OptState  # moments, counts and accumulated gradients of the optimiser
    nonfinite_streak: jax.Array  # int32 []: consecutive steps skipped for non-finite loss/grads
    nonfinite_total: jax.Array  # int32 []: all steps skipped so far


def split_model(model: nnx.Module) -> tuple[nnx.GraphDef, nnx.State, nnx.State]:
    """`(graphdef, params, model_state)`: the nnx.Param variables and all the others."""
    return nnx.split(model, nnx.Param, ...)


def merge_model(graphdef: nnx.GraphDef, state: TrainState) -> nnx.Module:
    """The module that `state` holds the variables of."""
    return nnx.merge(graphdef, state.params, state.model_state)


def _check_no_rng_streams(model: nnx.Module) -> None:
    streams = nnx.state(model, nnx.RngState)
    if jax.tree.leaves(streams):
        paths = [jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_leaves_with_path(streams)]
        raise ValueError(
            f"the model holds nnx.Rngs streams ({', '.join(paths[:4])}); randomness is an "
            "argument here: use rngs only at construction and draw dropout/noise from the "
            "loss_fn's rng (e.g. `model(x, rngs=nnx.Rngs(rng))`)"
        )


def abstract_state(
    model_fn: ModelFn,
    optimizer: Optimizer,
    mesh: Mesh,
    rng: jax.Array,
    mesh_cfg: MeshConfig | None = None,
) -> tuple[nnx.GraphDef, TrainState, Callable[..., TrainState]]:
    """The model's graphdef, the train state as `jax.ShapeDtypeStruct`s carrying their
    shardings (a restore target), and `init(loaded=None) -> TrainState`, which allocates it
    sharded.

    `loaded` is a list with one entry per parameter leaf (in `jax.tree.leaves(params)` order):
    an array on the leaf's sharding that the state takes as it is (pretrained weights), or None
    where the model's own initialiser runs. The initialisers of the loaded leaves drop out of
    the compiled program, so a run that starts from trained weights does not compile them.
    Nothing is allocated here. `rng` is a JAX PRNG key (typed or raw).
    """
    mesh_cfg = mesh_cfg or MeshConfig()
    if isinstance(rng, jax.Array) and not rng.is_fully_addressable:
        rng = rng.addressable_data(0)  # a replicated key: every process holds the same value
    key_data = np.asarray(jax.random.key_data(rng))
    impl = jax.random.key_impl(rng) if jnp.issubdtype(rng.dtype, jax.dtypes.prng_key) else None

    def init_fn(data: jax.Array, loaded: list | None) -> TrainState:
        key = jax.random.wrap_key_data(data, impl=impl) if impl else data
        model = model_fn(nnx.Rngs(key))
        _, params, model_state = split_model(model)
        if loaded is not None:
            fresh, treedef = jax.tree.flatten(params)
            if len(loaded) != len(fresh):
                raise ValueError(f"{len(loaded)} loaded entries for {len(fresh)} parameter leaves")
            params = treedef.unflatten(
                [x if given is None else given for x, given in zip(fresh, loaded, strict=True)]
            )
        return TrainState(
            step=jnp.zeros((), jnp.int32),
            params=params,
            model_state=model_state,
            opt_state=optimizer.init(params),
            nonfinite_streak=jnp.zeros((), jnp.int32),
            nonfinite_total=jnp.zeros((), jnp.int32),
        )

    abstract_model = nnx.eval_shape(lambda: model_fn(nnx.Rngs(0)))
    _check_no_rng_streams(abstract_model)
    graphdef, _, _ = split_model(abstract_model)
    shapes = jax.eval_shape(init_fn, key_data, None)
    shardings = sharding.param_shardings(mesh, shapes, mesh_cfg)
    abstract = jax.tree.map(
        lambda s, sh: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=sh), shapes, shardings
    )
    jitted = sharding.jit_once(init_fn, mesh, shardings)

    def init(loaded: list | None = None) -> TrainState:
        return jitted(key_data, loaded)

    return graphdef, abstract, init


def state_shardings(abstract: TrainState) -> TrainState:
    """The `NamedSharding` of every leaf of an abstract (or concrete) train state."""
    return jax.tree.map(lambda x: x.sharding, abstract)


def create(
    model_fn: ModelFn,
    optimizer: Optimizer,
    mesh: Mesh,
    rng: jax.Array,
    mesh_cfg: MeshConfig | None = None,
) -> tuple[nnx.GraphDef, TrainState]:
    """Build `model_fn(nnx.Rngs(rng))` and its optimiser state directly on their devices.

    Parameters are replicated or FSDP-sharded by `mesh_cfg`'s size rule (the optimiser moments
    follow the parameters they belong to); counters are replicated.
    """
    graphdef, _, init = abstract_state(model_fn, optimizer, mesh, rng, mesh_cfg)
    return graphdef, init()
