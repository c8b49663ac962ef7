"""Process-level set-up shared by entry points and tests: compilation cache, run directories,
atomic JSON, the hardware a benchmark ran on, and SIGINT deferred to a safe point."""

import contextlib
import dataclasses
import json
import os
import platform
import signal
import threading
from collections.abc import Iterator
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


@dataclasses.dataclass(frozen=True)
class Partial:
    """A command stopped by Ctrl-C after `done` of `requested` units (chains, episodes): the
    words its report and its KeyboardInterrupt use, and the record its results keep."""

    done: int
    requested: int
    unit: str

    def __str__(self) -> str:
        return f"{self.done} of {self.requested} {self.unit}s"

    def record(self) -> dict[str, int]:
        return {"done": self.done, "requested": self.requested}

    def note(self) -> str:
        return f"**Interrupted** after {self}: the tables cover those."

    def error(self, out: str | os.PathLike) -> KeyboardInterrupt:
        return KeyboardInterrupt(f"SIGINT: stopped after {self}; partial results in {out}")


class StopRequest:
    """Set by the first SIGINT inside `deferred_sigint`; the code polls `requested`."""

    def __init__(self) -> None:
        self.requested = False


@contextlib.contextmanager
def deferred_sigint() -> Iterator[StopRequest]:
    """Turn the first SIGINT (Ctrl-C, `timeout --signal=INT`) into a request to stop at the
    next safe point instead of a KeyboardInterrupt wherever the main thread happens to be (in
    a jitted call whose inputs were donated, say, which would lose the state). A second SIGINT
    raises KeyboardInterrupt at once. The previous handler comes back on exit. Outside the
    main thread (where Python allows no handler) SIGINT behaves as before and `requested`
    stays False.
    """
    stop = StopRequest()
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return

    def handler(signum, frame) -> None:
        if stop.requested:
            raise KeyboardInterrupt
        stop.requested = True
        print("SIGINT: stopping after this step (again to interrupt at once)", flush=True)

    previous = signal.signal(signal.SIGINT, handler)
    try:
        yield stop
    finally:
        signal.signal(signal.SIGINT, previous)
