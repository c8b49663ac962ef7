"""Parameters by path: a pure dict of arrays (a checkpoint's or a converter's) as {names: array},
and model states filled from it, leaf by leaf, with errors that name the source and the path."""

from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from vla3d_jax import sharding
from vla3d_jax.models import freeze


def param_names(path: tuple) -> tuple[str, ...]:
    """A parameter's key path as names from the model root (list indices as strings)."""
    return tuple(map(str, freeze.path_names(path)))


def is_adapter(names: tuple[str, ...]) -> bool:
    """Whether a parameter is a LoRA adapter weight (`models.lora`), which no source holds."""
    return names[-1:] in (("lora_a",), ("lora_b",))


def base_key(names: tuple[str, ...]) -> tuple[str, ...]:
    """A parameter's names with LoRA wrappers' `base` level dropped: its path in the model the
    adapters were applied to."""
    return tuple(n for n in names if n != "base")


def flatten(tree: Any, prefix: tuple = ()) -> dict[tuple[str, ...], np.ndarray]:
    """A nested pure dict as {path of names: host array}."""
    if isinstance(tree, Mapping):
        out = {}
        for k, v in tree.items():
            out |= flatten(v, prefix + (str(k),))
        return out
    return {prefix: np.asarray(tree)}


def placed_like(value: np.ndarray, x: Any, where: str, key: tuple[str, ...]) -> jax.Array:
    """`value` cast to `x`'s dtype and laid out on `x`'s sharding (each device gets its own
    slice of the host array); a shape other than `x`'s names `where` and the parameter."""
    value = np.asarray(value)
    if value.shape != x.shape:
        raise ValueError(
            f"{where}: parameter {'/'.join(key)} has shape {value.shape}, this model "
            f"{x.shape} (another preset?)"
        )
    return sharding.place(value.astype(x.dtype), x.sharding)


def restored(state: Any, flat: Mapping[tuple[str, ...], np.ndarray], where: str) -> Any:
    """`state` (abstract or not) with every leaf taken from `flat` by its names, as device
    arrays of the leaf's dtype; a leaf `flat` lacks names `where`."""

    def leaf(path, x):
        key = param_names(path)
        if key not in flat:
            raise ValueError(f"{where}: the checkpoint lacks parameter {'/'.join(key)}")
        return jnp.asarray(flat[key], x.dtype)

    return jax.tree_util.tree_map_with_path(leaf, state)
