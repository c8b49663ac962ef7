"""Assertions shared by the test suite: portability of jitted entry points.

Every jitted entry point must lower for TPU as well as CPU (and so carry no CUDA-only custom
call). Lowering for TPU needs no TPU: `jit(f).trace(...).lower(lowering_platforms=...)` works on
a CPU-only machine.
"""

from collections.abc import Callable, Sequence
from typing import Any

import jax

_CUDA_ONLY_MARKERS = ("__gpu$", "cu_threefry", "triton", "mosaic_gpu", "cudnn", "cublas")


def assert_lowers(
    fn: Callable[..., Any],
    *args: Any,
    platforms: Sequence[str] = ("cpu", "tpu"),
    static_argnums: int | Sequence[int] = (),
    **kwargs: Any,
) -> dict[str, str]:
    """Assert that `jax.jit(fn)` lowers for each platform in `platforms`; return the StableHLO.

    `fn` may already be jitted. Arguments may be arrays or `jax.ShapeDtypeStruct`s. Fails with
    the platform named if lowering raises, or if the module holds a custom call known to exist on
    CUDA only.
    """
    jitted = fn if hasattr(fn, "trace") else jax.jit(fn, static_argnums=static_argnums)
    traced = jitted.trace(*args, **kwargs)
    texts = {}
    for platform in platforms:
        try:
            lowered = traced.lower(lowering_platforms=(platform,))
        except Exception as err:  # noqa: BLE001 - re-raised with the platform named
            raise AssertionError(
                f"{getattr(fn, '__name__', fn)!r} does not lower for {platform!r}: {err}"
            ) from err
        text = lowered.as_text()
        for marker in _CUDA_ONLY_MARKERS:
            if marker in text and platform != "cuda":
                raise AssertionError(
                    f"{getattr(fn, '__name__', fn)!r} lowered for {platform!r} contains the "
                    f"CUDA-only custom call marker {marker!r}"
                )
        texts[platform] = text
    return texts
