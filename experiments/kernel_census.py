"""How many kernels a program launches per loop iteration on an NVIDIA H100, without a GPU.

    pip install -e '.[kernels]'   # the CUDA PJRT plugin and ptxas, for compiling only
    python -m experiments.kernel_census --program decode --json runs/census_decode.json
    python -m experiments.kernel_census --program render

The program is compiled for a described H100 (a deviceless topology) and XLA's optimised HLO is
read: per while-loop body, and for the program's entry, the instructions that launch work
(fusions, library calls, copies, and so on), by kind. It is a count, not a timing. It tells
whether a change removes kernels before a GPU is at hand, where launch count is what bounds the
time (the batch-1 decode runs about 2 us per kernel on an H200). No autotuning runs, so
the choice of GEMM kernels may differ from a compile on the device.

Programs:
  decode: greedy action decoding at batch 1 as `bench infer --preset small --sampler voxel`
          runs it (8 action units, bfloat16 compute); the innermost loop is one token.
  render: one rendering chunk of the flat caster (512 playtable worlds, two 128x128 views, as
          `render_batch` splits 4096 worlds on a GPU); the entry is one chunk.
"""

import collections
import dataclasses
import math
import os
import re
from typing import Any

import tyro

# Described from the H100 SXM's published figures (132 SMs, 50 MiB L2, 3.35 TB/s, sm_90).
H100 = """
gpu_device_info {
  cuda_compute_capability { major: 9 minor: 0 }
  core_count: 132
  fpus_per_core: 128
  threads_per_core_limit: 2048
  threads_per_block_limit: 1024
  threads_per_warp: 32
  block_dim_limit_x: 2147483647
  block_dim_limit_y: 65535
  block_dim_limit_z: 65535
  shared_memory_per_block: 49152
  shared_memory_per_block_optin: 232448
  shared_memory_per_core: 233472
  registers_per_core_limit: 65536
  registers_per_block_limit: 65536
  l2_cache_size: 52428800
  memory_bandwidth: 3352320000000
  clock_rate_ghz: 1.98
  device_memory_size: 84929347584
}
platform_name: "CUDA"
dnn_version_info { major: 9 minor: 8 }
runtime_version { major: 12 minor: 8 }
device_description_str: "NVIDIA H100 80GB HBM3"
"""

LARGE = 1 << 20  # elements of an output that make a launch "large" (per pixel, say)
# HLO instructions that launch nothing of their own.
_FREE = {"parameter", "constant", "get-tuple-element", "tuple", "bitcast", "while", "after-all"}


@dataclasses.dataclass(frozen=True)
class KernelCensus:
    """Kernels per loop iteration of a program compiled for an H100 without a GPU."""

    program: str = "decode"  # "decode" or "render"
    json: str | None = None  # write the census here


def _dims(shape: str) -> list[str]:
    """The dimension lists of an HLO shape: "(f32[2,3]{1,0}, s32[])" -> ["2,3", ""]."""
    return re.findall(r"\[([\d,]*)\]", shape)


def census(hlo: str) -> dict[str, Any]:
    """Launches of an optimised HLO module's entry and of each while-loop body, in the order
    the bodies appear: {"entry": {...}, "loops": [{"body", "launches", "large_launches",
    "by_kind"}, ...]}, where `large_launches` counts those with an output of at least `LARGE`
    elements and `by_kind` counts fusions by their kind name (loop_reduce_fusion, ...) and other
    ops by op."""
    computations = {}
    for text in re.split(r"\n(?=(?:ENTRY )?%[\w.\-]+ )", hlo):
        name = re.match(r"(?:ENTRY )?%([\w.\-]+)", text)
        if name:
            computations[name.group(1)] = text
    entry = [n for n, t in computations.items() if t.startswith("ENTRY")]
    if len(entry) != 1:
        raise ValueError(f"expected one ENTRY computation in the HLO, found {len(entry)}")
    bodies = list(dict.fromkeys(re.findall(r"\bwhile\(.*?body=%([\w.\-]+)", hlo)))

    def count(name: str) -> dict[str, Any]:
        kinds: collections.Counter = collections.Counter()
        large = 0
        for inst, shape, op in re.findall(
            r"^\s+(?:ROOT )?%([\w.\-]+) = (.+?) ([a-z][\w\-]*)\(", computations[name], re.M
        ):
            if op in _FREE:
                continue
            kinds[re.sub(r"(\.\d+)+$", "", inst) if op == "fusion" else op] += 1
            sizes = [math.prod(int(n) for n in d.split(",") if n) for d in _dims(shape)]
            large += max(sizes, default=0) >= LARGE
        return {
            "body": name,
            "launches": sum(kinds.values()),
            "large_launches": large,
            "by_kind": dict(kinds.most_common()),
        }

    return {"entry": count(entry[0]), "loops": [count(b) for b in bodies]}


def _h100_sharding():
    os.environ.setdefault("JAX_SKIP_CUDA_CONSTRAINTS_CHECK", "1")  # no CUDA runtime needed
    import jax
    from jax.experimental import topologies

    try:
        topology = topologies.get_topology_desc(
            platform="cuda", target_config=H100, topology="1x1x1"
        )
    except (NotImplementedError, RuntimeError) as e:
        raise SystemExit(
            "kernel_census compiles for a GPU without one through the CUDA PJRT plugin and "
            f"ptxas: pip install -e '.[kernels]' ({type(e).__name__}: {e})"
        ) from e
    mesh = topologies.make_mesh(topology, (1,), ("x",))
    return jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())


def _abstract(tree, sharding):
    import jax
    import jax.numpy as jnp

    return jax.tree.map(
        lambda x: jax.ShapeDtypeStruct(jnp.shape(x), jnp.result_type(x), sharding=sharding), tree
    )


def _decode_program():
    import jax
    from flax import nnx

    from vla3d_jax import bench_model

    cfg = bench_model.InferBench(preset="small", sampler="voxel", dtype="bfloat16").resolved()
    vcfg = cfg.model_config()
    graphdef, params = nnx.split(nnx.eval_shape(lambda: vcfg.create(nnx.Rngs(0))))
    units = cfg.action_units
    encode, greedy = bench_model.make_action_fns(
        graphdef, vcfg, action_units=units, max_len=units * bench_model.ACTION_UNIT_TOKENS
    )
    batch = bench_model.infer_batch(vcfg, jax.random.key(0), 1, cfg.prompt_len)
    return greedy, (params, *jax.eval_shape(encode, params, batch))


def _render_program():
    import jax
    import jax.numpy as jnp

    from envs_mjx import camera as camera_lib
    from envs_mjx import scene as scene_lib

    scene = scene_lib.load_scene("playtable")
    cam = camera_lib.CameraConfig(height=128, width=128, backend="flat").create(
        scene.mj_model, scene.geom_object
    )
    worlds = camera_lib.ACCELERATOR_RAYS // (cam.num_views * 128 * 128)
    home = scene_lib.home_data(scene)
    data = jax.tree.map(lambda x: jnp.broadcast_to(x, (worlds,) + x.shape), home)

    def render(d):
        frames = camera_lib.render_batch(cam, scene.mjx_model, d, chunk=worlds)
        return frames["rgb"], frames["depth"], frames["seg"]

    return render, (data,)


PROGRAMS = {"decode": _decode_program, "render": _render_program}


def main(cfg: KernelCensus) -> dict[str, Any]:
    if cfg.program not in PROGRAMS:
        raise SystemExit(f"--program: unknown {cfg.program!r}; choose from {list(PROGRAMS)}")
    import jax

    sharding = _h100_sharding()
    fn, args = PROGRAMS[cfg.program]()
    hlo = jax.jit(fn).lower(*_abstract(args, sharding)).compile().as_text()
    result = {"program": cfg.program, "target": "NVIDIA H100 (deviceless)", "jax": jax.__version__}
    result |= census(hlo)
    rows = [("entry", result["entry"])] + [(f"loop {i}", c) for i, c in enumerate(result["loops"])]
    for label, c in rows:
        top = ", ".join(f"{k} {n}" for k, n in list(c["by_kind"].items())[:4])
        print(f"{label:8s} {c['launches']:5d} launches, {c['large_launches']:3d} large  ({top})")
    if cfg.json:
        from vla3d_jax.runtime import write_json

        os.makedirs(os.path.dirname(os.path.abspath(cfg.json)), exist_ok=True)
        write_json(cfg.json, result)
        print(f"wrote {cfg.json}")
    return result


if __name__ == "__main__":
    main(tyro.cli(KernelCensus))
