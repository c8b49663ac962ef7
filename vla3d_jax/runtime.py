"""Process-level JAX set-up shared by entry points and tests (compilation cache)."""

import os
from pathlib import Path

import jax

_DEFAULT_CACHE = Path.home() / ".cache" / "vla3d_jax" / "xla"


def enable_compilation_cache(path: str | os.PathLike | None = None) -> Path:
    """Turn on JAX's persistent compilation cache so reruns skip XLA compiles.

    The directory is `path`, else `$VLA3D_JAX_CACHE_DIR`, else `~/.cache/vla3d_jax/xla`.
    Returns the directory used.
    """
    cache = Path(path or os.environ.get("VLA3D_JAX_CACHE_DIR") or _DEFAULT_CACHE)
    cache.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(cache))
    # Cache everything that took noticeable time; the defaults skip small programs.
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return cache
