"""Which parameters of the VLA model train: named policies as nnx filters and as bool pytrees
over the parameter state (for `optax.multi_transform` / `train.optimizer.make_optimizer`), and a
row mask that lets only chosen token ids of the embedding tables move.

Policies:

- "all": everything trains.
- "paper": the LLM (T5) is frozen except its input embedding `t5/shared` and output head
  `t5/lm_head` (whose rows the new interaction tokens need); the Q-Former with its projection
  trains (paper §4.2, REFERENCE.md). Unlike the paper, whose 3D features come from a frozen
  pretrained 2D network, our 3D encoder is trained from scratch, so it trains too; pass
  `train_backbone=False` to freeze its (e.g. pretrained, plugged-in) 2D backbone.
- "embeddings_only_new_tokens": the alignment stage. Only `t5/shared` and `t5/lm_head` are
  trainable leaves, and of them only the rows of the interaction tokens should move, which a
  leaf mask cannot say: chain `keep_token_rows(new_token_ids(cfg))` after the optimiser.
"""

from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx

from vla3d_jax.tokens import special_tokens

POLICIES = ("all", "paper", "embeddings_only_new_tokens")
# The embedding tables and the axis of each that runs over the vocabulary.
EMBEDDING_TABLES = {("t5", "shared", "embedding"): 0, ("t5", "lm_head", "kernel"): 1}
BACKBONE = ("encoder", "backbone")


def _check_policy(policy: str) -> None:
    if policy not in POLICIES:
        raise ValueError(f"unknown freezing policy {policy!r}; known: {', '.join(POLICIES)}")


def trains(path: Sequence[Any], policy: str, train_backbone: bool = True) -> bool:
    """Whether the parameter at `path` (names from the model root, e.g.
    ("t5", "encoder", "blocks", 0, "attn", "q", "kernel")) trains under `policy`."""
    _check_policy(policy)
    path = tuple(path)
    if not train_backbone and path[: len(BACKBONE)] == BACKBONE:
        return False
    if policy == "all":
        return True
    table = path in EMBEDDING_TABLES
    if policy == "paper":
        return table or path[:1] != ("t5",)
    return table


def trainable_filter(policy: str, train_backbone: bool = True) -> Callable[[tuple, Any], bool]:
    """An nnx filter `(path, value) -> bool` selecting what trains, e.g.
    `nnx.state(model, nnx.All(nnx.Param, trainable_filter("paper")))`."""
    _check_policy(policy)

    def selects(path: tuple, value: Any) -> bool:
        del value
        return trains(path, policy, train_backbone)

    return selects


def path_names(path: tuple) -> tuple[Any, ...]:
    """A pytree key path as plain names (list indices stay ints), without the trailing `.value`
    an nnx.Variable adds (a layer may itself be called "value")."""
    if path and isinstance(path[-1], jax.tree_util.GetAttrKey) and path[-1].name == "value":
        path = path[:-1]
    out = []
    for key in path:
        for attr in ("key", "name", "idx"):
            if hasattr(key, attr):
                out.append(getattr(key, attr))
                break
        else:
            out.append(key)
    return tuple(out)


def _paths(tree: Any) -> list[tuple[Any, ...]]:
    return [path_names(p) for p, _ in jax.tree_util.tree_leaves_with_path(tree)]


def trainable_mask(model_state: Any, policy: str = "paper", train_backbone: bool = True) -> Any:
    """A pytree of Python bools with the structure of `model_state` (an `nnx.State` of the VLA's
    parameters, its pure dict, or the module itself, whose `nnx.Param` state is used): True
    where the leaf trains. For `make_optimizer(cfg, trainable=functools.partial(trainable_mask,
    policy="paper"))` or `optax.multi_transform` labels.

    Raises a ValueError when the state lacks the T5 embedding tables a policy refers to.
    """
    _check_policy(policy)
    if isinstance(model_state, nnx.Module):
        model_state = nnx.state(model_state, nnx.Param)
    if policy != "all":
        missing = set(EMBEDDING_TABLES) - set(_paths(model_state))
        if missing:
            names = ", ".join("/".join(map(str, m)) for m in sorted(missing))
            raise ValueError(
                f"policy {policy!r} needs the VLA's T5 embedding tables, but the state has no "
                f"{names}: pass the parameters of a `VLA` (paths from the model root)"
            )
    return jax.tree_util.tree_map_with_path(
        lambda path, _: trains(path_names(path), policy, train_backbone), model_state
    )


def new_token_ids(cfg: Any) -> np.ndarray:
    """Ids [779] of the interaction tokens of a `VLAConfig` (contiguous from first_special_id)."""
    first = cfg.first_special_id
    return np.arange(first, first + len(special_tokens()), dtype=np.int32)


def mask_token_rows(tree: Any, token_ids: Sequence[int] | np.ndarray) -> Any:
    """Zero the vocabulary rows outside `token_ids` of `t5/shared/embedding` [V, D] and
    `t5/lm_head/kernel` [D, V] in `tree` (gradients or updates, structured like the
    parameters); every other leaf is returned as it is."""
    token_ids = np.asarray(token_ids)
    if token_ids.ndim != 1 or not np.issubdtype(token_ids.dtype, np.integer):
        raise ValueError(
            f"token_ids must be a 1-D int array, got {token_ids.dtype} {token_ids.shape}"
        )
    found = []

    def leaf(path, x):
        axis = EMBEDDING_TABLES.get(path_names(path))
        if axis is None:
            return x
        vocab = x.shape[axis]
        if token_ids.size and (token_ids.min() < 0 or token_ids.max() >= vocab):
            raise ValueError(f"token_ids must lie in [0, {vocab}), the rows of {path_names(path)}")
        found.append(path)
        keep = np.zeros(vocab, bool)
        keep[token_ids] = True
        shape = [1] * x.ndim
        shape[axis] = vocab
        return jnp.where(keep.reshape(shape), x, jnp.zeros_like(x))

    out = jax.tree_util.tree_map_with_path(leaf, tree)
    if not found:
        raise ValueError(
            "mask_token_rows found neither t5/shared/embedding nor t5/lm_head/kernel in the tree"
        )
    return out


def keep_token_rows(token_ids: Sequence[int] | np.ndarray) -> optax.GradientTransformation:
    """An optax transformation zeroing every update row of the embedding tables outside
    `token_ids` (see `mask_token_rows`). Chain it *after* the optimiser, so that neither Adam
    moments nor weight decay move the other rows: `optax.chain(adamw, keep_token_rows(ids))`."""

    def init(params):
        del params
        return optax.EmptyState()

    def update(updates, state, params=None):
        del params
        return mask_token_rows(updates, token_ids), state

    return optax.GradientTransformation(init, update)
