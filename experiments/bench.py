"""Benchmarks: each prints a table and writes JSON (with the hardware it ran on).

    python -m experiments.bench env --json runs/bench/env_cpu.json                 # CPU: B=1, 64
    python -m experiments.bench env --batch-sizes 1 64 1024 4096 --json env.json   # on a GPU
    python -m experiments.bench env --help
    python -m experiments.bench data --config generate_calvin --episodes 256 --json data.json
    python -m experiments.bench data --data data/calvin --loader.workers 8   # the loader alone
    python -m experiments.bench train --json train.json    # small preset on a GPU, debug on CPU
    python -m experiments.bench infer --json infer.json    # action latency (batch 1), throughput
    python -m experiments.bench diffusion --json diffusion.json  # train images/s, DDIM latency
    python -m experiments.bench rollout --batch-sizes 1000 --json rollout.json  # env-steps/s

`env`: the full playtable (or rlbench) scene. For each batch size it times the jit compile, raw
physics steps/s (`mjx.step`), control steps/s (IK + physics substeps) with and without rendering,
rendered frames/s of our camera, and, side by side, `mujoco.Renderer` (OpenGL) frames/s on the
same scene and resolution. A "frame" is one view's RGB + depth + segmentation image.
"""

import ctypes.util
import os


def gl_backend(find_library=ctypes.util.find_library, display: str | None = None) -> str | None:
    """MUJOCO_GL for the OpenGL renderer column, chosen before anything imports mujoco: "egl"
    (headless) where the EGL library is installed; else MuJoCo's default (None) where a display
    is; else "disable" -- `import mujoco` itself fails with MUJOCO_GL=egl and no EGL, and would
    take every benchmark down with it. The column then reports itself unavailable."""
    if find_library("EGL"):
        return "egl"
    return None if display else "disable"


if "MUJOCO_GL" not in os.environ:  # a MUJOCO_GL already set is left alone
    _gl = gl_backend(display=os.environ.get("DISPLAY"))
    if _gl:
        os.environ["MUJOCO_GL"] = _gl

import dataclasses
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import tyro

from envs_mjx.camera import resolve_backend
from vla3d_jax.data.pipeline import LoaderConfig
from vla3d_jax.runtime import enable_compilation_cache, hardware, write_json


@dataclasses.dataclass(frozen=True)
class EnvBench:
    """Simulator throughput: physics, control, camera, and MuJoCo's OpenGL renderer."""

    scene: str = "playtable"  # "playtable" or "rlbench"
    batch_sizes: tuple[int, ...] = (1, 64)  # worlds per batch; add 1024 4096 on an accelerator
    steps: int = 8  # control steps per timed call (a lax.scan), to amortise dispatch
    repeats: int = 3  # timed calls per measurement; the best is reported
    height: int = 128  # image rows per view
    width: int = 128  # image columns per view
    camera_backend: str = "auto"  # caster: "auto" (fused on CPU, else flat), "fused", "flat", "mjx"
    camera_tile: int = 16  # pixel tile side the fused caster culls geoms against (0: whole view)
    parts: tuple[str, ...] = ("physics", "control", "control_render", "render")  # what to time
    gl: bool = True  # also time mujoco.Renderer (headless through EGL where it is installed)
    gl_frames: int = 40  # frames rendered by mujoco.Renderer per view
    json: str | None = None  # write the results here
    trace: str | None = None  # write a profiler trace of the run here (experiments.trace_summary)


_hardware = hardware


def _time(fn: Callable, *args, repeats: int) -> tuple[float, float]:
    """(compile seconds, best run seconds) of a jitted `fn` on `args`."""
    t0 = time.perf_counter()
    compiled = fn.lower(*args).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(compiled(*args))  # warm-up
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        best = min(best, time.perf_counter() - t0)
    return compile_s, best


def _frames_checksum(frames: dict[str, jax.Array]) -> jax.Array:
    """A scalar that depends on every pixel, so XLA cannot drop any of the rendering."""
    depth = jnp.where(jnp.isfinite(frames["depth"]), frames["depth"], 0.0)
    return (
        jnp.sum(frames["rgb"].astype(jnp.float32)) + jnp.sum(depth) + jnp.sum(frames["seg"])
    ).astype(jnp.float32)


def _gl_frames_per_s(scene, cfg: EnvBench) -> float | None:
    """mujoco.Renderer frames/s (RGB + depth + segmentation per view) on the home state."""
    import mujoco

    m = scene.mj_model
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key("home").id)
    mujoco.mj_forward(m, d)
    try:
        renderer = mujoco.Renderer(m, cfg.height, cfg.width)
    except Exception as err:  # noqa: BLE001 - reported in the table, the rest still runs
        print(f"mujoco.Renderer unavailable ({err}); skipping the OpenGL column")
        return None
    t0 = time.perf_counter()
    for _ in range(cfg.gl_frames):
        for cam in scene.cameras:
            renderer.update_scene(d, cam)
            renderer.disable_depth_rendering()
            renderer.disable_segmentation_rendering()
            renderer.render()
            renderer.enable_depth_rendering()
            renderer.render()
            renderer.disable_depth_rendering()
            renderer.enable_segmentation_rendering()
            renderer.render()
    renderer.close()
    return cfg.gl_frames * len(scene.cameras) / (time.perf_counter() - t0)


def bench_env(cfg: EnvBench) -> dict[str, Any]:
    from mujoco import mjx

    from envs_mjx import camera as camera_lib
    from envs_mjx import control
    from envs_mjx import scene as scene_lib

    scene = scene_lib.load_scene(cfg.scene)
    m = scene.mjx_model
    ctrl_cfg = control.ControlConfig()
    substeps = ctrl_cfg.substeps(scene)
    unknown = set(cfg.parts) - set(_PARTS)
    if unknown:
        raise SystemExit(f"--parts: unknown {sorted(unknown)}; choose from {list(_PARTS)}")
    cam = camera_lib.CameraConfig(
        height=cfg.height, width=cfg.width, backend=cfg.camera_backend, tile=cfg.camera_tile
    ).create(scene.mj_model, scene.geom_object)
    views = len(cam.cfg.cameras)
    home = scene_lib.home_data(scene)
    hold = jnp.asarray(control.home_action(scene))

    def physics(d):
        step = jax.vmap(lambda x: mjx.step(m, x))
        return jax.lax.scan(lambda x, _: (step(x), None), d, None, cfg.steps * substeps)[0]

    def controlled(d, actions):
        step = jax.vmap(lambda x, a: control.control_step(scene, x, a, ctrl_cfg))
        return jax.lax.scan(lambda x, _: (step(x, actions), None), d, None, cfg.steps)[0]

    def controlled_render(d, actions):
        step = jax.vmap(lambda x, a: control.control_step(scene, x, a, ctrl_cfg))

        def body(carry, _):
            x, acc = carry
            x = step(x, actions)
            return (x, acc + _frames_checksum(camera_lib.render_batch(cam, m, x))), None

        return jax.lax.scan(body, (d, jnp.float32(0)), None, cfg.steps)[0]

    def render_only(d):
        batch = jax.tree.leaves(d)[0].shape[0]

        def body(acc, i):
            # A different, negligible camera offset per iteration: without it the render is
            # loop-invariant and XLA hoists it out of the scan, timing one frame for `steps`.
            shift = jnp.eye(4).at[2, 3].set(1e-6 * i.astype(jnp.float32))
            jitter = jnp.broadcast_to(shift, (batch, views, 4, 4))
            frames = camera_lib.render_batch(cam, m, d, jitter=jitter)
            return acc + _frames_checksum(frames), None

        return jax.lax.scan(body, jnp.float32(0), jnp.arange(cfg.steps))[0]

    rows = []
    for batch in cfg.batch_sizes:
        d = jax.tree.map(lambda x, b=batch: jnp.broadcast_to(x, (b,) + x.shape), home)
        # Small per-world offsets of the held pose, so IK has real work in every world.
        offsets = jax.random.uniform(jax.random.key(batch), (batch, 7), minval=-0.03, maxval=0.03)
        actions = hold + offsets.at[:, 3:].set(0.0)
        programs = {
            "physics": (physics, (d,), cfg.steps * substeps),
            "control": (controlled, (d, actions), cfg.steps),
            "control_render": (controlled_render, (d, actions), cfg.steps),
            "render": (render_only, (d,), cfg.steps * views),
        }
        row: dict[str, Any] = {"batch": batch, "compile_s": {}}
        for part in cfg.parts:
            fn, args, per_call = programs[part]
            row["compile_s"][part], seconds = _time(jax.jit(fn), *args, repeats=cfg.repeats)
            row[_RATE_KEYS[part]] = batch * per_call / seconds
        rows.append(row)
        _print_env_row(rows[-1], header=len(rows) == 1)
    gl = _gl_frames_per_s(scene, cfg) if cfg.gl else None
    print(
        f"mujoco.Renderer ({cfg.height}x{cfg.width}, rgb+depth+seg): "
        + (f"{gl:.1f} frames/s" if gl else "not measured")
    )
    return {
        "benchmark": "env",
        "config": dataclasses.asdict(cfg),
        "camera_backend": resolve_backend(cfg.camera_backend),
        "hardware": _hardware(),
        "scene": {
            "name": cfg.scene,
            "nq": scene.mj_model.nq,
            "nv": scene.mj_model.nv,
            "ngeom": scene.mj_model.ngeom,
            "contact_pairs": len(scene_lib.contact_pairs(scene.mj_model)),
            "timestep": float(scene.mj_model.opt.timestep),
            "substeps": substeps,
            "control_hz": ctrl_cfg.control_hz,
            "views": views,
        },
        "rows": rows,
        "gl_frames_per_s": gl,
    }


_PARTS = ("physics", "control", "control_render", "render")
_RATE_KEYS = {
    "physics": "physics_steps_per_s",
    "control": "control_steps_per_s",
    "control_render": "control_render_steps_per_s",
    "render": "frames_per_s",
}


def _print_env_row(r: dict[str, Any], header: bool) -> None:
    """One table row; parts that were not timed print as '-'."""
    if header:
        print(
            f"{'batch':>6} {'compile s (phys/ctrl/c+r/rend)':>32} {'phys st/s':>11} "
            f"{'ctrl st/s':>10} {'ctrl+render st/s':>17} {'frames/s':>10}"
        )
    c = r["compile_s"]
    compile_s = "/".join(f"{c[p]:.0f}" if p in c else "-" for p in _PARTS)
    rates = [f"{r[_RATE_KEYS[p]]:.0f}" if _RATE_KEYS[p] in r else "-" for p in _PARTS]
    print(
        f"{r['batch']:>6} {compile_s:>32} {rates[0]:>11} {rates[1]:>10} {rates[2]:>17} "
        f"{rates[3]:>10}"
    )


@dataclasses.dataclass(frozen=True)
class DataBench:
    """Dataset generation (episodes/s, samples/s) and loader (samples/s) throughput."""

    config: str = "generate_debug"  # a registered GenerateConfig
    episodes: int = 32  # episodes generated (the first batch also pays the compile)
    episodes_per_shard: int = 8  # worlds per batch
    out: str = ""  # where the dataset goes ("": a temporary directory, removed afterwards)
    data: str = ""  # time only the loader, on this existing dataset (nothing is generated)
    loader_batches: int = 20  # batches timed through the Grain loader
    loader: LoaderConfig = LoaderConfig(batch_size=16)  # the timed loader (--loader.workers ...)
    json: str | None = None  # write the results here
    trace: str | None = None  # write a profiler trace of the run here (experiments.trace_summary)


def _time_generation(cfg: DataBench, out: str) -> dict[str, Any]:
    from vla3d_jax import configs
    from vla3d_jax.data import generate as gen
    from vla3d_jax.data.generate import GenerateConfig

    base = configs.get_config(cfg.config, GenerateConfig)
    gcfg = dataclasses.replace(
        base, out=out, episodes=cfg.episodes, episodes_per_shard=cfg.episodes_per_shard,
        overwrite=True,
    )  # fmt: skip
    # When each batch is written, from the start: the next batch is simulated while one is
    # written, so the steady rate is read between the first and the last batch written.
    done: list[float] = []
    real = gen._batch

    def timed(*args):
        entry = real(*args)
        done.append(time.perf_counter() - t0)
        return entry

    gen._batch = timed
    try:
        t0 = time.perf_counter()
        info = gen.generate(gcfg, progress=False)
    finally:
        gen._batch = real
    batches = len(done) - 1 if len(done) > 1 else 1
    steady_s = done[-1] - done[0] if len(done) > 1 else done[0]
    records = sum(info["num_records"].values())
    return {
        "image_size": list(gcfg.record.image_size),
        "views": list(gcfg.record.views),
        "first_batch_s": done[0],
        "episodes_per_s": gcfg.episodes_per_shard * batches / steady_s,
        "samples_per_s": records / len(done) * batches / steady_s,
        "samples_per_episode": records / max(info["episodes"]["kept"], 1),
    }


def _time_loader(cfg: DataBench, out: str) -> dict[str, Any]:
    from vla3d_jax.data.pipeline import Loader
    from vla3d_jax.tokenizer import Tokenizer

    tok = Tokenizer.load(f"{out}/tokenizer")
    t0 = time.perf_counter()
    with Loader([out], "train", cfg.loader, tok) as loader:
        next(loader)  # start-up (worker processes, first reads)
        first = time.perf_counter() - t0
        t0 = time.perf_counter()
        for _ in range(cfg.loader_batches):
            next(loader)
        loader_s = time.perf_counter() - t0
    return {
        "loader_first_batch_s": first,
        "loader_samples_per_s": cfg.loader_batches * cfg.loader.batch_size / loader_s,
    }


def bench_data(cfg: DataBench) -> dict[str, Any]:
    import shutil
    import tempfile

    result: dict[str, Any] = {
        "benchmark": "data", "config": dataclasses.asdict(cfg), "hardware": _hardware(),
    }  # fmt: skip
    out = cfg.data or cfg.out or tempfile.mkdtemp(prefix="bench-data-")
    try:
        if not cfg.data:
            result |= _time_generation(cfg, out)
        result |= _time_loader(cfg, out)
    finally:
        if not (cfg.data or cfg.out):
            shutil.rmtree(out, ignore_errors=True)
    loader = cfg.loader
    print(
        f"{'first batch s':>14} {'episodes/s':>11} {'samples/s':>10} {'loader samples/s':>17}"
        f"   loader: batch {loader.batch_size}, {loader.read_threads} read threads, "
        f"{loader.workers} workers, goal fields {'on' if loader.goal_fields else 'off'}"
    )
    cells = [
        format(result[k], f) if k in result else "-"
        for k, f in (("first_batch_s", ".1f"), ("episodes_per_s", ".2f"), ("samples_per_s", ".1f"))
    ]
    print(f"{cells[0]:>14} {cells[1]:>11} {cells[2]:>10} {result['loader_samples_per_s']:>17.1f}")
    return result


from vla3d_jax.bench_diffusion import DiffusionBench, bench_diffusion  # noqa: E402
from vla3d_jax.bench_model import InferBench, TrainBench, bench_infer, bench_train  # noqa: E402
from vla3d_jax.bench_rollout import RolloutBench, bench_rollout  # noqa: E402

_BENCHMARKS = {
    "env": (EnvBench, bench_env),
    "data": (DataBench, bench_data),
    "train": (TrainBench, bench_train),
    "infer": (InferBench, bench_infer),
    "diffusion": (DiffusionBench, bench_diffusion),
    "rollout": (RolloutBench, bench_rollout),
}


def main() -> None:
    enable_compilation_cache()
    cfg = tyro.extras.subcommand_cli_from_dict({k: kind for k, (kind, _) in _BENCHMARKS.items()})
    run = next(fn for kind, fn in _BENCHMARKS.values() if type(cfg) is kind)
    if cfg.trace:
        with jax.profiler.trace(cfg.trace, create_perfetto_trace=True):
            results = run(cfg)
        print(f"wrote a profiler trace under {cfg.trace}")
    else:
        results = run(cfg)
    if cfg.json:
        os.makedirs(os.path.dirname(os.path.abspath(cfg.json)), exist_ok=True)
        write_json(cfg.json, results)
        print(f"wrote {cfg.json}")


if __name__ == "__main__":
    main()
