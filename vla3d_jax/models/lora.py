"""LoRA adapters for any NNX model: wrap chosen linear / einsum layers by path, train only them.

`apply(model, targets, rank, alpha, rngs)` replaces, in place, every supported layer whose path
(e.g. "blocks/3/attn/q") matches one of the `targets` regexes by a `LoRA` wrapper computing
`base(x) + (alpha / rank) * (x A) B`, with A small random and B zero, so the wrapped model starts
out identical to the original. The adapter weights are `LoRAParam`s (an `nnx.Param` subclass), so

    graphdef, lora_params, frozen = nnx.split(model, LoRAParam, ...)

separates what trains from what does not, and `optimizer(tx, params)` wraps an optax optimizer so
that, over the full parameter state, only the adapters move. `merge` folds the adapters into the
base kernels (for export or fast inference), `unmerge` takes them out again.

Supported layers: `nnx.Linear` and `nnx.Einsum` (any equation `lhs,kernel->out`), plus any layer
type registered with `register(cls, einsum_of)` (a function giving its equation, for a bias-free
dense layer e.g. `lambda m: "...i,io->...o"`). For a kernel with several axes, the axes it shares
with the input form the adapter's input side and the rest its output side: the update is a
rank-r matrix over (input axes) x (output axes), reshaped to the kernel.
"""

import functools
import math
import re
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx

LoRAParam = nnx.LoRAParam  # flax's nnx.Param subclass for adapter weights

_EINSUM_OF: dict[type, Callable[[nnx.Module], str]] = {
    nnx.Linear: lambda m: "...i,io->...o",
    nnx.Einsum: lambda m: m.einsum_str,
}


def register(cls: type, einsum_of: Callable[[nnx.Module], str]) -> None:
    """Make layers of type `cls` (with a `kernel` Param, applied as `einsum(eq, x, kernel)` plus
    any bias) wrappable; `einsum_of(layer)` returns that equation."""
    _EINSUM_OF[cls] = einsum_of


def _einsum_of(layer: nnx.Module) -> str | None:
    for cls in type(layer).__mro__:
        if cls in _EINSUM_OF:
            return _EINSUM_OF[cls](layer)
    return None


class _Equation:
    """The adapter's two einsums derived from a layer's `lhs,kernel->out`."""

    def __init__(self, equation: str, kernel_shape: tuple[int, ...]):
        eq = equation.replace(" ", "")
        try:
            inputs, out = eq.split("->")
            lhs, kernel = inputs.split(",")
        except ValueError:
            raise ValueError(f"LoRA needs an einsum 'lhs,kernel->out', got {equation!r}") from None
        if len(kernel) != len(kernel_shape) or "." in kernel:
            raise ValueError(f"einsum {equation!r}: kernel axes {kernel!r} vs shape {kernel_shape}")
        rank_letter = next(c for c in "rzyxwvutsqponmlkjihgfedcba" if c not in eq)
        in_axes = [i for i, c in enumerate(kernel) if c in lhs]
        out_axes = [i for i, c in enumerate(kernel) if c not in lhs]
        if not in_axes or not out_axes:
            raise ValueError(f"einsum {equation!r}: LoRA needs kernel axes on both sides")
        ins, outs = "".join(kernel[i] for i in in_axes), "".join(kernel[i] for i in out_axes)
        kept = "".join(c for c in lhs if c in out or c == ".")
        self.down = f"{lhs},{ins}{rank_letter}->{kept}{rank_letter}"  # x A
        self.up = f"{kept}{rank_letter},{rank_letter}{outs}->{out}"  # (x A) B
        self.in_shape = tuple(kernel_shape[i] for i in in_axes)
        self.out_shape = tuple(kernel_shape[i] for i in out_axes)
        # (A B) comes out as [*in_axes, *out_axes]; this puts it back in kernel order.
        self.to_kernel = tuple(np.argsort(in_axes + out_axes))


def _delta(a: jax.Array, b: jax.Array, equation: str, kernel_shape: tuple[int, ...]) -> jax.Array:
    """A [*in, r] @ B [r, *out], transposed into the layout of the kernel."""
    eq = _Equation(equation, tuple(kernel_shape))
    rank = a.shape[-1]
    full = (a.reshape(-1, rank) @ b.reshape(rank, -1)).reshape(eq.in_shape + eq.out_shape)
    return jnp.transpose(full, eq.to_kernel)


@functools.partial(jax.jit, static_argnames=("equation", "scale"))
def _fold(kernel: jax.Array, a: jax.Array, b: jax.Array, equation: str, scale: float) -> jax.Array:
    """kernel + scale * (A B), computed in float32 and returned in the kernel's dtype."""
    delta = _delta(a.astype(jnp.float32), b.astype(jnp.float32), equation, kernel.shape)
    return (kernel.astype(jnp.float32) + scale * delta).astype(kernel.dtype)


class LoRA(nnx.Module):
    """A wrapped layer: `base(x) + scale * (x A) B`, scale = alpha / rank.

    lora_a: [*input-side kernel axes, rank]; lora_b: [rank, *output-side kernel axes].
    After `merge` the base kernel holds the update and the adapter path is skipped.
    """

    def __init__(self, base: nnx.Module, rank: int, alpha: float, *, rngs: nnx.Rngs):
        equation = _einsum_of(base)
        if equation is None:
            raise TypeError(f"LoRA cannot wrap {type(base).__name__}: register() it first")
        if rank < 1:
            raise ValueError(f"LoRA rank must be >= 1, got {rank}")
        kernel = base.kernel[...]
        eq = _Equation(equation, kernel.shape)
        fan_in = math.prod(eq.in_shape)
        self.base = base
        self.equation = equation
        self.rank, self.alpha, self.scale = rank, float(alpha), float(alpha) / rank
        self.merged = False
        # A ~ N(0, 1 / fan_in) as a default dense init; B = 0 makes the update start at zero.
        std = 1.0 / math.sqrt(fan_in)
        a = std * jax.random.normal(rngs.params(), (*eq.in_shape, rank), jnp.float32)
        self.lora_a = LoRAParam(a)
        self.lora_b = LoRAParam(jnp.zeros((rank, *eq.out_shape), jnp.float32))

    def delta(self) -> jax.Array:
        """The update scale * A B in the layout of the base kernel (float32)."""
        delta = _delta(self.lora_a[...], self.lora_b[...], self.equation, self.base.kernel.shape)
        return self.scale * delta

    def _add_update(self, sign: float) -> None:
        kernel = self.base.kernel
        kernel[...] = _fold(
            kernel[...], self.lora_a[...], self.lora_b[...], self.equation, sign * self.scale
        )

    def __call__(self, x: jax.Array, *args: Any, **kwargs: Any) -> jax.Array:
        """Same arguments and result as the base layer."""
        y = self.base(x, *args, **kwargs)
        if self.merged:
            return y
        # nnx.Einsum also takes its equation at call time.
        equation = kwargs.get("einsum_str") or self.equation
        eq = _Equation(equation, self.base.kernel.shape)
        dtype = y.dtype
        a, b = self.lora_a[...].astype(dtype), self.lora_b[...].astype(dtype)
        h = jnp.einsum(eq.down, jnp.asarray(x).astype(dtype), a)
        return y + self.scale * jnp.einsum(eq.up, h, b)


def _path_str(path: tuple) -> str:
    return "/".join(str(p) for p in path)


def _layers(model: nnx.Module) -> list[tuple[tuple, nnx.Module]]:
    """(path, module) of every module in the graph, the root excluded."""
    return [(p, m) for p, m in nnx.iter_graph(model) if isinstance(m, nnx.Module) and p]


def _set_child(parent: Any, key: Any, child: nnx.Module) -> None:
    if isinstance(key, int):  # an element of an nnx.List
        parent[key] = child
    else:
        setattr(parent, key, child)


def _get_child(parent: Any, key: Any) -> Any:
    return parent[key] if isinstance(key, int) else getattr(parent, key)


def wrappable_paths(model: nnx.Module) -> list[str]:
    """Paths of the layers `apply` could wrap (supported types, not already wrapped), sorted."""
    inside_lora = {p + ("base",) for p, m in _layers(model) if isinstance(m, LoRA)}
    return sorted(
        _path_str(p)
        for p, m in _layers(model)
        if _einsum_of(m) is not None and p not in inside_lora and not isinstance(m, LoRA)
    )


def apply(
    model: nnx.Module,
    targets: Sequence[str],
    rank: int,
    alpha: float,
    rngs: nnx.Rngs,
) -> list[str]:
    """Wrap, in place, each supported layer whose "/"-joined path `re.search`es a target regex.

    Returns the wrapped paths. A target matching no layer raises, listing the wrappable paths.
    """
    if isinstance(targets, str):
        targets = (targets,)
    candidates = wrappable_paths(model)
    chosen = {p: [t for t in targets if re.search(t, p)] for p in candidates}
    for target in targets:
        if not any(target in hits for hits in chosen.values()):
            raise ValueError(
                f"LoRA target {target!r} matches no wrappable layer; wrappable: {candidates}"
            )
    wrapped = [p for p, hits in chosen.items() if hits]
    modules = {_path_str(p): (p, m) for p, m in _layers(model)}
    for name in wrapped:
        path, layer = modules[name]
        parent = model
        for key in path[:-1]:
            parent = _get_child(parent, key)
        _set_child(parent, path[-1], LoRA(layer, rank, alpha, rngs=rngs))
    return wrapped


def adapters(model: nnx.Module) -> list[tuple[str, LoRA]]:
    """(path, wrapper) of every LoRA wrapper in the model."""
    return [(_path_str(p), m) for p, m in _layers(model) if isinstance(m, LoRA)]


def merge(model: nnx.Module) -> None:
    """Fold every adapter into its base kernel, in place; the adapter path is then skipped.

    The merged flag is static (part of the graphdef): `nnx.split` the model again afterwards.
    """
    for _, lora in adapters(model):
        if not lora.merged:
            lora._add_update(+1.0)
            lora.merged = True


def unmerge(model: nnx.Module) -> None:
    """Undo `merge`: subtract each adapter's update from its base kernel, in place."""
    for _, lora in adapters(model):
        if lora.merged:
            lora._add_update(-1.0)
            lora.merged = False


def _is_variable(x: Any) -> bool:
    return isinstance(x, nnx.Variable)


def trainable_mask(params: Any) -> Any:
    """For an nnx.State of parameters: a prefix pytree with True at each LoRAParam, False at every
    other variable. Use it with `optax.multi_transform` (see `optimizer`), not `optax.masked`:
    `optax.masked` passes the raw gradient through as the update of masked-out leaves."""
    return jax.tree.map(lambda v: isinstance(v, LoRAParam), params, is_leaf=_is_variable)


def optimizer(tx: optax.GradientTransformation, params: Any) -> optax.GradientTransformation:
    """`tx` on the adapter weights of `params` (an nnx.State), zero updates on everything else, so
    `optax.apply_updates` leaves the base parameters bit-identical."""
    labels = jax.tree.map(
        lambda v: "lora" if isinstance(v, LoRAParam) else "frozen", params, is_leaf=_is_variable
    )
    return optax.multi_transform({"lora": tx, "frozen": optax.set_to_zero()}, labels)
