"""Process-level set-up shared by entry points and tests: compilation cache, run directories,
atomic JSON, and the hardware a benchmark ran on."""

import json
import os
import platform
from pathlib import Path
from typing import Any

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


def prepare_run_dir(path: str | os.PathLike, overwrite: bool = False, resume: bool = False) -> Path:
    """Create the run directory `path`, refusing one that already holds files.

    An existing non-empty directory is an error unless `resume` (keep and continue it) or
    `overwrite` (write into it, replacing files of the same name) is given.
    """
    run = Path(path)
    if run.exists() and not run.is_dir():
        raise FileExistsError(f"run directory {run} exists and is not a directory")
    if run.is_dir() and any(run.iterdir()) and not (overwrite or resume):
        raise FileExistsError(
            f"run directory {run} already holds files; pass --resume to continue it or "
            "--overwrite to write over it"
        )
    run.mkdir(parents=True, exist_ok=True)
    return run


def write_json(path: str | os.PathLike, payload: object) -> Path:
    """Write JSON atomically (temporary file, then rename), so a crash never leaves half a file."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(payload, indent=2, sort_keys=True) + "\n")
    tmp.replace(path)
    return path


def hardware() -> dict[str, Any]:
    """What a benchmark ran on: backend, device kind and count, host cores, JAX version."""
    dev = jax.devices()[0]
    return {
        "backend": jax.default_backend(),
        "device": getattr(dev, "device_kind", str(dev)),
        "device_count": jax.device_count(),
        "cpu_count": os.cpu_count(),
        "processor": platform.processor() or platform.machine(),
        "jax": jax.__version__,
    }
