"""Benchmarks of the diffusion models, run as `bench diffusion` by `experiments/bench.py`: training
throughput of the autoencoder, the UNet alone, the RGB-D goal model and the point goal model, and
the latency of sampling goals (DDIM, 50 steps by default) at batch 1 and 64.

Inputs are fixed fake batches resident on the device (`goal.fake_frames`, shapes of the generated
datasets), so the numbers measure the models, not the input pipeline. Parameters are float32,
compute in the preset's dtype (bfloat16 on accelerators). "images/s" counts, per part:
  vae    images through the autoencoder (4 per sample: initial and goal, RGB and depth),
  unet   denoised latent RGB-D pairs (one per sample; the UNet alone, as the PyTorch side-by-side
         `experiments/torch_unet_bench.py` runs it),
  rgbd   goal samples through the whole RGB-D goal model (frozen encoder + UNet + text),
  point  goal clouds through the point goal model (cloud preparation included).
"""

import dataclasses
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from vla3d_jax import sharding
from vla3d_jax.bench_model import (
    _compile,
    _compile_counted,
    _fmt,
    _peak_memory,
    _print_table,
    _timed,
    hardware,
    peak_flops,
)
from vla3d_jax.models.diffusion.goal import fake_frames
from vla3d_jax.runtime import write_json
from vla3d_jax.train import diffusion as diff
from vla3d_jax.train import state as state_lib
from vla3d_jax.train import step as step_lib
from vla3d_jax.train.optimizer import make_optimizer
from vla3d_jax.train.pretrain import compute_dtype

PARTS = ("vae", "unet", "rgbd", "point")
# Per preset: training batch (the autoencoder's is smaller, 4 images a sample), image side,
# sampling batches.
SIZES = {
    "debug": dict(batch_size=4, vae_batch_size=4, image_size=32, sample_batches=(1, 4)),
    "small": dict(batch_size=64, vae_batch_size=32, image_size=128, sample_batches=(1, 64)),
}
_BOUNDS = {"config": {"annotate": {"bounds": {"lo": [-0.5, -0.5, 0.0], "hi": [0.5, 0.5, 1.0]}}}}


@dataclasses.dataclass(frozen=True)
class DiffusionBench:
    """Diffusion models: training images/s and goal-sampling latency (see the module doc)."""

    preset: str = "auto"  # "debug", "small" (the diffusion_*_small models), "auto": debug on CPU
    dtype: str = "auto"  # compute dtype: "auto" = bfloat16 on accelerators, float32 on CPU
    parts: tuple[str, ...] = PARTS  # what to time
    batch_size: int | None = None  # training samples per step (None: the preset's)
    vae_batch_size: int | None = None  # the autoencoder's (None: the preset's)
    image_size: int | None = None  # side of the square images (None: the preset's)
    steps: int = 10  # timed train steps
    warmup: int = 2  # untimed calls after each compile
    sample_steps: int = 50  # DDIM steps per sampling call
    sample_batches: tuple[int, ...] = ()  # () = the preset's (1 and 64 on "small")
    guidance: tuple[float, ...] = ()  # sampling guidance; () = the models' default (none)
    runs: int = 5  # timed sampling calls per batch
    vocab_size: int = 1200  # text conditioner vocabulary
    prompt_len: int = 64  # prompt tokens
    seed: int = 0
    json: str | None = None  # write the results here
    trace: str | None = None  # write a profiler trace of the run here (experiments.trace_summary)

    def __post_init__(self):
        if self.preset not in ("auto", "debug", "small"):
            raise ValueError(f"DiffusionBench.preset must be auto/debug/small, got {self.preset!r}")
        unknown = set(self.parts) - set(PARTS)
        if unknown or not self.parts:
            raise ValueError(
                f"DiffusionBench.parts: unknown {sorted(unknown)}; choose from {PARTS}"
            )
        for field in ("batch_size", "vae_batch_size", "image_size"):
            v = getattr(self, field)
            if v is not None and v < 1:
                raise ValueError(f"DiffusionBench.{field} must be >= 1 or None, got {v}")
        for field in ("steps", "sample_steps", "runs", "prompt_len", "vocab_size"):
            if getattr(self, field) < 1:
                raise ValueError(f"DiffusionBench.{field} must be >= 1, got {getattr(self, field)}")

    def resolved(self) -> "DiffusionBench":
        preset = self.preset
        if preset == "auto":
            preset = "debug" if jax.default_backend() == "cpu" else "small"
        sizes = SIZES[preset]
        return dataclasses.replace(
            self,
            preset=preset,
            dtype=compute_dtype(self.dtype),
            batch_size=self.batch_size or sizes["batch_size"],
            vae_batch_size=self.vae_batch_size or sizes["vae_batch_size"],
            image_size=self.image_size or sizes["image_size"],
            sample_batches=self.sample_batches or sizes["sample_batches"],
        )


def model_configs(cfg: DiffusionBench) -> dict[str, Any]:
    """The autoencoder, RGB-D and point goal model configs of the preset at the bench's sizes."""
    size = (cfg.image_size, cfg.image_size)
    run = diff.DiffusionConfig(
        kind="rgbd", model=cfg.preset, vae_workdir="(bench)",
        loader=dataclasses.replace(diff.DiffusionConfig().loader, max_prompt_tokens=cfg.prompt_len),
    )  # fmt: skip
    vae = diff.vae_config(cfg.preset, size, cfg.dtype)
    return {
        "vae": vae,
        "rgbd": diff.rgbd_config(run, vae, size, cfg.vocab_size, cfg.dtype),
        "point": diff.point_config(run, _BOUNDS, size, cfg.vocab_size, cfg.dtype),
    }


def _unet_loss(model, batch, rng):
    """The UNet alone: MSE of its prediction on noisy latents against a random target (what the
    PyTorch side-by-side computes)."""
    pred = model(batch["x_t"], batch["t"], batch["cond"], batch["cond_mask"])
    return jnp.mean(jnp.square(pred - batch["target"])), {}


def _train_program(part: str, cfg: DiffusionBench, mcfgs: dict):
    """(model_fn, loss_fn, host batch, images per sample) of a training part."""
    rng = jax.random.key(cfg.seed)
    if part == "vae":
        b = cfg.vae_batch_size
        batch = fake_frames(rng, b, cfg.image_size, cfg.image_size)
        batch["scene_valid"] = np.ones((b, 1), bool)
        return mcfgs["vae"].create, diff.vae_loss_fn(1e-6), batch, 4, b
    b = cfg.batch_size
    if part == "unet":
        ucfg = mcfgs["rgbd"].unet
        side = cfg.image_size // mcfgs["vae"].downsample_factor
        ucfg = dataclasses.replace(ucfg, sample_size=side)
        batch = {k: np.asarray(v) for k, v in ucfg.fake_inputs(rng, b).items()}
        batch["target"] = np.asarray(jax.random.normal(rng, batch["x_t"].shape[:-1] + (8,)))
        return ucfg.create, _unet_loss, batch, 1, b
    mcfg = mcfgs[part]
    return mcfg.create, diff.goal_loss_fn, mcfg.fake_batch(rng, b), 1, b


def bench_train_part(part: str, cfg: DiffusionBench, mcfgs: dict) -> dict[str, Any]:
    model_fn, loss_fn, batch, per_sample, b = _train_program(part, cfg, mcfgs)
    mesh = sharding.make_mesh(sharding.MeshConfig(), jax.devices()[:1])
    optimizer = make_optimizer(diff.DiffusionConfig().optimizer, diff.trainable_mask(part, 0))
    graphdef, state = state_lib.create(model_fn, optimizer, mesh, jax.random.key(cfg.seed))
    step = step_lib.jit_train_step(
        step_lib.make_train_step(graphdef, optimizer, loss_fn), state_lib.state_shardings(state),
        mesh,
    )  # fmt: skip
    batch = sharding.shard_batch(batch, mesh)
    rng = jax.random.key(cfg.seed + 1)
    leaves = step.leaves(state)  # the flat program, as the training loop calls it
    compiled, compile_s, flops = _compile_counted(step.flat, leaves, batch, rng)

    def call():
        nonlocal leaves
        leaves, metrics = compiled(leaves, batch, rng)
        return metrics

    times = _timed(call, cfg.warmup, cfg.steps)
    loss = float(call()["loss"])
    if not np.isfinite(loss):
        raise FloatingPointError(f"bench diffusion {part}: the loss became {loss}")
    device = jax.devices()[0]
    peak = None if device.platform == "cpu" else peak_flops(device.device_kind)
    seconds = times["mean_s"]
    return {
        "batch": b,
        "params": sum(int(np.prod(x.shape)) for x in jax.tree.leaves(state.params)),
        "compile_s": compile_s,
        "step_s": times,
        "images_per_s": b * per_sample / seconds,
        "flops_per_step": flops,
        "mfu": None if peak is None else flops / seconds / peak,
        "peak_memory_bytes": _peak_memory(device),
        "final_loss": loss,
    }


def _guidance(kind: str, guidance: tuple[float, ...]):
    if not guidance:
        return None
    if kind == "rgbd" and len(guidance) == 2:
        return tuple(guidance)
    return float(guidance[-1])


def bench_sample_part(part: str, cfg: DiffusionBench, mcfgs: dict) -> dict[str, Any]:
    """Latency of one jitted `sample` call (DDIM, `sample_steps`) per batch size."""
    mcfg = mcfgs[part]
    graphdef, params = nnx.split(mcfg.create(nnx.Rngs(cfg.seed)))
    scale = _guidance(part, cfg.guidance)

    @jax.jit
    def sample(params, batch, rng):
        model = nnx.merge(graphdef, params)
        cond, mask = model.text_condition(batch)
        return model.sample(batch, rng, cond, mask, steps=cfg.sample_steps, guidance=scale)

    rows = {}
    rng = jax.random.key(cfg.seed)
    for b in cfg.sample_batches:
        batch = jax.device_put(mcfg.fake_batch(rng, b))
        compiled, compile_s = _compile(sample, params, batch, rng)
        t = _timed(lambda c=compiled, x=batch: c(params, x, rng), cfg.warmup, cfg.runs)
        rows[str(b)] = {"compile_s": compile_s, **t, "samples_per_s": b / t["mean_s"]}
    return rows


def bench_diffusion(cfg: DiffusionBench) -> dict[str, Any]:
    """Time the configured parts; print a table and return JSON-able results."""
    cfg = cfg.resolved()
    mcfgs = model_configs(cfg)
    train, sample = {}, {}
    result = {
        "benchmark": "diffusion",
        "config": dataclasses.asdict(cfg),
        "hardware": hardware(),
        "models": {k: dataclasses.asdict(v) for k, v in mcfgs.items()},
        "train": train,
        "sample": sample,
        "timing": "fixed fake batches resident on the device, outputs blocked on; train steps "
        f"include the AdamW update; compute {cfg.dtype}, params float32",
    }
    rows = [
        ("preset", f"{cfg.preset}, compute {cfg.dtype}, {cfg.image_size}x{cfg.image_size} images"),
        ("hardware", result["hardware"]["device"]),
    ]
    print(f"{rows[0][1]}, on {rows[1][1]}", flush=True)
    # Each part is printed and, with --json, saved as soon as it is timed: a run cut short
    # (cold compiles of every part add up) keeps what it measured, marked incomplete.
    for part in cfg.parts:
        r = train[part] = bench_train_part(part, cfg, mcfgs)
        mfu = None if r["mfu"] is None else 100 * r["mfu"]
        rows.append((
            f"train {part} (batch {r['batch']}, {r['params'] / 1e6:.1f}M params)",
            f"{r['step_s']['mean_s'] * 1e3:.1f} ms/step, {r['images_per_s']:.1f} images/s, "
            f"MFU {_fmt(mfu, '.1f')}%, compile {r['compile_s']:.1f} s",
        ))  # fmt: skip
        _progress(cfg, result, rows[-1])
        if part in ("rgbd", "point"):
            sample[part] = bench_sample_part(part, cfg, mcfgs)
            for b, r in sample[part].items():
                rows.append((
                    f"sample {part} b={b} ({cfg.sample_steps} DDIM steps)",
                    f"{r['mean_s'] * 1e3:.1f} ms (p50 {r['p50_s'] * 1e3:.1f}), "
                    f"{r['samples_per_s']:.1f} goals/s, compile {r['compile_s']:.1f} s",
                ))  # fmt: skip
                _progress(cfg, result, rows[-1])
    _print_table(rows)
    return result


def _progress(cfg: DiffusionBench, result: dict[str, Any], row: tuple[str, str]) -> None:
    print(f"  done: {row[0]}: {row[1]}", flush=True)
    if cfg.json:
        Path(cfg.json).parent.mkdir(parents=True, exist_ok=True)
        write_json(cfg.json, {**result, "incomplete": True})
