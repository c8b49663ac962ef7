"""Device mesh, batch and parameter shardings, and multi-host start-up.

Parallelism is plain `jax.jit` over a `("data", "fsdp")` mesh: batches shard their leading axis
over both axes, parameters are replicated or FSDP-sharded by a size rule, and XLA inserts the
collectives. Parameters are born sharded: `nnx.eval_shape` -> shardings -> one initialising
program (`jit_once`: on the host's CPU for an accelerator mesh) whose outputs each device gets
only its slices of.
"""

import dataclasses
import math
import os
from collections.abc import Callable, Mapping
from typing import Any

import jax
import numpy as np
from flax import nnx
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

AXES = ("data", "fsdp")
BATCH_AXES = ("data", "fsdp")  # a batch's leading axis is split over every device


@dataclasses.dataclass(frozen=True)
class MeshConfig:
    data: int = -1  # data-parallel replicas; -1 takes all devices left after `fsdp`
    fsdp: int = 1  # devices each large parameter is split over (ZeRO-3 style)
    # Parameters with fewer elements stay replicated: at 2**18 (1 MiB in float32) the
    # all-gather latency outweighs the memory saved, and biases, norms and small embeddings
    # stay local to every device.
    fsdp_min_size: int = 2**18

    def __post_init__(self):
        if self.data != -1 and self.data < 1:
            raise ValueError(f"MeshConfig.data must be -1 or >= 1, got {self.data}")
        if self.fsdp < 1:
            raise ValueError(f"MeshConfig.fsdp must be >= 1, got {self.fsdp}")
        if self.fsdp_min_size < 0:
            raise ValueError(f"MeshConfig.fsdp_min_size must be >= 0, got {self.fsdp_min_size}")


def make_mesh(cfg: MeshConfig, devices: list[jax.Device] | None = None) -> Mesh:
    """A `("data", "fsdp")` mesh over `devices` (default: all devices of all processes)."""
    devices = list(jax.devices() if devices is None else devices)
    n = len(devices)
    data = cfg.data
    if data == -1:
        if n % cfg.fsdp:
            raise ValueError(f"MeshConfig.fsdp={cfg.fsdp} does not divide the {n} devices")
        data = n // cfg.fsdp
    if data * cfg.fsdp != n:
        raise ValueError(
            f"MeshConfig data={data} x fsdp={cfg.fsdp} = {data * cfg.fsdp} devices, "
            f"but {n} devices are available"
        )
    # Auto axis types: sharding propagates through ops as in classic jit. JAX's default
    # (Explicit) would make every sharding part of the types and need annotations everywhere.
    auto = (jax.sharding.AxisType.Auto,) * len(AXES)
    return jax.make_mesh((data, cfg.fsdp), AXES, axis_types=auto, devices=devices)


def devices_mesh(count: int) -> Mesh | None:
    """A data-parallel mesh of the first `count` devices (0: every device), for work split over
    a batch only (rollout worlds); None when that is one device."""
    available = jax.devices()
    if count < 0 or count > len(available):
        raise ValueError(f"devices: need 0 (all) .. {len(available)} visible devices, got {count}")
    chosen = available[:count] if count else available
    return None if len(chosen) == 1 else make_mesh(MeshConfig(), chosen)


def replicated(mesh: Mesh) -> NamedSharding:
    """The sharding of a value every device holds whole (parameters outside FSDP, scalars)."""
    return NamedSharding(mesh, P())


def batch_sharding(mesh: Mesh) -> NamedSharding:
    """The sharding of every batch leaf: leading axis over all devices, other axes whole."""
    return NamedSharding(mesh, P(BATCH_AXES))


def shard_batch(batch: Any, mesh: Mesh) -> Any:
    """Turn this process's numpy batch (a pytree) into global `jax.Array`s sharded on the batch.

    Each process passes its own slice of the global batch; the global batch is the processes'
    slices concatenated, so the per-process leading size must split over the local devices.
    """
    sharding = batch_sharding(mesh)
    n_local = len(mesh.local_devices)

    def put(path, leaf):
        leaf = np.asarray(leaf)
        if leaf.ndim == 0 or leaf.shape[0] % n_local:
            raise ValueError(
                f"batch leaf {jax.tree_util.keystr(path)} has shape {leaf.shape}: its leading "
                f"(per-process) batch size must be divisible by the {n_local} local devices "
                f"of the mesh {dict(mesh.shape)}"
            )
        return jax.make_array_from_process_local_data(sharding, leaf)

    return jax.tree_util.tree_map_with_path(put, batch)


def param_spec(shape: tuple[int, ...], fsdp: int, min_size: int) -> P:
    """The size rule: replicate small leaves, else shard the largest axis `fsdp` divides.

    Ties go to the last such axis: leading axes of stacked parameters are layer axes that
    `lax.scan` slices, and a slice should not live on one device.
    """
    if fsdp == 1 or math.prod(shape) < min_size:
        return P()
    candidates = [i for i, d in enumerate(shape) if d % fsdp == 0]
    if not candidates:
        return P()
    axis = max(candidates, key=lambda i: (shape[i], i))
    return P(*(("fsdp" if i == axis else None) for i in range(len(shape))))


def param_shardings(mesh: Mesh, abstract_params: Any, cfg: MeshConfig) -> Any:
    """`NamedSharding`s for a pytree of arrays or `jax.ShapeDtypeStruct`s (same structure)."""
    fsdp = mesh.shape["fsdp"]  # the mesh, not cfg, says how the devices were laid out
    return jax.tree.map(
        lambda x: NamedSharding(mesh, param_spec(tuple(x.shape), fsdp, cfg.fsdp_min_size)),
        abstract_params,
    )


def shard_params(params: Any, shardings: Any) -> Any:
    """Move existing parameters onto their shardings (prefer `init_sharded` for new ones)."""
    return jax.device_put(params, shardings)


def quick_compile_options(mesh: Mesh | None = None, quick: bool = True) -> dict[str, Any] | None:
    """XLA compiler options for a program on `mesh` (None: the default backend) that runs once
    or a few times: with `quick` and on CPU, LLVM's backend optimisation is turned off (else
    None: the defaults). That takes 40-50% off a model's compile there and about a third off an
    MJX reset's; results agree to float rounding (parameter initialisation is bit-identical)
    and the program runs about 2x slower (an MJX reset up to 9x), which a single run
    (initialisation, a batch of resets) or a short debug run does not notice."""
    platform = jax.default_backend() if mesh is None else mesh.devices.flat[0].platform
    on_cpu = platform == "cpu"
    return {"xla_backend_optimization_level": 0} if quick and on_cpu else None


def jit_once(fn: Callable, mesh: Mesh, out_shardings: Any, on_host: bool | None = None) -> Callable:
    """`fn` compiled for a program that runs once per process, such as parameter
    initialisation; the call's outputs are laid out on `out_shardings` (a tree like them).

    On a CPU mesh that is `jax.jit(fn, out_shardings=...)` with `quick_compile_options`. On an
    accelerator mesh (`on_host` None, or True anywhere) the program is compiled and run on the
    host's CPU the same way and its outputs copied onto their shardings, each device getting
    only its own slices. Such a program (thousands of small random fills, one output each) is
    nearly all compile: on one H100 a goal model's state took three minutes to be ready, 19 s
    once its programs were in the compilation cache (BUILD_NOTES.md). The host holds the whole
    output for a moment, and a seed gives the same values on every backend. It runs on the mesh
    instead without a CPU backend (`JAX_PLATFORMS` leaving it out) and for arguments that are
    not all on this process (the global arrays of a multi-process run)."""
    on_mesh = jax.jit(fn, out_shardings=out_shardings, compiler_options=quick_compile_options(mesh))
    if on_host is None:
        on_host = mesh.devices.flat[0].platform != "cpu"
    cpus = _host_cpus() if on_host else []
    if not cpus:
        return on_mesh
    host = jax.jit(
        fn,
        out_shardings=NamedSharding(Mesh(np.array(cpus[:1]), ("host",)), P()),
        compiler_options={"xla_backend_optimization_level": 0},
    )

    def run(*args):
        if not all(getattr(x, "is_fully_addressable", True) for x in jax.tree.leaves(args)):
            return on_mesh(*args)
        return jax.tree.map(place, host(*jax.device_put(args, cpus[0])), out_shardings)

    return run


def _host_cpus() -> list[jax.Device]:
    try:
        return jax.local_devices(backend="cpu")
    except RuntimeError:  # the CPU backend is not initialised
        return []


def place(x: Any, target: Any) -> jax.Array:
    """A host array (numpy, or a jax array on the host) laid out on `target` (a sharding),
    each device taking only its slices; on a multi-process run every process passes the same
    value. PRNG key arrays keep their key type."""
    if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
        data = place(jax.random.key_data(x), target)
        return jax.random.wrap_key_data(data, impl=jax.random.key_impl(x))
    value = np.asarray(x)
    return jax.make_array_from_callback(value.shape, target, lambda idx: value[idx])


def init_sharded(
    create_fn: Callable[[], nnx.Module], mesh: Mesh, cfg: MeshConfig
) -> tuple[nnx.GraphDef, nnx.State]:
    """Build `create_fn()`'s module with its state born sharded; return `(graphdef, state)`.

    The module is first built abstractly (no memory), its shapes give the shardings, and the
    real initialisation runs under `jit(out_shardings=...)` so no device ever holds a whole
    FSDP-sharded parameter. `create_fn` takes no arguments: close over the config and seed.
    """
    graphdef, abstract_state = nnx.split(nnx.eval_shape(create_fn))
    shardings = param_shardings(mesh, abstract_state, cfg)
    state = jit_once(lambda: nnx.state(create_fn()), mesh, shardings)()
    return graphdef, state


# ---------------------------------------------------------------------------------------------
# Multi-host start-up


@dataclasses.dataclass(frozen=True)
class ClusterSpec:
    source: str  # which environment said this is a multi-process run ("env", "slurm", ...)
    coordinator_address: str | None  # host:port of process 0; None lets JAX detect it
    num_processes: int | None  # None lets JAX detect it
    process_id: int | None  # None lets JAX detect it


def _env_int(environ: Mapping[str, str], name: str) -> int | None:
    value = environ.get(name)
    if value is None or value == "":
        return None
    try:
        return int(value)
    except ValueError:
        raise ValueError(f"environment variable {name}={value!r} is not an integer") from None


def detect_cluster(environ: Mapping[str, str] | None = None) -> ClusterSpec | None:
    """How this process was launched, if as one of several; None for a single process.

    Explicit `JAX_COORDINATOR_ADDRESS` + `JAX_NUM_PROCESSES` + `JAX_PROCESS_ID` win; else the
    launchers `jax.distributed.initialize` auto-detects from the environment: Slurm (srun),
    Open MPI (mpirun) and GKE TPU slices. A GCE TPU pod is known only through its metadata
    server: pass `force=True` to `init_distributed` there.
    """
    env = os.environ if environ is None else environ
    address = env.get("JAX_COORDINATOR_ADDRESS") or None
    count, pid = _env_int(env, "JAX_NUM_PROCESSES"), _env_int(env, "JAX_PROCESS_ID")
    if address is not None or count is not None:
        return ClusterSpec("env", address, count, pid) if count != 1 else None
    slurm = ("SLURM_JOB_ID", "SLURM_STEP_NODELIST", "SLURM_STEP_NUM_NODES", "SLURM_NTASKS")
    if all(v in env for v in slurm) and (_env_int(env, "SLURM_NTASKS") or 1) > 1:
        return ClusterSpec("slurm", None, None, None)
    if (_env_int(env, "OMPI_COMM_WORLD_SIZE") or 1) > 1:
        return ClusterSpec("ompi", None, None, None)
    hosts = env.get("TPU_PROCESS_ADDRESSES") or env.get("TPU_WORKER_HOSTNAMES") or ""
    if len([h for h in hosts.split(",") if h]) > 1:
        return ClusterSpec("tpu", None, None, None)
    return None


_initialized = False


def init_distributed(force: bool = False) -> tuple[int, int]:
    """Start `jax.distributed` if this is a multi-process run; return (process_index, count).

    Call it first in an entry point, before any other JAX call. A no-op on a single process
    and on every call after the first.
    """
    global _initialized
    already = _initialized or getattr(jax.distributed, "is_initialized", lambda: False)()
    spec = detect_cluster()
    if not already and (spec is not None or force):
        kwargs = {}
        if spec is not None:
            kwargs = dict(
                coordinator_address=spec.coordinator_address,
                num_processes=spec.num_processes,
                process_id=spec.process_id,
            )
        jax.distributed.initialize(**kwargs)
        _initialized = True
    return jax.process_index(), jax.process_count()
